"""A recording of `taskpref demo`, read by an MCAP implementation other than the writer's.

The recorder writes with the Python `mcap` package; tests/mcap_js/check_mcap.mjs reads the
file with the TypeScript one (@mcap/core, on node), validating every CRC it offers, and
every message against its channel's JSON Schema with ajv. The test runs a real router and
`taskpref demo --no-router` against it, with a subscriber of its own on the robot's keys
from before the demo starts, and checks the file against what that subscriber received.

The checker's own failures are shown on files built here: truncated, a flipped byte in a
chunk, in the summary, in the data section, and a message its schema rejects.
"""

from __future__ import annotations

import hashlib
import json
import threading
from collections import Counter, defaultdict
from pathlib import Path

import pytest
from helpers import free_endpoint
from mcap.writer import CompressionType, Writer
from system_support import (
    System,
    check_mcap,
    wait_subscription_routed,
)
from taskpref.schemas.keys import parse_channel_key

ROBOT = "mcapjs"
SESSION = "independent-1"
DEMOS = 3
DEMO_TIMEOUT_S = 120.0  # a hang guard only; the demo takes about 7 s


class Recording:
    """The demo's file, the checker's report on it, and what our own subscriber received."""

    def __init__(self, path: Path, report: dict, received: list[tuple[str, bytes]]):
        self.path = path
        self.report = report
        self.received = received


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Recording:
    directory = tmp_path_factory.mktemp("mcap_independent")
    endpoint = free_endpoint()
    out = directory / "demo.mcap"
    probe_key = f"taskpref/{ROBOT}/probe/routed"
    received: list[tuple[str, bytes]] = []
    lock = threading.Lock()
    probe_seen = threading.Event()

    def on_sample(key: str, payload: bytes) -> None:
        if key == probe_key:
            probe_seen.set()
            return
        with lock:
            received.append((key, payload))

    with System(endpoint, ROBOT, directory) as system:
        system.start_router()
        system.bus.subscribe(f"taskpref/{ROBOT}/**", on_sample)
        wait_subscription_routed(endpoint, ROBOT, probe_key, probe_seen)
        demo = system.start("demo", [
            "demo", "--no-router", "--endpoint", endpoint, "--robot", ROBOT,
            "--record", str(out), "--session", SESSION, "--demos", str(DEMOS),
            "--seed", "3", "--snapshot-dir", str(directory / "snapshots"),
            "--dashboard-out", str(directory / "dashboards"),
        ])
        assert demo.wait(DEMO_TIMEOUT_S) == 0, demo.tail()
        with lock:
            seen = list(received)

    check = check_mcap(out)
    assert check.returncode == 0 and check.report is not None, (
        f"check_mcap exited {check.returncode}: {check.stderr}"
        + (f"\nvalidation failures: {check.report['validationFailures']}"
           if check.report else ""))
    return Recording(out, check.report, seen)


def _channel_messages(received: list[tuple[str, bytes]]) -> Counter[tuple[str, str]]:
    """(key, sha256 of the payload) of what arrived on the session's channel keys."""
    out: Counter[tuple[str, str]] = Counter()
    for key, payload in received:
        try:
            robot, session, _ = parse_channel_key(key)
        except ValueError:
            continue
        if (robot, session) == (ROBOT, SESSION):
            out[(key, hashlib.sha256(payload).hexdigest())] += 1
    return out


def test_every_crc_is_there_and_valid(recording):
    crc = recording.report["crc"]
    assert crc["summary"] == {"present": True, "valid": True}
    assert crc["chunks"]["count"] >= 1
    assert crc["chunks"]["withCrc"] == crc["chunks"]["count"] and crc["chunks"]["valid"]
    # Optional in MCAP (zero: not computed); the recorder computes it.
    assert crc["dataSection"]["present"] and crc["dataSection"]["valid"] is True
    assert recording.report["chunkCompression"] == ["zstd"]
    assert recording.report["indexedMessages"] == len(recording.report["messages"])


def test_schemas_are_json_schemas_of_objects(recording):
    schemas = recording.report["schemas"]
    assert schemas
    for schema in schemas:
        assert schema["encoding"] == "jsonschema", schema["name"]
        assert schema["data"]["type"] == "object", schema["name"]
        assert schema["data"]["$schema"].startswith("https://json-schema.org/"), schema["name"]
    assert len({s["name"] for s in schemas}) == len(schemas)


def test_one_json_channel_per_key_of_the_robot_and_session(recording):
    channels = recording.report["channels"]
    schema_names = {s["id"]: s["name"] for s in recording.report["schemas"]}
    topics = [c["topic"] for c in channels]
    assert len(topics) == len(set(topics)), f"a key on several channels: {sorted(topics)}"
    assert {m["topic"] for m in recording.report["messages"]} == set(topics)
    for channel in channels:
        robot, session, name = parse_channel_key(channel["topic"])
        assert (robot, session) == (ROBOT, SESSION), channel["topic"]
        assert channel["messageEncoding"] == "json", channel["topic"]
        assert schema_names[channel["schemaId"]] == f"taskpref.{name}", channel["topic"]
    assert {parse_channel_key(t)[2] for t in topics} >= {"demo", "action", "question",
                                                         "answer", "model"}


def test_every_message_validates_against_its_schema(recording):
    assert recording.report["validationFailures"] == []
    assert len(recording.report["messages"]) > 0


def test_sequences_and_times_are_the_messages_own(recording):
    by_key: dict[tuple[str, str], list[int]] = defaultdict(list)
    for m in recording.report["messages"]:
        body = json.loads(m["data"])
        assert int(m["sequence"]) == body["seq"], m
        assert int(m["publishTime"]) == body["stamp_ns"], m
        assert int(m["logTime"]) >= int(m["publishTime"]) - 10**9, m  # receive, not invent
        # several services may report errors, each with its own sequence
        publisher = body.get("service", "") if m["topic"].endswith("/error") else ""
        by_key[(m["topic"], publisher)].append(body["seq"])
    for key, seqs in by_key.items():
        assert sorted(seqs) == list(range(len(seqs))), f"{key}: sequences {sorted(seqs)}"


def test_every_message_our_subscriber_received_is_in_the_file(recording):
    received = _channel_messages(recording.received)
    in_file = Counter((m["topic"], m["sha256"]) for m in recording.report["messages"])
    assert sum(received.values()) > 0
    missing = received - in_file
    assert not missing, (
        f"{sum(missing.values())} of {sum(received.values())} messages received are not in"
        f" the file: {sorted(k for k, _ in missing)}")


def test_the_metadata_names_the_robot_and_task(recording):
    records = [m for m in recording.report["metadata"] if m["name"] == "taskpref"]
    assert len(records) == 1, recording.report["metadata"]
    assert records[0]["metadata"]["robot"] == ROBOT
    assert records[0]["metadata"]["task"] == "sandwich"
    # The session's own record: how its learner learned it, the task file included.
    (session,) = [m["metadata"] for m in recording.report["metadata"]
                  if m["name"] == f"taskpref.session.{SESSION}"]
    assert json.loads(session["config"])["seed"] == 3
    assert session["task"] == "sandwich" and "[[actions]]" in session["task_toml"]
    assert json.loads(session["versions"])["python"]
    assert recording.report["header"]["library"].startswith("taskpref ")


# -- the checker fails on bad files ------------------------------------------------------------


def test_a_truncated_recording_is_rejected(recording, tmp_path):
    data = recording.path.read_bytes()
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(data[: len(data) * 2 // 3])
    check = check_mcap(truncated)
    assert check.returncode == 1 and check.report is None
    assert "invalid MCAP" in check.stderr, check.stderr


SCHEMA = {"$schema": "https://json-schema.org/draft/2020-12/schema", "type": "object",
          "properties": {"n": {"type": "integer", "minimum": 0}}, "required": ["n"]}


def _write(path: Path, payloads: list[bytes], *, data_crc: bool = False) -> bytes:
    """A small file of our own: uncompressed chunks, so flipped bytes meet the CRCs."""
    with open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.NONE, enable_data_crcs=data_crc)
        writer.start(profile="", library="test")
        writer.add_metadata("taskpref", {"robot": "r", "task": "MARKED-TASK"})
        schema = writer.register_schema("t.x", "jsonschema", json.dumps(SCHEMA).encode())
        channel = writer.register_channel("taskpref/r/s/MARKED-TOPIC", "json", schema)
        for i, payload in enumerate(payloads):
            writer.add_message(channel, log_time=i + 1, data=payload, publish_time=i + 1,
                               sequence=i)
        writer.finish()
    return path.read_bytes()


def _flip(data: bytes, marker: bytes, *, last: bool = False) -> bytes:
    at = data.rfind(marker) if last else data.find(marker)
    assert at >= 0, marker
    out = bytearray(data)
    out[at] ^= 0x20
    return bytes(out)


def test_a_valid_file_of_our_own_passes(tmp_path):
    path = tmp_path / "good.mcap"
    _write(path, [b'{"n": 1}', b'{"n": 2}'], data_crc=True)
    check = check_mcap(path)
    assert check.returncode == 0, check.stderr
    assert check.report["crc"]["dataSection"] == {
        "present": True, "valid": True, "computed": check.report["crc"]["dataSection"]["computed"]}
    assert [m["data"] for m in check.report["messages"]] == ['{"n": 1}', '{"n": 2}']


@pytest.mark.parametrize("marker, last, reason", [
    (b'"n": 2', False, "Incorrect chunk CRC"),  # a message's data, inside the chunk
    (b"taskpref", True, "Incorrect summary CRC"),  # the metadata index, in the summary
    (b"MARKED-TASK", False, "Incorrect data section CRC"),  # the metadata record
])
def test_a_flipped_byte_fails_its_crc(tmp_path, marker, last, reason):
    path = tmp_path / "flipped.mcap"
    path.write_bytes(_flip(_write(path, [b'{"n": 1}', b'{"n": 2}'], data_crc=True), marker,
                           last=last))
    check = check_mcap(path)
    assert check.returncode == 1 and check.report is None
    assert reason in check.stderr, check.stderr


def test_a_message_its_schema_rejects_is_reported(tmp_path):
    path = tmp_path / "invalid-message.mcap"
    _write(path, [b'{"n": 1}', b'{"n": -1}', b'{"m": 0}', b"not json"])
    check = check_mcap(path)
    assert check.returncode == 3, check.stderr
    failures = check.report["validationFailures"]
    assert [f["sequence"] for f in failures] == ["1", "2", "3"]
    assert "must be >= 0" in failures[0]["errors"][0]
    assert "must have required property 'n'" in failures[1]["errors"][0]
    assert "not UTF-8 JSON" in failures[2]["errors"][0]
