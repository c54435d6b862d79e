"""Many concurrent sessions against 1 and 2 learner processes: latency, throughput, memory.

Set-up: a router and L learner processes (`taskpref learner --instance main|l2 ...`, one
shared snapshot directory in a temporary folder, or with --own-folders one each, as on hosts
that share no storage, where each learner tells the others every change of its sessions:
services/learner/replicas.py; strategy T, exact engine) as children on a
free loopback port; their output goes to <out>/children.log. This process holds one client
session (`LearnerClient`, tools/bench/client.py) and plays N virtual users, each a capture
and a dialogue at once: DemoStarted, the
user's actions one at a time, DemoEnded, and after its demonstrations SessionEnded and a new
session (a new name, so sessions come and go as they would in use); a QuestionAsked is
answered at once with its first option. The next action goes out once the learner has
ended the turn (TurnEnded), and

- at people's pace: no sooner than --pace seconds (2) after the user's previous action (the
  users start spread evenly over the first pace period);
- at full speed: at once.

Measured, after --warmup seconds of each run: action -> question, perf_counter_ns() right
before the ActionObserved is published to the callback receiving the learner's QuestionAsked
or NoQuestion for it (median, p99); turns per second, and the sessions per second they make
(turns per second over the users' turns per session; the sessions that finished within the
run are counted too); the learners' resident memory (VmRSS) before and after each run,
after its sessions were archived (--finished-archive 2 on the learners), and what that
makes per session started; the live sessions left in the learners (rpc/status) once the
run is over. The load average before and after each run is recorded beside its figures:
the machine may be shared.

Written to --out: sessions.json (meta; "runs": one entry per run; "summary": people's pace
p50/p99 per N and learners, full-speed throughput per learners and its ratio) and
sessions.png, atomically.
"""

from __future__ import annotations

import argparse
import heapq
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from taskpref.schemas import keys
from taskpref.schemas.messages import QuestionAsked
from taskpref.schemas.shipped import default_task_path, default_user_paths
from taskpref.tools.bench.client import (
    BenchError,
    Harness,
    LearnerClient,
    Reply,
    asks_after,
    ends_phase,
    ends_turn,
    replies_to,
)
from taskpref.tools.report.output import write_atomically, write_json
from taskpref.tools.report.progress import TerminalBar
from taskpref.tools.report.stats import load_average, machine, ms, show, summary, table
from taskpref.tools.run.options import learner_instances
from taskpref.tools.run.supervisor import free_endpoint

__all__ = ["add_arguments", "run", "SessionsConfig", "run_bench"]

JSON_NAME = "sessions.json"
PLOT_NAME = "sessions.png"
LOG_NAME = "children.log"
AIM_P99_MS = 50.0  # 100 sessions at people's pace on the project's 2-core machine
MODES = ("people", "full")


@dataclass(frozen=True)
class SessionsConfig:
    sessions: tuple[int, ...] = (1, 10, 50, 100)  # at people's pace
    full_speed_sessions: int = 100
    learners: tuple[int, ...] = (1, 2)
    pace_s: float = 2.0
    duration_s: float = 20.0
    warmup_s: float = 3.0
    demos: int = 3
    strategy: str = "T"
    seed: int = 0
    user: str = "classic"
    finished_archive_s: float = 2.0
    robot: str = "bench-sessions"
    endpoint: str | None = None
    startup_timeout_s: float = 30.0
    stall_s: float = 30.0  # no turn ended for this long: the learners are stuck
    own_folders: bool = False  # each learner its own snapshot directory (no shared root)

    def __post_init__(self):
        keys.check_name("robot", self.robot)
        if not self.sessions and self.full_speed_sessions < 1:
            raise ValueError("nothing to run: give --sessions or --full-speed-sessions")
        for name in ("pace_s", "duration_s", "startup_timeout_s", "stall_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0 <= self.warmup_s < self.duration_s:
            raise ValueError(f"warmup_s must be in [0, duration_s), got {self.warmup_s}")
        if any(n < 1 for n in self.sessions) or self.full_speed_sessions < 0:
            raise ValueError("session counts must be at least 1 (full speed: 0 skips it)")
        if not self.learners or any(n < 1 for n in self.learners):
            raise ValueError(f"learners must be counts >= 1, got {self.learners}")
        if self.demos < 1:
            raise ValueError(f"demos must be at least 1, got {self.demos}")


def _counts(text: str, option: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ValueError(f"{option} {text!r}: give comma-separated integers") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = SessionsConfig()
    parser.add_argument("--sessions", default=",".join(map(str, d.sessions)),
                        help="concurrent sessions at people's pace, one run each (default"
                        f" {','.join(map(str, d.sessions))}; empty: none)")
    parser.add_argument("--full-speed-sessions", type=int, default=d.full_speed_sessions,
                        help=f"concurrent sessions at full speed (default"
                        f" {d.full_speed_sessions}; 0: no such run)")
    parser.add_argument("--learners", default=",".join(map(str, d.learners)),
                        help="learner processes, one set of runs each (default 1,2)")
    parser.add_argument("--pace", type=float, default=d.pace_s, metavar="SECONDS",
                        help=f"people's pace: an action every this long (default {d.pace_s:g})")
    parser.add_argument("--duration", type=float, default=d.duration_s, metavar="SECONDS",
                        help=f"length of each run (default {d.duration_s:g})")
    parser.add_argument("--warmup", type=float, default=d.warmup_s, metavar="SECONDS",
                        help=f"not counted at the start of each run (default {d.warmup_s:g})")
    parser.add_argument("--demos", type=int, default=d.demos,
                        help=f"demonstrations per session (default {d.demos})")
    parser.add_argument("--user", default=d.user,
                        help=f"virtual user of deploy/users (default {d.user})")
    parser.add_argument("--seed", type=int, default=d.seed, help="learner and users' seed")
    parser.add_argument("--endpoint", default=None,
                        help="the router's endpoint (default: a free loopback port)")
    parser.add_argument("--out", type=Path, default=Path("out/bench"),
                        help="where sessions.json, sessions.png and children.log go")
    parser.add_argument("--own-folders", action="store_true",
                        help="each learner its own snapshot directory, as on hosts sharing no"
                        " storage (the learners tell each other every change)")
    parser.add_argument("--quiet", action="store_true", help="no progress, no table")


def config_from_args(args: argparse.Namespace) -> SessionsConfig:
    users = sorted(p.stem for p in default_user_paths())
    if args.user not in users:
        raise ValueError(f"--user {args.user}: not one of {', '.join(users)}")
    return SessionsConfig(
        sessions=_counts(args.sessions, "--sessions"),
        full_speed_sessions=args.full_speed_sessions,
        learners=_counts(args.learners, "--learners"),
        pace_s=args.pace, duration_s=args.duration, warmup_s=args.warmup, demos=args.demos,
        user=args.user, seed=args.seed, endpoint=args.endpoint, own_folders=args.own_folders,
    )


# -- the virtual users ----------------------------------------------------------------------


@dataclass
class _User:
    """One virtual user: its demonstrations, the session it is in, where it stands."""

    index: int
    demos: list[list[str]]
    session: str = ""
    sessions: int = 0  # sessions started
    demo: int = 0
    step: int = 0
    sent_ns: int = 0  # the last action's publish time (perf_counter_ns)
    answered: bool = False  # the last action's question or no-question arrived
    reviewing: bool = False  # in the learner's question phase after demonstration demo - 1
    next_s: float = 0.0  # when its next action is due (perf_counter)


@dataclass
class _Tally:
    latencies_ms: list[float] = field(default_factory=list)
    asked: int = 0
    turns: int = 0  # ended in the measured window
    finished: int = 0  # sessions finished in the measured window
    started: int = 0  # sessions started in the whole run
    sessions_seen: list[str] = field(default_factory=list)


class _Driver:
    """Plays the users over the learner's client; every message handled on the calling
    thread."""

    def __init__(self, client: LearnerClient, config: SessionsConfig, prefix: str,
                 users: list[_User], full_speed: bool):
        self.client = client
        self.config = config
        self.prefix = prefix
        self.users = users
        self.full_speed = full_speed
        self.by_session: dict[str, _User] = {}
        self.tally = _Tally()
        self._due: list[tuple[float, int]] = []  # (when, user index)

    def run(self, progress) -> None:
        c = self.config
        start = time.perf_counter()
        self.measure_from = start + c.warmup_s
        end = start + c.duration_s
        spread = 0.0 if self.full_speed else c.pace_s
        for u in self.users:
            self._new_session(u)
            self._schedule(u, start + spread * u.index / len(self.users))
        last_turn = time.perf_counter()
        while (now := time.perf_counter()) < end:
            while self._due and self._due[0][0] <= now:
                _, i = heapq.heappop(self._due)
                self._act(self.users[i])
            wait = min(end, self._due[0][0] if self._due else end) - time.perf_counter()
            reply = self.client.receive(min(wait, 0.05))
            if reply is None:
                if time.perf_counter() - last_turn > c.stall_s:
                    raise BenchError(f"no turn ended for {c.stall_s:g} s")
                continue
            if self._handle(reply):
                last_turn = time.perf_counter()
                progress(self.tally)
        for u in self.users:  # the sessions going on are ended, so the learners archive them
            self._end_session(u)

    def _schedule(self, u: _User, when: float) -> None:
        u.next_s = when
        heapq.heappush(self._due, (when, u.index))

    def _new_session(self, u: _User) -> None:
        u.session = f"{self.prefix}-u{u.index}-{u.sessions}"
        u.sessions += 1
        u.demo = u.step = 0
        self.by_session[u.session] = u
        self.tally.started += 1
        self.tally.sessions_seen.append(u.session)
        self.client.demo_started(u.session, 0)

    def _end_session(self, u: _User) -> None:
        self.client.session_ended(u.session, u.demo)
        self.by_session.pop(u.session, None)

    def _act(self, u: _User) -> None:
        u.answered = False
        sent = self.client.action(u.session, demo=u.demo, step=u.step,
                                  action=u.demos[u.demo][u.step])
        u.sent_ns = sent.published_ns

    def _handle(self, reply: Reply) -> bool:
        """Take one message of the learner; True if it ended a turn."""
        m = reply.message
        u = self.by_session.get(reply.session)
        if u is None:
            return False
        measured = u.sent_ns / 1e9 >= self.measure_from
        if u.reviewing:  # answered, not timed: no action asks them
            if asks_after(m, u.demo - 1):
                self.client.answer(u.session, m.question_id, m.options[0].answer, "virtual")
            elif ends_phase(m, u.demo - 1):
                u.reviewing = False
                self._next_demo(u)
                self._schedule(u, time.perf_counter())
            return False
        if replies_to(m, u.demo, u.step) and not u.answered:
            u.answered = True
            if measured:
                self.tally.latencies_ms.append((reply.received_ns - u.sent_ns) / 1e6)
            if isinstance(m, QuestionAsked):
                self.tally.asked += measured
                self.client.answer(u.session, m.question_id, m.options[0].answer, "virtual")
            return False
        if not ends_turn(m, u.demo, u.step):
            return False
        self.tally.turns += measured
        pace_due = u.sent_ns / 1e9 + (0.0 if self.full_speed else self.config.pace_s)
        u.step += 1
        if u.step == len(u.demos[u.demo]):
            self.client.demo_ended(u.session, u.demo, u.step)
            u.demo, u.step = u.demo + 1, 0
            u.reviewing = True  # the next demonstration after the learner's questions
            self.tally.finished += measured and u.demo == len(u.demos)
            return True
        self._schedule(u, max(time.perf_counter(), pace_due))
        return True

    def _next_demo(self, u: _User) -> None:
        """After the question phase: the next demonstration, or a new session."""
        if u.demo == len(u.demos):
            self._end_session(u)
            self._new_session(u)
        else:
            self.client.demo_started(u.session, u.demo)


# -- runs ---------------------------------------------------------------------------------


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


class _Learners:
    """L learner processes of one robot on one router, sharing a snapshot directory (or each
    with its own: config.own_folders), and the client of their sessions."""

    def __init__(self, harness: Harness, bus, config: SessionsConfig, endpoint: str, n: int,
                 snapshots: Path):
        from taskpref.services.learner.ring import member_key

        self.harness, self.config = harness, config
        self.instances = learner_instances(n)
        common = ["learner", "--connect", endpoint, "--robot", config.robot,
                  "--connect-timeout", f"{config.startup_timeout_s:g}",
                  "--task", str(default_task_path()), "--strategy", config.strategy,
                  "--seed", str(config.seed),
                  "--finished-archive", f"{config.finished_archive_s:g}"]
        self.children = [
            harness.start(f"learner-{name}", [
                *common, "--snapshot-dir",
                str(snapshots / name if config.own_folders else snapshots), "--instance", name])
            for name in self.instances]
        harness.wait_alive(bus, [member_key(config.robot, name) for name in self.instances],
                           self.children, config.startup_timeout_s)
        self.client = LearnerClient(bus, config.robot)

    def check(self) -> None:
        self.harness.check(self.children)

    def rss_mb(self) -> list[float | None]:
        return [_rss_mb(c.process.pid) for c in self.children]

    def stop(self) -> None:
        for c in reversed(self.children):
            self.harness.stop(c)


def _users(config: SessionsConfig, n: int) -> list[_User]:
    from taskpref.schemas.files import load_task, load_user
    from taskpref.services.capture.service import demonstrations

    task = load_task(default_task_path())
    paths = {p.stem: p for p in default_user_paths()}
    if config.user not in paths:
        raise ValueError(f"--user {config.user}: not one of {', '.join(sorted(paths))}")
    user = load_user(paths[config.user], task)
    return [_User(i, [[task.ids[a] for a in d] for d in
                      demonstrations(task, user, config.seed + i, config.demos)])
            for i in range(n)]


def _one_run(learners: _Learners, config: SessionsConfig, mode: str, n: int,
             prefix: str, progress) -> dict[str, Any]:
    from taskpref.services.learner.ring import owner

    load_before, rss_before = load_average(), learners.rss_mb()
    users = _users(config, n)
    turns_per_session = summary(sum(len(d) for d in u.demos) for u in users)["mean"]
    driver = _Driver(learners.client, config, prefix, users, full_speed=mode == "full")
    started = datetime.now(UTC)
    driver.run(progress)
    learners.check()
    load_after = load_average()
    measured_s = config.duration_s - config.warmup_s
    # every session archived (its publishers closed), or as many as within 30 s
    deadline = time.monotonic() + config.finished_archive_s + 30.0
    time.sleep(config.finished_archive_s + 1.0)
    while (live := learners.client.live_sessions()) and time.monotonic() < deadline:
        time.sleep(1.0)
    rss_after = learners.rss_mb()
    learners.client.forget()  # this process's publishers of the run: caches and heartbeats
    t = driver.tally
    owners = [owner(s, learners.instances) for s in t.sessions_seen]
    grown = [b - a for a, b in zip(rss_before, rss_after, strict=True)
             if a is not None and b is not None]
    return {
        "mode": mode, "learners": len(learners.instances), "sessions": n,
        "started": started.isoformat(timespec="seconds"),
        "duration_s": config.duration_s, "warmup_s": config.warmup_s,
        "action_to_question_ms": summary(t.latencies_ms),
        "questions_asked": t.asked, "turns": t.turns,
        "turns_per_s": t.turns / measured_s, "sessions_finished": t.finished,
        "sessions_per_s": t.finished / measured_s,
        # what the turn rate makes in whole sessions (runs too short for many to finish)
        "turns_per_session": turns_per_session,
        "sessions_per_s_from_turns": t.turns / measured_s / turns_per_session,
        "sessions_started": t.started,
        "sessions_per_learner": {i: owners.count(i) for i in learners.instances},
        "rss_mb_before": rss_before, "rss_mb_after": rss_after,
        "rss_kb_per_session": (1024 * sum(grown) / t.started) if grown and t.started else None,
        "live_sessions_after": live,
        "load_before": load_before, "load_after": load_after,
    }


def run_bench(config: SessionsConfig, out: Path, quiet: bool = False) -> list[dict[str, Any]]:
    """Every run of the config; the children are stopped on the way out."""
    from taskpref.services.runtime import ZenohOptions, open_bus

    endpoint = config.endpoint or free_endpoint()
    plan = [(learners, mode, n) for learners in config.learners
            for mode, n in ([("people", n) for n in config.sessions]
                            + ([("full", config.full_speed_sessions)]
                               if config.full_speed_sessions else []))]
    runs = []
    with (tempfile.TemporaryDirectory(prefix="bench-sessions-") as tmp,
          Harness(out / LOG_NAME) as harness, _Progress(plan, config, quiet) as progress):
        harness.start("router", ["router", "--listen", endpoint, "--robot", config.robot])
        options = ZenohOptions(mode="client", connect=(endpoint,), robot=config.robot,
                               connect_timeout_s=config.startup_timeout_s)
        with open_bus(options) as bus:
            for n_learners in config.learners:
                # A robot of its own: new learners must not be handed the sessions of the
                # last ones (a subscriber recovers what publishers' caches still hold).
                phase = replace(config, robot=f"{config.robot}-{n_learners}")
                learners = _Learners(harness, bus, phase, endpoint, n_learners,
                                     Path(tmp) / f"learners-{n_learners}")
                for k, (count, mode, n) in enumerate(plan):
                    if count != n_learners:
                        continue
                    progress.begin(count, mode, n)
                    runs.append(_one_run(learners, phase, mode, n, f"r{k}", progress.update))
                    progress.done(runs[-1])
                learners.stop()
    return runs


class _Progress:
    """The runs' progress: a bar (tools/report/progress.py) with the current run's turns and
    latency on a terminal, a line per finished run otherwise."""

    def __init__(self, plan, config: SessionsConfig, quiet: bool):
        from rich.progress import TextColumn

        self.config = config
        self.quiet = quiet
        self.total = len(plan)
        self.k = 0
        self._last = 0.0
        self._terminal = TerminalBar("bench-sessions", self.total, quiet, remaining=False,
                                     transient=False, fields={"now": ""},
                                     extra_columns=(TextColumn("{task.fields[now]}"),))
        self.bar, self.task = self._terminal.bar, self._terminal.task

    def __enter__(self) -> _Progress:
        self._terminal.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._terminal.__exit__(*exc)

    def begin(self, learners: int, mode: str, n: int) -> None:
        self.k += 1
        self._what = f"{learners} learner(s), {n} sessions at {_mode_name(mode)}"
        if self.bar is not None:
            self.bar.update(self.task, description=f"run {self.k}/{self.total}: {self._what}",
                            now="")

    def update(self, tally: _Tally) -> None:
        now = time.monotonic()
        if self.bar is None or now - self._last < 0.5:
            return
        self._last = now
        x = tally.latencies_ms[-200:]
        median = f", recent median {summary(x)['median']:.0f} ms" if x else ""
        self.bar.update(self.task, now=f"{tally.turns} turns{median}")

    def done(self, run: dict[str, Any]) -> None:
        s = run["action_to_question_ms"]
        line = (f"{self._what}: {run['turns']} turns, {run['turns_per_s']:.1f}/s, p50"
                f" {ms(s['median'])} ms, p99 {ms(s['p99'])} ms, load {run['load_after']}")
        if self.bar is not None:
            self.bar.advance(self.task)
            self.bar.console.print(line)
        elif not self.quiet:
            print(line, file=sys.stderr, flush=True)


def _mode_name(mode: str) -> str:
    return "people's pace" if mode == "people" else "full speed"


# -- results --------------------------------------------------------------------------------


def summarize(runs: list[dict[str, Any]]) -> dict[str, Any]:
    people: dict[str, dict[str, Any]] = {}
    full: dict[str, dict[str, Any]] = {}
    for r in runs:
        s = r["action_to_question_ms"]
        entry = {"p50_ms": s["median"], "p99_ms": s["p99"], "turns_per_s": r["turns_per_s"],
                 "sessions_per_s": r["sessions_per_s"],
                 "sessions_per_s_from_turns": r["sessions_per_s_from_turns"],
                 "load_after": r["load_after"]}
        if r["mode"] == "people":
            people.setdefault(str(r["sessions"]), {})[str(r["learners"])] = entry
        else:
            full[str(r["learners"])] = entry
    ratio = None
    if "1" in full and "2" in full and full["1"]["turns_per_s"] > 0:
        ratio = full["2"]["turns_per_s"] / full["1"]["turns_per_s"]
    return {"people_pace": people, "full_speed": full, "full_speed_ratio_2_to_1": ratio,
            "aim_p99_ms": AIM_P99_MS}


def record_of(runs: list[dict[str, Any]], config: SessionsConfig, started: datetime
              ) -> dict[str, Any]:
    from taskpref.services.kit.versions import software_versions

    return {
        "meta": {"date": started.isoformat(timespec="seconds"), **machine(),
                 "versions": software_versions(),
                 "config": {k: (list(v) if isinstance(v, tuple) else v)
                            for k, v in asdict(config).items()}},
        "runs": runs,
        "summary": summarize(runs),
    }


def render_table(record: dict[str, Any]):
    t = table("bench-sessions: action -> question (ms), throughput, memory",
              ("learners", "sessions", "pace", "p50", "p99", "turns/s", "sessions/s",
               "RSS after (MB)", "kB/session", "live after", "load after"))
    for r in record["runs"]:
        s = r["action_to_question_ms"]
        rss = ", ".join("-" if x is None else f"{x:.0f}" for x in r["rss_mb_after"])
        per = r["rss_kb_per_session"]
        t.add_row(str(r["learners"]), str(r["sessions"]), _mode_name(r["mode"]),
                  ms(s["median"]), ms(s["p99"]), f"{r['turns_per_s']:.1f}",
                  f"{r['sessions_per_s_from_turns']:.2f}", rss,
                  "-" if per is None else f"{per:.0f}",
                  str(r["live_sessions_after"]), str(r["load_after"]))
    return t


def write_plot(path: Path, record: dict[str, Any]) -> None:
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = record["runs"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    for learners in sorted({r["learners"] for r in runs}):
        mine = sorted((r for r in runs if r["mode"] == "people" and r["learners"] == learners),
                      key=lambda r: r["sessions"])
        if not mine:
            continue
        n = [r["sessions"] for r in mine]
        for stat, style in (("median", "-o"), ("p99", "--s")):
            ax1.plot(n, [r["action_to_question_ms"][stat] or np.nan for r in mine], style,
                     label=f"{learners} learner(s), {'p50' if stat == 'median' else 'p99'}")
    ax1.axhline(AIM_P99_MS, color="red", lw=0.8, label=f"aim: p99 <= {AIM_P99_MS:g} ms")
    ax1.set_xscale("log")
    ax1.set_yscale("log")
    ax1.set_xlabel("concurrent sessions (an action every 2 s each)")
    ax1.set_ylabel("action -> question (ms)")
    loads = [r["load_after"][0] for r in runs if r["mode"] == "people" and r["load_after"]]
    ax1.set_title("people's pace" + (f" (load average {min(loads):.1f}-{max(loads):.1f})"
                                     if loads else ""))
    ax1.legend(fontsize=8)
    full = [r for r in runs if r["mode"] == "full"]
    if full:
        x = np.arange(len(full))
        ax2.bar(x, [r["turns_per_s"] for r in full], color="tab:blue")
        for i, r in enumerate(full):
            s = r["action_to_question_ms"]
            ax2.text(i, r["turns_per_s"], f"{r['sessions_per_s_from_turns']:.2f} sessions/s\np50"
                     f" {ms(s['median'])} ms\np99 {ms(s['p99'])} ms\nload {r['load_after']}",
                     ha="center", va="bottom", fontsize=8)
        ax2.set_xticks(x, [f"{r['learners']} learner(s)" for r in full])
        ax2.set_ylabel("turns per second")
        ax2.set_title(f"full speed, {full[0]['sessions']} concurrent sessions")
        ax2.margins(y=0.35)
    fig.suptitle(f"bench-sessions on {record['meta']['cpu_count']} CPUs"
                 f" ({record['meta']['date']})", fontsize=10)
    fig.tight_layout()

    def save(f) -> None:
        fig.savefig(f, format="png", dpi=110)

    write_atomically(path, save)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    started = datetime.now(UTC)
    try:
        runs = run_bench(config, out, quiet=args.quiet)
    except BenchError as exc:
        print(f"taskpref bench-sessions: {exc} (the children's output: {out / LOG_NAME})",
              file=sys.stderr)
        return 1
    record = record_of(runs, config, started)
    if not args.quiet:
        show(render_table(record))
    json_path, plot_path = out / JSON_NAME, out / PLOT_NAME
    write_json(json_path, record)
    write_plot(plot_path, record)
    print(f"wrote {json_path}")
    print(f"wrote {plot_path}")
    return 0

