"""Faults on the system spread over three hosts (tests/hosts_support.py): a session survives
a service killed and restarted, a router restarted, a link down for 30 s.

Each test builds the hosts (network namespaces, so it needs root; it is skipped, saying why,
without), starts a router per host, the recorder and the dashboard on the workstation, the
learner on the server and the dialogue on the robot, and an independent log of every
channel message in each host. Then, run after run (a new session each, the capture on the
robot with its own --seed), it disturbs one process at a point of the session drawn from a
seeded random generator: SIGKILL (or SIGTERM), then the same command again. Each run must
end with:
- the session complete: the capture (the restarted one, if it was the one killed) exits 0;
- the learner's model bit-identical to the same session learned in-process, undisturbed;
- every message the independent logs saw in the recordings: the killed recorders' files
  (recovered with `taskpref recover`) and the running recorder's, together.
The outage test takes the link between two hosts down for 30 s mid-session instead; a loss
the publishers' caches cannot cover may then be in the recording as a RecordingGap.

TASKPREF_FAULT_RUNS sets the runs per test (default 3).
"""

from __future__ import annotations

import base64
import collections
import json
import os
import random
import signal
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from helpers import mcap_messages, robot_name
from hosts_support import HOST_OF, HOSTS, LINKS, Deployment
from netns import Network
from system_support import (
    Proc,
    assert_same_model,
    in_process_session,
    typed_actions,
)
from taskpref.schemas.keys import decoder_for, parse_channel_key
from taskpref.schemas.messages import RecordingGap

SEED = 5  # the learner's and the dialogue's (the virtual teacher's truth)
DEMOS = 3  # per session: about 80 messages
RUNS = int(os.environ.get("TASKPREF_FAULT_RUNS", "3"))
FLUSH_S = "0.2"  # recorders' --flush: a killed recorder has lost little
SESSION_DEADLINE_S = 60.0  # a disturbed session must end within this (after the fault)
RECORDED_WITHIN_S = 20.0
OUTAGE_S = 30.0

pytestmark = pytest.mark.slow


def _robot(request, suffix: str = "") -> str:
    return robot_name(request, prefix="faults-", suffix=suffix)


# -- the rig: the deployment, its current processes, its recordings ---------------------------


@dataclass
class Rig:
    """The three hosts running the system; `procs` holds the current process of each service
    ("router@<host>" for routers), `recordings` every recorder file, oldest first (a killed
    recorder's as recovered)."""

    d: Deployment
    dir: Path
    procs: dict[str, Proc] = field(default_factory=dict)
    recordings: list[Path] = field(default_factory=list)
    killed: set[Path] = field(default_factory=set)  # recorder files cut off, not recovered
    log: list[str] = field(default_factory=list)  # what each run did, for the failure message

    def start(self) -> None:
        d = self.d
        d.start_routers()
        for host in HOSTS:
            self.procs[f"router@{host}"] = d.routers[host]
        d.observe()
        self.recordings.append(self.dir / "recording.mcap")
        recorder = d.on("recorder")  # subscribes with history: it may start with the others
        self.procs["recorder"] = recorder.start("recorder", [
            "record", *recorder.connect_args(), "--out", str(self.recordings[-1]),
            "--flush", FLUSH_S])
        self.procs["dashboard"] = d.on("dashboard").start_dashboard(self.dir / "dashboards",
                                                                    wait=False)
        self.procs["learner"] = d.on("learner").start_learner(self.dir / "snapshots", SEED,
                                                              wait=False)
        self.procs["dialogue"] = d.on("dialogue").start_dialogue(SEED, wait=False)
        for service in ("recorder", "dashboard", "learner", "dialogue"):
            for host in HOSTS:  # up, and seen from every host
                d[host].wait_alive(service, self.procs[service])

    def start_capture(self, session: str, demo_seed: int) -> Proc:
        self.procs["capture"] = self.d.on("capture").start_capture(session, demo_seed, DEMOS)
        return self.procs["capture"]

    # -- what the independent logs saw ---------------------------------------------------------

    def seen(self, session: str) -> set[tuple[str, bytes]]:
        return {(k, p) for k, p in self.d.seen() if _session_of(k) == session}

    def unseen(self, session: str) -> str:
        """Per host, the messages of the session that another host's log saw and its own did
        not (what was lost on the way to that host), for a failure message."""
        logs = {h: {(k, p) for k, p in log.snapshot() if _session_of(k) == session}
                for h, log in self.d.observers.items()}
        every = set().union(*logs.values())
        lines = []
        for host, items in logs.items():
            lost = sorted(_describe(k, p) for k, p in every - items)
            if lost:
                lines.append(f"  not seen in {host}: {len(lost)}: {', '.join(lost[:10])}")
        return "\n".join(lines) or "  every host's log saw every message of the session"

    def asked_once(self, session: str, what: str, again: int) -> None:
        """Every question spoken to the person once; a restarted dialogue asks once more
        only the question pending when it started (`again` of them), never the history it
        may be handed from the learner's cache."""
        spoken = collections.Counter()
        for key, payload in self.seen(session):
            if key.endswith("/speech"):
                u = decoder_for("speech").decode(payload)
                if u.role == "question":
                    spoken[u.question_id] += 1
        twice = sorted(q for q, n in spoken.items() if n > 1)
        assert spoken and len(twice) <= again and all(spoken[q] == 2 for q in twice), (
            f"{what}: questions spoken more than once: {twice} ({dict(spoken)})")

    def count(self, session: str) -> int:
        """The most messages of the session any one host's log has seen."""
        return max(sum(_session_of(k) == session for k, _ in log.snapshot())
                   for log in self.d.observers.values())

    # -- faults --------------------------------------------------------------------------------

    def disturb(self, target: str, sig: signal.Signals) -> Proc:
        """Signal the target's process, wait for it to exit, start the same command again.

        A recorder's same command keeps the killed file and records into the next free name
        (recording-2.mcap, ...); the killed file is recovered once the session is over."""
        proc = self.procs[target]
        if sig == signal.SIGKILL:
            proc.kill()
        else:
            proc.signal(sig)
            proc.wait(20.0)
        host, system = self._system_of(target)
        if target == "recorder":
            self.killed.add(self.recordings[-1])
            first = self.dir / "recording.mcap"
            taken = {p for p in self.dir.glob("recording*.mcap")}
            n = 2
            while first.with_name(f"recording-{n}.mcap") in taken:
                n += 1
            self.recordings.append(first.with_name(f"recording-{n}.mcap"))  # what it claims
        restarted = system.restart(proc)
        self.procs[target] = restarted
        if target.startswith("router@"):
            self.d.routers[host] = restarted
        return restarted

    def recover(self) -> None:
        """`taskpref recover` each killed recorder's file not recovered yet."""
        for n, path in enumerate(self.recordings):
            if path in self.killed:
                self.killed.discard(path)
                out = path.with_suffix(".recovered.mcap")
                proc = self.d["workstation"].start(
                    "recover", ["recover", str(path), "--out", str(out)])
                assert proc.wait(30.0) == 0, proc.tail()
                self.recordings[n] = out

    def _system_of(self, target: str):
        host = target.split("@", 1)[1] if "@" in target else HOST_OF[target]
        return host, self.d[host]

    # -- checks --------------------------------------------------------------------------------

    def finished(self, capture: Proc, session: str, what: str) -> None:
        try:
            code = capture.wait(SESSION_DEADLINE_S)
        except AssertionError:
            code = None
        if code != 0:
            raise AssertionError(
                f"{what}: the session did not complete (capture exit {code})\n"
                + "\n".join(self.log) + "\n" + self.unseen(session) + "\n" + self.tails())

    def same_model(self, session: str, demo_seed: int, what: str) -> None:
        model = self.d["server"].model(session, timeout_s=10.0)
        try:
            assert_same_model(model, in_process_session(session, SEED, DEMOS, demo_seed))
        except AssertionError as exc:
            raise AssertionError(f"{what}: {exc}\n" + "\n".join(self.log)) from None

    def recorded(self, session: str, what: str, *, gaps_allowed: bool = False) -> None:
        """Every message of the session any log saw is in some recording (or, if
        gaps_allowed, counted in a RecordingGap of its key)."""
        self.recover()
        wanted = self.seen(session)
        deadline = time.monotonic() + RECORDED_WITHIN_S
        while True:
            held = {(t, data) for path in self.recordings for t, _, data in mcap_messages(path)}
            missing = wanted - held
            if gaps_allowed:
                missing = _not_covered_by_gaps(missing, self.recordings)
            if not missing or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        if missing:
            examples = sorted(_describe(k, p) for k, p in missing)
            raise AssertionError(
                f"{what}: {len(missing)} of {len(wanted)} messages seen are in no recording"
                f" ({', '.join(p.name for p in self.recordings)}): {examples[:12]}\n"
                + "\n".join(self.log) + "\n" + self.unseen(session) + "\n"
                + self.tails(("recorder",)))

    def tails(self, names=("capture", "learner", "dialogue", "recorder")) -> str:
        return "\n".join(f"--- {name} ({p.log.name}, rc {p.popen.returncode}) ---\n{p.tail(25)}"
                         for name, p in self.procs.items() if name in names)

    def dump(self) -> None:
        """Each host's log into observed-<host>.jsonl (key, base64 payload), to read after."""
        for host, log in self.d.observers.items():
            with open(self.dir / f"observed-{host}.jsonl", "w") as f:
                for key, payload in log.snapshot():
                    f.write(json.dumps([key, base64.b64encode(payload).decode()]) + "\n")

    def stop_recorder(self) -> None:
        recorder = self.procs["recorder"]
        recorder.signal(signal.SIGINT)
        assert recorder.wait(20.0) == 0, recorder.tail()


def _clock(t: float) -> str:
    """A wall-clock time as the services' logs write it (HH:MM:SS,mmm)."""
    return time.strftime("%H:%M:%S", time.localtime(t)) + f",{int(t % 1 * 1000):03d}"


def _session_of(key: str) -> str | None:
    try:
        return parse_channel_key(key)[1]
    except ValueError:
        return None


def _describe(key: str, payload: bytes) -> str:
    channel = key.rsplit("/", 1)[1]
    try:
        m = decoder_for(channel).decode(payload)
        return f"{channel} {type(m).__name__} seq {m.seq}"
    except Exception:
        return f"{channel} (undecodable)"


def _not_covered_by_gaps(missing: set[tuple[str, bytes]], files: list[Path]
                         ) -> set[tuple[str, bytes]]:
    """The missing messages beyond what the files' RecordingGaps count for their keys."""
    gapped: Counter[str] = Counter()
    for path in files:
        for topic, _, data in mcap_messages(path):
            if topic.endswith("/gap"):
                gap = decoder_for("gap").decode(data)
                assert isinstance(gap, RecordingGap)
                gapped[gap.key] += gap.missed
    by_key: dict[str, list[tuple[str, bytes]]] = {}
    for item in sorted(missing):
        by_key.setdefault(item[0], []).append(item)
    return {item for key, items in by_key.items() for item in items[gapped[key]:]}


# -- one disturbed session ---------------------------------------------------------------------


def disturbed_session(rig: Rig, run: int, target: str, sig: signal.Signals,
                      rng: random.Random) -> None:
    """A session of its own; `target` disturbed once the logs have seen a drawn number of its
    messages; then the three checks."""
    session = f"r{run}"
    demo_seed = 100 + run
    kill_at = rng.randint(2, 60)  # of about 80 messages
    what = f"run {run}: {sig.name} {target} after {kill_at} messages of session {session}"
    rig.log.append(what)
    capture = rig.start_capture(session, demo_seed)
    while rig.count(session) < kill_at and capture.running:
        time.sleep(0.005)
    assert capture.running, f"{what}: the session ended before the fault\n{rig.tails()}"
    t0 = time.monotonic()
    rig.log.append(f"  {sig.name} at {_clock(time.time())}")
    restarted = rig.disturb(target, sig)
    rig.log.append(f"  restarted {target} (pid {restarted.pid}) {time.monotonic() - t0:.2f} s"
                   f" after the signal")
    rig.finished(rig.procs["capture"], session, what)
    rig.log.append(f"  capture exited {time.monotonic() - t0:.1f} s after the signal")
    rig.same_model(session, demo_seed, what)
    rig.recorded(session, what)


def fault_runs(netns_request, tmp_path: Path, targets: list[str], sig: signal.Signals,
               seed: str) -> None:
    rng = random.Random(seed)
    with (Network(HOSTS, LINKS) as net,
          Deployment(net, _robot(netns_request), tmp_path) as d):
        rig = Rig(d, tmp_path)
        try:
            rig.start()
            for run in range(RUNS):
                disturbed_session(rig, run, targets[run % len(targets)], sig, rng)
            rig.stop_recorder()
            # Checked at the end: a later restart must not ask an earlier session again.
            for run in range(RUNS):
                target = targets[run % len(targets)]
                rig.asked_once(f"r{run}", f"after {RUNS} runs ({seed})",
                               again=1 if target == "dialogue" else 0)
        finally:
            rig.dump()
    assert not net.left_behind(), "the test's namespaces are left behind"


# -- (a) a service killed and restarted --------------------------------------------------------

@pytest.mark.parametrize("service", ["learner", "dialogue", "capture", "recorder", "dashboard"])
def test_a_service_killed_and_restarted_mid_session(request, tmp_path, service):
    fault_runs(request, tmp_path, [service], signal.SIGKILL, f"kill {service}")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["killed", "stopped"])
def test_a_router_restarted_mid_session(request, tmp_path, sig):
    """Run after run, the router of the robot, the server, then the workstation."""
    fault_runs(request, tmp_path, [f"router@{h}" for h in HOSTS], sig, f"router {sig.name}")


# -- (c) a link down for 30 s ------------------------------------------------------------------


@pytest.mark.parametrize("link", [("robot", "server"), ("server", "workstation")],
                         ids=["robot-server", "server-workstation"])
def test_a_30s_outage_between_two_hosts_mid_session(request, tmp_path, link):
    """A person types the demonstrations (a terminal capture); the link goes down in the
    turn of a drawn action, and the person types the rest slowly enough that the session
    goes on after the link is up again."""
    session, demo_seed = "outage", 200
    rng = random.Random(f"outage {link}")
    with (Network(HOSTS, LINKS) as net,
          Deployment(net, _robot(request), tmp_path) as d):
        rig = Rig(d, tmp_path)
        try:
            rig.start()
            capture = rig.procs["capture"] = d.on("capture").start_typed_capture(session, DEMOS)
            outage(rig, net.link(*link), capture, session, demo_seed, rng)
            rig.finished(capture, session, rig.log[0])
            rig.same_model(session, demo_seed, rig.log[0])
            rig.recorded(session, rig.log[0], gaps_allowed=True)
            rig.stop_recorder()
        finally:
            rig.dump()
    assert not net.left_behind(), "the test's namespaces are left behind"


def outage(rig: Rig, link, capture: Proc, session: str, demo_seed: int,
           rng: random.Random) -> None:
    """Type actions until the server has seen a drawn number of them, take the link down
    for OUTAGE_S while the next one's turn is under way, type the rest spread over the outage
    and 5 s after it (the last once the link is up); returns once the link is up."""
    actions = typed_actions(demo_seed, DEMOS)
    cut_after = rng.randint(2, len(actions) - 4)
    rig.log.append(f"{OUTAGE_S:g} s outage of {link} in the turn of action {cut_after + 1}")
    server = rig.d.observers["server"]
    for action in actions[:cut_after + 1]:
        capture.type_line(action)
    server.wait_until(lambda items: sum(k.endswith(f"/{session}/action") for k, _ in items)
                      >= cut_after, 60.0, f"{cut_after} actions at the server")
    cut = link.cut_in_background(OUTAGE_S)
    rest = actions[cut_after + 1:]
    for action in rest:
        time.sleep((OUTAGE_S + 5.0) / len(rest))
        if not capture.running:
            break
        capture.type_line(action)
    cut.join()
    rig.log.append("  link " + ", ".join(f"{e} at {_clock(t)}" for t, e in link.events[-2:])
                   + f"; capture {'running' if capture.running else 'exited'}")
