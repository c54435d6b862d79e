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
from typing import TYPE_CHECKING, Any

from taskpref.schemas.shipped import (
    DEPLOY_DIR,
    default_task_path,
    default_user_paths,
    task_file,
    user_file,
)
from taskpref.tools.report.output import write_json
from taskpref.tools.report.progress import TerminalBar

if TYPE_CHECKING:
    from taskpref.services.core import LearnerOptions, Task
    from taskpref.services.sim import ExperimentConfig, ExperimentResult, SessionResult, User

__all__ = ["add_arguments", "run"]

LEARNERS = ("P", "A", "R", "T")
MI_SUFFIX = "-MI"
ENGINES = ("exact", "montecarlo")
CRITERIA = ("entropy", "mutual_information", "risk", "both")
TEACHERS = ("expert", "noisy")
ANSWER_MODELS = ("factors", "project")
BREAKFAST = ("sandwich", "coffee", "tea", "cereals", "milk")
BLAS_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
# T's threshold without --paper: the 0.36-quantile of A's scores (docs/results.md, "Two
# questions a step": within 10% of A's KL with some 60% fewer questions).
DEFAULT_TAU_QUANTILE = 0.36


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
    a("--tau-fraction", metavar="F", type=float, default=None,
      help="calibrate tau as this fraction of A's best score, in (0, 1], as the paper did "
           "(default: 0.5 with --paper; without, --tau-quantile's default)")
    a("--tau-quantile", metavar="Q", type=float, default=None,
      help="calibrate tau as the Q-quantile of A's question scores, in (0, 1): T asks about "
           f"as often as A's best Q of questions (default: {DEFAULT_TAU_QUANTILE}, or the "
           "paper's fraction with --paper or --tau-fraction)")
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
    a("--plausibility-floor", metavar="P", type=float, default=None,
      help="ask no question offering only moves predicted below this probability that this "
           "demonstration did not make (default: the learner's, 0 with --paper)")
    a("--denial-risk", metavar="R", type=float, default=None,
      help="ask no question whose answers denying a move of this demonstration are likelier "
           "than R, in [0, 1] (default: the learner's, 1 = no limit with --paper)")
    a("--adverbs", metavar="A,B|none", default=None,
      help="the yes/no adverbs asked, or none (default: every adverb of the task)")
    a("--no-choices", action="store_true", help="ask no \"X or Y?\" questions")
    a("--how-often", action=argparse.BooleanOptionalAction, default=None,
      help="ask \"how often?\" questions with five graded answers (default: the learner's, "
           "off with --paper)")
    a("--again", metavar="{none,repeatable,all}", default=None,
      help="which actions a question may follow with themselves (default: the learner's, "
           "none with --paper)")
    a("--scope", metavar="{context,rows}", default=None,
      help="what the question phase after a demonstration asks about: the rows in context at "
           "its steps, or every row it or earlier ones reached (default: the learner's)")
    a("--context-penalty", metavar="C", type=float, default=0.0,
      help="score penalty of questions about the previous step (default: %(default)s)")
    a("--min-gain", metavar="G", type=float, default=None,
      help="ask only questions whose score is at most -G, the least expected entropy drop "
           "worth an answer (default: the learner's)")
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
    from taskpref.services.sim import ExperimentConfig, TeacherConfig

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
    if args.tau_fraction is not None and not 0.0 < args.tau_fraction <= 1.0:
        raise ValueError(f"--tau-fraction must be in (0, 1], got {args.tau_fraction}")
    if args.tau_quantile is not None and not 0.0 < args.tau_quantile < 1.0:
        raise ValueError(f"--tau-quantile must be in (0, 1), got {args.tau_quantile}")
    tau_quantile = args.tau_quantile
    if tau_quantile is None and args.tau_fraction is None and not args.paper:
        tau_quantile = DEFAULT_TAU_QUANTILE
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
        tau_fraction=0.5 if args.tau_fraction is None else args.tau_fraction,
        tau_quantile=tau_quantile,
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
    from taskpref.services.core import LearnerOptions
    from taskpref.services.core.options import SCOPES
    from taskpref.services.core.questions import AGAIN

    base = LearnerOptions.paper() if args.paper else LearnerOptions()
    if args.answer_model is not None:
        _choice("--answer-model", args.answer_model, ANSWER_MODELS)
    if args.plausibility_floor is not None and not 0.0 <= args.plausibility_floor < 1.0:
        raise ValueError(f"--plausibility-floor must be in [0, 1), got {args.plausibility_floor}")
    if args.denial_risk is not None and not 0.0 <= args.denial_risk <= 1.0:
        raise ValueError(f"--denial-risk must be in [0, 1], got {args.denial_risk}")
    if args.again is not None:
        _choice("--again", args.again, AGAIN)
    if args.scope is not None:
        _choice("--scope", args.scope, SCOPES)
    adverbs = base.adverbs
    if args.adverbs is not None:
        adverbs = () if args.adverbs.strip() == "none" else tuple(
            a.strip() for a in args.adverbs.split(",") if a.strip())
        if not adverbs and args.adverbs.strip() != "none":
            raise ValueError(f"--adverbs must be a comma list of adverbs or none, got "
                             f"{args.adverbs!r}")
    if not (math.isfinite(args.context_penalty) and args.context_penalty >= 0.0):
        raise ValueError(f"--context-penalty must be >= 0, got {args.context_penalty}")
    if args.min_gain is not None and not (math.isfinite(args.min_gain)
                                          and args.min_gain >= 0.0):
        raise ValueError(f"--min-gain must be >= 0, got {args.min_gain}")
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
        plausibility_floor=(base.plausibility_floor if args.plausibility_floor is None
                            else args.plausibility_floor),
        denial_risk=base.denial_risk if args.denial_risk is None else args.denial_risk,
        context_penalty=args.context_penalty,
        adverbs=adverbs,
        choices=base.choices and not args.no_choices,
        how_often=base.how_often if args.how_often is None else args.how_often,
        again=base.again if args.again is None else args.again,
        scope=base.scope if args.scope is None else args.scope,
        min_gain=base.min_gain if args.min_gain is None else args.min_gain,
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
        from rich.progress import TextColumn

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


Loaded = list[tuple["Task", list["User"]]]


def load_worlds(opts: Options) -> Loaded:
    from taskpref.schemas.files import load_task, load_users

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
    from taskpref.services.sim import run_experiment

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
    from threadpoolctl import threadpool_limits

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


# -- the command ----------------------------------------------------------------------------


def run(args: argparse.Namespace) -> int:
    from taskpref.tools.experiments.paper import (
        PAPER,
        check_claims,
        plot,
        print_report,
        summarise,
        tau_report,
        versus_passive,
    )
    from taskpref.tools.report.stats import console as report_console

    started = time.perf_counter()
    opts = parse_options(args)
    worlds = load_worlds(opts)
    results = run_sessions(worlds, opts)
    summary = summarise(results, [u for _, users in worlds for u in users])
    versus_passive(summary)
    taus = tau_report(results)
    claims = check_claims(summary, opts.config.demonstrations)

    console = report_console()
    print_report(summary, claims, taus, opts, console)
    data = {"config": opts.raw, **taus, "paper": PAPER, "claims": claims, "learners": summary,
            "elapsed_s": time.perf_counter() - started}
    written = [write_json(opts.out / "results.json", data),
               plot(opts.out / "kl_curves.png", summary, opts)]
    for path in written:
        console.print(f"wrote {path}")
    console.print(f"elapsed {time.perf_counter() - started:.1f} s")
    return 0
