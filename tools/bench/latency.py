"""Time a learner's turn across processes: an action published to its question received.

Set-up: a router and a learner (`taskpref learner --strategy A --engine exact --no-snapshots
--question-timeout 0`) run as child processes, on a free loopback port unless --endpoint says
otherwise; their output goes to <out>/children.log. This process holds one client session
that plays both other services (`LearnerClient`, tools/bench/client.py):
- capture: one session per shipped virtual user (`bench-<user>`), each playing that user's
  demonstrations (the stream `capture.service.demonstrations` draws for --seed): DemoStarted,
  the actions one at a time, DemoEnded; the next action only once the learner has ended the
  previous turn (its TurnEnded), as capture does;
- dialogue: it subscribes to taskpref/<robot>/*/question (and .../model, .../error) and
  answers every QuestionAsked at once, with the virtual expert teacher's answer (the
  DeterministicTeacher on the user's ground truth, as the dialogue's virtual teacher) or,
  with --answers first, the question's first option.
Nothing starts before the router's and the learner's liveliness tokens are seen. The first
--warmup actions of every session are played and not counted (they declare the publishers
of each session's keys on both sides, and take the one-off slow turns of a young session:
with 3 warm-up actions a single ~30 ms turn came right after them on every run at seed 0),
then --actions turns are measured, round-robin over the sessions a demonstration at a time.

One more wait keeps the turns in order, outside the timed spans: the learner's demo and action
subscribers deliver on threads of their own (zenoh-python runs each subscriber's callback on
its own thread), so an action sent right behind its DemoStarted can be handled before it,
which expires the question just asked and counts the action as a transition from the last
demonstration's end. After each DemoStarted this tool asks the learner's rpc/status until
the learner has handled it.

Measured per turn, all on one machine:
- action -> question: time.perf_counter_ns() right before bus.publish of the ActionObserved,
  to time.perf_counter_ns() on entry of the subscriber callback that receives the learner's
  QuestionAsked or NoQuestion for that step (both taken in this process);
- learner side: the QuestionAsked / NoQuestion stamp_ns minus the ActionObserved stamp_ns (both
  time.time_ns, taken by each publisher's MessageWriter just before it encodes): the action's
  trip to the learner plus the learner's work; the rest of the first figure is the question's
  trip back;
- answer -> model update: perf_counter_ns right before publishing the AnswerGiven, to the
  receipt of the ModelUpdated(cause="answer") for that question.
Reported: median, p90, p99 (linear interpolation), max and n, in milliseconds
(tools/report/stats.py).

Written to --out: latency.json (flat keys `action_to_question_ms.median` / `.p90` / `.p99` /
`.max` / `.min` / `.mean` / `.n` / `.runs`, the same for `learner_side_ms` and
`answer_to_model_ms`, `action_to_question_ms.question_asked.*` and `.no_question.*` for the
two kinds of reply, every turn under "turns", and "meta": date, versions, CPUs, load average
before and after, the set-up), and latency.png (the CDFs and the turn-by-turn series), both
atomically. The project's aim on its 2-core machine, a median under 15 ms and a p99 under
40 ms, is shown beside the figures; it is not checked (the machine is shared and noisy).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from taskpref.schemas import keys
from taskpref.schemas.messages import (
    ErrorReported,
    Message,
    ModelUpdated,
    QuestionAsked,
    QuestionExpired,
    TurnEnded,
)
from taskpref.schemas.shipped import default_task_path, default_user_paths
from taskpref.tools.bench.client import (
    BenchError,
    Harness,
    LearnerClient,
    asks_after,
    ends_phase,
    ends_turn,
    replies_to,
)
from taskpref.tools.report.output import write_atomically, write_json
from taskpref.tools.report.progress import TerminalBar
from taskpref.tools.report.stats import load_average, machine, ms, show, summary, table
from taskpref.tools.run.supervisor import free_endpoint

if TYPE_CHECKING:
    from taskpref.services.core import Task
    from taskpref.services.sim import VirtualUser

__all__ = ["add_arguments", "run", "LatencyConfig", "TurnRecord", "config_from_args"]

JSON_NAME = "latency.json"
PLOT_NAME = "latency.png"
LOG_NAME = "children.log"
SERVICE = "bench-latency"
TARGET_MEDIAN_MS, TARGET_P99_MS = 15.0, 40.0  # the project's aim at K = 9, exact engine
ANSWERS = ("teacher", "first")
MEASURES = {
    "action_to_question_ms": "action -> question",
    "learner_side_ms": "learner side (stamps)",
    "answer_to_model_ms": "answer -> model update",
}
_POLL_S = 0.25  # how often a wait looks at the children


# -- configuration ------------------------------------------------------------------------


@dataclass(frozen=True)
class LatencyConfig:
    actions: int = 300
    warmup: int = 10
    strategy: str = "A"
    engine: str = "exact"
    answers: str = "teacher"
    endpoint: str | None = None  # None: tcp/127.0.0.1:<a free port>
    robot: str = "bench"
    seed: int = 0
    snapshots: bool = False
    startup_timeout_s: float = 30.0
    turn_timeout_s: float = 10.0


def config_from_args(args: argparse.Namespace) -> LatencyConfig:
    """Validate the command line; ValueError names the offending option."""
    from taskpref.services.runtime import check_endpoint

    if args.actions < 1:
        raise ValueError(f"--actions must be at least 1, got {args.actions}")
    if args.warmup < 0:
        raise ValueError(f"--warmup must be 0 or more, got {args.warmup}")
    if args.seed < 0:
        raise ValueError(f"--seed must be 0 or more, got {args.seed}")
    for option, value in (("--startup-timeout", args.startup_timeout),
                          ("--turn-timeout", args.turn_timeout)):
        if not 0 < value < float("inf"):
            raise ValueError(f"{option} must be a positive number of seconds, got {value!r}")
    try:
        keys.check_name("robot", args.robot)
    except ValueError as exc:
        raise ValueError(f"--robot: {exc}") from None
    if args.endpoint is not None:
        check_endpoint("--endpoint", args.endpoint)
    return LatencyConfig(
        actions=args.actions, warmup=args.warmup, strategy=args.strategy, engine=args.engine,
        answers=args.answers, endpoint=args.endpoint, robot=args.robot, seed=args.seed,
        snapshots=args.snapshots, startup_timeout_s=args.startup_timeout,
        turn_timeout_s=args.turn_timeout,
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--actions", type=int, default=300, metavar="N",
                        help="measured turns, after the warm-up (default 300; a p99 needs a"
                             " few hundred)")
    parser.add_argument("--warmup", type=int, default=10, metavar="N",
                        help="unmeasured actions at the start of every session (default 10)")
    parser.add_argument("--strategy", choices=("P", "A", "R", "T"), default="A",
                        help="the learner's strategy (default A: a question after every action)")
    parser.add_argument("--engine", choices=("exact", "montecarlo"), default="exact",
                        help="the learner's posterior engine (default exact)")
    parser.add_argument("--answers", choices=ANSWERS, default="teacher",
                        help="teacher: the virtual expert's answer (default); first: the first"
                             " option")
    parser.add_argument("--endpoint", default=None, metavar="ENDPOINT",
                        help="where the router listens and everyone connects (default"
                             " tcp/127.0.0.1:<a free port>)")
    parser.add_argument("--robot", default="bench", help="robot name, a key chunk (default bench)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the demonstrations, the teacher and the learner (default 0)")
    parser.add_argument("--snapshots", action="store_true",
                        help="let the learner write its snapshots (to a temporary directory);"
                             " default --no-snapshots")
    parser.add_argument("--startup-timeout", type=float, default=30.0, metavar="SECONDS",
                        help="for the router's and the learner's liveliness tokens (default 30)")
    parser.add_argument("--turn-timeout", type=float, default=10.0, metavar="SECONDS",
                        help="longest wait for a question or a model update (default 10)")
    parser.add_argument("--out", type=Path, default=Path("out/bench-latency"), metavar="DIR",
                        help="where latency.json, latency.png and children.log go"
                             " (default out/bench-latency)")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress and no table; only the paths written")


# -- the pieces of a run ------------------------------------------------------------------


@dataclass(frozen=True)
class TurnRecord:
    """One turn: the action, the learner's reply, and the latencies (ms)."""

    session: str
    demo: int
    step: int
    action: str
    reply: str  # "question_asked" or "no_question:<reason>"
    kind: str | None  # the question's kind (PFQ, ...), None without a question
    answer: str | None
    action_to_question_ms: float
    learner_side_ms: float
    answer_to_model_ms: float | None  # None: no question, "I don't know", or not folded in


@dataclass
class _Player:
    """One session: a virtual user's demonstrations and, for its questions, its teacher."""

    name: str
    user: VirtualUser
    channels: keys.SessionKeys
    demos: Iterator[list[int]]
    answer: Callable[[QuestionAsked], str]
    demo: int = -1
    queue: list[int] | None = None  # what is left of the open demonstration
    step: int = 0


def _demo_stream(task: Task, user: VirtualUser, seed: int) -> Iterator[list[int]]:
    """The user's demonstrations without end: its first n are demonstrations(task, user,
    seed, n), the stream capture plays (the same Generator, drawn the same way)."""
    import numpy as np
    from taskpref.services.sim.experiment import seed_streams

    rng = np.random.default_rng(seed_streams(seed).demos)
    while True:
        yield user.demonstrate(task, rng)


def _answerer(task: Task, user: VirtualUser, config: LatencyConfig):
    if config.answers == "first":
        return lambda m: m.options[0].answer
    from taskpref.schemas.questions import read_question
    from taskpref.services.dialogue.answerers import VirtualTeacher

    teacher = VirtualTeacher(task, user, config.seed)
    return lambda m: teacher.answer(read_question(task, m))


class _Client:
    """The bench's sessions, played turn by turn over the learner's client; times them."""

    def __init__(self, client: LearnerClient, harness: Harness, task: Task,
                 config: LatencyConfig):
        self.client = client
        self.harness = harness
        self.task = task
        self.config = config

    def wait_ready(self) -> None:
        """Wait for the router's and the learner's liveliness tokens."""
        tokens = [keys.alive_key(self.config.robot, s) for s in ("router", "learner")]
        self.harness.wait_alive(self.client.bus, tokens, self.harness.sup.children,
                                self.config.startup_timeout_s)

    def _wait(self, player: _Player, wanted: Callable[[Message], bool], what: str,
              answer_pending: bool = False) -> tuple[int, Message]:
        """(receive time, message) of the first message of the player's session that is
        `wanted`; an ErrorReported about the answer (if one is pending) is returned too."""
        timeout = self.config.turn_timeout_s
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise BenchError(f"session {player.name}: no {what} within {timeout:g} s"
                                 + self.harness.tail())
            reply = self.client.receive(min(remaining, _POLL_S))
            if reply is None:
                self.harness.check()
                continue
            if reply.session != player.name:
                continue
            message = reply.message
            if isinstance(message, ErrorReported) and message.service != SERVICE:
                if answer_pending and message.key == player.channels.answer:
                    return reply.received_ns, message
                raise BenchError(f"{message.service} rejected {message.key}: {message.reason}")
            if isinstance(message, QuestionExpired):
                raise BenchError(f"session {player.name}: question {message.question_id}"
                                 f" expired ({message.reason})")
            if wanted(message):
                return reply.received_ns, message

    def _sync(self, player: _Player, done: Callable[[dict], bool], what: str) -> None:
        """Ask the learner's rpc/status until its entry for the session satisfies `done`."""
        timeout = self.config.turn_timeout_s
        deadline = time.monotonic() + timeout
        while True:
            entry = self.client.session_status(player.name, timeout_s=timeout)
            if entry is not None and done(entry):
                return
            if time.monotonic() > deadline:
                raise BenchError(f"session {player.name}: the learner has not handled {what}"
                                 f" after {timeout:g} s" + self.harness.tail())
            self.harness.check()
            time.sleep(0.001)

    def turn(self, player: _Player) -> TurnRecord:
        """Play the player's next action and wait until the learner has ended its turn."""
        client = self.client
        if not player.queue:
            player.queue = list(next(player.demos))
            player.demo += 1
            player.step = 0
            client.demo_started(player.name, player.demo)
            # Not the action at once: the learner's demo and action subscribers deliver on
            # threads of their own, so an action sent right behind its DemoStarted may be
            # handled first. Wait until the learner says it is in this demonstration.
            demo = player.demo
            self._sync(player, lambda entry: entry["demo"] == demo, f"DemoStarted {demo}")
        demo, step, action = player.demo, player.step, self.task.ids[player.queue.pop(0)]
        sent = client.action(player.name, demo=demo, step=step, action=action)
        received_ns, reply = self._wait(player, lambda m: replies_to(m, demo, step),
                                        f"question for demonstration {demo} step {step}")
        answer, answered = None, None
        if isinstance(reply, QuestionAsked):
            answer = player.answer(reply)
            answered = client.answer(player.name, reply.question_id, answer, SERVICE)
        to_model = self._end_of_turn(player, demo, step, reply, answered)
        player.step += 1
        if not player.queue:
            client.demo_ended(player.name, demo, player.step)
            self._question_phase(player, demo)
        return TurnRecord(
            session=player.name, demo=demo, step=step, action=action,
            reply="question_asked" if isinstance(reply, QuestionAsked)
            else f"no_question:{reply.reason}",
            kind=reply.kind if isinstance(reply, QuestionAsked) else None,
            answer=answer,
            action_to_question_ms=(received_ns - sent.published_ns) / 1e6,
            learner_side_ms=(reply.stamp_ns - sent.message.stamp_ns) / 1e6,
            answer_to_model_ms=to_model,
        )

    def _question_phase(self, player: _Player, demo: int) -> None:
        """The learner's questions after the demonstration (not timed: no action asks
        them), each answered, until the phase ends."""
        while True:
            _, m = self._wait(player, lambda m: asks_after(m, demo) or ends_phase(m, demo),
                              f"the question phase after demonstration {demo}")
            if ends_phase(m, demo):
                return
            self.client.answer(player.name, m.question_id, player.answer(m), SERVICE)

    def _end_of_turn(self, player: _Player, demo: int, step: int, reply: Message,
                     answered) -> float | None:
        """Wait for the turn's TurnEnded and, when it says the answer was folded in, for the
        ModelUpdated of the answer (the two come on different keys, in either order); the
        answer -> model update time in ms, or None."""
        qid = reply.question_id if isinstance(reply, QuestionAsked) else None

        def wanted(m: Message) -> bool:
            return ends_turn(m, demo, step) or (isinstance(m, ModelUpdated)
                                                and m.cause == "answer" and m.question_id == qid)

        end, model_ns = None, None
        while end is None or (end.outcome == "answered" and model_ns is None):
            what = (f"end of the turn at demonstration {demo} step {step}" if end is None
                    else f"model update for the answer to {qid}")
            ns, m = self._wait(player, wanted, what, answer_pending=answered is not None)
            if isinstance(m, TurnEnded):
                end = m
            elif isinstance(m, ModelUpdated):
                model_ns = ns
        return None if model_ns is None else (model_ns - answered.published_ns) / 1e6


class _Progress(TerminalBar):
    """A rich progress bar on stderr when it is a terminal, plain lines otherwise, or nothing."""

    def __init__(self, total: int, quiet: bool):
        super().__init__("starting", total, quiet, remaining=False)
        self.total = total
        self.every = max(1, total // 10)

    def note(self, text: str) -> None:
        if self.bar is not None:
            self.bar.update(self.task, description=text)
        elif not self.quiet:
            print(f"bench-latency: {text}", file=sys.stderr, flush=True)

    def measured(self, turns: list[TurnRecord]) -> None:
        n = len(turns)
        if self.bar is not None:
            median = summary(t.action_to_question_ms for t in turns)["median"]
            self.bar.update(self.task, completed=n, description=f"median {median:.1f} ms")
        elif not self.quiet and (n % self.every == 0 or n == self.total):
            median = summary(t.action_to_question_ms for t in turns)["median"]
            print(f"bench-latency: {n}/{self.total} turns, action -> question median"
                  f" {median:.1f} ms so far", file=sys.stderr, flush=True)


def _learner_args(config: LatencyConfig, endpoint: str, snapshot_dir: str | None) -> list[str]:
    args = ["learner", "--connect", endpoint, "--connect-timeout", f"{config.startup_timeout_s:g}",
            "--robot", config.robot, "--task", str(default_task_path()),
            "--strategy", config.strategy, "--engine", config.engine,
            "--seed", str(config.seed), "--question-timeout", "0"]
    return args + (["--no-snapshots"] if snapshot_dir is None else ["--snapshot-dir",
                                                                    snapshot_dir])


@dataclass
class _Run:
    turns: list[TurnRecord]
    warmup_turns: int
    endpoint: str
    learner_args: list[str]
    startup_s: float
    measure_s: float
    missed_samples: int
    status_queries: int
    load_after: list[float] | None
    users: list[str]


def run_latency(config: LatencyConfig, task: Task, users: list[VirtualUser], out: Path,
                quiet: bool = False) -> _Run:
    """Start the children, warm up, measure config.actions turns; the children are stopped
    on the way out, whatever happens."""
    from taskpref.services.runtime import ZenohOptions, open_bus

    endpoint = config.endpoint or free_endpoint()
    log = out / LOG_NAME
    with (tempfile.TemporaryDirectory(prefix="bench-latency-") as tmp, Harness(log) as harness,
          _Progress(config.actions, quiet) as progress):
        snapshot_dir = str(Path(tmp) / "snapshots") if config.snapshots else None
        learner_args = _learner_args(config, endpoint, snapshot_dir)
        if not quiet:
            print(f"bench-latency: starting a router on {endpoint} and a learner"
                  f" (their output: {log})", file=sys.stderr, flush=True)
        launched = time.monotonic()
        harness.start("router", ["router", "--listen", endpoint, "--robot", config.robot])
        harness.start("learner", learner_args)
        options = ZenohOptions(mode="client", connect=(endpoint,), robot=config.robot,
                               connect_timeout_s=config.startup_timeout_s)
        with open_bus(options) as bus:
            learner = LearnerClient(bus, config.robot, channels=("question", "model", "error"))
            client = _Client(learner, harness, task, config)
            client.wait_ready()
            startup_s = time.monotonic() - launched
            players = [
                _Player(f"bench-{u.name}", u, keys.SessionKeys(config.robot, f"bench-{u.name}"),
                        _demo_stream(task, u, config.seed), _answerer(task, u, config))
                for u in users
            ]
            progress.note(f"learner up after {startup_s:.1f} s; warm-up:"
                          f" {config.warmup} actions in each of {len(players)} sessions")
            warm = 0
            for player in players:
                for _ in range(config.warmup):
                    client.turn(player)
                    warm += 1
            progress.note(f"measuring {config.actions} turns")
            turns: list[TurnRecord] = []
            started = time.perf_counter()
            while len(turns) < config.actions:
                for player in players:  # the rest of its demonstration, or a new one
                    while len(turns) < config.actions:
                        turns.append(client.turn(player))
                        progress.measured(turns)
                        if not player.queue:
                            break
            measure_s = time.perf_counter() - started
            load_after = load_average()
            missed, syncs = bus.missed, learner.status_queries
    return _Run(turns, warm, endpoint, learner_args, startup_s, measure_s, missed, syncs,
                load_after, [u.name for u in users])


# -- reporting ----------------------------------------------------------------------------


def _series(turns: list[TurnRecord]) -> dict[str, list[float]]:
    """The values of every measure (and the two kinds of reply), in turn order."""
    out: dict[str, list[float]] = {name: [] for name in MEASURES}
    out["action_to_question_ms.question_asked"] = []
    out["action_to_question_ms.no_question"] = []
    for t in turns:
        out["action_to_question_ms"].append(t.action_to_question_ms)
        out["learner_side_ms"].append(t.learner_side_ms)
        if t.answer_to_model_ms is not None:
            out["answer_to_model_ms"].append(t.answer_to_model_ms)
        kind = "question_asked" if t.reply == "question_asked" else "no_question"
        out[f"action_to_question_ms.{kind}"].append(t.action_to_question_ms)
    return out


def latency_record(result: _Run, config: LatencyConfig, task: Task, started: datetime,
                   load_before) -> dict:
    """The latency.json object: flat measurement keys, the turns, and "meta"."""
    from importlib.metadata import version

    from taskpref.services.core.questions import DONT_KNOW

    record: dict[str, Any] = {}
    for name, values in _series(result.turns).items():
        for figure, value in summary(values).items():
            record[f"{name}.{figure}"] = value
        record[f"{name}.runs"] = values
    record["turns"] = [asdict(t) for t in result.turns]
    replies = Counter(t.reply for t in result.turns)
    record["meta"] = {
        "date": started.isoformat(timespec="seconds"),
        **machine(),
        "zenoh": version("eclipse-zenoh"),
        "numpy": version("numpy"),
        "load_average_before": load_before,
        "load_average_after": result.load_after,
        "task": task.name,
        "K": task.k,
        "strategy": config.strategy,
        "engine": config.engine,
        "answers": config.answers,
        "snapshots": config.snapshots,
        "actions": config.actions,
        "warmup_per_session": config.warmup,
        "warmup_turns": result.warmup_turns,
        "sessions": [f"bench-{u}" for u in result.users],
        "users": result.users,
        "seed": config.seed,
        "robot": config.robot,
        "endpoint": result.endpoint,
        "learner_args": result.learner_args,
        "replies": dict(sorted(replies.items())),
        "answers_not_folded_in": sum(t.reply == "question_asked" and t.answer != DONT_KNOW
                                     and t.answer_to_model_ms is None for t in result.turns),
        "missed_samples": result.missed_samples,
        "status_queries": result.status_queries,
        "startup_s": round(result.startup_s, 3),
        "measure_s": round(result.measure_s, 3),
        "timers": {
            "action_to_question_ms": "perf_counter_ns before bus.publish(ActionObserved) ->"
                                     " perf_counter_ns on entry of the question subscriber's"
                                     " callback (this process)",
            "learner_side_ms": "QuestionAsked/NoQuestion stamp_ns - ActionObserved stamp_ns"
                               " (time.time_ns of each publisher)",
            "answer_to_model_ms": "perf_counter_ns before bus.publish(AnswerGiven) ->"
                                  " receipt of ModelUpdated(cause=answer)",
        },
        "target": {"median_ms": TARGET_MEDIAN_MS, "p99_ms": TARGET_P99_MS,
                   "note": "the project's aim on its 2-core machine; not checked"},
    }
    return record


def render_table(record: dict, config: LatencyConfig):
    meta = record["meta"]
    head = summary(record["action_to_question_ms.runs"])
    verdicts = []
    for label, value, target in (("median", head["median"], TARGET_MEDIAN_MS),
                                 ("p99", head["p99"], TARGET_P99_MS)):
        if value is not None:
            met = "within" if value < target else "NOT within"
            verdicts.append(f"{label} {ms(value)} ms {met} the {target:g} ms aim")
    t = table(f"Cross-process latency on loopback, ms (K = {meta['K']}, learner"
              f" {config.strategy}, {config.engine} engine)",
              ("measure", "n", "median", "p90", "p99", "max"),
              caption=f"{'; '.join(verdicts)} (not checked: shared machine).\n"
                      f"{meta['warmup_turns']} warm-up turns not counted; load average"
                      f" {meta['load_average_before']} before,"
                      f" {meta['load_average_after']} after.")
    rows = [
        ("action -> question", "action_to_question_ms", None),
        ("  QuestionAsked", "action_to_question_ms.question_asked", "dim"),
        ("  NoQuestion", "action_to_question_ms.no_question", "dim"),
        ("learner side (stamps)", "learner_side_ms", None),
        ("answer -> model update", "answer_to_model_ms", None),
    ]
    for label, key, style in rows:
        s = summary(record[f"{key}.runs"])
        t.add_row(label, str(s["n"]), ms(s["median"]), ms(s["p90"]), ms(s["p99"]), ms(s["max"]),
                  style=style)
    return t


def write_plot(path: Path, record: dict, config: LatencyConfig) -> None:
    """Left: the CDF of each measure, with the aims; right: action -> question turn by turn."""
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, (cdf, series) = plt.subplots(1, 2, figsize=(11, 4.5))
    try:
        for n, (name, label) in enumerate(MEASURES.items()):
            x = np.sort(record[f"{name}.runs"])
            if x.size:
                cdf.step(x, np.arange(1, x.size + 1) / x.size, where="post", color=f"C{n}",
                         label=f"{label} (median {ms(float(np.median(x)))} ms)")
        cdf.axvline(TARGET_MEDIAN_MS, color="0.4", ls="--", lw=1,
                    label=f"aim: median < {TARGET_MEDIAN_MS:g} ms")
        cdf.axvline(TARGET_P99_MS, color="0.4", ls=":", lw=1,
                    label=f"aim: p99 < {TARGET_P99_MS:g} ms")
        cdf.axhline(0.5, color="0.8", lw=0.8)
        cdf.axhline(0.99, color="0.8", lw=0.8)
        cdf.set_xscale("log")
        cdf.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
        cdf.set_xlabel("latency (ms, log scale)")
        cdf.set_ylabel("fraction of turns")
        cdf.set_ylim(0, 1.01)
        cdf.grid(True, which="both", alpha=0.3)
        cdf.legend(fontsize="small", loc="center left")
        turns = record["turns"]
        for kind, marker, color in (("question_asked", "o", "C0"), ("no_question", "x", "C3")):
            picked = [(i, t["action_to_question_ms"]) for i, t in enumerate(turns)
                      if (t["reply"] == "question_asked") == (kind == "question_asked")]
            if picked:
                i, y = zip(*picked, strict=True)
                series.plot(i, y, marker, color=color, markersize=3, label=kind)
        series.axhline(TARGET_MEDIAN_MS, color="0.4", ls="--", lw=1)
        series.axhline(TARGET_P99_MS, color="0.4", ls=":", lw=1)
        series.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
        series.set_xlabel("measured turn")
        series.set_ylabel("action -> question (ms)")
        series.grid(True, alpha=0.3)
        series.legend(fontsize="small")
        meta = record["meta"]
        fig.suptitle(f"Action published -> question received, across processes (K = {meta['K']},"
                     f" learner {config.strategy}, {config.engine} engine,"
                     f" {meta['cpu_count']} CPUs)", fontsize=10)
        fig.tight_layout()
        write_atomically(path, lambda f: fig.savefig(f, format="png", dpi=120))
    finally:
        plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from taskpref.schemas.files import load_task, load_users

    config = config_from_args(args)
    task = load_task(default_task_path())
    users = load_users(default_user_paths(), task)
    if not users:
        raise ValueError("no virtual users found in deploy/users")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    started, load_before = datetime.now(UTC), load_average()
    try:
        result = run_latency(config, task, users, out, quiet=args.quiet)
    except BenchError as exc:
        print(f"taskpref bench-latency: {exc}", file=sys.stderr)
        return 1
    record = latency_record(result, config, task, started, load_before)
    if not args.quiet:
        show(render_table(record, config))
    json_path, plot_path = out / JSON_NAME, out / PLOT_NAME
    write_json(json_path, record)
    write_plot(plot_path, record, config)
    print(f"wrote {json_path}")
    print(f"wrote {plot_path}")
    return 0
