"""Run the paper's simulation experiment (section 4, Figure 3) and compare it with the paper.

Learners P, A, R and T train on demonstrations of virtual users while a simulated teacher answers
their questions; KL(truth || learner) and the questions asked are recorded after every
demonstration, averaged over users and seeds, tabulated next to the paper's numbers, checked
against the paper's claims, written to results.json and plotted as kl_curves.png.

    taskpref simulate                                  # exact engine, 5 seeds, 4 users, 20 demos
    taskpref simulate --paper                          # the paper's learner and protocol
    taskpref simulate --breakfast                      # real people: five Breakfast activities
    taskpref simulate --criterion both --seeds 10 --out out/mi
    taskpref simulate --engine montecarlo --samples 100000 --tau -0.29

Besides KL to the truth, every learner's predictive log-loss of the next action on held-out
demonstrations is reported (LL), and how soon each learner reaches P's last KL and LL.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.progress import TextColumn
from rich.table import Table
from taskpref.schemas.files import (
    DEPLOY_DIR,
    default_task_path,
    default_user_paths,
    load_task,
    load_users,
)
from taskpref.schemas.shipped import task_file, user_file
from taskpref.services.core import LearnerOptions, Task
from taskpref.services.sim import (
    ExperimentConfig,
    ExperimentResult,
    SessionResult,
    TeacherConfig,
    User,
    run_experiment,
)
from taskpref.tools.report.output import write_atomically, write_json
from taskpref.tools.report.progress import TerminalBar
from threadpoolctl import threadpool_limits

__all__ = ["add_arguments", "run"]

LEARNERS = ("P", "A", "R", "T")
MI_SUFFIX = "-MI"
CHECKPOINTS = (1, 5, 10, 12, 20)  # demonstrations tabulated (those <= --demos)
ENGINES = ("exact", "montecarlo")
CRITERIA = ("entropy", "mutual_information", "risk", "both")
TEACHERS = ("expert", "noisy")
ANSWER_MODELS = ("factors", "project")
BREAKFAST = ("sandwich", "coffee", "tea", "cereals", "milk")
BLAS_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

# method §7, read off the paper's Figure 3 and text.
PAPER = {
    "kl_after_first": [6.0, 7.0],
    "kl": {
        "10": {"A": 0.7, "T": 0.9, "P": 1.8, "R": 2.4},
        "20": {"A": 0.4, "T": 0.8, "P": 1.05, "R": 1.7},
    },
    "active_at_5_matches_passive_at": 12,
    "threshold_fewer_questions_than_active": {"1-10": 0.59, "11-20": 0.96},
    "tau": -0.29,
    "users": 4,
    "sessions_per_user": 1,
}

# Paper-like styles (A and R blue, P and T salmon), made distinguishable by shade and dash.
STYLE = {
    "A": ("#1f3a93", "-"),
    "R": ("#5b8def", "--"),
    "P": ("#e8604c", "-"),
    "T": ("#a8322d", ":"),
    "A-MI": ("#2e8b57", "-"),
    "T-MI": ("#7cc47f", ":"),
}


# -- options --------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    a = parser.add_argument
    a("--task", metavar="PATH", type=task_file, default=None,
      help=f"task file or shipped task name (default: sandwich, {default_task_path()})")
    a("--users", metavar="PATH", type=user_file, nargs="+", default=None,
      help="virtual-user files or shipped user names (default: the shipped users in "
           f"{default_task_path().parent.parent / 'users'})")
    a("--learners", metavar="P,A,R,T", default=",".join(LEARNERS),
      help="comma-separated learners: P passive, A active, R random, T threshold "
           "(default: %(default)s)")
    a("--demos", metavar="D", type=int, default=20,
      help="demonstrations per session (default: %(default)s)")
    a("--seeds", metavar="N", type=int, default=5, help="run seeds 0..N-1 (default: %(default)s)")
    a("--engine", metavar="{exact,montecarlo}", default="exact",
      help="posterior engine (default: %(default)s)")
    a("--samples", metavar="N", type=int, default=100_000,
      help="Monte-Carlo samples per evaluation, montecarlo engine only "
           "(default: %(default)s)")
    a("--criterion", metavar="{entropy,mutual_information,risk,both}", default="entropy",
      help="question-selection criterion (risk: the expected KL of the row from its mean); "
           "'both' also runs A and T with mutual information (reported as A-MI and T-MI; "
           "default: %(default)s)")
    a("--tau", metavar="calibrate|FLOAT", default="calibrate",
      help="T's threshold: 'calibrate' = --tau-fraction x the best score of A's questions "
           "(as the paper did), or a fixed number (default: %(default)s)")
    a("--tau-fraction", metavar="F", type=float, default=0.5,
      help="fraction of A's best score used when calibrating tau, in (0, 1] "
           "(default: %(default)s)")
    a("--tau-quantile", metavar="Q", type=float, default=None,
      help="calibrate tau as the Q-quantile of A's question scores instead, in (0, 1): T "
           "asks about as often as A's best Q of questions (default: the paper's fraction)")
    a("--alternate", action="store_true", help="alternate FQ and DQ questions (the user study)")
    a("--paper", action="store_true",
      help="the paper's learner: every answer projected once, every in-context question "
           "(the learner options below then start from the paper's)")
    a("--breakfast", action="store_true",
      help="real people instead of --task/--users: the five Breakfast Actions activities "
           f"({', '.join(BREAKFAST)}; {DEPLOY_DIR / 'datasets' / 'breakfast'})")
    a("--answer-model", metavar="{factors,project}", default=None,
      help="answers kept as refined likelihood factors, or projected once as in the paper "
           "(default: factors; project with --paper)")
    a("--ask-again", action="store_true",
      help="allow asking a question already answered (the paper does)")
    a("--ask-done", action="store_true",
      help="allow questions about actions already done in this demonstration (the paper does)")
    a("--plausibility-floor", metavar="P", type=float, default=0.0,
      help="ask only about actions predicted with at least this probability "
           "(default: %(default)s)")
    a("--context-penalty", metavar="C", type=float, default=0.0,
      help="score penalty of questions about the previous step (default: %(default)s)")
    a("--review-questions", metavar="N", type=int, default=None,
      help="questions the learner may ask after each demonstration about any of its steps "
           "(default: the learner's, 0 with --paper)")
    a("--step-questions", metavar="N", type=int, default=None,
      help="questions the learner may ask at one step while watching "
           "(default: the learner's, 1 with --paper)")
    a("--answer-weight", metavar="W", type=float, default=None,
      help="share of an answer's shift of its row kept, in (0, 1] (default: the learner's)")
    a("--population-prior", action="store_true",
      help="start each session from a prior fitted to earlier people (recorded users) or "
           "to the other users")
    a("--teacher", metavar="{expert,noisy}", default="expert",
      help="expert answers deterministically; noisy draws answers with probability M "
           "(default: %(default)s)")
    a("--slip-rate", metavar="P", type=float, default=0.0,
      help="noisy teacher: probability of a wrong answer, in [0, 1) (default: %(default)s)")
    a("--dont-know-rate", metavar="P", type=float, default=0.0,
      help="noisy teacher: probability of answering \"I don't know\", in [0, 1) "
           "(default: %(default)s)")
    a("--jobs", metavar="N", type=int, default=min(2, os.cpu_count() or 1),
      help="worker processes (default: min(2, CPUs) = %(default)s)")
    a("--out", metavar="DIR", default="out/simulate",
      help="output directory for results.json and kl_curves.png (default: %(default)s)")
    a("--quiet", action="store_true", help="no progress bar or progress lines on stderr")


@dataclass(frozen=True)
class World:
    """A task and the users run on it."""

    task: Path
    users: tuple[Path, ...]


@dataclass(frozen=True)
class Options:
    worlds: tuple[World, ...]
    learners: tuple[str, ...]
    config: ExperimentConfig        # the paper's run (entropy or MI criterion)
    mi_config: ExperimentConfig | None  # --criterion both: A and T again with MI
    jobs: int
    out: Path
    quiet: bool
    raw: dict[str, Any]             # every option as given, for results.json


def parse_options(args: argparse.Namespace) -> Options:
    """Validate every option once, up front: ValueError naming the option."""
    if args.breakfast:
        if args.task or args.users:
            raise ValueError("--breakfast brings its own tasks and users; drop --task/--users")
        worlds = tuple(
            World(_existing("--breakfast", DEPLOY_DIR / "tasks" / "breakfast" / f"{a}.toml"),
                  (_existing("--breakfast", DEPLOY_DIR / "datasets" / "breakfast" / f"{a}.toml"),))
            for a in BREAKFAST
        )
    else:
        task = _existing("--task", args.task or default_task_path())
        users = tuple(_existing("--users", p) for p in (args.users or default_user_paths()))
        if not users:
            raise ValueError("--users: no user files given (and none shipped)")
        worlds = (World(task, users),)
    learners = _learners(args.learners)
    _choice("--engine", args.engine, ENGINES)
    _choice("--criterion", args.criterion, CRITERIA)
    _choice("--teacher", args.teacher, TEACHERS)
    _at_least("--demos", args.demos, 1)
    _at_least("--seeds", args.seeds, 1)
    _at_least("--samples", args.samples, 1)
    _at_least("--jobs", args.jobs, 1)
    tau = _tau(args.tau)
    if not 0.0 < args.tau_fraction <= 1.0:
        raise ValueError(f"--tau-fraction must be in (0, 1], got {args.tau_fraction}")
    if args.tau_quantile is not None and not 0.0 < args.tau_quantile < 1.0:
        raise ValueError(f"--tau-quantile must be in (0, 1), got {args.tau_quantile}")
    for name, rate in (("--slip-rate", args.slip_rate), ("--dont-know-rate", args.dont_know_rate)):
        if not 0.0 <= rate < 1.0:
            raise ValueError(f"{name} must be in [0, 1), got {rate}")
        if rate and args.teacher != "noisy":
            raise ValueError(f"{name} needs --teacher noisy")
    if args.slip_rate + args.dont_know_rate >= 1.0:
        raise ValueError("--slip-rate plus --dont-know-rate must be below 1")
    options = _learner_options(args)

    config = ExperimentConfig(
        strategies=learners,
        demonstrations=args.demos,
        seeds=tuple(range(args.seeds)),
        engine=args.engine,
        n_samples=args.samples,
        criterion="entropy" if args.criterion == "both" else args.criterion,
        tau=tau,
        tau_fraction=args.tau_fraction,
        tau_quantile=args.tau_quantile,
        alternate_families=args.alternate,
        teacher=TeacherConfig(args.teacher, args.slip_rate, args.dont_know_rate),
        options=options,
        population_prior=args.population_prior,
    )
    mi_learners = tuple(s for s in ("A", "T") if s in learners)
    mi_config = None
    if args.criterion == "both" and mi_learners:
        mi_config = replace(config, strategies=mi_learners, criterion="mutual_information")
    raw = {k: v for k, v in vars(args).items() if not k.startswith("_") and k != "command"}
    raw.update(task=[str(w.task) for w in worlds] if args.breakfast else str(worlds[0].task),
               users=[str(p) for w in worlds for p in w.users], learners=list(learners),
               tau="calibrate" if tau is None else tau,
               learner_options={k: getattr(options, k) for k in options.__dataclass_fields__})
    return Options(worlds, learners, config, mi_config, args.jobs, Path(args.out),
                   args.quiet, raw)


def _learner_options(args: argparse.Namespace) -> LearnerOptions:
    base = LearnerOptions.paper() if args.paper else LearnerOptions()
    if args.answer_model is not None:
        _choice("--answer-model", args.answer_model, ANSWER_MODELS)
    if not 0.0 <= args.plausibility_floor < 1.0:
        raise ValueError(f"--plausibility-floor must be in [0, 1), got {args.plausibility_floor}")
    if not (math.isfinite(args.context_penalty) and args.context_penalty >= 0.0):
        raise ValueError(f"--context-penalty must be >= 0, got {args.context_penalty}")
    if args.review_questions is not None:
        _at_least("--review-questions", args.review_questions, 0)
    if args.step_questions is not None:
        _at_least("--step-questions", args.step_questions, 1)
    if args.answer_weight is not None and not 0.0 < args.answer_weight <= 1.0:
        raise ValueError(f"--answer-weight must be in (0, 1], got {args.answer_weight}")
    return replace(
        base,
        review_questions=(base.review_questions if args.review_questions is None
                          else args.review_questions),
        step_questions=base.step_questions if args.step_questions is None else args.step_questions,
        answer_weight=base.answer_weight if args.answer_weight is None else args.answer_weight,
        answer_model=args.answer_model or base.answer_model,
        skip_answered=base.skip_answered and not args.ask_again,
        skip_done=base.skip_done and not args.ask_done,
        plausibility_floor=args.plausibility_floor,
        context_penalty=args.context_penalty,
    )


def _existing(option: str, path: str | Path) -> Path:
    # A missing file would otherwise surface as a bare OSError traceback.
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{option}: no such file: {p}")
    return p


def _learners(text: str) -> tuple[str, ...]:
    names = tuple(s.strip().upper() for s in text.split(",") if s.strip())
    bad = [s for s in names if s not in LEARNERS]
    if not names or bad:
        raise ValueError(
            f"--learners must be a comma list of {','.join(LEARNERS)}, got {text!r}"
            + (f" (unknown: {', '.join(bad)})" if bad else "")
        )
    if len(set(names)) != len(names):
        raise ValueError(f"--learners lists a learner twice: {text!r}")
    return names


def _choice(option: str, value: str, choices: Sequence[str]) -> None:
    if value not in choices:
        raise ValueError(f"{option} must be one of {', '.join(choices)}, got {value!r}")


def _at_least(option: str, value: int, low: int) -> None:
    if value < low:
        raise ValueError(f"{option} must be at least {low}, got {value}")


def _tau(text: str) -> float | None:
    if text == "calibrate":
        return None
    try:
        tau = float(text)
    except ValueError:
        raise ValueError(f"--tau must be 'calibrate' or a number, got {text!r}") from None
    if not math.isfinite(tau):
        raise ValueError(f"--tau must be finite, got {text!r}")
    return tau


# -- running --------------------------------------------------------------------------------


class SessionProgress:
    """Progress over sessions on stderr: a rich bar on a terminal, a plain line every ~10%
    otherwise (so CI logs show progress), nothing when quiet."""

    def __init__(self, total: int, quiet: bool):
        self.total, self.done, self.quiet = total, 0, quiet
        self.started = time.perf_counter()
        self.step = max(1, math.ceil(total / 10))
        self.terminal = TerminalBar("[bold]simulate", total, quiet, transient=False,
                                    extra_columns=[TextColumn("{task.fields[last]}")],
                                    fields={"last": ""})

    def __enter__(self) -> SessionProgress:
        self.terminal.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.terminal.__exit__(*exc)

    def callback(self, suffix: str = "") -> Callable[[SessionResult], None]:
        def report(s: SessionResult) -> None:
            self.done += 1
            last = f"{s.strategy}{suffix} {s.user} seed {s.seed}"
            if self.terminal.bar is not None:
                self.terminal.bar.update(self.terminal.task, advance=1, last=f"last: {last}")
            elif not self.quiet and (self.done % self.step == 0 or self.done == self.total):
                elapsed = time.perf_counter() - self.started
                print(f"simulate: {self.done}/{self.total} sessions "
                      f"({100 * self.done // self.total}%) in {elapsed:.0f} s; last {last}",
                      file=sys.stderr, flush=True)
        return report


def session_count(config: ExperimentConfig, n_users: int) -> int:
    """Sessions run_experiment will run: the learners, plus A when only T's tau needs it."""
    strategies = set(config.strategies)
    if "T" in strategies and config.tau is None:
        strategies.add("A")
    return len(config.seeds) * n_users * len(strategies)


Loaded = list[tuple[Task, list[User]]]


def load_worlds(opts: Options) -> Loaded:
    loaded = []
    for w in opts.worlds:
        task = load_task(w.task)
        loaded.append((task, load_users(w.users, task)))
    return loaded


def run_sessions(worlds: Loaded, opts: Options) -> list[ExperimentResult]:
    """The paper's run, and with --criterion both the MI run whose learners get the suffix.

    With several tasks (--breakfast) each is run on its own (T's tau calibrated per task) and
    their sessions are pooled; the pooled result's tau is then a {task: tau} mapping.
    """
    configs = [c for c in (opts.config, opts.mi_config) if c is not None]
    total = sum(session_count(c, len(users)) for c in configs for _, users in worlds)
    results = []
    with _one_blas_thread(), SessionProgress(total, opts.quiet) as progress:
        for config in configs:
            suffix = MI_SUFFIX if config is opts.mi_config else ""
            parts = [run_experiment(task, users, config, jobs=opts.jobs,
                                    progress=progress.callback(suffix))
                     for task, users in worlds]
            taus = {task.name: part.tau for (task, _), part in zip(worlds, parts, strict=True)}
            result = replace(parts[0], sessions=[s for p in parts for s in p.sessions],
                             tau=parts[0].tau if len(parts) == 1 else taus)
            if suffix:
                result = replace(result, sessions=[
                    replace(s, strategy=s.strategy + suffix) for s in result.sessions
                ])
            results.append(result)
    return results


@contextmanager
def _one_blas_thread() -> Iterator[None]:
    """One BLAS thread per process while sessions run.

    Parallelism comes from --jobs processes and the arrays are tiny, so extra BLAS threads only
    spin: measured here, the default run took 2x the wall and 3.5x the CPU time with them. It
    also makes runs reproducible across machines: the thread count changes float rounding,
    which can flip near-ties in question selection. The environment covers spawned workers,
    threadpoolctl this process and forked ones.
    """
    saved = {k: os.environ.get(k) for k in BLAS_ENV}
    os.environ.update(dict.fromkeys(BLAS_ENV, "1"))
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# -- summarising ----------------------------------------------------------------------------


def summarise(results: list[ExperimentResult], users: list[User]) -> dict[str, Any]:
    """Per learner: curves over all user x seed sessions, and per user."""
    summary = {}
    for result in results:
        labels = dict.fromkeys(s.strategy for s in result.sessions)  # ordered, unique
        for label in labels:
            c = _lists(result.curves(label))
            q = np.asarray(c["questions_mean"])
            summary[label] = {
                **c,
                "sessions": len(result.of(label)),
                "questions_total_mean": float(q.sum()),
                "questions_1_10_mean": float(q[:10].sum()),
                "questions_11_20_mean": float(q[10:20].sum()) if len(q) > 10 else None,
                "per_user": {u.name: _lists(result.curves(label, u.name)) for u in users},
            }
    return summary


def _lists(curves: dict[str, np.ndarray]) -> dict[str, list[float]]:
    return {k: [float(x) for x in v] for k, v in curves.items()}


def tau_report(results: list[ExperimentResult]) -> dict[str, Any]:
    """tau (and tau_mi) used, and where each came from."""
    out: dict[str, Any] = {}
    for result, key in zip(results, ("tau", "tau_mi"), strict=False):
        cfg = result.config
        if key == "tau_mi" and cfg.criterion != "mutual_information":
            continue
        out[key] = result.tau
        a = "A-MI" if key == "tau_mi" else "A"
        if "T" not in cfg.strategies:
            out[key + "_source"] = "not used (no learner T)"
        elif cfg.tau is not None:
            out[key + "_source"] = ("fixed by --tau" if key == "tau"
                                    else "fixed by --tau, applied as is to the -I score")
        elif cfg.tau_quantile is not None:
            per_task = " per task" if isinstance(result.tau, dict) else ""
            out[key + "_source"] = (f"calibrated{per_task}: the {cfg.tau_quantile:g}-quantile of"
                                    f" the scores of {a}'s questions")
        elif isinstance(result.tau, dict):
            out[key + "_source"] = (f"calibrated per task: {cfg.tau_fraction:g} x the best score"
                                    f" of {a}'s questions on that task, as the paper did")
        else:
            best = result.tau / cfg.tau_fraction
            out[key + "_source"] = (f"calibrated: {cfg.tau_fraction:g} x the best score of "
                                    f"{a}'s questions ({best:.4f}), as the paper did")
    return out


# -- the paper's claims ---------------------------------------------------------------------


def check_claims(summary: dict[str, Any], demos: int) -> dict[str, dict[str, Any]]:
    """Each of the paper's claims against our numbers; holds None when it cannot be checked."""
    claims = [
        _claim_fast_as_passive(summary, demos),
        _claim_threshold_savings(summary, demos),
        _claim_random_worst(summary, demos),
        _claim_below_passive(summary, demos),
        _claim_threshold_halves(summary),
    ]
    return {c.pop("name"): c for c in claims}


def _kl(summary, learner: str, demo: int) -> float:
    return summary[learner]["kl_mean"][demo - 1]


def _fewer(summary, key: str) -> float | None:
    """1 - Q_T / Q_A for the given question total; None when A asked nothing."""
    a, t = summary["A"][key], summary["T"][key]
    return None if a is None or t is None or a == 0 else 1.0 - t / a


def _missing(name: str, text: str, needed: Sequence[str], summary, demos, min_demos=1):
    lacking = [s for s in needed if s not in summary]
    if lacking or demos < min_demos:
        why = (f"needs learners {', '.join(lacking)}" if lacking
               else f"needs at least {min_demos} demonstrations")
        return {"name": name, "claim": text, "holds": None, "line": why}
    return None


def _claim_fast_as_passive(summary, demos):
    name, text = "a", "A and T after 5 demonstrations match P after 12"
    if skip := _missing(name, text, ("A", "T", "P"), summary, demos, 12):
        return skip
    a5, t5, p12 = _kl(summary, "A", 5), _kl(summary, "T", 5), _kl(summary, "P", 12)
    return {"name": name, "claim": text, "holds": bool(a5 <= p12 and t5 <= p12),
            "A_kl_5": a5, "T_kl_5": t5, "P_kl_12": p12,
            "line": f"KL A(5) = {a5:.2f}, T(5) = {t5:.2f}, P(12) = {p12:.2f} "
                    "(match: KL(5) <= P(12))"}


def _claim_threshold_savings(summary, demos):
    name, text = "b", "T asks 59% fewer questions than A in demos 1-10 and 96% fewer in 11-20"
    if skip := _missing(name, text, ("A", "T"), summary, demos, 11):
        return skip
    first, second = _fewer(summary, "questions_1_10_mean"), _fewer(summary, "questions_11_20_mean")
    paper = PAPER["threshold_fewer_questions_than_active"]
    holds = (first is not None and second is not None
             and first >= paper["1-10"] and second >= paper["11-20"])
    return {"name": name, "claim": text, "holds": holds,
            "fewer_1_10": first, "fewer_11_20": second,
            "line": f"T asks {_pct(first)} fewer in 1-10, {_pct(second)} fewer in 11-20 "
                    "(holds if at least the paper's savings in both)"}


def _claim_random_worst(summary, demos):
    name, text = "c", "R is the worst learner (highest mean KL at the last demonstration)"
    if skip := _missing(name, text, ("R",), summary, demos):
        return skip
    present = [s for s in LEARNERS if s in summary]
    ranking = sorted(present, key=lambda s: _kl(summary, s, demos))
    return {"name": name, "claim": text,
            "holds": len(present) > 1 and ranking[-1] == "R",
            "ranking": {s: _kl(summary, s, demos) for s in ranking},
            "line": f"at demo {demos}: "
                    + " < ".join(f"{s} {_kl(summary, s, demos):.2f}" for s in ranking)}


def _claim_below_passive(summary, demos):
    name, text = "d", "A and T below P at every demonstration from the second on"
    if skip := _missing(name, text, ("A", "T", "P"), summary, demos, 2):
        return skip
    failure = next(
        ((s, d) for d in range(2, demos + 1) for s in ("A", "T")
         if _kl(summary, s, d) >= _kl(summary, "P", d)),
        None,
    )
    if failure is None:
        return {"name": name, "claim": text, "holds": True, "first_failure": None,
                "line": f"below P at every demonstration 2-{demos}"}
    s, d = failure
    return {"name": name, "claim": text, "holds": False,
            "first_failure": {"learner": s, "demo": d, "kl": _kl(summary, s, d),
                              "P_kl": _kl(summary, "P", d)},
            "line": f"first fails at demo {d}: {s} {_kl(summary, s, d):.2f} "
                    f">= P {_kl(summary, 'P', d):.2f}"}


def _claim_threshold_halves(summary):
    name, text = "e", "T asks at least 50% fewer questions than A over all demonstrations"
    if skip := _missing(name, text, ("A", "T"), summary, 1):
        return skip
    fewer = _fewer(summary, "questions_total_mean")
    a, t = summary["A"]["questions_total_mean"], summary["T"]["questions_total_mean"]
    return {"name": name, "claim": text, "holds": fewer is not None and fewer >= 0.5,
            "fewer": fewer, "A_questions": a, "T_questions": t,
            "line": f"per session A asks {a:.1f}, T {t:.1f}: {_pct(fewer)} fewer"}


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.0f}%"


# -- reporting ------------------------------------------------------------------------------


def _print_predictions(summary, checkpoints: list[int], console: Console) -> None:
    """The measure that needs no ground truth: how often each action was foreseen."""
    if not all("hit_rate_mean" in s for s in summary.values()):
        return
    console.print("Prediction of each action before it is counted: hit rate in demonstration d"
                  " (log-loss in nats), mean over the sessions", soft_wrap=True)
    table = Table()
    table.add_column("learner")
    for d in checkpoints:
        table.add_column(f"hit@{d}", justify="right")
    for label, s in summary.items():
        table.add_row(label, *(f"{s['hit_rate_mean'][d - 1]:.2f} ({s['log_loss_mean'][d - 1]:.2f})"
                               for d in checkpoints))
    console.print(table)


def print_report(summary, claims, taus, opts: Options, console: Console) -> None:
    demos = opts.config.demonstrations
    checkpoints = [d for d in CHECKPOINTS if d <= demos]
    n_users = sum(len(w.users) for w in opts.worlds)
    console.print(f"KL(truth || learner) after demonstration d, mean ± sd over "
                  f"{_n(len(opts.config.seeds), 'seed')} x {_n(n_users, 'user')}; "
                  "Q = questions asked per session in those demonstrations; dim rows: the paper",
                  soft_wrap=True)
    table = Table()
    table.add_column("learner")
    for d in checkpoints:
        table.add_column(f"KL@{d}", justify="right")
    table.add_column(f"Q 1-{min(demos, 10)}", justify="right")
    if demos > 10:
        table.add_column(f"Q 11-{min(demos, 20)}", justify="right")
    for label, s in summary.items():
        row = [label] + [f"{s['kl_mean'][d - 1]:.2f} ± {s['kl_sd'][d - 1]:.2f}"
                         for d in checkpoints]
        row.append(f"{s['questions_1_10_mean']:.1f}")
        if demos > 10:
            row.append(f"{s['questions_11_20_mean']:.1f}")
        table.add_row(*row)
        if label in LEARNERS:
            table.add_row(*_paper_row(label, checkpoints, demos), style="dim")
    console.print(table)
    _print_predictions(summary, checkpoints, console)
    print_held_out(summary, demos, console)

    for key in ("tau", "tau_mi"):
        if key in taus:
            value = _tau_text(taus[key])
            console.print(f"{key} = {value}: {taus[key + '_source']}"
                          + (f" (paper: {PAPER['tau']})" if key == "tau" else ""), soft_wrap=True)
    console.print("The paper's claims against ours:")
    for name, c in claims.items():
        verdict = {True: "holds", False: "does not hold", None: "not checked"}[c["holds"]]
        colour = {True: "green", False: "red", None: "yellow"}[c["holds"]]
        console.print(f"  ({name}) {c['claim']}: {c['line']} -> [{colour}]{verdict}[/]",
                      soft_wrap=True)


def _tau_text(tau) -> str:
    if isinstance(tau, dict):
        return ", ".join(f"{name} {_tau_text(t)}" for name, t in tau.items())
    return "none" if tau is None else f"{tau:.4f}"


def print_held_out(summary, demos: int, console: Console) -> None:
    """Held-out log-loss, and how soon each learner reaches P's last KL and log-loss."""
    checkpoints = [d for d in CHECKPOINTS if d <= demos]
    console.print("LL = mean -log p(next action) in nats on held-out demonstrations (people "
                  "left out of what the learners see and of the teacher's truth); 'reaches "
                  f"P@{demos}': first demonstration at which the learner's mean is at most P's "
                  f"at {demos}; 'worse than P': demonstrations with a higher mean than P's",
                  soft_wrap=True)
    table = Table()
    table.add_column("learner")
    for d in checkpoints:
        table.add_column(f"LL@{d}", justify="right")
    for name in ("KL", "LL"):
        table.add_column(f"{name} reaches P@{demos}", justify="right")
        table.add_column(f"{name} worse than P", justify="right")
    for label, s in summary.items():
        row = [label] + [f"{s['held_out_log_loss_mean'][d - 1]:.3f}" for d in checkpoints]
        for key in ("kl_mean", "held_out_log_loss_mean"):
            r = s.get("versus_passive", {}).get(key)
            row += ["-", "-"] if r is None else [
                "never" if r["reaches"] is None else str(r["reaches"]), str(len(r["worse"]))]
        table.add_row(*row)
    console.print(table)


def versus_passive(summary: dict[str, Any]) -> None:
    """Add to every learner where it reaches P's last value and where it is worse than P."""
    if "P" not in summary:
        return
    for label, s in summary.items():
        if label == "P":
            continue
        s["versus_passive"] = {}
        for key in ("kl_mean", "held_out_log_loss_mean"):
            mine, passive = np.asarray(s[key]), np.asarray(summary["P"][key])
            reached = np.flatnonzero(mine <= passive[-1])
            s["versus_passive"][key] = {
                "reaches": int(reached[0]) + 1 if reached.size else None,
                "worse": [int(d) + 1 for d in np.flatnonzero(mine > passive)],
            }


def _paper_row(learner: str, checkpoints: Sequence[int], demos: int) -> list[str]:
    lo, hi = PAPER["kl_after_first"]
    cells = []
    for d in checkpoints:
        if d == 1:
            cells.append(f"{lo:g}-{hi:g}")
        else:
            cells.append(f"{PAPER['kl'][str(d)][learner]:g}" if str(d) in PAPER["kl"] else "")
    saving = PAPER["threshold_fewer_questions_than_active"]
    is_t = learner == "T"
    cells.append(f"-{100 * saving['1-10']:.0f}% vs A" if is_t else ("0" if learner == "P" else ""))
    if demos > 10:
        cells.append(f"-{100 * saving['11-20']:.0f}% vs A" if is_t
                     else ("0" if learner == "P" else ""))
    return ["  paper", *cells]


def _stdout_console() -> Console:
    console = Console(highlight=False)
    if not console.is_terminal:
        console.width = max(console.width, 132)  # keep the table on one line per row in logs
    return console


# -- files ----------------------------------------------------------------------------------


def plot(path: Path, summary: dict[str, Any], opts: Options) -> Path:
    """Figure 3's style: KL curves with a 1-sd band, and questions per demonstration."""
    import matplotlib

    matplotlib.use("Agg")  # here, not at import: importing this module must not switch backends
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    cfg = opts.config
    x = np.arange(1, cfg.demonstrations + 1)
    sessions = len(cfg.seeds) * sum(len(w.users) for w in opts.worlds)
    fig, (ax_kl, ax_ll, ax_q) = plt.subplots(1, 3, figsize=(16, 4.8),
                                             gridspec_kw={"width_ratios": [3, 2, 2]})
    for label, s in summary.items():
        colour, dash = STYLE.get(label, ("grey", "-"))
        mean, sd = np.asarray(s["kl_mean"]), np.asarray(s["kl_sd"])
        ax_kl.plot(x, mean, dash, color=colour, lw=2, label=_learner_name(label))
        # KL is never negative, so the band stops at 0.
        ax_kl.fill_between(x, np.maximum(mean - sd, 0), mean + sd, color=colour, alpha=0.15,
                           lw=0)
        ax_ll.plot(x, s["held_out_log_loss_mean"], dash, color=colour, lw=2, label=label)
        ax_q.plot(x, s["questions_mean"], dash, color=colour, lw=2, marker="o", ms=3,
                  label=label)
    ax_ll.set_xlabel("Number of demonstrations")
    ax_ll.set_ylabel("held-out log-loss of the next action (nats)\nmean over sessions")
    ax_ll.legend(frameon=False)
    ax_kl.set_xlabel("Number of demonstrations")
    ax_kl.set_ylabel(r"KL($\theta_{\mathrm{ground\ truth}}\,\|\,\theta_{\mathrm{learner}}$)"
                     f"\nmean, band = 1 sd over {sessions} user x seed sessions")
    ax_kl.set_ylim(bottom=0)
    ax_kl.legend(frameon=False)
    ax_q.set_xlabel("Number of demonstrations")
    ax_q.set_ylabel("questions asked in the demonstration\n(mean over sessions)")
    ax_q.set_ylim(bottom=0)
    ax_q.legend(frameon=False, ncol=2, loc="center right")
    for ax in (ax_kl, ax_ll, ax_q):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    users = ", ".join(sorted(summary[next(iter(summary))]["per_user"]))
    fig.suptitle(f"{cfg.engine} engine, criterion {opts.raw['criterion']}, "
                 f"{_n(len(cfg.seeds), 'seed')} x "
                 f"{_n(sum(len(w.users) for w in opts.worlds), 'user')} ({users})")
    fig.tight_layout()
    try:
        write_atomically(path, lambda f: fig.savefig(f, format="png", dpi=120))
    finally:
        plt.close(fig)
    return path


def _n(count: int, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"


def _learner_name(label: str) -> str:
    base = {"P": "Passive", "A": "Active", "R": "Random", "T": "Threshold"}[label[0]]
    return f"{base} Learner ({label})"


# -- the command ----------------------------------------------------------------------------


def run(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    opts = parse_options(args)
    worlds = load_worlds(opts)
    results = run_sessions(worlds, opts)
    summary = summarise(results, [u for _, users in worlds for u in users])
    versus_passive(summary)
    taus = tau_report(results)
    claims = check_claims(summary, opts.config.demonstrations)

    console = _stdout_console()
    print_report(summary, claims, taus, opts, console)
    data = {"config": opts.raw, **taus, "paper": PAPER, "claims": claims, "learners": summary,
            "elapsed_s": time.perf_counter() - started}
    written = [write_json(opts.out / "results.json", data),
               plot(opts.out / "kl_curves.png", summary, opts)]
    for path in written:
        console.print(f"wrote {path}")
    console.print(f"elapsed {time.perf_counter() - started:.1f} s")
    return 0
