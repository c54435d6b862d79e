"""A flood of new session names on real processes (router, learner, dialogue, recorder, a
capture whose actions the test types), on the default profile: while 20 000 DemoStarted
messages, each of a session of its own, come from the test's Zenoh session (plain puts, as
fast as it sends them), the running session's turns take as long as before the flood (p99
within 2x of the quiet turns'), the learner opens only its allowance of new sessions
(--new-sessions; refusals counted in rpc/status), its memory and snapshot folder stay
bounded, the recorder makes no more than --max-channels channels and records the real
session whole, and the session ends with the model of an undisturbed one.
docs/operations.md, "Floods".
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

from helpers import mcap_messages
from system_support import (
    STARTUP_S,
    assert_same_model,
    in_process_session,
    start_recorder,
    typed_actions,
)
from taskpref.schemas.keys import rpc_key
from taskpref.schemas.messages import DemoStarted, encode, now_ns
from taskpref.services.kit.bus import query_json

SEED = 4
DEMOS = 3
FLOOD = 20_000
NEW_PER_S = 2.0  # the learner's --new-sessions here: bursts of 8, 4x that in all
MAX_CHANNELS = 300
TURN_S = 30.0


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for {pid}")


def p99(xs: list[float]) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, round(0.99 * (len(xs) - 1)))]


def test_a_flood_of_new_session_names_leaves_a_running_session_alone(system, tmp_path):
    s, session = system, "steady"
    snapshots = tmp_path / "snapshots"
    learner = s.start_learner(snapshots, SEED, "--new-sessions", str(NEW_PER_S))
    s.start_dialogue(SEED)
    out = tmp_path / "rec.mcap"
    recorder = start_recorder(s, out, "--max-channels", str(MAX_CHANNELS))
    models = s.collect(session, "model")
    typed = typed_actions(SEED, DEMOS)
    capture = s.start_typed_capture(session, DEMOS)
    s.wait_alive("capture", capture, STARTUP_S)

    def turn(i: int) -> float:
        t0 = time.monotonic()
        capture.type_line(typed[i])
        models.wait_until(lambda ms: sum(m.cause == "action" for m in ms) >= i + 1, TURN_S,
                          f"the model after action {i + 1}\n{s.logs()}")
        return time.monotonic() - t0

    half = len(typed) // 2
    quiet = [turn(i) for i in range(half)]
    rss_before = rss_kb(learner.pid)

    sent = threading.Event()
    flood_s: list[float] = []

    def flood() -> None:
        t0 = time.monotonic()
        for i in range(FLOOD):
            name = f"flood-{i}"
            message = DemoStarted(session=name, seq=0, stamp_ns=now_ns(), publisher="capture",
                                  epoch=1, order=0, demo=0)
            s.bus.session.put(s.keys(name).demo, encode(message))
            if i % 500 == 499:
                time.sleep(0.05)  # spread over the turns measured
        flood_s.append(time.monotonic() - t0)
        sent.set()

    flooder = threading.Thread(target=flood, name="flood", daemon=True)
    flood_start = time.monotonic()
    flooder.start()
    during = []
    for i in range(half, len(typed)):
        during.append(turn(i))
        if sent.is_set() and len(during) >= 5:
            break
    flooder.join(120)
    rest = list(range(half + len(during), len(typed)))
    assert flood_s, "the flood did not finish"

    selector = rpc_key(s.robot, "status")

    def admission() -> dict:
        status = query_json(s.bus, selector, service="learner", timeout_s=5.0)
        return status["new_sessions"]

    deadline, last, seen = time.monotonic() + 300, -1, time.monotonic()
    while (n := (a := admission())["admitted"] + a["refused"]) < FLOOD + 1 and (
            time.monotonic() < deadline and time.monotonic() - seen < 10):
        if n != last:
            last, seen = n, time.monotonic()
        time.sleep(0.5)
    figures = admission()
    taken_s = time.monotonic() - flood_start  # until the learner had taken it all
    rss_after = rss_kb(learner.pid)
    for i in rest:
        turn(i)
    assert capture.wait(TURN_S) == 0, capture.tail()
    assert_same_model(s.model(session), in_process_session(session, SEED, DEMOS,
                                                           demo_seed=SEED))

    seconds = flood_s[0]
    allowance = 1 + 4 * NEW_PER_S + NEW_PER_S * taken_s  # the "no source" allowance
    print(f"\nflood: {FLOOD} new names sent in {seconds:.1f} s, taken in {taken_s:.1f} s;"
          f" admitted"
          f" {figures['admitted']} (the real session's included), refused"
          f" {figures['refused']}; turn p99 quiet {p99(quiet) * 1000:.0f} ms"
          f" ({len(quiet)} turns), during {p99(during) * 1000:.0f} ms ({len(during)} turns);"
          f" learner RSS {rss_before} kB -> {rss_after} kB;"
          f" snapshots {len(list(snapshots.glob('*.json')))}")
    # Plain puts may be dropped on the way when the router's queues are full (zenoh's
    # congestion control for puts): not the learner's loss, and a handful at most.
    assert figures["admitted"] + figures["refused"] >= 0.99 * FLOOD
    assert figures["admitted"] <= allowance and figures["refused"] >= FLOOD - allowance
    assert len(list(snapshots.glob("*.json"))) <= figures["admitted"]
    assert p99(during) <= 2 * max(p99(quiet), 0.05), (quiet, during)
    assert rss_after < 2 * rss_before, (rss_before, rss_after)

    assert recorder.stop() == 0, recorder.tail()
    recorded = mcap_messages(out)
    topics = {topic for topic, _, _ in recorded}
    assert len(topics) <= MAX_CHANNELS
    assert "not recorded" in recorder.output()
    steady = s.keys(session)
    assert sum(t == steady.action for t, _, _ in recorded) == len(typed)


def _big(session: str, channel: str, i: int, size: int) -> bytes:
    """A message of `channel` about 900 kB long, each with its text fields over the schema's
    bounds (a 900 kB action name, reason, task file, explanation line, ...)."""
    head = (f'{{"session":"{session}","seq":{i},"stamp_ns":1,"publisher":"x{i}",'
            f'"epoch":{i},"order":0,')
    filler = "z" * size
    body = {
        "action": f'"type":"action_observed","demo":0,"step":{i},"action":"{filler}"}}',
        "demo": f'"type":"demo_started","demo":"{filler}"}}',
        "answer": f'"type":"answer_given","question_id":"q1","answer":"{filler}"}}',
        "model": f'"type":"model_updated","cause":"action","demo":0,"step":0,'
                 f'"actions":["{filler}"]}}',
        "error": f'"type":"error_reported","service":"x","key":"k","reason":"{filler}"}}',
        "config": f'"type":"session_configured","service":"x","config":{{}},'
                  f'"config_fingerprint":"f","task":"t","task_fingerprint":"f",'
                  f'"task_toml":"{filler}"}}',
        "speech": f'"type":"utterance","role":"info","text":"{filler}"}}',
    }[channel]
    return (head + body).encode()


BIG = 1000
BIG_BYTES = 900_000


def test_a_thousand_messages_of_900_kB_leave_learner_and_dashboard_memory_bounded(system,
                                                                               tmp_path):
    s, session = system, "heavy"
    learner = s.start_learner(tmp_path / "snapshots", SEED)
    s.start_dialogue(SEED)
    dashboard = s.start_dashboard(tmp_path / "rrd")
    errors = s.collect(session, "error")
    capture = s.start_capture(session, SEED, 1)
    assert capture.wait(120) == 0, capture.tail()
    time.sleep(2.0)
    before = {"learner": rss_kb(learner.pid), "dashboard": rss_kb(dashboard.pid)}
    channels = ("action", "demo", "answer", "model", "error", "config", "speech")
    t0 = time.monotonic()
    for i in range(BIG):
        channel = channels[i % len(channels)]
        s.bus.session.put(getattr(s.keys(session), channel),
                          _big(session, channel, i, BIG_BYTES))
        if i % 20 == 19:
            time.sleep(0.05)
    sent_s = time.monotonic() - t0
    to_learner = sum(channels[i % len(channels)] in ("action", "demo", "answer")
                     for i in range(BIG))
    refused = errors.wait_until(
        lambda ms: sum(m.service == "learner" and m.code == "malformed" for m in ms)
        >= to_learner, 180, f"the learner's {to_learner} refusals\n{s.logs()}")
    time.sleep(3.0)  # the dashboard's own share taken meanwhile
    after = {"learner": rss_kb(learner.pid), "dashboard": rss_kb(dashboard.pid)}
    print(f"\n{BIG} messages of {BIG_BYTES} B sent in {sent_s:.1f} s; RSS kB before"
          f" {before}, after {after}; learner refusals {len(refused)}")
    assert all(len(m.reason) <= 4000 for m in refused)
    for name in before:
        assert after[name] < 2 * before[name], (name, before, after)
    assert dashboard.running and learner.running
