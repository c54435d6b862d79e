"""The system on three hosts (tests/hosts_support.py) over mutual TLS with the ACL by role
(`--secure`, a `taskpref secure init` directory made for the test's robot): a session ends
with the model bit-identical to the in-process learner's and every message any host saw in
the workstation's recording; so does one whose link is down for 30 s mid-session (a loss the
publishers' caches cannot cover may then be a RecordingGap). Needs root (network namespaces),
skipped without, saying why.
"""

from __future__ import annotations

import random

import pytest
from hosts_support import HOSTS, LINKS, Deployment
from netns import Network
from test_faults import DEMOS, Rig, _robot, outage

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
