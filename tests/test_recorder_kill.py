"""A recorder killed with SIGKILL mid-session loses nothing: recover its file, start a second
recorder, and the two files together hold every message of the session.

Real processes on loopback: a router, recorder #1 (`taskpref record --out a.mcap`), the
learner, the dialogue (virtual teacher) and the capture (virtual user, several
demonstrations), and the test's own subscriber on taskpref/<robot>/**, which sees every
message of the session. Once that subscriber has seen a tenth of the session and a.mcap
holds some of it on disk, recorder #1 is killed with SIGKILL and recorder #2 starts (`--out
b.mcap`): it subscribes with history, so the publishers' caches give it what it missed. When
the session is over and b.mcap holds every message the test saw, recorder #2 is stopped with
SIGINT and `taskpref recover a.mcap` makes a.recovered.mcap.

Then: every (key, payload) the test saw is in a.recovered or b; a.recovered holds part of the
session but not all of it; no (key, seq) appears with two different payloads; nobody
reported a gap.
"""

from __future__ import annotations

import signal
from collections import Counter

from helpers import free_endpoint, mcap_messages
from system_support import (
    ChannelLog,
    LivelinessWatch,
    System,
    demo_ended,
    start_recorder,
    wait_until_recorded,
)
from taskpref.schemas.keys import alive_key

ROBOT = "recorder-kill"
SESSION = "rk1"
SEED = 3
DEMOS = 30
KILL_AFTER = 60  # messages seen by the test's subscriber (the session has about 650)
FLUSH_S = "0.2"  # recorders' --flush: a.mcap has something on disk early
TIMEOUT_S = 40.0
MCAP_MAGIC = b"\x89MCAP0\r\n"  # a finished MCAP file ends with it, after its footer


def test_a_killed_recorder_recovered_and_a_restarted_one_hold_the_whole_session(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    recovered = tmp_path / "a.recovered.mcap"
    with System(free_endpoint(), ROBOT, tmp_path) as system:
        system.start_router()
        seen = ChannelLog(system)
        first = start_recorder(system, a, "--flush", FLUSH_S)
        system.start_learner(tmp_path / "snapshots", SEED)
        system.start_dialogue(SEED)
        capture = system.start_capture(SESSION, SEED, DEMOS)

        seen.wait_until(lambda items: len(items) >= KILL_AFTER, TIMEOUT_S,
                        f"{KILL_AFTER} messages of the session")
        wait_until_recorded(a, seen.snapshot()[:1], TIMEOUT_S)  # a.mcap has flushed some
        recorder_token = LivelinessWatch(system.bus, alive_key(ROBOT, "recorder"))
        recorder_token.wait_until(alive=True)
        assert capture.running, f"the session ended before the kill\n{system.logs()}"
        first.kill()
        assert first.popen.returncode == -signal.SIGKILL
        recorder_token.wait_until(alive=False)  # so the token waited for next is #2's
        second = start_recorder(system, b, "--flush", FLUSH_S)
        assert capture.running, f"the session ended before recorder #2 started\n{system.logs()}"

        assert capture.wait(TIMEOUT_S) == 0, system.logs()
        items = seen.wait_until(
            lambda items: demo_ended(items, system.keys(SESSION), DEMOS - 1), TIMEOUT_S,
            "the session's last DemoEnded")
        wait_until_recorded(b, items, TIMEOUT_S)
        second.signal(signal.SIGINT)
        assert second.wait(15.0) == 0, second.tail()
        assert system.start("recover", ["recover", str(a), "--out", str(recovered)]).wait(
            30.0) == 0, system.logs()
        items = seen.snapshot()
        assert system.bus.missed == 0

    assert not a.read_bytes().endswith(MCAP_MAGIC), "a.mcap was finished: it was not killed"
    in_a = mcap_messages(recovered)
    in_b = mcap_messages(b)
    both = {(topic, data) for topic, _, data in in_a + in_b}
    lost = [item for item in items if item not in both]
    assert not lost, f"{len(lost)} of {len(items)} messages in neither file, e.g. {lost[0]}"

    a_set = {(topic, data) for topic, _, data in in_a}
    b_set = {(topic, data) for topic, _, data in in_b}
    assert a_set, "a.recovered.mcap holds nothing"
    assert b_set - a_set, "a.recovered.mcap holds everything: the kill was not mid-session"
    assert set(items) >= a_set | b_set, "a file holds a message the session did not publish"

    payloads: dict[tuple[str, int], set[bytes]] = {}
    for topic, seq, data in in_a + in_b:
        payloads.setdefault((topic, seq), set()).add(data)
    conflicts = {k: v for k, v in payloads.items() if len(v) > 1}
    assert not conflicts, f"(key, seq) with different payloads: {conflicts}"
    # each file holds a message once
    for name, messages in (("a.recovered", in_a), ("b", in_b)):
        twice = [k for k, n in Counter((t, s) for t, s, _ in messages).items() if n > 1]
        assert not twice, f"{name}: recorded twice: {twice}"
    assert "gap record" not in first.output() + second.output()
    assert "no gaps" in second.output()
