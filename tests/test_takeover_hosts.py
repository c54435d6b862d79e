"""Two learners on two server hosts that share nothing but the network (tests/netns.py,
tests/hosts_support.py): the one holding a session is killed with SIGKILL mid-turn, and
the other goes on with the session from the state it was told (services/learner/
replicas.py). The session ends bit-identical to the in-process learner's, no question is
spoken twice, and the workstation's recording holds every message any host saw and learns
again to every model update both learners published; so over mutual TLS with the routers'
ACL by role (`--secure`). Needs root (network namespaces),
skipped without, saying why.

    robot         router, capture, dialogue
    server-a      router, learner instance a (its own snapshot folder)
    server-b      router, learner instance b (its own snapshot folder)
    workstation   router, recorder

Links: robot <-> server-a, robot <-> server-b, server-a <-> workstation, server-b <->
workstation; each server's router connects to the routers of the hosts it has a link to.
"""

from __future__ import annotations

import collections
import signal

import pytest
from helpers import robot_name
from hosts_support import Deployment
from netns import Network
from system_support import (
    STARTUP_S,
    KillAfterActions,
    assert_same_model,
    in_process_session,
    start_recorder,
    wait_until_recorded,
)
from taskpref.schemas.keys import decoder_for, parse_channel_key
from taskpref.services.learner.ring import member_key, owner
from taskpref.tools.recordings.recording import open_recording
from taskpref.tools.recordings.relearn import group_sessions, relearn_session

pytestmark = pytest.mark.slow

HOSTS = ("robot", "server-a", "server-b", "workstation")
LINKS = (("robot", "server-a"), ("robot", "server-b"), ("server-a", "workstation"),
         ("server-b", "workstation"))
INSTANCE = {"server-a": "a", "server-b": "b"}
SEED = 5
DEMOS = 3
KILL_AT_ACTION = 5
SESSION_TIMEOUT_S = 180.0


def _session_of(key: str) -> str | None:
    try:
        return parse_channel_key(key)[1]
    except ValueError:
        return None


@pytest.mark.parametrize("secure", [False, True], ids=["tcp", "mutual-tls"])
def test_a_learner_killed_on_one_server_goes_on_at_the_other(request, tmp_path, secure):
    """Over mutual TLS too: the routers' ACL lets a learner tell another its replicas."""
    robot = robot_name(request, prefix="takeover-")
    moved = next(f"s{i}" for i in range(100) if owner(f"s{i}", {"a", "b"}) == "b")
    with (Network(HOSTS, LINKS) as net,
          Deployment(net, robot, tmp_path, hosts=HOSTS, secure=secure) as d):
        d.start_routers()
        d.observe()
        recording = tmp_path / "recording.mcap"
        recorder = start_recorder(d["workstation"], recording, "--flush", "0.2")
        learners = {host: d[host].start_learner(tmp_path / host / "snapshots", SEED,
                                                "--instance", INSTANCE[host], wait=False)
                    for host in INSTANCE}
        for host in HOSTS:  # both learners up, and seen from every host
            d[host].bus.wait_for_liveliness(
                [member_key(robot, i) for i in INSTANCE.values()], STARTUP_S)
        d["robot"].start_dialogue(SEED)
        doomed = learners["server-b"]
        trigger = KillAfterActions(doomed, KILL_AT_ACTION)  # mid-turn: the question on its way
        d["robot"].bus.subscribe(d["robot"].keys(moved).model, trigger)
        capture = d["robot"].start_capture(moved, SEED, DEMOS)
        assert trigger.killed.wait(SESSION_TIMEOUT_S), f"learner b was not killed\n{d.logs()}"
        assert doomed.wait(10.0) == -signal.SIGKILL
        code = capture.wait(SESSION_TIMEOUT_S)
        assert code == 0, f"the capture exited with {code}\n{d.logs()}"

        survivor = learners["server-a"].output()
        assert (f"session {moved} taken over from learner instance b, which is gone (from"
                " the state it told" in survivor), survivor[-3000:]
        assert_same_model(d["robot"].model(moved, timeout_s=10.0),
                          in_process_session(moved, SEED, DEMOS))
        assert list((tmp_path / "server-a" / "snapshots").rglob(f"{moved}.json"))
        seen = {(k, p) for k, p in d.seen() if _session_of(k) == moved}
        spoken = collections.Counter(
            u.question_id for k, p in seen if k.endswith("/speech")
            for u in [decoder_for("speech").decode(p)] if u.role == "question")
        assert spoken and max(spoken.values()) == 1, f"a question spoken twice: {spoken}"

        wait_until_recorded(recording, seen, 30.0)
        recorder.signal(signal.SIGINT)
        assert recorder.wait(30.0) == 0, recorder.tail()
        with open_recording(recording) as rec:
            comparison = relearn_session(moved, group_sessions(rec.messages())[moved])
        assert comparison.identical, comparison.first_difference
        assert comparison.recorded > DEMOS
        if secure:  # the ACL let the learners tell, and ask, each other all they needed
            refused = [line for proc in d.routers.values()
                       for line in proc.output().splitlines() if "refused" in line]
            assert not refused, refused[:5]
    assert not net.left_behind(), "the test's namespaces are left behind"
