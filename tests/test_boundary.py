"""The services' boundary (services/kit/boundary.py, services/kit/worker.py), on the in-memory bus.

1. decode: anything wrong with the bytes is one Malformed, deep nesting and bad numbers
   included; the size limit names itself; sequence numbers and stamps are bounded so that an
   MCAP file holds them.
2. RefusalLog: the first lines of a second in full, the rest as one summary line.
3. run_service: a payload over the limit is refused before decoding, a handler that raises
   (RecursionError included) costs one refusal, and the service takes the next message.
4. The learner, dialogue and capture services: every hostile payload of tests/hostile.py on
   each of their input keys is exactly one ErrorReported by that service, and a valid
   message after them is still taken; the dashboard takes them without failing.
5. The recorder: whatever arrives, its file is valid and holds the valid messages.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter

import numpy as np
import pytest
from helpers import finished_mcap
from hostile import NESTED, hostile, valid_examples
from taskpref.schemas.keys import SessionKeys, channel_key, decoder_for
from taskpref.schemas.messages import (
    MAX_SEQ,
    ActionObserved,
    DemoStarted,
    ErrorReported,
    ModelUpdated,
    encode,
)
from taskpref.services.capture.service import CaptureConfig, CaptureService
from taskpref.services.dashboard.service import Dashboard, DashboardService
from taskpref.services.dialogue.answerers import VirtualTeacher
from taskpref.services.dialogue.service import DialogueConfig, DialogueService
from taskpref.services.dialogue.speech import SpeechConfig
from taskpref.services.dialogue.voice import AtOnce
from taskpref.services.kit.boundary import (
    DEFAULT_MAX_PAYLOAD,
    Malformed,
    PayloadLimit,
    RefusalLog,
    decode,
)
from taskpref.services.kit.bus import MemoryBus, MessageWriter
from taskpref.services.kit.worker import Inbox, run_service
from taskpref.services.learner.service import LearnerConfig, LearnerService
from taskpref.services.recorder.service import RecorderService, RecordingMetadata

ROBOT = "b1"
SESSION = "s1"
PER_KEY = 300  # hostile payloads per key here; tests/test_fuzz.py sends 10,000 to processes


# -- 1. decode and the bounds -------------------------------------------------------------


@pytest.mark.parametrize("payload", NESTED, ids=["arrays", "objects", "in-a-field"])
def test_deep_nesting_is_refused_not_raised(payload):
    for channel in ("action", "question", "model", "error"):
        with pytest.raises(Malformed):
            decode(channel, payload)


def test_the_hostile_payloads_start_from_every_published_message_type():
    from taskpref.schemas.keys import MESSAGES_BY_CHANNEL

    examples = valid_examples(SESSION)
    assert set(examples) == set(MESSAGES_BY_CHANNEL) - {"gap"}
    for channel, messages in examples.items():
        assert {type(m) for m in messages} == set(MESSAGES_BY_CHANNEL[channel]), channel
        for m in messages:
            assert decode(channel, encode(m)) == m


def test_sequence_numbers_and_stamps_fit_an_mcap_file():
    ok = encode(ActionObserved(session="s", seq=MAX_SEQ, stamp_ns=2**63 - 1, demo=0, step=0,
                               action="bread"))
    assert decode("action", ok).seq == 2**32 - 1
    for field, value in (("seq", 2**32), ("seq", 10**18), ("seq", -1), ("stamp_ns", 2**63),
                         ("stamp_ns", 2**64)):
        bad = ok.replace(f'"{field}":{2**32 - 1 if field == "seq" else 2**63 - 1}'.encode(),
                         f'"{field}":{value}'.encode())
        assert bad != ok
        with pytest.raises(Malformed, match=rf"\$\.{field}"):
            decode("action", bad)


def test_a_writer_never_numbers_past_the_bound():
    writer = MessageWriter(MemoryBus())
    writer.resume("k", MAX_SEQ)
    assert writer.send("k", DemoStarted, "s", demo=0).seq == MAX_SEQ
    with pytest.raises(OverflowError, match="past 4294967295"):
        writer.send("k", DemoStarted, "s", demo=0)


def test_the_size_limit_names_itself_and_is_validated():
    limit = PayloadLimit()
    assert limit.max_bytes == DEFAULT_MAX_PAYLOAD
    assert limit.exceeded_by(DEFAULT_MAX_PAYLOAD) is None
    assert limit.exceeded_by(10_000_000) == (
        f"payload of 10000000 bytes is over the limit of {DEFAULT_MAX_PAYLOAD} bytes"
        " (--max-payload)")
    for bad in (0, -5):
        with pytest.raises(ValueError, match="--max-payload"):
            PayloadLimit(bad)


def test_max_payload_is_a_zenoh_option_of_every_service():
    import argparse

    from taskpref.services.runtime import ZenohOptions, add_zenoh_arguments, zenoh_options

    parser = add_zenoh_arguments(argparse.ArgumentParser())
    options = zenoh_options(parser.parse_args(["--max-payload", "5000"]))
    assert options.payload_limit == PayloadLimit(5000)
    with pytest.raises(ValueError, match="--max-payload 0"):
        ZenohOptions(max_payload=0)


# -- 2. the rate-limited log ---------------------------------------------------------------


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_a_flood_of_refusals_is_summarised_once_a_second(caplog):
    clock = FakeClock()
    refusals = RefusalLog(logging.getLogger("test.refusals"), "svc", burst=5, clock=clock)
    with caplog.at_level(logging.WARNING, logger="test.refusals"):
        for i in range(1000):
            clock.t = i * 0.0009  # 1000 in 0.9 s
            refusals.refused(f"k{i}", "bad")
        assert len(caplog.records) == 5
        refusals.tick(0.95)
        assert len(caplog.records) == 5  # the second is not over
        refusals.tick(1.0)
        lines = [r.getMessage() for r in caplog.records]
    assert lines[:5] == [f"svc: refused k{i}: bad" for i in range(5)]
    assert lines[5:] == ["svc: 995 more refused in 1 s (the last on k999: bad)"]
    assert refusals.total == 1000
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="test.refusals"):
        clock.t = 5.0
        refusals.refused("k", "again")  # a new second: in full again
        refusals.tick(7.0)
    assert [r.getMessage() for r in caplog.records] == ["svc: refused k: again"]


# -- 3. run_service ------------------------------------------------------------------------


class Fragile:
    """A service whose handler raises on some payloads, and which reports refusals."""

    def __init__(self):
        self.taken: list[bytes] = []
        self.refused: list[tuple[str, str]] = []

    def on_message(self, key: str, payload: bytes) -> None:
        if payload == b"recurse":
            raise RecursionError("maximum recursion depth exceeded")
        if payload == b"bug":
            raise KeyError("oops")
        self.taken.append(payload)

    def tick(self, now_s: float) -> None:
        pass

    def refuse(self, key: str, reason: str, code: str) -> None:
        self.refused.append((key, reason, code))


def test_run_service_survives_its_handler_and_refuses_oversized_payloads():
    bus = MemoryBus(PayloadLimit(100))
    service, stop = Fragile(), threading.Event()
    ready = threading.Event()
    worker = threading.Thread(target=run_service, args=(bus, service, ["t/**"], stop),
                              kwargs={"on_ready": ready.set, "tick_s": 0.01})
    worker.start()
    try:
        assert ready.wait(5.0)
        for payload in (b"recurse", b"x" * 101, b"bug", b"x" * 100, b"last"):
            bus.publish("t/a", payload)
        deadline = threading.Event()
        for _ in range(500):
            if service.taken[-1:] == [b"last"]:
                break
            deadline.wait(0.01)
    finally:
        stop.set()
        worker.join(5.0)
    assert service.taken == [b"x" * 100, b"last"]
    assert service.refused == [
        ("t/a", "message dropped: RecursionError: maximum recursion depth exceeded", "internal"),
        ("t/a", "payload of 101 bytes is over the limit of 100 bytes (--max-payload)",
         "too_large"),
        ("t/a", "message dropped: KeyError: 'oops'", "internal"),
    ]


# -- 4. the services ------------------------------------------------------------------------


def _errors(bus: MemoryBus, service: str) -> list[ErrorReported]:
    """The service's reports (the error keys also carry the hostile payloads sent there)."""
    out = []
    for _, payload in bus.messages(f"taskpref/{ROBOT}/*/error"):
        try:
            out.append(decode("error", payload))
        except Malformed:
            continue
    return [e for e in out if e.service == service]


def _channels(subscriptions: list[str]) -> tuple[str, ...]:
    """The channels a service subscribes to (the last chunk of each key expression)."""
    return tuple(expr.rsplit("/", 1)[1] for expr in subscriptions)


def _flood(bus: MemoryBus, inbox: Inbox, service, channels: tuple[str, ...],
           session: str = SESSION) -> Counter:
    """Every hostile payload of each channel into the service; how many per key."""
    sent: Counter = Counter()
    rng = np.random.default_rng(7)
    for channel in channels:
        key = channel_key(ROBOT, session, channel)
        for _, payload in hostile(channel, session, PER_KEY, rng):
            bus.publish(key, payload)
            inbox.drain(service)
            sent[key] += 1
    return sent


def _attach(bus: MemoryBus, service, subscriptions) -> Inbox:
    inbox = Inbox(limit=bus.payload_limit)
    for key_expr in subscriptions:
        bus.subscribe(key_expr, inbox.put)
    return inbox


def _per_key(errors: list[ErrorReported]) -> Counter:
    return Counter(e.key for e in errors)


def test_the_learner_reports_each_hostile_payload_once_and_goes_on(task):
    bus = MemoryBus()
    learner = LearnerService(bus, task, LearnerConfig(robot=ROBOT, strategy="P"))
    inbox = _attach(bus, learner, learner.subscriptions)
    learner.serve()
    assert _channels(learner.subscriptions) == ("demo", "action", "answer")
    sent = _flood(bus, inbox, learner, _channels(learner.subscriptions))
    assert _per_key(_errors(bus, "learner")) == sent
    assert learner.sessions == []  # nothing of it made a session
    writer = MessageWriter(bus)
    writer.send(channel_key(ROBOT, SESSION, "action"), ActionObserved, SESSION, demo=0,
                step=0, action="bread")
    inbox.drain(learner)
    models = [decoder_for("model").decode(p) for _, p in bus.messages(f"taskpref/{ROBOT}/*/model")]
    assert [type(m) for m in models] == [ModelUpdated] and models[0].step == 0


def test_the_dialogue_reports_each_hostile_payload_once_and_goes_on(task, user):
    bus = MemoryBus()
    config = DialogueConfig(robot=ROBOT, task=task, user=user, speech=SpeechConfig("none"))
    dialogue = DialogueService(config, bus, VirtualTeacher(task, user, 0), AtOnce(_Silent()))
    inbox = _attach(bus, dialogue, dialogue.subscriptions())
    sent = _flood(bus, inbox, dialogue, _channels(dialogue.subscriptions()))
    assert _per_key(_errors(bus, "dialogue")) == sent
    assert dialogue.counts["errors"] == sum(sent.values())


def test_the_capture_reports_each_hostile_payload_once_and_goes_on(task, user):
    bus = MemoryBus()
    config = CaptureConfig(robot=ROBOT, session=SESSION, task=task, user=user,
                           demonstrations=1)
    capture = CaptureService(config, bus)
    inbox = _attach(bus, capture, capture.subscriptions())
    capture.start()  # the first action is out: the capture waits for the learner's turn
    sent = _flood(bus, inbox, capture, _channels(capture.subscriptions()))
    assert _per_key(_errors(bus, "capture")) == sent
    assert not capture.done and capture.waiting


def test_the_dashboard_takes_hostile_payloads_without_failing():
    bus = MemoryBus()
    dashboard = DashboardService(ROBOT, Dashboard(lambda session: None))
    inbox = _attach(bus, dashboard, dashboard.subscriptions())
    sent = _flood(bus, inbox, dashboard, tuple(valid_examples(SESSION)))
    assert sum(sent.values()) == PER_KEY * len(valid_examples(SESSION))
    assert dashboard.dashboard.received == 0  # not one of them was taken


class _Silent:
    def say(self, text: str, name: str) -> bool:
        return False

    def close(self) -> None:
        pass


# -- 5. the recorder -------------------------------------------------------------------------


def test_the_recorder_writes_a_valid_file_whatever_arrives(tmp_path):
    bus = MemoryBus()
    path = tmp_path / "hostile.mcap"
    keys = SessionKeys(ROBOT, SESSION)
    good = encode(ActionObserved(session=SESSION, seq=MAX_SEQ, stamp_ns=2**63 - 1, demo=0,
                                 step=0, action="bread"))
    with RecorderService(bus, path, RecordingMetadata.collect(ROBOT, "sandwich")) as recorder:
        recorder.subscribe()
        rng = np.random.default_rng(3)
        for channel in valid_examples(SESSION):
            for _, payload in hostile(channel, SESSION, 100, rng):
                bus.publish(channel_key(ROBOT, SESSION, channel), payload)
        bus.publish(keys.action, good)
        recorder.drain()
    assert sum(recorder.skipped.values()) == 100 * len(valid_examples(SESSION))
    messages = [(topic, m.sequence, m.publish_time, m.data) for topic, m in finished_mcap(path)]
    assert messages == [(keys.action, MAX_SEQ, 2**63 - 1, good)]


def test_the_recorder_goes_on_when_a_message_cannot_be_written(tmp_path, monkeypatch):
    """A failure inside the MCAP writer (none known today: the schema bounds seq and stamp)
    costs that message only; the file is finished and holds the others."""
    bus = MemoryBus()
    path = tmp_path / "failing.mcap"
    keys = SessionKeys(ROBOT, SESSION)
    writer = MessageWriter(bus)
    with RecorderService(bus, path, RecordingMetadata.collect(ROBOT, "sandwich")) as recorder:
        recorder.subscribe()
        real_add = recorder._writer.add_message

        def add_message(channel_id, log_time, data, publish_time, sequence=0):
            if b'"step":1' in data:
                raise OverflowError("sequence does not fit")
            return real_add(channel_id, log_time, data, publish_time, sequence)

        monkeypatch.setattr(recorder._writer, "add_message", add_message)
        for step in range(3):
            writer.send(keys.action, ActionObserved, SESSION, demo=0, step=step, action="bread")
        recorder.drain()
    assert recorder.skipped[keys.action] == 1
    steps = [decode("action", m.data).step for _, m in finished_mcap(path)]
    assert steps == [0, 2]


def test_a_strangers_far_window_seq_does_not_block_a_session(task):
    """A stranger's ActionObserved in bounds but far ahead of the session's stream (as the
    person's capture, and as nobody known) is refused, and the person's next action is
    taken."""
    bus = MemoryBus()
    learner = LearnerService(bus, task, LearnerConfig(robot=ROBOT, strategy="P"))
    inbox = _attach(bus, learner, learner.subscriptions)
    learner.serve()
    capture = MessageWriter(bus, publisher="capture")
    key = channel_key(ROBOT, SESSION, "action")
    for step, action in enumerate(("bread", "butter")):
        capture.send(key, ActionObserved, SESSION, demo=0, step=step, action=action)
    for publisher, epoch in (("capture", capture.epoch), ("", 0)):
        bus.publish(key, encode(ActionObserved(session=SESSION, seq=MAX_SEQ, stamp_ns=1,
                                               publisher=publisher, epoch=epoch, demo=0,
                                               step=2, action="ham")))
    capture.send(key, ActionObserved, SESSION, demo=0, step=2, action="cheese")
    inbox.drain(learner)
    models = [decoder_for("model").decode(p) for _, p in bus.messages(key[:-6] + "model")]
    assert [m.step for m in models if m.cause == "action"] == [0, 1, 2]
    last = models[-1]
    butter, cheese, ham = (last.actions.index(a) for a in ("butter", "cheese", "ham"))
    assert last.transition_alpha[butter][cheese] > last.transition_alpha[butter][ham]
    errors = _errors(bus, "learner")
    assert len(errors) == 2 and all(e.key == key for e in errors), errors


def test_an_inbox_holds_bounded_bytes_in_all_and_of_one_source(caplog):
    """Messages coming faster than the worker takes them: what does not fit is dropped,
    counted and said in one line; another source still gets through."""
    inbox = Inbox(max_bytes=10_000, max_source_bytes=4_000)
    big = b"x" * 900
    with caplog.at_level(logging.WARNING, logger="taskpref.worker"):
        for _ in range(10):
            inbox.put("taskpref/r/s/action", big, "flooder")
        for _ in range(10):
            inbox.put("taskpref/r/s/action", big, None)
        for _ in range(10):
            inbox.put("taskpref/r/s/action", big, "third")
    assert inbox.queued == 4 + 4 + 2 and inbox.dropped == 6 + 6 + 8
    assert "dropped: the queue holds" in caplog.text
    while inbox.get(0.0) is not None:
        pass
    inbox.put("taskpref/r/s/action", big, "flooder")  # room again
    assert inbox.queued == 1 and inbox.dropped == 20


def test_wakes_queued_together_are_each_taken():
    """Input given on other threads (Inbox.wake) twice before the worker takes either, with
    a message between and after: each comes out, in order, nothing raises."""
    inbox = Inbox()
    inbox.wake()
    inbox.wake()
    inbox.put("taskpref/r/s/action", b"x", None)
    inbox.wake()
    taken = [inbox.get(0.0) for _ in range(4)]
    assert [t[0] for t in taken] == ["", "", "taskpref/r/s/action", ""]
    assert inbox.get(0.0) is None and inbox.queued == 0
