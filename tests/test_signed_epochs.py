"""Signed epochs (services/runtime/signed.py): under the secure profile a publisher's stream
is the certificate's that signed its epoch. The learner service on a MemoryBus whose writers
sign with real certificates of a `taskpref secure init` directory (one per capture, issued
by `taskpref secure issue`), checked against its CA: another capture's certificate can
neither supersede nor duplicate the session's capture, even once the capture is gone; a
restarted capture with the same certificate goes on; new sessions are admitted per
certificate. Over real processes on namespace hosts: tests/test_secure_hosts.py.
"""

from __future__ import annotations

import json

import pytest
from taskpref.schemas.messages import ActionObserved, DemoStarted, ErrorReported, ModelUpdated
from taskpref.services.kit.bus import MemoryBus, MessageWriter
from taskpref.services.runtime.secure import SecureDir
from taskpref.services.runtime.signed import Signer, Verifier
from taskpref.tools.run.secure import init, issue
from test_learner_service import FakeClock, Rig, of

ROBOT = "nemo"


@pytest.fixture(scope="module")
def secure(tmp_path_factory) -> SecureDir:
    d = init(tmp_path_factory.mktemp("secure") / "dir", ROBOT, ["localhost"])
    for name in ("kitchen-1", "kitchen-2"):
        issue(d.path, "capture", name)
    return d


def _signer(d: SecureDir, name: str | None) -> Signer:
    return Signer(d.cert("capture", name), d.key("capture", name))


def _capture(rig: Rig, d: SecureDir, source: str, name: str | None, epoch: int) -> MessageWriter:
    """A capture process: its own Zenoh session `source`, signing with `name`'s certificate."""
    view = rig.bus.client(source)
    view.signer = _signer(d, name)
    return MessageWriter(view, publisher="capture", epoch=epoch)


def _rig(d: SecureDir, **config) -> Rig:
    bus = MemoryBus()
    bus.verifier = Verifier(d.ca)
    return Rig(bus=bus, strategy="P", sources=True, **config)


def _errors(rig: Rig) -> list[ErrorReported]:
    return of(rig.drain(), ErrorReported)


def test_identity_is_the_certificates(secure):
    assert _signer(secure, "kitchen-1").identity == "capture/kitchen-1"
    assert _signer(secure, None).identity == "capture"
    secure.check_role("capture", ROBOT, "kitchen-2")
    with pytest.raises(ValueError, match=r"capture@kitchen-3\.pem is missing.*secure issue"):
        secure.check_role("capture", ROBOT, "kitchen-3")


def test_another_captures_certificate_can_neither_supersede_nor_duplicate(secure):
    rig, reference = _rig(secure), _rig(secure)
    for r in (rig, reference):
        r.capture = _capture(r, secure, "capture-1", "kitchen-1", 1000)
        r.demo("s1", 0)
        r.act("s1", 0, 0, "bread")
    assert rig.service.session("s1").owners["capture"].identity == "capture/kitchen-1"
    # Another session's capture, with a valid certificate of the role: a newer epoch ...
    other = _capture(rig, secure, "capture-9", "kitchen-2", 2000)
    other.send(rig.key("s1", "action"), ActionObserved, "s1", demo=0, step=1, action="ham")
    # ... the real capture's epoch and next numbers, signed with its own key (no proof fits)
    same = _capture(rig, secure, "capture-9", "kitchen-2", 1000)
    same.resume(rig.key("s1", "action"), rig.capture.next_seq(rig.key("s1", "action")))
    same.send(rig.key("s1", "action"), ActionObserved, "s1", demo=0, step=1, action="ham")
    # ... the role's own certificate, and none at all
    role = _capture(rig, secure, "capture-8", None, 3000)
    role.send(rig.key("s1", "action"), ActionObserved, "s1", demo=0, step=1, action="ham")
    MessageWriter(rig.bus.client("capture-7"), publisher="capture", epoch=4000).send(
        rig.key("s1", "action"), ActionObserved, "s1", demo=0, step=1, action="ham")
    errors = _errors(rig)
    assert [e.code for e in errors] == ["not_owner"] * 4, errors
    assert "signed by certificate capture/kitchen-2, not by capture/kitchen-1" in errors[0].reason
    assert "signed by certificate capture, not by capture/kitchen-1" in errors[2].reason
    assert "carries no signed epoch" in errors[3].reason
    # The real capture dies; the other's newer epoch is still not the capture's.
    rig.capture.bus.close()
    other = _capture(rig, secure, "capture-10", "kitchen-2", 5000)
    other.send(rig.key("s1", "action"), ActionObserved, "s1", demo=0, step=1, action="ham")
    assert [e.code for e in _errors(rig)] == ["not_owner"]
    # It restarts with its certificate (a new Zenoh session, a newer epoch): it goes on.
    for r in (rig, reference):
        r.capture = _capture(r, secure, "capture-2", "kitchen-1", 6000)
        assert [type(m) for m in r.act("s1", 0, 1, "butter")][0] is ModelUpdated
    assert rig.service.session("s1").owners["capture"].source == "capture-2"
    assert [a.tolist() for a in rig.alphas("s1")] == [a.tolist() for a in reference.alphas("s1")]
    assert rig.service._verifier.checked <= 8  # once per (session, publisher, epoch, proof)


def test_a_proof_copied_into_another_zenoh_session_is_refused(secure):
    """The signature binds the epoch: a copy of it (seen on the bus) in another Zenoh session
    under the same epoch is still not the stream's owner."""
    rig = _rig(secure)
    rig.capture = _capture(rig, secure, "capture-1", "kitchen-1", 1000)
    rig.demo("s1", 0)
    rig.act("s1", 0, 0, "bread")
    copied = MessageWriter(rig.bus.client("intruder"), publisher="capture", epoch=1000)
    copied.signer = rig.capture.signer  # the same proof bytes, another Zenoh session
    copied.resume(rig.key("s1", "action"), rig.capture.next_seq(rig.key("s1", "action")))
    copied.send(rig.key("s1", "action"), ActionObserved, "s1", demo=0, step=1, action="ham")
    (error,) = _errors(rig)
    assert error.code == "not_owner" and "Zenoh session intruder" in error.reason


def test_the_owners_certificate_survives_a_restart_of_the_learner(secure, tmp_path):
    rig = _rig(secure, snapshot_dir=tmp_path)
    rig.capture = _capture(rig, secure, "capture-1", "kitchen-1", 1000)
    rig.demo("s1", 0)
    rig.start_service()
    assert rig.service.session("s1").owners["capture"].identity == "capture/kitchen-1"
    _capture(rig, secure, "capture-9", "kitchen-2", 2000).send(
        rig.key("s1", "action"), ActionObserved, "s1", demo=0, step=0, action="ham")
    assert [e.code for e in _errors(rig)] == ["not_owner"]


def test_new_sessions_are_admitted_per_certificate(secure):
    """Two processes of one certificate share its allowance (burst 4 at 1 a second); another
    certificate has its own; rpc/status counts the refusals per certificate."""
    clock = FakeClock(0.0)
    rig = _rig(secure, new_sessions_per_s=1.0, clock=clock)
    flooders = [_capture(rig, secure, f"flooder-{n}", "kitchen-2", 1000 + n) for n in range(2)]
    for i in range(10):
        flooders[i % 2].send(rig.key(f"junk-{i}", "demo"), DemoStarted, f"junk-{i}", demo=0)
    errors = _errors(rig)
    assert len(errors) == 10 - 4 and {e.code for e in errors} == {"too_many_sessions"}
    assert "from one certificate" in errors[0].reason and "capture/kitchen-2" in errors[0].reason
    real = _capture(rig, secure, "capture-1", "kitchen-1", 5000)
    real.send(rig.key("real", "demo"), DemoStarted, "real", demo=0)
    assert _errors(rig) == [] and "real" in rig.service.sessions
    admission = json.loads(rig.service.query_status("k", ""))["new_sessions"]
    assert admission["refused"] == 6 and admission["admitted"] == 5
    assert admission["refused_by_certificate"] == {"capture/kitchen-2": 6}
