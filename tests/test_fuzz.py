"""Hostile input on every input key, to real processes: nothing dies, every refusal is
reported once, and the next session learns what a clean one learns.

A router, the recorder, the dashboard (saving .rrd files), the learner, the dialogue and a
capture of session "fuzz" (a person's terminal that nobody types into: it waits, listening
to its session's question key) run as `taskpref` processes.
The test publishes PER_KEY payloads of tests/hostile.py on each channel key of session
"fuzz" (demo, action, answer, question, model, speech, error, config: random bytes,
truncations of valid messages, nesting 100,000 deep, 10 MB and just over the limit, fields
of the wrong type, sequence numbers and stamps out of bounds, other channels' messages),
all keys interleaved; as many on the learner's keys of session "known", which the learner
has (a person's first action is in); and a stranger's messages with sequence numbers beyond
32 bits on the keys of the session that follows. Then:

- every process still runs;
- each service that reports on a key has reported each payload on it exactly once
  (ErrorReported counted by service and key: the learner on demo, action and answer, the
  dialogue on question, the capture on its session's question) and, after the flood,
  nothing more;
- the log of each service holds summaries ("N more refused in 1 s"), not a line per
  payload;
- the model of session "known" is what it was;
- a session run after the flood ("after", a virtual user) ends with the model the core
  learns in-process from the same pieces, bit for bit, though a stranger publishes on its
  keys while it runs, in bounds but far ahead of its stream (each refused once);
- the recorder, stopped, leaves a valid MCAP file (summary and all) holding that session.
"""

from __future__ import annotations

import os
import re
import threading
import time
from collections import Counter

import numpy as np
import pytest
from helpers import finished_mcap, free_endpoint
from hostile import hostile, valid_examples
from system_support import (
    TASK_PATH,
    System,
    assert_same_model,
    in_process_session,
    start_recorder,
)
from taskpref.schemas.keys import UNKNOWN_SESSION, channel_key
from taskpref.schemas.messages import (
    MAX_SEQ,
    ActionObserved,
    DemoStarted,
    ModelUpdated,
    TurnEnded,
    encode,
)
from taskpref.services.kit.boundary import Malformed, decode
from taskpref.services.kit.bus import MessageWriter

pytestmark = pytest.mark.slow

PER_KEY = int(os.environ.get("TASKPREF_FUZZ_PER_KEY", "10000"))
SEED = 2
DEMOS = 3
FUZZ, KNOWN, AFTER = "fuzz", "known", "after"
# Who reports what it refuses on which channel of a session (the dashboard and the
# recorder only log and count).
REPORTERS = {
    "learner": ("demo", "action", "answer"),
    "dialogue": ("question",),
    "capture": ("question",),
}
FLOOD_TIMEOUT_S = 600.0
FLOOD_CHUNK = 5000  # payloads published before their reports are awaited
CHUNK_TIMEOUT_S = 60.0


class ErrorCount:
    """ErrorReported on the robot's error keys from now on, by (service, key)."""

    def __init__(self, system: System):
        self._changed = threading.Condition()
        self.counts: Counter = Counter()
        system.bus.subscribe(f"taskpref/{system.robot}/*/error", self._put)

    def _put(self, key: str, payload: bytes) -> None:
        try:
            e = decode("error", payload)
        except Malformed:  # our own hostile payloads on the error key
            return
        with self._changed:
            self.counts[(e.service, e.key)] += 1
            self._changed.notify_all()

    def wait_for(self, expected: Counter, timeout_s: float, system: System) -> Counter:
        """Until every expected count is reached, a process has exited, or timeout_s; then
        what there is."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while not all(self.counts[k] >= n for k, n in expected.items()):
                if time.monotonic() > deadline or not all(p.running for p in system.procs):
                    break
                self._changed.wait(0.5)
            return Counter(self.counts)

    def quiet_for(self, seconds: float) -> Counter:
        """What there is once nothing has come for `seconds`."""
        while True:
            with self._changed:
                before = sum(self.counts.values())
                self._changed.wait(seconds)
                if sum(self.counts.values()) == before:
                    return Counter(self.counts)


def _far_ahead(robot: str, publisher: str, epoch: int) -> list[tuple[str, bytes]]:
    """A stranger's messages on the next session's keys while it runs: in bounds, far ahead
    of its stream (as its own capture, and as a publisher nobody knows)."""
    out = []
    for who, when in ((publisher, epoch), ("stranger", time.time_ns())):
        common = dict(session=AFTER, seq=MAX_SEQ, stamp_ns=1, publisher=who, epoch=when,
                      order=MAX_SEQ)
        out.append((channel_key(robot, AFTER, "action"),
                    encode(ActionObserved(**common, demo=0, step=50, action="ham"))))
        out.append((channel_key(robot, AFTER, "demo"), encode(DemoStarted(**common, demo=7))))
    return out


def _strangers(robot: str) -> list[tuple[str, bytes]]:
    """A stranger's messages on the next session's keys, seq far beyond 32 bits."""
    action = encode(ActionObserved(session=AFTER, seq=0, stamp_ns=1, demo=0, step=0,
                                   action="bread"))
    demo = encode(DemoStarted(session=AFTER, seq=0, stamp_ns=1, demo=0))
    out = []
    for seq in (2**32, 10**18, 2**63, 2**64 + 1):
        out.append((channel_key(robot, AFTER, "action"),
                    action.replace(b'"seq":0', f'"seq":{seq}'.encode())))
        out.append((channel_key(robot, AFTER, "demo"),
                    demo.replace(b'"seq":0', f'"seq":{seq}'.encode())))
    return out


def _a_known_session(s: System) -> ModelUpdated:
    """Session KNOWN, begun by a person's first action and its turn over: its model."""
    turns = s.collect(KNOWN, "question")
    person = MessageWriter(s.bus, publisher="person")
    person.send(channel_key(s.robot, KNOWN, "demo"), DemoStarted, KNOWN, demo=0)
    person.send(channel_key(s.robot, KNOWN, "action"), ActionObserved, KNOWN, demo=0, step=0,
                action="bread")
    turns.wait_until(lambda m: any(isinstance(t, TurnEnded) for t in m), 30.0,
                     "the learner's first turn of session known")
    return s.model(KNOWN)


def test_hostile_input_on_every_key_kills_nothing_and_changes_nothing(tmp_path):
    robot = f"fuzz-{os.getpid()}"
    with System(free_endpoint(), robot, tmp_path) as s:
        s.start_router()
        recording = tmp_path / "fuzz.mcap"
        recorder = start_recorder(s, recording)
        dashboard = s.start("dashboard", ["dashboard", *s.connect_args(), "--viewer", "save",
                                          "--out", str(tmp_path / "dashboards")])
        s.wait_alive("dashboard", dashboard)
        s.start_learner(tmp_path / "snapshots", SEED)
        s.start_dialogue(SEED)
        person = s.start("capture", [
            "capture", *s.connect_args(), "--session", FUZZ, "--task", str(TASK_PATH),
            "--source", "terminal", "--wait-for", "learner,dialogue",
        ], typed=True)
        s.wait_alive("capture", person)
        errors = ErrorCount(s)
        known = _a_known_session(s)

        rng = np.random.default_rng(20261215)
        flood = [(channel_key(robot, FUZZ, channel), payload)
                 for channel in valid_examples(FUZZ)
                 for _, payload in hostile(channel, FUZZ, PER_KEY, rng)]
        flood += [(channel_key(robot, KNOWN, channel), payload)  # a session the learner has
                  for channel in REPORTERS["learner"]
                  for _, payload in hostile(channel, KNOWN, PER_KEY, rng)]
        flood += _strangers(robot)
        order = rng.permutation(len(flood))
        sent = Counter(key for key, _ in flood)
        expected = Counter({(service, channel_key(robot, FUZZ, c)): sent[channel_key(
            robot, FUZZ, c)] for service, channels in REPORTERS.items() for c in channels})
        expected.update({("learner", key): n for key, n in sent.items()
                         if f"/{AFTER}/" in key or f"/{KNOWN}/" in key})

        # In chunks, each reported before the next goes out: a burst of 120 000 at once can
        # outrun the router's queues on a busy host, and a payload dropped on the way is not
        # the services' loss (the counts below would miss it all the same).
        reporters: dict[str, list[str]] = {}
        for svc, key in expected:
            reporters.setdefault(key, []).append(svc)
        so_far: Counter = Counter()
        started = time.monotonic()
        for chunk in np.array_split(order, max(1, len(order) // FLOOD_CHUNK)):
            for i in chunk:
                key = flood[i][0]
                s.bus.publish(*flood[i])
                so_far.update((svc, key) for svc in reporters.get(key, ()))
            errors.wait_for(so_far, CHUNK_TIMEOUT_S, s)
        published_s = time.monotonic() - started
        got = errors.wait_for(expected, FLOOD_TIMEOUT_S, s)
        got = errors.quiet_for(2.0)
        handled_s = time.monotonic() - started
        print(f"\n{len(flood)} payloads published in {published_s:.1f} s, all reported"
              f" after {handled_s:.1f} s (load average {os.getloadavg()[0]:.2f})")

        dead = [f"{p.name} (rc {p.popen.returncode})" for p in s.procs if not p.running]
        assert dead == [], f"exited: {dead}\n{s.logs()}"
        missing = {k: (n, got[k]) for k, n in expected.items() if got[k] != n}
        assert missing == {}, f"(service, key): (sent, reported) differ: {missing}"
        assert set(got) == set(expected), f"reports nobody asked for: {set(got) - set(expected)}"
        for proc in (s.procs[1:]):
            lines = proc.output().count("refused ")
            assert lines < len(flood) / 20, f"{proc.name}: {lines} log lines for the flood"
        for name in REPORTERS:
            proc = next(p for p in s.procs if p.name == name)
            assert re.search(r"\d+ more refused in 1 s", proc.output()), proc.tail()

        assert s.model(KNOWN) == known  # not one of them changed it

        # The next session learns what a clean one learns, though a stranger's messages far
        # ahead of its stream come while it runs.
        actions = s.collect(AFTER, "action")
        capture = s.start_capture(AFTER, SEED, DEMOS)
        first = actions.wait_until(lambda m: len(m) >= 2, 60.0, "two actions")[0]
        for key, payload in _far_ahead(robot, first.publisher, first.epoch):
            s.bus.publish(key, payload)
            expected[("learner", key)] += 1
        code = capture.wait(120.0)
        assert code == 0, f"capture exited with {code}\n{s.logs()}"
        assert_same_model(s.model(AFTER), in_process_session(AFTER, SEED, DEMOS))
        got = errors.quiet_for(1.0)
        assert {k: got[k] for k in expected if f"/{AFTER}/" in k[1]} == {
            k: n for k, n in expected.items() if f"/{AFTER}/" in k[1]}

        assert recorder.stop() == 0, recorder.tail()
        assert person.running and dashboard.running
    records = [(topic, m.data) for topic, m in finished_mcap(recording)]
    topics = Counter(topic for topic, _ in records)
    assert topics[channel_key(robot, AFTER, "model")] > 0
    # A report about a session a service does not have goes to the unknown session's key.
    about_fuzz = sum(f"/{FUZZ}/" in decode("error", data).key for topic, data in records
                     if topic in (channel_key(robot, FUZZ, "error"),
                                  channel_key(robot, UNKNOWN_SESSION, "error")))
    assert about_fuzz == sum(n for (_, key), n in expected.items() if f"/{FUZZ}/" in key)
    assert (tmp_path / "dashboards" / f"{AFTER}.rrd").is_file()
