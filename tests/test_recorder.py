"""The recorder: messages on taskpref/<robot>/** into an MCAP file, read back with mcap.

1. On the in-memory bus: one MCAP channel per key, the channel's JSON Schema (an object
   root) as a jsonschema schema, JSON messages with publish_time = stamp_ns and sequence =
   seq, the bytes unchanged, the "taskpref" metadata record, zstd chunks; undecodable
   payloads and non-channel keys skipped and counted; a flush every flush_s leaves the
   chunks readable in an unfinished file.
2. Real processes on loopback: a router, the recorder (`python -m
   taskpref.services.recorder.main`), the learner, the dialogue and the capture for one
   demonstration; once the session is over and the recorder's flushed file holds what the
   test's own subscriber saw, SIGTERM: the recorder exits 0 and its file holds exactly the
   messages (key, payload) that subscriber saw on the session's keys.
3. Losses: a loss reported by the transport becomes exactly one RecordingGap in the file
   (on the in-memory bus, by a direct call); and for real, a publisher with a cache of 3
   sends 10 messages while the router is down (killed with SIGKILL, then started again) and
   one more once it is back: the recorder gets the last 3 from the publisher's cache and
   writes one gap record for the 8 before them.
4. Signals arriving again and again while the worker waits never stall its step().
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from contextlib import suppress

import pytest
from helpers import free_endpoint, mcap_messages
from mcap.reader import make_reader
from system_support import (
    ChannelLog,
    LivelinessWatch,
    System,
    demo_ended,
    wait_until_recorded,
)
from taskpref.schemas.keys import SessionKeys, alive_key, decoder_for
from taskpref.schemas.messages import (
    ActionObserved,
    AnswerGiven,
    DemoStarted,
    NoQuestion,
    QuestionExpired,
    RecordingGap,
    encode,
)
from taskpref.services.kit.bus import MemoryBus, MessageWriter
from taskpref.services.recorder.service import (
    METADATA_NAME,
    UNKNOWN_SESSION,
    RecorderService,
    RecordingMetadata,
)
from taskpref.services.runtime import ZenohOptions, open_bus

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
        assert mcap_messages(path) == []  # still in the chunk in progress
        recorder.tick(now[0] + 1.0)
        # The file has no summary or footer yet.
        on_disk = [data for _, _, data in mcap_messages(path)]
        assert on_disk == [p for _, p in bus.messages("taskpref/rec1/**")]
    summary, _, _ = _read(path)
    assert len(summary.chunk_indexes) == 1


def test_records_a_session_of_real_processes(tmp_path):
    endpoint = free_endpoint()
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
            seen = ChannelLog(system)
            system.start_learner(tmp_path / "snapshots", 2)
            system.start_dialogue(2)
            capture = system.start_capture(session, 2, 1)
            assert capture.wait(40.0) == 0, system.logs()
            # The session is over once its DemoEnded is out; the recorder and this test hear
            # it by two paths through the router: stop the recorder once its flushed file
            # holds every message this test saw.
            seen.wait_until(lambda items: demo_ended(items, system.keys(session), 0), 20.0,
                            "the session's DemoEnded")
            wait_until_recorded(out, seen.snapshot(), 20.0)
            recorder.send_signal(signal.SIGTERM)
            assert recorder.wait(timeout=15) == 0, log_path.read_text()
        finally:
            if recorder.poll() is None:
                with suppress(ProcessLookupError):
                    os.killpg(recorder.pid, signal.SIGKILL)
                recorder.wait()
        prefix = f"taskpref/{robot}/{session}/"
        expected = Counter(item for item in seen.snapshot() if item[0].startswith(prefix))

    assert {k.rsplit("/", 1)[1] for k, _ in expected} >= {"demo", "action", "model"}
    summary, messages, metadata = _read(out)
    recorded = Counter((c.topic, m.data) for _, c, m in messages if c.topic.startswith(prefix))
    assert recorded == expected
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    assert metadata[0].metadata["robot"] == robot
    assert f"{len(messages)} messages" in log_path.read_text()


@pytest.mark.parametrize("flush_s", [0.0, -1.0])
def test_flush_period_must_be_positive(tmp_path, flush_s):
    with pytest.raises(ValueError, match="flush_s"):
        RecorderService(MemoryBus(), tmp_path / "x.mcap", _metadata(), flush_s=flush_s)


# -- losses ----------------------------------------------------------------------------------


def test_a_reported_loss_becomes_one_gap_record_in_the_file(tmp_path, caplog):
    bus = MemoryBus()
    path = tmp_path / "gaps.mcap"
    times = iter(range(5_000, 1_000_000, 10))
    with caplog.at_level(logging.INFO, logger="taskpref.recorder"), RecorderService(
        bus, path, _metadata(), clock=lambda: next(times)
    ) as recorder:
        recorder.subscribe()
        _publish_session(bus, "s1")  # received at 5000 ... 5050
        recorder.missed("taskpref/rec1/**", 4, "zid1:7", "taskpref/rec1/s1/action")  # at 5060
        # a publisher none of whose messages arrived: its key is not known
        recorder.missed("taskpref/rec1/**", 2, "zid2:3", None)  # at 5070
        assert recorder.drain() == 8
    assert recorder.lost == 6

    summary, messages, _ = _read(path)
    gaps = [(c.topic, m) for _, c, m in messages if c.topic.endswith("/gap")]
    assert [topic for topic, _ in gaps] == ["taskpref/rec1/s1/gap", "taskpref/rec1/unknown/gap"]
    decoded = [decoder_for("gap").decode(m.data) for _, m in gaps]
    assert decoded == [
        RecordingGap(session="s1", seq=0, stamp_ns=5060, key="taskpref/rec1/s1/action",
                     missed=4, source="zid1:7"),
        RecordingGap(session=UNKNOWN_SESSION, seq=1, stamp_ns=5070, key="taskpref/rec1/**",
                     missed=2, source="zid2:3"),
    ]
    assert recorder.gaps == decoded
    assert [(m.log_time, m.publish_time, m.sequence) for _, m in gaps] == [
        (5060, 5060, 0), (5070, 5070, 1)]
    gap_channels = [c for c in summary.channels.values() if c.topic.endswith("/gap")]
    assert {summary.schemas[c.schema_id].name for c in gap_channels} == {"taskpref.gap"}
    # the session's own messages are there as before
    assert [m.data for _, c, m in messages if not c.topic.endswith("/gap")] == [
        p for _, p in bus.messages("taskpref/rec1/**")]

    errors = [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]
    assert any("4 message(s) of taskpref/rec1/s1/action lost" in e for e in errors), errors
    assert any("2 message(s) of taskpref/rec1/** lost" in e for e in errors), errors
    assert any("2 gap record(s): 6 message(s) lost" in e for e in errors), errors


def _record_until(recorder: RecorderService, done, what: str, timeout_s: float = 20.0) -> None:
    """Run the recorder's worker (as its process does) until done() holds."""
    deadline = time.monotonic() + timeout_s
    while not done():
        assert time.monotonic() < deadline, f"{what}: not within {timeout_s:g} s"
        recorder.step(timeout_s=0.05)


def test_a_loss_beyond_the_publishers_cache_is_recovered_in_part_and_recorded_as_a_gap(
    tmp_path, caplog
):
    """The router is killed while a publisher with a cache of 3 sends 10 messages (steps
    2-11), then started again: with no new message, the publisher's next heartbeat tells the
    recorder what it lacks, which gets 9, 10 and 11 from the cache and one gap record for
    the 7 others; then step 12 comes as it is sent."""
    endpoint = free_endpoint()
    robot, session = "recorder-gap", "g1"
    key = SessionKeys(robot, session).action
    token = alive_key(robot, "recorder")
    path = tmp_path / "gap.mcap"
    options = ZenohOptions(connect=(endpoint,), robot=robot, connect_timeout_s=20.0)
    with System(endpoint, robot, tmp_path) as system, caplog.at_level(logging.ERROR):
        router = system.start_router()
        with open_bus(options) as recorder_bus, RecorderService(
            recorder_bus, path, RecordingMetadata.collect(robot, "sandwich")
        ) as recorder, open_bus(options, cache_samples=3, heartbeat_s=0.2) as publisher:
            recorder.subscribe()
            recorder_bus.alive(token)  # after the subscription, as `taskpref record` does
            recorder_seen = LivelinessWatch(publisher, token)
            router_seen = LivelinessWatch(system.bus, alive_key(robot, "router"))
            recorder_seen.wait_until(alive=True)
            router_seen.wait_until(alive=True)
            writer = MessageWriter(publisher)

            def send(step: int) -> None:
                writer.send(key, ActionObserved, session, demo=0, step=step, action="bread")

            send(0)
            send(1)
            _record_until(recorder, lambda: recorder.messages == 2, "steps 0 and 1")
            router.kill()
            recorder_seen.wait_until(alive=False)  # the publisher knows it is cut off
            for step in range(2, 12):
                send(step)
            router_seen.wait_until(alive=False)
            system.start_router()
            recorder_seen.wait_until(alive=True)  # both are back, on the new router
            _record_until(recorder, lambda: recorder.gaps and recorder.messages == 6,
                          "the cached tail and a gap record, before anything new is sent")
            send(12)
            _record_until(recorder, lambda: recorder.messages == 7, "step 12")
        assert recorder_bus.missed == 7

    _, messages, _ = _read(path)
    actions = [decoder_for("action").decode(m.data) for _, c, m in messages if c.topic == key]
    assert [a.step for a in actions] == [0, 1, 9, 10, 11, 12]
    [gap] = [decoder_for("gap").decode(m.data) for _, c, m in messages if c.topic.endswith("/gap")]
    assert (gap.key, gap.session, gap.missed, gap.seq) == (key, session, 7, 0)
    assert gap.source.startswith(f"{publisher.zid}:")
    errors = [r.getMessage() for r in caplog.records if r.name == "taskpref.recorder"]
    assert any(f"7 message(s) of {key} lost" in e for e in errors), errors


# -- the worker's wait -------------------------------------------------------------------------

_SEND_SIGNALS = """
import os, signal, time
for _ in range(10000):
    os.kill({pid}, signal.SIGUSR1)
    time.sleep(0.0002)
"""


def test_signals_arriving_while_the_worker_waits_do_not_stall_it(tmp_path):
    """SIGTERM reaches `taskpref record` while its worker waits in step(); the wait must
    still end at its timeout, so the loop sees the stop event (a queue.SimpleQueue's
    get(timeout) interrupted by a signal could wait forever in CPython 3.11)."""
    previous = signal.signal(signal.SIGUSR1, lambda *_: None)
    sender = subprocess.Popen([sys.executable, "-c", _SEND_SIGNALS.format(pid=os.getpid())])
    try:
        with RecorderService(MemoryBus(), tmp_path / "waits.mcap", _metadata()) as recorder:
            steps = 0
            while sender.poll() is None and steps < 500:
                # a step still waiting 2 s after its 0.5 ms timeout is stuck: this frees it
                rescue = threading.Timer(2.0, recorder.receive, ("rescue", b""))
                rescue.start()
                recorder.step(timeout_s=0.0005)
                rescue.cancel()
                steps += 1
        assert recorder.skipped == {}, f"a step waited for the rescue message ({steps} steps)"
        assert steps > 100  # the signals came while it waited, again and again
    finally:
        sender.kill()
        sender.wait()
        signal.signal(signal.SIGUSR1, previous)


class HistoryBus(MemoryBus):
    """A MemoryBus that takes history subscriptions, noting them (a cache it does not have)."""

    publisher_caches = True

    def __init__(self):
        super().__init__()
        self.history_subscriptions: list[str] = []

    def subscribe(self, key_expr, handler, *, history: bool = False, on_miss=None):
        if history:
            self.history_subscriptions.append(key_expr)
        super().subscribe(key_expr, handler)


def test_a_key_that_starts_late_is_fetched_again_and_repeats_are_written_once(tmp_path):
    bus = HistoryBus()
    path = tmp_path / "rec.mcap"
    k = SessionKeys(ROBOT, "s1")
    writer = MessageWriter(bus)
    with RecorderService(bus, path, _metadata()) as recorder:
        recorder.subscribe()
        assert bus.history_subscriptions == [f"taskpref/{ROBOT}/**"]
        writer.send(k.demo, DemoStarted, "s1", demo=0)  # seq 0: nothing to fetch
        writer.resume(k.action, 5)
        late = writer.send(k.action, ActionObserved, "s1", demo=0, step=5, action="bread")
        recorder.drain()
        # the action key began at seq 5: one more history subscription, on that key only
        assert bus.history_subscriptions == [f"taskpref/{ROBOT}/**", k.action]
        bus.publish(k.action, encode(late))  # the same message again: both subscriptions
        recorder.drain()  # deliver it, and neither copy is written
        assert recorder.duplicates == 2 and recorder.messages == 2
    _, messages, _ = _read(path)
    assert sorted(m.sequence for _, _, m in messages) == [0, 5]



def test_a_flood_of_new_keys_makes_at_most_max_channels_channels(tmp_path, caplog):
    """A session's keys go on being recorded once the file has its channels; the keys of a
    flood beyond them are counted (over_channels), one summary line, nothing else kept."""
    bus = MemoryBus()
    path = tmp_path / "flood.mcap"
    with caplog.at_level(logging.INFO, logger="taskpref.recorder"), RecorderService(
            bus, path, _metadata(), max_channels=6) as recorder:
        recorder.subscribe()
        _publish_session(bus, "s1")  # 4 channels
        flood = MessageWriter(bus)
        for i in range(50):
            flood.send(SessionKeys(ROBOT, f"junk-{i}").demo, DemoStarted, f"junk-{i}", demo=0)
        writer = MessageWriter(bus, publisher="capture")
        writer.send(SessionKeys(ROBOT, "s1").action, ActionObserved, "s1", demo=0, step=2,
                    action="ham")
        recorder.drain()
        assert recorder.over_channels == 48 and len(recorder.stats) == 6
        assert len(recorder.skipped) == 0
    summary, messages, _ = _read(path)
    assert len(summary.channels) == 6 and len(messages) == 6 + 2 + 1
    assert "48 message(s) on keys beyond the file's 6 channels not recorded" in caplog.text
