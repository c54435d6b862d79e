"""The paper's simulation experiment (section 4, Figure 3) as a pure function.

For every seed and virtual user: a ground truth (a passive learner on 200 of the user's
demonstrations), one set of demonstrations shared by all learners (common random
numbers), and one session per learner in which a simulated teacher answers from the
ground truth. After every demonstration: KL(truth || learner), the questions asked, and the
predictive log-loss of the next action on held-out demonstrations (50 fresh ones of a
virtual user).

A recorded user (real people) is a population: for every seed its people are split at random
into held-out people (the log-loss) and the others; the truth is alpha 1 plus every order of
the others, and each demonstration is one of the others' orders, each person at most once.
With a population prior the learner starts from a prior fitted to earlier people: the
others not demonstrating in this session, or for a virtual user the other users.
Learner T's tau is either given or calibrated as the paper did: half of the best
(most negative) score learner A's chosen questions reached in the same experiment.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import nullcontext
from dataclasses import dataclass, field, replace

import numpy as np
from taskpref.services.core import kernels
from taskpref.services.core.engine import PosteriorEngine
from taskpref.services.core.exact_engine import ExactEngine
from taskpref.services.core.learner import Learner, LearnerOptions, Strategy
from taskpref.services.core.model import TaskModel
from taskpref.services.core.montecarlo_engine import MonteCarloEngine
from taskpref.services.core.population import fit_population_prior
from taskpref.services.core.prediction import score_prediction
from taskpref.services.core.selection import Criterion
from taskpref.services.core.task import Task

from .odd import SECONDS as TEACHING_SECONDS
from .odd import Asked, answer_seconds, classify, odd_counts
from .teachers import DeterministicTeacher, NoisyTeacher
from .virtual_users import RecordedUser, User, VirtualUser

__all__ = [
    "SeedStreams",
    "seed_streams",
    "virtual_truth",
    "TeacherConfig",
    "ExperimentConfig",
    "SessionResult",
    "ExperimentResult",
    "ground_truth",
    "run_session",
    "run_experiment",
    "calibrate_tau",
    "make_engine",
    "held_out_log_loss",
]


@dataclass(frozen=True)
class TeacherConfig:
    """kind "expert" answers deterministically; "noisy" draws answers with probability M."""

    kind: str = "expert"
    slip_rate: float = 0.0
    dont_know_rate: float = 0.0

    def __post_init__(self):
        if self.kind not in ("expert", "noisy"):
            raise ValueError(f"teacher kind must be 'expert' or 'noisy', got {self.kind!r}")
        if self.kind == "expert" and (self.slip_rate or self.dont_know_rate):
            raise ValueError("slip and don't-know rates need the noisy teacher")


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything that defines a run; tau None means calibrate it from learner A."""

    strategies: tuple[str, ...] = ("P", "A", "R", "T")
    demonstrations: int = 20
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    engine: str = "exact"
    n_samples: int = 100_000
    criterion: str = "entropy"
    tau: float | None = None
    tau_fraction: float = 0.5
    tau_quantile: float | None = None    # calibrate on A's score quantile instead (see below)
    alternate_families: bool = False
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    truth_demonstrations: int = 200
    options: LearnerOptions = field(default_factory=LearnerOptions)
    held_out_fraction: float = 0.2       # recorded users: people held out for the log-loss
    held_out_demonstrations: int = 50    # virtual users: fresh demonstrations for it
    population_prior: bool = False
    earlier_demonstrations: int = 20     # virtual users: per other user, for the prior

    @classmethod
    def paper(cls, **changes) -> ExperimentConfig:
        """The paper's protocol: its learner (LearnerOptions.paper()), uniform priors."""
        return cls(options=LearnerOptions.paper(), **changes)

    def __post_init__(self):
        for s in self.strategies:
            Strategy(s)
        Criterion(self.criterion)
        if self.engine not in ("exact", "montecarlo"):
            raise ValueError(f"engine must be 'exact' or 'montecarlo', got {self.engine!r}")
        if self.demonstrations < 1 or self.truth_demonstrations < 1 or not self.seeds:
            raise ValueError("need at least one demonstration, one truth demonstration, one seed")
        if not 0.0 < self.tau_fraction <= 1.0:
            raise ValueError(f"tau_fraction must be in (0, 1], got {self.tau_fraction}")
        if self.tau_quantile is not None and not 0.0 < self.tau_quantile < 1.0:
            raise ValueError(f"tau_quantile must be in (0, 1), got {self.tau_quantile}")
        if not 0.0 < self.held_out_fraction < 1.0 or self.held_out_demonstrations < 1:
            raise ValueError("held_out_fraction must be in (0, 1), held_out_demonstrations >= 1")


@dataclass(frozen=True)
class SessionResult:
    """One learner's session with one user.

    kl:         (D,) KL(truth || learner) after each demonstration.
    questions:  (D,) questions asked during each demonstration.
    best_scores: score of every question the learner asked (A's feed tau calibration).
    hit_rate, log_loss: (D,) each demonstration's share of actions the model foresaw and
                its mean log-loss of them (the prediction module), or None.
    held_out_loss: (D,) mean -log p(next action) on the held-out demonstrations, in nats,
                or None.
    seconds:    (D,) the person's teaching time up to the end of each demonstration, in
                seconds (services/sim/odd.py, SECONDS), or None.
    odd:        the odd-question counts of the session (odd_counts), or None.
    kinds:      questions asked by kind ("FHQ": n, ...).
    """

    user: str
    seed: int
    strategy: str
    kl: np.ndarray
    questions: np.ndarray
    best_scores: tuple[float, ...] = ()
    hit_rate: np.ndarray | None = None
    log_loss: np.ndarray | None = None
    held_out_loss: np.ndarray | None = None
    seconds: np.ndarray | None = None
    odd: dict[str, int] | None = None
    kinds: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class ExperimentResult:
    """tau: T's threshold; pooled results of several tasks map each task's name to its own."""

    config: ExperimentConfig
    tau: float | dict[str, float | None] | None
    sessions: list[SessionResult]

    def of(self, strategy: str, user: str | None = None) -> list[SessionResult]:
        return [
            s for s in self.sessions
            if s.strategy == strategy and (user is None or s.user == user)
        ]

    def curves(self, strategy: str, user: str | None = None) -> dict[str, np.ndarray]:
        """Mean and sd over sessions of KL, mean questions per demonstration, and (when every
        session scored its predictions) the mean hit rate and log-loss: (D,) each."""
        runs = self.of(strategy, user)
        kl = np.stack([s.kl for s in runs])
        q = np.stack([s.questions for s in runs])
        out = {"kl_mean": kl.mean(0), "kl_sd": kl.std(0), "questions_mean": q.mean(0)}
        if all(s.hit_rate is not None for s in runs):
            out["hit_rate_mean"] = np.stack([s.hit_rate for s in runs]).mean(0)
            out["log_loss_mean"] = np.stack([s.log_loss for s in runs]).mean(0)
        if all(s.held_out_loss is not None for s in runs):
            ll = np.stack([s.held_out_loss for s in runs])
            out["held_out_log_loss_mean"] = ll.mean(0)
            out["held_out_log_loss_sd"] = ll.std(0)
        if all(s.seconds is not None for s in runs):
            out["seconds_mean"] = np.stack([s.seconds for s in runs]).mean(0)
        return out


def calibrate_tau(scores: Sequence[float], fraction: float = 0.5,
                  quantile: float | None = None) -> float:
    """tau = fraction x the best (lowest) score learner A's questions reached (the paper), or
    with a quantile the score that this share of A's questions reached or bettered."""
    if not scores:
        raise ValueError("calibration needs learner A to have asked at least one question")
    if quantile is not None:
        return float(np.quantile(np.asarray(scores, float), quantile))
    return fraction * float(np.min(scores))


def make_engine(task: Task, config: ExperimentConfig, rng: np.random.Generator) -> PosteriorEngine:
    if config.engine == "exact":
        return ExactEngine(task.memberships)
    return MonteCarloEngine(task.memberships, n_samples=config.n_samples, rng=rng)


def held_out_log_loss(model: TaskModel, demonstrations: list[list[int]]) -> float:
    """Mean -log p(a_t | a_{t-1}) over every action of the demonstrations (start included)."""
    start, trans = model.start_mean, model.transition_mean
    total, n = 0.0, 0
    for demo in demonstrations:
        total -= np.log(start[demo[0]])
        total -= np.log(trans[demo[:-1], demo[1:]]).sum()
        n += len(demo)
    return total / n


def ground_truth(task: Task, user, n: int, rng: np.random.Generator) -> TaskModel:
    """A passive learner with alpha = 1 trained on n demonstrations of the user."""
    truth = TaskModel(np.ones(task.k), np.ones((task.k, task.k)))
    for _ in range(n):
        truth.observe_demonstration(user.demonstrate(task, rng))
    return truth


def run_session(
    task: Task,
    truth: TaskModel,
    demonstrations: list[list[int]],
    learner: Learner,
    teacher,
    predictions: list[tuple[float, float]] | None = None,
    held_out: list[list[int]] | None = None,
    held_out_loss: list[float] | None = None,
    log: list[Asked] | None = None,
    seconds: list[float] | None = None,
) -> tuple[np.ndarray, np.ndarray, tuple[float, ...]]:
    """Play the demonstrations to the learner; returns (kl (D,), questions (D,), scores).

    predictions: if a list, each demonstration's (hit rate, mean log-loss) of the model's
    prediction of every action before it is counted is appended to it.
    held_out, held_out_loss: if given, the mean log-loss of the held-out demonstrations
    under the model after each demonstration is appended to held_out_loss.
    log: if a list, every question asked is appended to it (Asked).
    seconds: if a list, the teaching time up to the end of each demonstration is appended.
    """
    kl, asked, scores = [], [], []
    elapsed = 0.0

    def ask(turn, n: int, done: tuple[int, ...], ended: bool) -> None:
        nonlocal elapsed
        if turn.score is not None:
            scores.append(turn.score)
        answer = teacher.answer(turn.question)
        learner.answer(turn.question, answer)
        elapsed += answer_seconds(turn.question)
        if log is not None:
            log.append(Asked(n, done, ended, turn.question, answer))

    for n, demo in enumerate(demonstrations):
        learner.begin_demonstration()
        before = learner.questions_asked
        foreseen = []
        for step, action in enumerate(demo):
            if predictions is not None:
                foreseen.append(score_prediction(learner.model, learner.previous, action))
            turn = learner.observe(action)
            elapsed += TEACHING_SECONDS["action"]
            for more in range(learner.options.step_questions):
                if more:
                    turn = learner.follow_up()
                if turn.question is None:
                    break
                ask(turn, n, tuple(demo[:step + 1]), False)
        while (turn := learner.review()).question is not None:
            ask(turn, n, tuple(demo), True)
        kl.append(learner.model.kl_from(truth))
        asked.append(learner.questions_asked - before)
        if seconds is not None:
            seconds.append(elapsed)
        if predictions is not None and foreseen:
            predictions.append((float(np.mean([p.hit for p in foreseen])),
                                float(np.mean([p.log_loss for p in foreseen]))))
        if held_out and held_out_loss is not None:
            held_out_loss.append(held_out_log_loss(learner.model, held_out))
    return np.array(kl), np.array(asked), tuple(scores)


@dataclass(frozen=True)
class _Job:
    task: Task
    user: User
    others: tuple[User, ...]  # the other users, for a population prior
    user_index: int
    seed: int
    strategy: str
    tau: float | None
    config: ExperimentConfig


def _streams(seed: int, user_index: int) -> dict[str, np.random.SeedSequence]:
    """Independent, named random streams per (seed, user); learners get their own below."""
    root = np.random.SeedSequence(entropy=seed, spawn_key=(user_index,))
    # Children are fixed by their index: adding streams leaves the first three unchanged.
    truth, demos, sessions, held_out, earlier = root.spawn(5)
    return {"truth": truth, "demos": demos, "sessions": sessions, "held_out": held_out,
            "earlier": earlier}


def _world(job: _Job, streams) -> tuple[TaskModel, list[list[int]], list[list[int]], list]:
    """truth, demonstrations, held-out demonstrations, earlier people (each a demo list)."""
    task, user, cfg = job.task, job.user, job.config
    if isinstance(user, RecordedUser):
        split = np.random.default_rng(streams["truth"]).permutation(len(user.people))
        n_held = max(1, round(cfg.held_out_fraction * len(split)))
        held, rest = split[:n_held], split[n_held:]
        truth = TaskModel(np.ones(task.k), np.ones((task.k, task.k)))
        for i in rest:
            truth.observe_demonstration(user.recorded(task, i))
        order = np.random.default_rng(streams["demos"]).permutation(rest)
        if len(order) >= cfg.demonstrations:
            shown = order[:cfg.demonstrations]
        else:  # fewer people than demonstrations: they come round again
            shown = np.resize(order, cfg.demonstrations)
        demos = [user.recorded(task, i) for i in shown]
        earlier = [[user.recorded(task, i)] for i in order[cfg.demonstrations:]]
        return truth, demos, [user.recorded(task, i) for i in held], earlier
    truth = ground_truth(task, user, cfg.truth_demonstrations,
                         np.random.default_rng(streams["truth"]))
    demo_rng = np.random.default_rng(streams["demos"])
    demos = [user.demonstrate(task, demo_rng) for _ in range(cfg.demonstrations)]
    held_rng = np.random.default_rng(streams["held_out"])
    held = [user.demonstrate(task, held_rng) for _ in range(cfg.held_out_demonstrations)]
    earlier_rng = np.random.default_rng(streams["earlier"])
    earlier = [[o.demonstrate(task, earlier_rng) for _ in range(cfg.earlier_demonstrations)]
               for o in job.others]
    return truth, demos, held, earlier


def _run_job(job: _Job) -> SessionResult:
    task, user, cfg = job.task, job.user, job.config
    streams = _streams(job.seed, job.user_index)
    truth, demos, held_out, earlier = _world(job, streams)
    if cfg.population_prior:
        task = fit_population_prior(task, earlier).task
    # Each strategy gets the same child stream index, so P, A, R, T differ only by strategy.
    learner_ss, teacher_ss, engine_ss = streams["sessions"].spawn(3)
    engine = make_engine(task, cfg, np.random.default_rng(engine_ss))
    learner = Learner(
        task,
        engine,
        strategy=job.strategy,
        criterion=cfg.criterion,
        tau=job.tau if job.tau is not None else 0.0,
        alternate_families=cfg.alternate_families,
        options=cfg.options,
        rng=np.random.default_rng(learner_ss),
    )
    if cfg.teacher.kind == "expert":
        teacher = DeterministicTeacher(truth, task.memberships)
    else:
        teacher = NoisyTeacher(
            truth, task.memberships, np.random.default_rng(teacher_ss),
            slip_rate=cfg.teacher.slip_rate, dont_know_rate=cfg.teacher.dont_know_rate,
        )
    scored: list[tuple[float, float]] = []
    loss: list[float] = []
    log: list[Asked] = []
    seconds: list[float] = []
    kl, questions, scores = run_session(task, truth, demos, learner, teacher, scored,
                                        held_out, loss, log, seconds)
    hit_rate, log_loss = np.array(scored).T
    kinds: dict[str, int] = {}
    for a in log:
        kinds[str(a.question.kind)] = kinds.get(str(a.question.kind), 0) + 1
    return SessionResult(user.name, job.seed, job.strategy, kl, questions, scores,
                         hit_rate, log_loss, np.array(loss), np.array(seconds),
                         odd_counts(classify(task, truth, log)), kinds)


def run_experiment(
    task: Task,
    users: Sequence[User],
    config: ExperimentConfig,
    *,
    jobs: int = 1,
    progress: Callable[[SessionResult], None] | None = None,
) -> ExperimentResult:
    """Run every (seed, user, strategy) session; T runs last when its tau is calibrated."""
    for u in users:
        u.check(task)
    strategies = list(config.strategies)
    calibrating = "T" in strategies and config.tau is None
    first = [s for s in strategies if not (calibrating and s == "T")]
    if calibrating and "A" not in first:
        first.append("A")  # calibration needs A even if A is not reported

    def jobs_for(strats, tau):
        return [
            _Job(task, u, tuple(o for o in users if o is not u), n, seed, s, tau, config)
            for seed in config.seeds for n, u in enumerate(users) for s in strats
        ]

    # One pool of workers for both rounds, forked after the compiled kernels are loaded: a
    # worker's start is paid once.
    if jobs > 1:
        kernels.warm_up()
    with ProcessPoolExecutor(max_workers=jobs) if jobs > 1 else nullcontext() as pool:
        sessions = _run_all(jobs_for(first, config.tau), pool, progress)
        tau = config.tau
        if calibrating:
            tau = calibrate_tau(
                [x for s in sessions if s.strategy == "A" for x in s.best_scores],
                config.tau_fraction, config.tau_quantile,
            )
            sessions += _run_all(jobs_for(["T"], tau), pool, progress)
    sessions = [s for s in sessions if s.strategy in strategies]
    return ExperimentResult(config=replace(config), tau=tau, sessions=sessions)


def _run_all(job_list: list[_Job], pool: ProcessPoolExecutor | None, progress
             ) -> list[SessionResult]:
    """Every job, in this process without a pool; results in the jobs' order."""
    results: list[SessionResult] = []
    for res in map(_run_job, job_list) if pool is None else pool.map(_run_job, job_list):
        results.append(res)
        if progress:
            progress(res)
    return results


# -- the streams of one seed, for services that play a virtual user -----------------------


@dataclass(frozen=True)
class SeedStreams:
    """Independent named streams of one seed (fresh SeedSequences: use each once)."""

    truth: np.random.SeedSequence
    demos: np.random.SeedSequence
    learner: np.random.SeedSequence
    teacher: np.random.SeedSequence
    engine: np.random.SeedSequence


def seed_streams(seed: int) -> SeedStreams:
    """The experiment's streams for (seed, user index 0): truth, demos, then per session."""
    streams = _streams(seed, 0)
    learner, teacher, engine = streams["sessions"].spawn(3)
    return SeedStreams(streams["truth"], streams["demos"], learner, teacher, engine)


def virtual_truth(task: Task, user: VirtualUser, seed: int, demonstrations: int = 200
                  ) -> TaskModel:
    """The ground truth a virtual teacher answers from: a passive learner on `demonstrations`
    of `user`, drawn from seed_streams(seed).truth (the dashboard's KL uses the same)."""
    rng = np.random.default_rng(seed_streams(seed).truth)
    return ground_truth(task, user, demonstrations, rng)
