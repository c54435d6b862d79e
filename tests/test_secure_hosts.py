"""The system on three hosts (tests/hosts_support.py) over mutual TLS with the ACL by role
(`--secure`, a `taskpref secure init` directory made for the test's robot): a session ends
with the model bit-identical to the in-process learner's and every message any host saw in
the workstation's recording; so does one whose link is down for 30 s mid-session (a loss the
publishers' caches cannot cover may then be a RecordingGap). Another session's capture
certificate (`taskpref secure issue`, a capture of its own) signing a newer epoch, or the
capture's epoch and next numbers, under the session's capture is refused (not_owner, naming
both certificates) while the capture runs, and after it died; the capture started again with
its certificate goes on and the session ends with the undisturbed model; the dialogue's
certificate publishing an action is the router's refusal, counted in its log; that other
certificate's flood of new sessions is admitted at its allowance, its refusals counted per
certificate in rpc/status. Needs root
(network namespaces), skipped without, saying why.
"""

from __future__ import annotations

import base64
import json
import random
import re
import signal
import sys
from pathlib import Path

import pytest
from hosts_support import HOSTS, LINKS, Deployment
from netns import Network
from system_support import STARTUP_S, typed_actions
from taskpref.schemas.keys import rpc_key
from taskpref.schemas.messages import ActionObserved, DemoStarted, encode, now_ns
from taskpref.tools.run.secure import issue
from test_faults import DEMOS, SEED, Rig, _robot, outage

INTRUDER = Path(__file__).resolve().parent / "secure_intruder.py"
TURN_S = 60.0
FLOOD = 60  # new sessions at once from one certificate

pytestmark = pytest.mark.slow


def _secure_routers(d: Deployment) -> None:
    """Every router and service really is on tls/ with --secure (not a fallback to tcp)."""
    for host in HOSTS:
        for proc in d[host].procs:
            assert "--secure" in proc.args, (host, proc.name, proc.args)
            assert not any(a.startswith("tcp/") for a in proc.args), (host, proc.args)


def test_a_session_over_mutual_tls(request, tmp_path):
    session, demo_seed = "tls", 300
    with (Network(HOSTS, LINKS) as net,
          Deployment(net, _robot(request), tmp_path, secure=True) as d):
        rig = Rig(d, tmp_path)
        try:
            rig.start()
            capture = rig.start_capture(session, demo_seed)
            _secure_routers(d)
            what = f"session {session} over mutual TLS"
            rig.finished(capture, session, what)
            rig.same_model(session, demo_seed, what)
            rig.recorded(session, what)
            assert rig.count(session) > DEMOS * 10, rig.count(session)
            rig.stop_recorder()
            rig.asked_once(session, what, again=0)
        finally:
            rig.dump()
    assert not net.left_behind(), "the test's namespaces are left behind"


def test_a_30s_outage_over_mutual_tls(request, tmp_path):
    """As test_faults' outage, robot <-> server, every link and client over mutual TLS."""
    session, demo_seed = "outage", 200
    link = ("robot", "server")
    with (Network(HOSTS, LINKS) as net,
          Deployment(net, _robot(request), tmp_path, secure=True) as d):
        rig = Rig(d, tmp_path)
        try:
            rig.start()
            capture = rig.procs["capture"] = d.on("capture").start_typed_capture(session, DEMOS)
            _secure_routers(d)
            outage(rig, net.link(*link), capture, session, demo_seed,
                   random.Random(f"secure outage {link}"))
            rig.finished(capture, session, rig.log[0])
            rig.same_model(session, demo_seed, rig.log[0])
            rig.recorded(session, rig.log[0], gaps_allowed=True)
            rig.stop_recorder()
        finally:
            rig.dump()
    assert not net.left_behind(), "the test's namespaces are left behind"


def _forge(d: Deployment, host: str, role: str, cert: str | None, message, *more: str,
           channel: str = "action") -> dict:
    """tests/secure_intruder.py in `host`, on its router, signing `message`'s epoch with
    DIR/<cert>.pem (a certificate of the CA, shown to the router too)."""
    extra = [] if cert is None else ["--cert", str(d.secure / f"{cert}.pem"),
                                     "--key-file", str(d.secure / f"{cert}-key.pem")]
    extra += more
    done = d.net[host].run([
        sys.executable, str(INTRUDER), "--connect", d[host].endpoint, "--robot", d.robot,
        "--secure", str(d.secure), "--role", role, "--key",
        getattr(d[host].keys(message.session), channel),
        "--payload-b64", base64.b64encode(encode(message)).decode(), "--count", "1", "--sign",
        *extra], timeout_s=60.0)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_another_sessions_capture_certificate_cannot_take_the_capture_over(request, tmp_path):
    session = "owned"
    with (Network(HOSTS, LINKS) as net,
          Deployment(net, _robot(request), tmp_path, secure=True) as d):
        for name in ("kitchen-1", "kitchen-2"):  # this session's capture, another session's
            issue(d.secure, "capture", name)
        rig = Rig(d, tmp_path)
        try:
            rig.start()
            server = d["server"]
            errors = server.collect(session, "error")
            models = server.collect(session, "model")
            actions = server.collect(session, "action")
            typed = typed_actions(SEED, DEMOS)
            capture = rig.procs["capture"] = d.on("capture").start_typed_capture(
                session, DEMOS, "--certificate", "kitchen-1")
            d.on("capture").wait_alive("capture", capture, STARTUP_S)
            done = 0

            def type_(upto: int) -> None:
                nonlocal done
                for action in typed[done:upto]:
                    capture.type_line(action)
                    done += 1
                    models.wait_until(lambda ms, n=done: sum(m.cause == "action" for m in ms)
                                      >= n, TURN_S, f"the model after action {done}\n"
                                      f"{rig.tails()}")

            type_(3)
            last = actions.messages[-1]

            def forged(epoch: int, seq: int, order: int) -> ActionObserved:
                return ActionObserved(session=session, seq=seq, stamp_ns=now_ns(),
                                      publisher="capture", epoch=epoch, order=order,
                                      demo=last.demo, step=last.step + 1, action="ham")

            other = "capture@kitchen-2"
            newer, same = forged(last.epoch + 1, 0, 0), forged(last.epoch, last.seq + 1,
                                                               last.order + 1)
            for message in (newer, same):  # while the capture runs
                assert _forge(d, "robot", "capture", other, message)["opened"]
            capture.kill()  # the capture dies: its stream is still its certificate's
            assert _forge(d, "robot", "capture", other, forged(now_ns(), 0, 0))["opened"]
            # the dialogue's certificate may not publish actions at all: the router's refusal
            assert _forge(d, "robot", "dialogue", None, forged(now_ns(), 0, 0))["opened"]
            # the other certificate opening FLOOD new sessions at once: its allowance, no more
            flood = DemoStarted(session="flood", seq=0, stamp_ns=now_ns(), publisher="capture",
                                epoch=now_ns(), order=0, demo=0)
            assert _forge(d, "robot", "capture", other, flood, "--sessions", str(FLOOD),
                          channel="demo")["opened"]
            refused = errors.wait_until(lambda ms: len(ms) >= 3, TURN_S, "the refusals")
            assert [e.code for e in refused] == ["not_owner"] * 3, refused
            assert all("capture/kitchen-2, not by capture/kitchen-1" in e.reason
                       for e in refused), refused
            capture = rig.procs["capture"] = d.on("capture").restart(capture)
            d.on("capture").wait_alive("capture", capture, STARTUP_S)
            type_(len(typed))
            rig.finished(capture, session, "the capture started again")
            rig.same_model(session, SEED, "another session's capture certificate refused")
            assert [e.code for e in errors.messages] == ["not_owner"] * 3, errors.messages
            (status,) = [r for _, p in server.bus.query(rpc_key(d.robot, "status"),
                                                        timeout_s=5.0)
                         if (r := json.loads(p)).get("service") == "learner"]
            assert status["rejected_messages"] >= 3, status
            admission = status["new_sessions"]
            by = admission["refused_by_certificate"]
            assert set(by) == {"capture/kitchen-2"} and by["capture/kitchen-2"] >= FLOOD // 2, (
                admission)  # 5 a second in bursts of 20 from one certificate
            assert admission["refused"] == by["capture/kitchen-2"], admission
            router = d.routers["robot"]
            router.signal(signal.SIGINT)
            assert router.wait(20.0) == 0, router.tail()
            log = router.output()
            assert re.search(r"router: refused Put \(ingress\) on \S+/owned/action: not"
                             r" allowed for role dialogue", log), log[-3000:]
            counted = re.search(r"\((\d+) refused by the access control in all\)", log)
            assert counted and int(counted.group(1)) >= 1, log[-3000:]
        finally:
            rig.dump()
    assert not net.left_behind(), "the test's namespaces are left behind"
