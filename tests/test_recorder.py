"""The recorder: messages on taskpref/<robot>/** into an MCAP file, read back with mcap.

1. On the in-memory bus: one MCAP channel per key, the channel's JSON Schema (an object
   root) as a jsonschema schema, JSON messages with publish_time = stamp_ns and sequence =
   seq, the bytes unchanged, the "taskpref" metadata record, zstd chunks; undecodable
   payloads and non-channel keys skipped and counted; a flush every flush_s leaves the
   chunks readable in an unfinished file.
2. Real processes on loopback: a router, the recorder (`python -m
   taskpref.services.recorder.main`), the learner, the dialogue and the capture for one
   demonstration; after SIGTERM the recorder exits 0 and its file holds exactly the
   messages (key, payload) the test's own subscriber saw on the session's keys.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from contextlib import suppress

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader
from system_support import System, free_port
from taskpref.schemas.keys import SessionKeys
from taskpref.schemas.messages import (
    ActionObserved,
    AnswerGiven,
    DemoStarted,
    NoQuestion,
    QuestionExpired,
)
from taskpref.services.bus import MemoryBus, MessageWriter
from taskpref.services.recorder.service import (
    METADATA_NAME,
    RecorderService,
    RecordingMetadata,
)

ROBOT = "rec1"


def _metadata() -> RecordingMetadata:
    return RecordingMetadata.collect(ROBOT, "sandwich")


def _publish_session(bus: MemoryBus, session: str) -> None:
    writer = MessageWriter(bus)
    k = SessionKeys(ROBOT, session)
    writer.send(k.demo, DemoStarted, session, demo=0)
    writer.send(k.action, ActionObserved, session, demo=0, step=0, action="bread")
    writer.send(k.question, NoQuestion, session, demo=0, step=0, reason="threshold")
    writer.send(k.action, ActionObserved, session, demo=0, step=1, action="butter")
    writer.send(k.question, QuestionExpired, session, question_id="q1", reason="new_action")
    writer.send(k.answer, AnswerGiven, session, question_id="q1", answer="dont_know")


def _read(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = list(reader.iter_messages(log_time_order=False))
        metadata = list(reader.iter_metadata())
    return summary, messages, metadata


def test_records_every_channel_key_with_schema_stamps_and_metadata(tmp_path):
    bus = MemoryBus()
    path = tmp_path / "rec.mcap"
    times = iter(range(1_000, 1_000_000, 7))
    with RecorderService(bus, path, _metadata(), clock=lambda: next(times)) as recorder:
        recorder.subscribe()
        _publish_session(bus, "s1")
        _publish_session(bus, "s2")
        bus.publish("taskpref/rec1/s1/action", b"not json")  # skipped and counted
        bus.publish("taskpref/other/s1/action", b"{}")  # another robot: not subscribed
        assert recorder.drain() == 13
    published = bus.messages("taskpref/rec1/*/*")[:12]
    assert recorder.skipped == {"taskpref/rec1/s1/action": 1}
    assert recorder.messages == 12

    summary, messages, metadata = _read(path)
    topics = sorted(c.topic for c in summary.channels.values())
    assert topics == sorted({k for k, _ in published})
    assert len(topics) == 8  # demo, action, question, answer for s1 and s2
    assert all(c.message_encoding == "json" for c in summary.channels.values())
    # one schema per channel type, shared by both sessions' keys
    assert len(summary.schemas) == 4
    for schema in summary.schemas.values():
        assert schema.encoding == "jsonschema"
        root = json.loads(schema.data)
        assert root["type"] == "object"
        assert schema.name == f"taskpref.{root['title'].split()[1]}"
    for channel in summary.channels.values():
        name = summary.schemas[channel.schema_id].name
        assert name == f"taskpref.{channel.topic.rsplit('/', 1)[1]}"

    assert [(c.topic, m.data) for _, c, m in messages] == published
    for (_, _, message), (_, payload) in zip(messages, published, strict=True):
        decoded = json.loads(payload)
        assert message.publish_time == decoded["stamp_ns"]
        assert message.sequence == decoded["seq"]
        assert message.data == payload
    log_times = [m.log_time for _, _, m in messages]
    assert log_times == sorted(log_times) and len(set(log_times)) == len(log_times)

    assert [m.name for m in metadata] == [METADATA_NAME]
    record = metadata[0].metadata
    assert record["robot"] == ROBOT and record["task"] == "sandwich"
    for name in ("taskpref", "python", "numpy", "zenoh", "mcap"):
        assert record[f"version.{name}"] not in ("", "unknown"), name

    assert summary.chunk_indexes
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    assert summary.statistics.message_count == 12


def test_flush_ends_the_chunk_so_an_unfinished_file_keeps_it(tmp_path):
    bus = MemoryBus()
    path = tmp_path / "rec.mcap"
    now = [100.0]
    with RecorderService(bus, path, _metadata(), flush_s=1.0,
                         monotonic=lambda: now[0]) as recorder:
        recorder.subscribe()
        _publish_session(bus, "s1")
        recorder.drain()
        recorder.tick(now[0] + 0.5)
        assert _messages_on_disk(path) == []  # still in the chunk in progress
        recorder.tick(now[0] + 1.0)
        on_disk = _messages_on_disk(path)  # the file has no summary or footer yet
        assert on_disk == [p for _, p in bus.messages("taskpref/rec1/**")]
    summary, _, _ = _read(path)
    assert len(summary.chunk_indexes) == 1


def _messages_on_disk(path) -> list[bytes]:
    """Messages in the complete records of a file being written (as after a SIGKILL)."""
    out = []
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, McapMessage):
                    out.append(record.data)
        except (McapError, EOFError, ValueError):
            pass
    return out


def test_records_a_session_of_real_processes(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    robot, session = "recorder-test", "rs1"
    out = tmp_path / "session.mcap"
    with System(endpoint, robot, tmp_path) as system:
        system.start_router()
        log_path = tmp_path / "recorder.log"
        with open(log_path, "wb") as log_file:
            recorder = subprocess.Popen(
                [sys.executable, "-m", "taskpref.services.recorder.main", "--connect", endpoint,
                 "--robot", robot, "--connect-timeout", "20", "--out", str(out)],
                stdin=subprocess.DEVNULL, stdout=log_file, stderr=subprocess.STDOUT,
                env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True,
            )
        try:
            try:
                system.wait_alive("recorder")
            except AssertionError as exc:
                raise AssertionError(f"{exc}\n{log_path.read_text()}") from None
            seen: list[tuple[str, bytes]] = []
            system.bus.subscribe(f"taskpref/{robot}/{session}/*",
                                 lambda k, p: seen.append((k, p)))
            system.start_learner(tmp_path / "snapshots", 2)
            system.start_dialogue(2)
            capture = system.start_capture(session, 2, 1)
            assert capture.wait(40.0) == 0, system.logs()
            # the recorder's and our subscriptions are two paths through the router: let
            # the last messages (published as the capture ends) reach both
            time.sleep(1.0)
            recorder.send_signal(signal.SIGTERM)
            assert recorder.wait(timeout=15) == 0, log_path.read_text()
        finally:
            if recorder.poll() is None:
                with suppress(ProcessLookupError):
                    os.killpg(recorder.pid, signal.SIGKILL)
                recorder.wait()
        expected = Counter(seen)

    assert {k.rsplit("/", 1)[1] for k, _ in expected} >= {"demo", "action", "model"}
    summary, messages, metadata = _read(out)
    prefix = f"taskpref/{robot}/{session}/"
    recorded = Counter((c.topic, m.data) for _, c, m in messages if c.topic.startswith(prefix))
    assert recorded == expected
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    assert metadata[0].metadata["robot"] == robot
    assert f"{len(messages)} messages" in log_path.read_text()


@pytest.mark.parametrize("flush_s", [0.0, -1.0])
def test_flush_period_must_be_positive(tmp_path, flush_s):
    with pytest.raises(ValueError, match="flush_s"):
        RecorderService(MemoryBus(), tmp_path / "x.mcap", _metadata(), flush_s=flush_s)
