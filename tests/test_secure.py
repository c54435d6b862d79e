"""The secure profile (`taskpref secure init`, `--secure DIR`, services/runtime/roles.py).

On real processes (a router with `--secure`, the learner, the recorder, each with its
role's certificate, on loopback): a process without a certificate, with one of another CA,
or with a role that may not publish the key (the dialogue's certificate publishing
actions, the dashboard's publishing answers) is refused every time: nothing of it reaches
the learner (no session, no error about it), the recording or the test's own subscriber,
and the router's log says so. The same publication with the right role gets through (so
the checks could fail). And the parts: the certificates, the role table against every key
the services use, the configs zenoh reads, and the refusals read from zenoh's log.
"""

from __future__ import annotations

import base64
import datetime as dt
import json
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import NameOID
from helpers import free_endpoint, free_port, mcap_messages, robot_name
from system_support import (
    STARTUP_S,
    TASK_PATH,
    System,
    start_recorder,
)
from taskpref.schemas.keys import CHANNELS, INPUTS, channel_key, decoder_for, rpc_key
from taskpref.schemas.messages import ActionObserved, AnswerGiven, DemoStarted, encode
from taskpref.services.runtime import ZenohOptions, build_config
from taskpref.services.runtime.roles import ALL, ASKED, ROLES, Role, access_control, role_names
from taskpref.services.runtime.signed import Verifier
from taskpref.services.runtime.zenoh_log import RefusalParser
from taskpref.tools.run.options import check_secure_roles
from taskpref.tools.run.secure import init

INTRUDER = Path(__file__).resolve().parent / "secure_intruder.py"
TRIES = 3  # each refused attempt is a new process: refused every time


def _robot(request) -> str:
    return robot_name(request, prefix="secure-")


# -- the directory -----------------------------------------------------------------------


def test_init_makes_a_ca_and_a_certificate_per_role(tmp_path):
    d = init(tmp_path / "s", "nemo", ["robot.local", "10.0.0.5"], days=30)
    ca = x509.load_pem_x509_certificate(d.ca.read_bytes())
    for role in role_names():
        cert = x509.load_pem_x509_certificate(d.cert(role).read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        cert.verify_directly_issued_by(ca)
        assert cert.not_valid_after_utc - cert.not_valid_before_utc < dt.timedelta(days=31)
        assert d.key(role).stat().st_mode & 0o077 == 0, f"{role}'s key is readable by others"
        d.check_role(role, "nemo")
        zenoh.Config.from_file(str(d.config(role)))  # zenoh reads what init wrote
    names = x509.load_pem_x509_certificate(d.cert("router").read_bytes()).extensions \
        .get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"localhost", "robot.local"} <= set(names.get_values_for_type(x509.DNSName))
    assert {"127.0.0.1", "10.0.0.5"} <= {str(a) for a in names.get_values_for_type(
        x509.IPAddress)}
    assert d.ca_key.stat().st_mode & 0o077 == 0
    with pytest.raises(ValueError, match="not an empty directory"):
        init(d.path, "nemo", ["robot.local"])
    with pytest.raises(ValueError, match="--hosts 'bad host'"):
        init(tmp_path / "t", "nemo", ["bad host"])


def test_check_role_names_what_is_wrong(tmp_path):
    d = init(tmp_path / "s", "nemo", ["localhost"])
    other = init(tmp_path / "o", "nemo", ["localhost"])
    with pytest.raises(ValueError, match="made for robot 'nemo', not 'dory'"):
        d.check_role("capture", "dory")
    with pytest.raises(ValueError, match="--role 'intruder': no such role"):
        d.check_role("intruder", "nemo")
    d.cert("capture").write_bytes(other.cert("capture").read_bytes())
    with pytest.raises(ValueError, match="capture.pem is not signed by ca.pem"):
        d.check_role("capture", "nemo")
    d.cert("capture").write_bytes(d.cert("learner").read_bytes())
    with pytest.raises(ValueError, match=r"common name \['learner'\], not \['capture'\]"):
        d.check_role("capture", "nemo")
    d.key("dialogue").unlink()
    with pytest.raises(ValueError, match="dialogue-key.pem is missing"):
        d.check_role("dialogue", "nemo")
    with pytest.raises(ValueError, match="--connect tcp/127.0.0.1:7447: --secure takes tls"):
        ZenohOptions(secure=d.path, role="learner", robot="nemo",
                     connect=("tcp/127.0.0.1:7447",))
    with pytest.raises(ValueError, match="give one"):
        ZenohOptions(secure=d.path, role="learner", robot="nemo",
                     config_path=d.config("learner"))


def test_a_moved_directory_still_works(tmp_path):
    d = init(tmp_path / "s", "nemo", ["localhost"])
    moved = d.path.rename(tmp_path / "moved")
    config = build_config(ZenohOptions(secure=moved, role="capture", robot="nemo"))
    tls = json.loads(config.get_json("transport/link/tls"))
    assert tls["connect_certificate"] == str(moved / "capture.pem")
    assert tls["root_ca_certificate"] == str(moved / "ca.pem") and tls["enable_mtls"]
    assert json.loads(config.get_json("connect/endpoints")) == ["tls/localhost:7447"]


# -- the role table --------------------------------------------------------------------------


def _allowed(acl: dict, role: str, message: str, key: str) -> bool:
    """Whether the ACL lets `role` send `message` on `key` (concrete, or a wildcard used as
    the services use it), by zenoh's own inclusion of key expressions."""
    policy = next(p for p in acl["policies"] if p["subjects"] == [role])
    rules = {r["id"]: r for r in acl["rules"]}
    return any(message in rules[r]["messages"] and "ingress" in rules[r]["flows"]
               and any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key))
                       for k in rules[r]["key_exprs"])
               for r in policy["rules"])


# What each service does on the wire, read from services/*/ (schemas/keys.py's keys).
USES = {
    "capture": [("put", "s/demo"), ("put", "s/action"), ("put", "s/error"),
                ("declare_subscriber", "s/question"), ("query", "rpc/session"),
                ("query", "rpc/recorded"), ("liveliness_token", "alive/capture"),
                ("declare_liveliness_subscriber", "alive/learner"),
                ("declare_liveliness_subscriber", "alive/recorder")],
    "dialogue": [("put", "s/answer"), ("put", "s/speech"), ("put", "unknown/error"),
                 ("declare_subscriber", "*/question"), ("declare_queryable", "rpc/status"),
                 ("reply", "rpc/status"), ("query", "rpc/status"), ("query", "rpc/session"),
                 ("liveliness_token", "alive/dialogue")],
    "learner": [("put", "s/question"), ("put", "s/model"), ("put", "s/config"),
                ("put", "unknown/error"), ("declare_subscriber", "*/demo"),
                ("declare_subscriber", "*/action"), ("declare_subscriber", "*/answer"),
                *[(m, f"rpc/{q}") for q in ("model", "explain", "status", "session")
                  for m in ("declare_queryable", "reply")],
                ("liveliness_token", "alive/learner")],
    "recorder": [("declare_subscriber", "**"), ("declare_subscriber", "s/action"),
                 ("query", "**/@adv/**"), ("declare_queryable", "rpc/recorded"),
                 ("reply", "rpc/recorded"), ("liveliness_token", "alive/recorder")],
    "dashboard": [*[("declare_subscriber", f"*/{c}") for c in
                    ("model", "question", "config", "action", "demo", "answer", "speech",
                     "error")], ("liveliness_token", "alive/dashboard")],
}
# The AdvancedPublisher's and AdvancedSubscriber's own keys (zenoh-ext 1.10).
ADV = "@adv/pub/0123456789abcdef/7/_"


def test_every_key_a_service_uses_is_allowed_to_its_role():
    acl = access_control("nemo")
    for role, uses in USES.items():
        for message, rest in uses:
            key = f"taskpref/nemo/{rest}"
            assert _allowed(acl, role, message, key), f"{role} may not {message} on {key}"
            if message == "put":  # its publisher's heartbeat, cache and token
                for m in ("put", "declare_queryable", "reply", "liveliness_token"):
                    assert _allowed(acl, role, m, f"{key}/{ADV}"), (role, m, key)
            if message == "declare_subscriber":  # its recovery and publisher watch
                for m in ("declare_subscriber", "query", "declare_liveliness_subscriber"):
                    assert _allowed(acl, role, m, f"{key}/@adv/pub/**"), (role, m, key)


def test_roles_publish_only_their_keys():
    acl = access_control("nemo")
    publishers = {c: {r for r in ROLES if r != "replay"
                      and _allowed(acl, r, "put", f"taskpref/nemo/s/{c}")} for c in CHANNELS}
    assert publishers == {
        "demo": {"capture", "ui", "ros2"}, "action": {"capture", "ui", "ros2"},
        "question": {"learner"}, "model": {"learner"}, "config": {"learner"},
        "answer": {"dialogue", "ui", "ros2"}, "speech": {"dialogue", "ui", "ros2"},
        "error": {"capture", "dialogue", "learner", "ui", "ros2", "perception"}, "gap": set(),
        "meta": {"study"},
    }
    # The robot's own programs put bare ids on the two input keys, and nothing else.
    inputs = {i: {r for r in ROLES if r != "replay"
                  and _allowed(acl, r, "put", f"taskpref/nemo/s/{i}")} for i in INPUTS}
    assert inputs == {"observed": {"perception"}, "replied": {"perception"}}
    # ... and of the channels only `error`: what it refused (`taskpref ros2 --beside`).
    assert {c for c in CHANNELS if _allowed(acl, "perception", "put", f"taskpref/nemo/s/{c}")
            } == {"error"}
    for role in ("recorder", "dashboard", "monitor"):
        assert not any(_allowed(acl, role, m, f"taskpref/nemo/s/{c}")
                       for c in CHANNELS for m in ("put", "delete", "declare_queryable"))
    answering = {r for r in ROLES if _allowed(acl, r, "reply", "taskpref/nemo/rpc/session")}
    assert answering == {"learner"}
    assert {r for r in ROLES if _allowed(acl, r, "reply", "taskpref/nemo/rpc/recorded")} \
        == {"recorder"}
    # A channel's grant is no query's: `*/model` also matches rpc/model.
    for role in ("recorder", "study", "monitor", "dashboard", "replay"):
        assert not _allowed(acl, role, "query", "taskpref/nemo/rpc/replica"), role
    assert not _allowed(acl, "dashboard", "query", "taskpref/nemo/rpc/model")
    assert not any(_allowed(acl, r, "declare_queryable", "taskpref/nemo/rpc/model")
                   for r in ROLES if r != "learner")
    assert not _allowed(acl, "dialogue", "liveliness_token", "taskpref/nemo/alive/learner")
    assert not _allowed(acl, "capture", "put", "taskpref/dory/s/action")  # another robot
    assert acl["default_permission"] == "deny"


def test_a_role_is_one_line():
    roles = {**ROLES, "kiosk": ROLES["capture"] | ROLES["dialogue"]}
    acl = access_control("nemo", roles)
    for c in ("demo", "action", "answer", "speech"):
        assert _allowed(acl, "kiosk", "put", f"taskpref/nemo/s/{c}")
    assert not _allowed(acl, "kiosk", "put", "taskpref/nemo/s/model")
    assert _allowed(acl, "kiosk", "liveliness_token", "taskpref/nemo/alive/kiosk")
    acl = access_control("nemo")  # the page's process holds the dialogue's token too
    assert _allowed(acl, "ui", "liveliness_token", "taskpref/nemo/alive/dialogue")
    assert _allowed(acl, "ui", "query", "taskpref/nemo/rpc/explain")
    assert not _allowed(acl, "dialogue", "liveliness_token", "taskpref/nemo/alive/ui")
    with pytest.raises(ValueError, match="role publishes"):
        Role(publishes=("actions",))
    assert Role(subscribes=(ALL,)).subscribes == (ALL,)


# -- zenoh's log ---------------------------------------------------------------------------


def test_refusals_are_read_from_zenohs_log():
    """Lines as zenoh 1.10.2 writes them (ANSI colours, thread ids)."""
    p = RefusalParser()
    t = "2026-12-21T13:16:07.9Z \x1b[35mTRACE\x1b[0m  rx-0 ThreadId(09) " \
        "\x1b[2mzenoh::net::routing::interceptor::access_control\x1b[0m\x1b[2m:\x1b[0m "
    zid = "8a6a61fbc53957447f8e807a4cd3da6b"
    subject = f"{zid} on Interface(lo)+CertCommonName(dialogue)+Transport(Tls)+{zid}"
    assert p.feed(t + "ACL (ingress): caching permissions for `taskpref/r/s/action` ...") is None
    assert p.feed(t + f"{subject} is unauthorized to Put (ingress) on taskpref/r/s/action") \
        is None  # working out the cache, not a message
    refusal = p.feed(t + f"Using cached result: {zid} is unauthorized to Put (ingress) on"
                         " taskpref/r/s/action")
    assert refusal == ("Put (ingress) on taskpref/r/s/action",
                       f"not allowed for role dialogue (zid {zid})")
    assert p.feed(t + f"Using cached result: {zid} is authorized to Put (ingress) on k") is None
    assert p.feed(t + f"{subject} is unauthorized to Put (ingress) on taskpref/r/x/action") \
        == ("Put (ingress) on taskpref/r/x/action", f"not allowed for role dialogue (zid {zid})")
    tls = "2026-12-21T13:17:44Z  WARN acc-0 ThreadId(05) zenoh_link_tls::unicast: "
    assert p.feed(tls + "peer sent no certificates. Hint: increase the system open file"
                        " limit.") == ("a TLS link", "peer sent no certificates")


# -- on real processes -----------------------------------------------------------------------


def intrude(s: System, role: str, key: str, payload: bytes, *extra: str) -> dict:
    """tests/secure_intruder.py run once against the system's router; its JSON line."""
    done = subprocess.run(
        [sys.executable, str(INTRUDER), "--connect", s.endpoint, "--robot", s.robot,
         "--secure", str(s.secure), "--role", role, "--key", key,
         "--payload-b64", base64.b64encode(payload).decode(), *extra],
        stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


class Secure:
    """A router, the learner and the recorder on loopback with --secure; the test's bus is
    a monitor subscribed to every key of the robot."""

    def __init__(self, system: System, recording: Path):
        self.s = system
        self.recording = recording
        self.seen: list[tuple[str, bytes]] = []
        self.changed = threading.Condition()
        self.router = system.start_router()
        self.learner = system.start_learner(recording.parent / "snapshots", 0)
        self.recorder = start_recorder(system, recording, "--flush", "0.2")
        system.bus.subscribe(f"taskpref/{system.robot}/**", self._put)

    def _put(self, key: str, payload: bytes) -> None:
        with self.changed:
            self.seen.append((key, payload))
            self.changed.notify_all()

    def intrude(self, role: str, key: str, payload: bytes, *extra: str) -> dict:
        return intrude(self.s, role, key, payload, *extra)

    def wait_seen(self, key: str, timeout_s: float = STARTUP_S) -> None:
        with self.changed:
            assert self.changed.wait_for(lambda: any(k == key for k, _ in self.seen),
                                         timeout_s), f"{key}: not seen"

    def session_known(self, session: str) -> bool:
        replies = self.s.bus.query(f"{rpc_key(self.s.robot, 'session')}?session={session}",
                                   timeout_s=5.0)
        assert len(replies) == 1, replies
        return "error" not in json.loads(replies[0][1])

    def recorded_keys(self) -> set[str]:
        self.recorder.signal(signal.SIGINT)
        assert self.recorder.wait(20.0) == 0, self.recorder.tail()
        return {topic for topic, _, _ in mcap_messages(self.recording)}


def test_intruders_are_refused_every_time_and_logged(request, tmp_path):
    robot = _robot(request)
    secure = init(tmp_path / "secure", robot, ["localhost"]).path
    other = init(tmp_path / "other-ca", robot, ["localhost"]).path
    endpoint = free_endpoint("tls")
    with System(endpoint, robot, tmp_path, secure=secure) as system:
        sec = Secure(system, tmp_path / "recording.mcap")
        common = dict(seq=0, stamp_ns=1, publisher="capture", epoch=1, order=0)

        def action(session: str, epoch: int = 1) -> bytes:  # after its DemoStarted (order 0)
            return encode(ActionObserved(session=session, **{**common, "order": 1,
                                                             "epoch": epoch},
                                         demo=0, step=0, action="bread"))

        answer = encode(AnswerGiven(session="ans", **common, question_id="q0", answer="yes"))
        attempts = {  # what, role, key, payload, extra intruder options
            "no certificate": ("capture", channel_key(robot, "nocert", "action"),
                               action("nocert"), ["--no-certificate"]),
            "another CA's certificate": ("capture", channel_key(robot, "otherca", "action"),
                                         action("otherca"), ["--trust", str(secure / "ca.pem")]),
            "the dialogue publishing actions": ("dialogue", channel_key(robot, "dia", "action"),
                                                action("dia"), []),
            "the dashboard publishing answers": ("dashboard", channel_key(robot, "ans", "answer"),
                                                 answer, ["--plain"]),
            "a certificate of the CA naming no role": (
                "capture", channel_key(robot, "norole", "action"), action("norole"),
                ["--cert", str(tmp_path / "intruder.pem"),
                 "--key-file", str(tmp_path / "intruder-key.pem")]),
        }
        _certificate_without_role(secure, tmp_path / "intruder.pem",
                                  tmp_path / "intruder-key.pem")
        for what, (role, key, payload, extra) in attempts.items():
            directory = other if what == "another CA's certificate" else secure
            for _ in range(TRIES):
                result = sec.intrude(role, key, payload, *extra, "--secure", str(directory))
                if what in ("no certificate", "another CA's certificate"):
                    assert not result["opened"], f"{what}: a session opened"
                else:
                    assert result["opened"], f"{what}: {result}"
        # The control: the capture's certificate publishing the same action gets through.
        demo = encode(DemoStarted(session="ok", **common, demo=0))
        assert sec.intrude("capture", channel_key(robot, "ok", "demo"), demo, "--count", "1",
                           "--sign")["opened"]
        sec.wait_seen(channel_key(robot, "ok", "demo"))
        # From another process, so another Zenoh session: the capture's stream goes on under
        # a newer epoch, as a restarted capture's (docs/architecture.md, Whose stream).
        restarted = encode(ActionObserved(session="ok", **{**common, "epoch": 2}, demo=0,
                                          step=0, action="bread"))
        assert sec.intrude("capture", channel_key(robot, "ok", "action"), restarted,
                           "--count", "1", "--sign")["opened"]
        sec.wait_seen(channel_key(robot, "ok", "model"))  # the learner took it
        assert sec.session_known("ok")

        for session in ("nocert", "otherca", "dia", "ans", "norole"):
            assert not sec.session_known(session), f"the learner has session {session}"
            assert not [k for k, _ in sec.seen if f"/{session}/" in k], (
                f"{session}: reached the test's subscriber: "
                f"{[k for k, _ in sec.seen if f'/{session}/' in k]}")
        assert not [k for k, p in sec.seen if k.endswith("/error")], "an error was reported"
        recorded = sec.recorded_keys()
        assert channel_key(robot, "ok", "action") in recorded, sorted(recorded)
        assert not [k for k in recorded if k.split("/")[2] in ("nocert", "otherca", "dia",
                                                                 "ans", "norole")], sorted(recorded)
        log = sec.router.output()
        assert len(re.findall(r"router: refused a TLS link: peer sent no certificates", log)) \
            >= TRIES, log[-3000:]
        # (BadSignature: the other CA has the same name, as a second init for the robot)
        assert len(re.findall(r"router: refused a TLS link: invalid peer certificate:"
                              r" (BadSignature|UnknownIssuer)", log)) >= TRIES, log[-3000:]
        for key, role in ((channel_key(robot, "dia", "action"), "dialogue"),
                          (channel_key(robot, "ans", "answer"), "dashboard")):
            assert re.search(rf"router: refused Put \(ingress\) on {key}: not allowed for"
                             rf" role {role}", log), log[-3000:]
        assert len(re.findall(r"router: refused every message of [0-9a-f]+: its certificate"
                              r" names no role", log)) >= TRIES, log[-3000:]
        for service in (sec.learner, sec.recorder):  # nothing of it came to refuse
            assert not re.search(r"(learner|recorder): refused ", service.output())
        assert sec.router.stop() == 0, sec.router.tail()  # its last line counts them all
        counted = re.search(r"\((\d+) refused by the access control in all\)",
                            sec.router.output())
        assert counted and int(counted.group(1)) >= 4 * TRIES, sec.router.tail()


@pytest.mark.parametrize("rust_log", [None, "info"])
def test_the_routers_log_counts_refusals_with_and_without_rust_log(request, tmp_path,
                                                                   monkeypatch, rust_log):
    """A real router at zenoh's default level (no RUST_LOG) and under an operator's
    RUST_LOG=info: a link without a certificate and the dialogue's Put on an action key are
    each a line of the router's log, and its last line counts them; under RUST_LOG=info
    zenoh's own INFO lines go through as well."""
    robot = _robot(request)
    secure = init(tmp_path / "secure", robot, ["localhost"]).path
    with System(free_endpoint("tls"), robot, tmp_path, secure=secure) as system:
        if rust_log is None:
            monkeypatch.delenv("RUST_LOG", raising=False)
        else:
            monkeypatch.setenv("RUST_LOG", rust_log)
        router = system.start_router()
        monkeypatch.delenv("RUST_LOG", raising=False)  # the intruders' own: zenoh's default
        key = channel_key(robot, "dia", "action")
        payload = encode(ActionObserved(session="dia", seq=0, stamp_ns=1, publisher="capture",
                                        epoch=1, demo=0, step=0, action="bread"))
        for _ in range(TRIES):  # zenoh logs a kind of message on a key once per transport
            assert not intrude(system, "capture", key, payload, "--no-certificate")["opened"]
            assert intrude(system, "dialogue", key, payload)["opened"]
        router.signal(signal.SIGINT)
        assert router.wait(20.0) == 0, router.tail()
        log = router.output()
    assert re.search(r"router: refused a TLS link: peer sent no certificates", log), log[-3000:]
    assert re.search(rf"router: refused Put \(ingress\) on {key}: not allowed for role"
                     r" dialogue", log), log[-3000:]
    counted = re.search(r"\((\d+) refused by the access control in all\)", log)
    assert counted and int(counted.group(1)) >= 2 * TRIES, log[-3000:]
    zenoh_info = re.findall(r"INFO zenoh: .* INFO ", log)
    assert bool(zenoh_info) == (rust_log == "info"), log[-3000:]


def _certificate_without_role(secure: Path, cert: Path, key: Path) -> None:
    """A certificate the directory's CA signs for the common name "intruder"."""
    from cryptography.hazmat.primitives import serialization
    from taskpref.tools.run import secure as tool

    ca_key = serialization.load_pem_private_key((secure / "ca-key.pem").read_bytes(), None)
    ca = x509.load_pem_x509_certificate((secure / "ca.pem").read_bytes())
    private, certificate = tool._make_leaf("intruder", ca_key, ca, 1, [])
    tool._write_key(key, private)
    tool._write(cert, tool._pem(certificate))


# -- taskpref demo / up --secure -------------------------------------------------------------


def _cli(cwd: Path, *args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "taskpref.tools.cli", *args], cwd=cwd,
                          stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=timeout_s)


def test_demo_runs_whole_over_mutual_tls_and_nothing_is_refused(request, tmp_path):
    """Every process of `taskpref demo --secure` does all it needs within its role: the
    session completes, the recording holds it, and the router refused nothing."""
    robot = _robot(request)
    secure = init(tmp_path / "secure", robot, ["localhost"]).path
    done = _cli(tmp_path, "demo", "--secure", str(secure), "--robot", robot, "--demos", "2",
                "--endpoint", free_endpoint("tls", "localhost"), "--session", "s")
    out = done.stdout + done.stderr
    assert done.returncode == 0, out[-4000:]
    assert "What I have learned:" in out
    assert "secure " in out and " as learner" in out  # each service said its role
    assert not re.search(r"router: refused|zenoh: .*(WARN|ERROR)", out), out[-4000:]
    (recording,) = (tmp_path / "out" / "demos" / "s").glob("*.mcap")  # the run's own folder
    topics = {topic for topic, _, _ in mcap_messages(recording)}
    assert {channel_key(robot, "s", c) for c in ("demo", "action", "question", "answer",
                                                  "model", "config", "speech")} <= topics
    assert (tmp_path / "out" / "demos" / "s" / "s.rrd").stat().st_size > 0
    # every input carries its writer's signed epoch (the learner took them: signed.py) ...
    inputs = [decoder_for(topic.rsplit("/", 1)[1]).decode(data)
              for topic, _, data in mcap_messages(recording)
              if topic.rsplit("/", 1)[1] in ("demo", "action", "answer")]
    verifier = Verifier(secure / "ca.pem")
    assert inputs and {verifier.identity(m) for m in inputs} == {"capture", "dialogue"}
    # ... and the recording relearns as any other
    relearned = _cli(tmp_path, "replay", str(recording), "--relearn")
    assert relearned.returncode == 0, (relearned.stdout + relearned.stderr)[-3000:]


def test_up_secure_refuses_what_it_cannot_use(tmp_path):
    secure = init(tmp_path / "secure", "nemo", ["localhost"]).path
    for args, text in (
        (["--zenoh-config", str(secure / "learner.json5")], "give one"),
        (["--endpoint", free_endpoint()], "--secure takes tls"),
        (["--robot", "dory"], "made for robot 'nemo', not 'dory'"),
    ):
        done = _cli(tmp_path, "up", "--secure", str(secure), "--answerer", "virtual", *args,
                    timeout_s=60.0)
        assert done.returncode == 2, done.stderr
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and text in lines[0], done.stderr
    (secure / "recorder-key.pem").unlink()
    done = _cli(tmp_path, "up", "--secure", str(secure), "--answerer", "virtual",
                timeout_s=60.0)
    assert done.returncode == 2 and "recorder-key.pem is missing" in done.stderr, done.stderr


def _expired_copy(d, role: str) -> bytes:
    """`role`'s certificate signed again by the directory's CA, valid until yesterday."""
    from cryptography.hazmat.primitives import hashes, serialization

    cert = x509.load_pem_x509_certificate(d.cert(role).read_bytes())
    ca_key = serialization.load_pem_private_key(d.ca_key.read_bytes(), password=None)
    ca = x509.load_pem_x509_certificate(d.ca.read_bytes())
    now = dt.datetime.now(dt.UTC)
    builder = (x509.CertificateBuilder().subject_name(cert.subject).issuer_name(ca.subject)
               .public_key(cert.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(now - dt.timedelta(days=30))
               .not_valid_after(now - dt.timedelta(days=1)))
    for extension in cert.extensions:
        builder = builder.add_extension(extension.value, extension.critical)
    return builder.sign(ca_key, hashes.SHA256()).public_bytes(serialization.Encoding.PEM)


@pytest.mark.parametrize("spoil, words", [
    ("missing", "ui.pem is missing (role ui)"),
    ("expired", "ui.pem is valid from"),
    ("other CA", "ui.pem is not signed by ca.pem"),
])
def test_up_and_study_with_the_page_check_the_pages_certificate_first(tmp_path, spoil, words):
    """`up --ui --secure` and `study ... --ui --secure`: the page's process has a role of its
    own (ui), and its certificate is checked with the others, before anything starts."""
    d = init(tmp_path / "secure", "nemo", ["localhost"])
    if spoil == "missing":
        d.cert("ui").unlink()
    elif spoil == "expired":
        d.cert("ui").write_bytes(_expired_copy(d, "ui"))
    else:
        d.cert("ui").write_bytes(init(tmp_path / "other", "nemo", ["localhost"]).cert("ui")
                                 .read_bytes())
    study = tmp_path / "page.toml"
    study.write_text(f'name = "page"\ntask = "{TASK_PATH}"\ndemos = 1\n\n[[conditions]]\n'
                     'id = "active"\nstrategy = "A"\n\n[[participants]]\nid = "p1"\n')
    work = tmp_path / "work"
    work.mkdir()
    endpoint = free_endpoint("tls", "localhost")
    for command in (["up", "--ui", "--ui-port", str(free_port())],
                    ["study", str(study), "next", "--consent", "--ui"]):
        done = _cli(work, *command, "--secure", str(d.path), "--robot", "nemo", "--endpoint",
                    endpoint, timeout_s=60.0)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1, done.stderr
        assert lines[0].startswith(f"taskpref {command[0]}: error: --secure {d.path}: {words}")
        assert "started" not in done.stdout + done.stderr
    assert list(work.iterdir()) == []  # nothing started, nothing written
    check_secure_roles(d.path, "nemo", endpoint, ui=False)  # no process of that uses ui.pem


def test_the_documented_role_table_is_the_role_table():
    page = (Path(__file__).resolve().parent.parent / "docs" / "operations.md").read_text()
    table = page.split("| role | publishes on", 1)[1].split("\n\n", 1)[0]
    rows = {m[1].split()[0]: [c.strip() for c in m[2].split("|")]
            for m in re.finditer(r"^\| (\w[^|]*) \|(.*)\|$", table, flags=re.M)}
    for name, role in ROLES.items():
        publishes, subscribes, answers, asks = rows[name]
        if role.publishes == CHANNELS:
            assert publishes == "every channel", (name, publishes)
        else:
            assert publishes.split(", ") == list(role.publishes) or role.publishes == (), name
        if role.subscribes == (ALL,):
            assert subscribes == "everything", (name, subscribes)
        else:
            assert subscribes.split(", ") == list(role.subscribes) or not role.subscribes, name
        assert set(re.findall(r"\w+", answers.replace("rpc/", ""))) == set(role.serves), name
        if set(role.queries) == set(ASKED):
            assert asks == "every rpc", (name, asks)
        else:
            assert set(re.findall(r"\w+", asks.replace("rpc/", ""))) == set(role.queries), name
