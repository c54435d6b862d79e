"""Learners P, A, R and T (method §6): watch each action, maybe ask, fold the answer in.

    learner = Learner(task, ExactEngine(task.memberships), strategy="T", tau=-0.29,
                      rng=np.random.default_rng(0))
    turn = learner.observe(task.index("bread"))     # passive update, then a question or none
    if turn.question is not None:
        reply = learner.answer(turn.question, "yes")  # model updated, robot's feedback line

    watched = learner.watch(task.index("butter"))   # observe, with how the model foresaw it
    watched.prediction.hit, watched.summary.predicted_next   # ... and what it says after
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from .engine import PosteriorEngine, PosteriorError, QueryEvaluation
from .model import TaskModel
from .options import LearnerOptions
from .prediction import Prediction, score_prediction
from .questions import (
    DONT_KNOW,
    Question,
    question_pool,
    row_pool,
)
from .selection import PoolScores, score_pool
from .sensible import denies, done_before, moves_seen
from .strategies import DEFAULT_CRITERION, PAPER_TAU, Criterion, Strategy
from .task import Task
from .wording import APOLOGY_LINE, feedback_line, no_question_line

__all__ = [
    "Strategy", "Learner", "LearnerOptions", "LearnerState", "AnswerFactor", "Turn", "Reply",
    "Summary", "Watched", "PAPER_TAU",
]

# A factor is fitted again once its cavity holds this much more evidence (relative total
# alpha) than when it was last fitted: smaller changes move a site by little, and each fit is
# a full posterior evaluation.
REFINE_GROWTH = 0.1

@dataclass(frozen=True)
class AnswerFactor:
    """One answer kept as a factor: the question, the answer, and its site.

    site: (K,) what the factor adds to its row's alpha (answer_model "factors"; may be
          negative), or None when the answer was projected once ("project").
    mass: the total alpha of the cavity the site was last fitted on.
    """

    question: Question
    answer: str
    site: np.ndarray | None = None
    mass: float = 0.0


@dataclass(frozen=True)
class LearnerState:
    """A learner's state beyond its task, engine and random streams: plain data, so that a
    service can store it and a restarted one continue bit for bit (`Learner.restore`).

    start_alpha (K,), transition_alpha (K, K): the model's Dirichlet parameters (prior +
                     counts + answer sites).
    previous:        the action just done (None at the start of a demonstration).
    questions_asked: questions asked so far.
    last_family:     "FQ" or "DQ" of the last question asked (alternate_families), or None.
    pending:         the question waiting for its answer and p(r|q) over its answers, or None.
    done:            actions observed in this demonstration, in order (the one just done last).
    answers:         every answer taken in, in order, with its site.
    stale:           rows (None for pi) that took counts since their factors were refined.
    reviewed:        questions asked in review() since the last demonstration ended.
    """

    start_alpha: np.ndarray
    transition_alpha: np.ndarray
    previous: int | None
    questions_asked: int
    last_family: str | None
    pending: tuple[Question, QueryEvaluation] | None
    done: tuple[int, ...] = ()
    answers: tuple[AnswerFactor, ...] = ()
    stale: tuple[int | None, ...] = ()
    reviewed: int = 0


@dataclass
class _Working:
    """The mutable form of LearnerState that a learner works on."""

    model: TaskModel
    previous: int | None = None
    questions_asked: int = 0
    last_family: str | None = None
    done: list[int] = field(default_factory=list)
    answers: list[AnswerFactor] = field(default_factory=list)
    stale: list[int | None] = field(default_factory=list)
    reviewed: int = 0
    pending: tuple[Question, QueryEvaluation] | None = None


@dataclass(frozen=True)
class Turn:
    """What the learner does after one observed action.

    question:   the question to ask, or None.
    score:      its score (Delta H or -I), None when nothing was scored.
    best_score: the best score of the pool (what T compares with tau), None if not scored.
    scores:     every pool question's score, for dashboards (None if not scored).
    line:       what the robot says instead of asking, or None.
    """

    question: Question | None
    score: float | None = None
    best_score: float | None = None
    scores: PoolScores | None = None
    line: str | None = None
    evaluation: QueryEvaluation | None = None  # p(r|q) of the question asked


@dataclass(frozen=True)
class Summary:
    """What a model says at a glance.

    start_entropy, row_entropy: the Dirichlet entropy of pi, and of each row of T (K,).
    predicted_next, predicted_probability: the most likely next action after the one just
                  done (the first action at a demonstration's start), and its probability.
    """

    start_entropy: float
    row_entropy: np.ndarray
    predicted_next: int
    predicted_probability: float


@dataclass(frozen=True)
class Watched:
    """One action watched (`Learner.watch`).

    previous:   the action before it (None at a demonstration's start).
    prediction: how the model before the action foresaw it (docs/dashboard.md, "Prediction").
    turn:       what the learner does after it (`observe`).
    summary:    the model after it, and after the turn.
    """

    previous: int | None
    prediction: Prediction
    turn: Turn
    summary: Summary


@dataclass(frozen=True)
class Reply:
    """The learner's reaction to an answer: whether it expected it, and what it says.

    error: why the model could not take the answer in (it is then unchanged), or None.
    """

    answer: str
    expected: bool | None
    line: str
    updated: bool
    error: str | None = None


class Learner:
    """An online learner of a task model.

    task:      the task (actions, priors, memberships).
    engine:    posterior engine (ExactEngine or MonteCarloEngine).
    strategy:  P (passive), A (always ask q*), R (random question), T (ask q* if score <= tau).
    criterion: "entropy" (the paper's Delta H) or "mutual_information".
    tau:       T's threshold on the score (entropy: paper -0.29).
    alternate_families: alternate FQ and DQ between asked questions (the user study).
    options:   how answers are treated and which questions are considered; the defaults are
               the project's, LearnerOptions.paper() is the paper's learner.
    rng:       Generator for R's choices and the feedback lines.
    """

    def __init__(
        self,
        task: Task,
        engine: PosteriorEngine,
        *,
        strategy: Strategy | str = Strategy.ACTIVE,
        criterion: Criterion | str = DEFAULT_CRITERION,
        tau: float = PAPER_TAU,
        alternate_families: bool = False,
        options: LearnerOptions | None = None,
        rng: np.random.Generator,
    ):
        self.task = task
        self.engine = engine
        self.strategy = Strategy(strategy)
        self.criterion = Criterion(criterion)
        self.tau = float(tau)
        self.alternate_families = alternate_families
        self.options = options or LearnerOptions()
        self.rng = rng
        self._s = _Working(TaskModel.from_prior(task))
        self._repeatable = [a.repeatable for a in task.actions]
        self._answered_of: tuple[list | None, int, set[tuple]] = (None, 0, set())
        self._pools: dict[tuple[int | None, int], list[Question]] = {}
        # A question to ask rather than the best when the two score alike (PoolScores.best):
        # relearning sets it to the recorded one (docs/numerics.md, "Near ties").
        self.follow: Question | None = None

    # The state's parts, under the names callers have always used.
    model = property(lambda self: self._s.model,
                     lambda self, m: setattr(self._s, "model", m))
    previous = property(lambda self: self._s.previous,
                        lambda self, p: setattr(self._s, "previous", p))
    questions_asked = property(lambda self: self._s.questions_asked,
                               lambda self, n: setattr(self._s, "questions_asked", n))
    _last_family = property(lambda self: self._s.last_family,
                            lambda self, f: setattr(self._s, "last_family", f))
    # questions asked in review() since the last demonstration ended
    reviewed = property(lambda self: self._s.reviewed)
    _pending = property(lambda self: self._s.pending,
                        lambda self, p: setattr(self._s, "pending", p))

    # -- the demonstration stream ---------------------------------------------------------

    def begin_demonstration(self) -> None:
        self.refine()
        self._s.previous = None
        self._s.pending = None
        self._s.done = []
        self._s.reviewed = 0

    def observe(self, action: int) -> Turn:
        """Count the action (before any question about it), then choose what to ask."""
        if not 0 <= action < self.task.k:
            raise ValueError(f"action index {action} outside 0..{self.task.k - 1}")
        st = self._s
        previous = st.previous
        if previous is None:
            st.done = []
            st.reviewed = 0
        st.model.observe(previous, action)
        if previous not in st.stale:
            st.stale.append(previous)
        st.done.append(action)
        # After the end action the next action starts a new demonstration.
        st.previous = None if self.task.is_end(action) else action
        st.pending = None
        if self.task.is_end(action):
            self.refine()
        pool = self._sensible(self._pool(previous, action))
        if self.strategy is Strategy.PASSIVE or not pool:
            return Turn(question=None)
        return self._choose(pool)

    def watch(self, action: int, counts: TaskModel | None = None) -> Watched:
        """`observe(action)` with what someone watching the model sees: how the model
        foresaw the action (scored before it is counted), the turn, and the model after.

        counts: raw counts of the starts and transitions seen (no prior) to count the
                action in too, or None.
        """
        previous = self.previous
        prediction = score_prediction(self.model, previous, action)
        if counts is not None:
            counts.observe(previous, action)
        turn = self.observe(action)
        return Watched(previous, prediction, turn, self.summary())

    def follow_up(self) -> Turn:
        """Another question about the step just seen, after its first was answered.

        The pool is the step's, less what was answered; the caller keeps the count
        (step_questions per step). T asks only below tau, R at random, P never.
        """
        st = self._s
        st.pending = None
        if self.strategy is Strategy.PASSIVE or not st.done:
            return Turn(question=None)
        previous = st.done[-2] if len(st.done) > 1 else None
        pool = self._sensible(self._pool(previous, st.done[-1]))
        if not pool:
            return Turn(question=None)
        return self._choose(pool)

    def _choose(self, pool: list[Question]) -> Turn:
        """The turn on a step's pool (not empty): R at random, A the best score, T the best
        only below tau; questions looking back a step carry the context penalty."""
        if self.strategy is Strategy.RANDOM:
            return self._ask_at_random(pool)
        scores = score_pool(self.model, pool, self.engine, self.criterion)
        current = self._s.done[-1]
        return self._best_of(pool, scores, lambda: np.array(
            [q.row is not None and q.row != current for q in pool]))

    def review(self) -> Turn:
        """After a demonstration: the best question about any of its steps, or none.

        The pool is every question that was in context at some step of the demonstration
        just seen (less those already answered or below the plausibility floor), each
        penalised by context_penalty per step back from the last. Up to review_questions
        per demonstration; T asks only below tau, R picks at random, P never asks.
        """
        st, opts = self._s, self.options
        st.pending = None
        if self.strategy is Strategy.PASSIVE or st.reviewed >= opts.review_questions:
            return Turn(question=None)
        back = self._review_pool()
        pool = self._sensible(list(back), review=True)
        if not pool:
            return Turn(question=None)
        if self.strategy is Strategy.RANDOM:
            st.reviewed += 1
            return self._ask_at_random(pool)
        scores = score_pool(self.model, pool, self.engine, self.criterion)
        turn = self._best_of(pool, scores, lambda: np.array([back[q] for q in pool], float))
        if turn.question is not None:
            st.reviewed += 1
        return turn

    def _best_of(self, pool: list[Question], scores: PoolScores,
                 steps_back: Callable[[], np.ndarray]) -> Turn:
        """A's or T's turn on a scored pool: each score raised by context_penalty per step
        back from the step in context (steps_back(): (Q,)), the best allowed question asked,
        T's only below tau, and neither's unless it scores at most -min_gain."""
        if self.options.context_penalty:
            scores = replace(scores, scores=scores.scores
                             + self.options.context_penalty * steps_back())
        allowed = self._allowed(pool, scores)
        if allowed is not None and not allowed.any():
            return Turn(None, None, None, scores)
        best = scores.best(allowed, prefer=self.follow)
        best_score = float(scores.scores[best])
        if (self.strategy is Strategy.THRESHOLD and best_score > self.tau
                or self.options.min_gain and best_score > -self.options.min_gain):
            return Turn(None, None, best_score, scores, line=no_question_line(self.rng))
        return self._ask(pool[best], scores.evaluations[best], best_score, best_score, scores)

    def _review_pool(self) -> dict[Question, int]:
        """The question phase's pool, each question with the steps its context lies behind
        the last: every question in context at a step of the demonstration ("context"), or
        every question about every row and the start ("rows"; a row the demonstration did
        not reach lies a whole demonstration back)."""
        st = self._s
        back: dict[Question, int] = {}
        steps = len(st.done)
        if self.options.scope == "rows":
            last = {a: t for t, a in enumerate(st.done)}
            # Rows this person's demonstrations reached (their alpha grew past the prior's).
            prior = self.task.transition_prior.sum(axis=1)
            reached = st.model.transitions.sum(axis=1) >= prior + 0.5
            rows = [None] + [r for r in range(self.task.k)
                             if not self.task.is_end(r) and (reached[r] or r in last)]
            for row in rows:
                behind = steps - 1 if row is None else steps - 1 - last.get(row, -1)
                for q in self._row_pool(row):
                    back[q] = behind
            return back
        for t, action in enumerate(st.done):
            previous = st.done[t - 1] if t else None
            for q in self._pool(previous, action):
                back[q] = steps - 1 - t  # later steps overwrite: the nearest context counts
        return back

    def answer(self, question: Question, answer: str) -> Reply:
        """Fold an answer to the pending question into the model."""
        if self._pending is None or self._pending[0] != question:
            raise ValueError("no such pending question: it was never asked, expired or answered")
        if answer not in question.answers:
            accepted = ", ".join(question.answers)
            raise ValueError(f"{question.kind} accepts {accepted}; got {answer!r}")
        _, evaluation = self._pending
        self._pending = None
        if answer == DONT_KNOW:
            return Reply(answer, None, APOLOGY_LINE, updated=False)
        row = self.model.row(question.row).copy()
        expected = evaluation.answers[int(np.argmax(evaluation.probability))] == answer
        try:
            posterior = self._weighted(row, self.engine.update(row, question.row_query(), answer))
        except PosteriorError as exc:
            # The answer is kept out rather than folded in badly; the caller reports it.
            return Reply(answer, expected, feedback_line(expected, self.rng), False, str(exc))
        self.model.set_row(question.row, posterior)
        site = posterior - row if self.options.answer_model == "factors" else None
        self._s.answers.append(AnswerFactor(question, answer, site, float(row.sum())))
        return Reply(answer, expected, feedback_line(expected, self.rng), updated=True)

    def refine(self) -> None:
        """Refine every answer factor against the counts seen since (one EP sweep).

        Each factor's site is taken out of its row (the cavity), the answer's membership is
        projected onto the cavity again, and the new site is what that projection adds. A
        factor whose cavity is not a proper Dirichlet, or whose projection fails, keeps its
        site. Only rows that took counts since are refined, and only factors whose cavity
        grew by REFINE_GROWTH since their last fit; nothing happens with answer_model
        "project".
        """
        st = self._s
        if not st.stale or self.options.answer_model != "factors":
            st.stale = []
            return
        stale, st.stale = set(st.stale), []
        for n, factor in enumerate(st.answers):
            q = factor.question
            if q.row not in stale:
                continue
            row = st.model.row(q.row)
            cavity = row - factor.site
            if not np.all(cavity > 0) or cavity.sum() < factor.mass * (1 + REFINE_GROWTH):
                continue
            try:
                posterior = self._weighted(
                    cavity, self.engine.update(cavity.copy(), q.row_query(), factor.answer))
            except PosteriorError:
                continue
            if not (np.all(np.isfinite(posterior)) and np.all(posterior > 0)):
                continue
            st.model.set_row(q.row, posterior)
            st.answers[n] = AnswerFactor(q, factor.answer, posterior - cavity,
                                         float(cavity.sum()))

    def predict_next(self) -> tuple[int, float]:
        """Most likely next action given what was just done, and its probability."""
        return self.model.predict_next(self.previous)

    def summary(self) -> Summary:
        """The model's entropies and its prediction of the next action."""
        h_start, h_rows = self.model.entropies()
        predicted, p = self.predict_next()
        return Summary(h_start, h_rows, predicted, p)

    @property
    def pending(self) -> Question | None:
        return None if self._pending is None else self._pending[0]

    def state(self) -> LearnerState:
        """Everything `restore` needs (the arrays are copies)."""
        st = self._s
        return LearnerState(
            start_alpha=st.model.start.copy(),
            transition_alpha=st.model.transitions.copy(),
            previous=st.previous,
            questions_asked=st.questions_asked,
            last_family=st.last_family,
            pending=st.pending,
            done=tuple(st.done),
            answers=tuple(st.answers),
            stale=tuple(st.stale),
            reviewed=st.reviewed,
        )

    def restore(self, state: LearnerState) -> None:
        """Continue from `state` (its task must be this learner's)."""
        k = self.task.k
        start = np.array(state.start_alpha, dtype=float)
        transitions = np.array(state.transition_alpha, dtype=float)
        if start.shape != (k,) or transitions.shape != (k, k):
            raise ValueError(f"alphas must have shapes ({k},) and ({k}, {k}); got"
                             f" {start.shape} and {transitions.shape}")
        for name, actions in (("previous action", [state.previous]), ("done", state.done)):
            bad = [a for a in actions if a is not None and not 0 <= a < k]
            if bad:
                raise ValueError(f"{name} {bad[0]} outside 0..{k - 1}")
        for f in state.answers:
            if f.site is not None and np.shape(f.site) != (k,):
                raise ValueError(f"answer site must have shape ({k},), got {np.shape(f.site)}")
        self._answered_of = (None, 0, set())
        self._s = _Working(
            model=TaskModel(start, transitions),
            previous=state.previous,
            questions_asked=int(state.questions_asked),
            last_family=state.last_family,
            done=list(state.done),
            answers=list(state.answers),
            stale=list(state.stale),
            reviewed=int(state.reviewed),
            pending=state.pending,
        )

    # -- internals --------------------------------------------------------------------------

    def _weighted(self, before: np.ndarray, projected: np.ndarray) -> np.ndarray:
        """The projection's shift kept at answer_weight (a convex mix: stays positive)."""
        w = self.options.answer_weight
        if w == 1.0 or self.options.answer_model != "factors":
            return projected
        return before + w * (projected - before)

    def _sensible(self, pool: list[Question], review: bool = False) -> list[Question]:
        """The pool without what a person would find odd or was already asked
        (services/core/sensible.py): answered already (the same question of its row, in
        whichever words), offering an action done before the step it asks about, or
        offering only moves below the plausibility floor that this demonstration did not
        make.

        review: the demonstration is over (a row it did not reach is about no step of it).
        """
        opts, st = self.options, self._s
        if not pool or not (opts.skip_answered or opts.skip_done or opts.plausibility_floor):
            return pool
        answered = self._answered() if opts.skip_answered else set()
        before: dict[int | None, set[int]] = {}
        seen = moves_seen(st.done) if opts.plausibility_floor else set()
        means: dict[int | None, np.ndarray] = {}
        kept = []
        for q in pool:
            if answered and q.content in answered:
                continue
            if opts.skip_done:
                if q.row not in before:
                    before[q.row] = done_before(self.task, st.done, q.row, review)
                if any(a in before[q.row] for a in q.named):
                    continue
            if opts.plausibility_floor:
                if q.row not in means:
                    means[q.row] = self.model.row(q.row) / self.model.row(q.row).sum()
                mean = means[q.row]
                if all(mean[a] < opts.plausibility_floor and (q.row, a) not in seen
                       for a in q.named):
                    continue
            kept.append(q)
        return kept

    def _answered(self) -> set[tuple]:
        """The questions answered so far: grown as answers come (refine() replaces a factor
        by one of the same question), made again when the answers list is another."""
        answers = self._s.answers
        seen, count, questions = self._answered_of
        if seen is not answers or count > len(answers):
            seen, count, questions = answers, 0, set()
        questions.update(f.question.content for f in answers[count:])
        self._answered_of = (answers, len(answers), questions)
        return questions

    def _row_pool(self, row: int | None) -> list[Question]:
        """row_pool(task, row), built once per row (a copy)."""
        key = ("row", row)
        pool = self._pools.get(key)
        if pool is None:
            pool = self._pools[key] = row_pool(self.task, row, self.options.vocabulary)
        return list(pool)

    def _pool(self, previous: int | None, current: int) -> list[Question]:
        """question_pool(task, previous, current), built once per context (a copy)."""
        pool = self._pools.get((previous, current))
        if pool is None:
            pool = self._pools[(previous, current)] = question_pool(
                self.task, previous, current, self.options.vocabulary)
        return list(pool)

    def _allowed(self, pool: list[Question], scores: PoolScores) -> np.ndarray | None:
        """Which scored questions may be asked (None: all): with denial_risk below 1 none
        whose answers that would deny a move of this demonstration are likelier than it;
        with alternate_families the other family, if the pool has it."""
        allowed = None
        if self.options.denial_risk < 1.0:
            seen = moves_seen(self._s.done)
            allowed = np.array([_denial_risk(q, e, seen) <= self.options.denial_risk
                                for q, e in zip(pool, scores.evaluations, strict=True)])
        if not self.alternate_families or self._last_family is None:
            return allowed
        family = np.array([q.family != self._last_family for q in pool])
        if allowed is not None:
            family &= allowed
        return family if family.any() else allowed

    def _ask_at_random(self, pool: list[Question]) -> Turn:
        """Learner R: a question of the pool drawn at random."""
        q = pool[int(self.rng.integers(len(pool)))]
        # Only p(r|q) is needed, to tell an expected answer from a surprising one.
        evaluation = self.engine.evaluate(
            self.model.row(q.row).copy(), [q.row_query()], fit=False, information=False
        )[0]
        return self._ask(q, evaluation, None, None, None)

    def _ask(self, q, evaluation, score, best_score, scores) -> Turn:
        self._pending = (q, evaluation)
        self.questions_asked += 1
        self._last_family = q.family
        return Turn(question=q, score=score, best_score=best_score, scores=scores,
                    evaluation=evaluation)


def _denial_risk(q: Question, evaluation: QueryEvaluation, seen: set) -> float:
    """p(r|q) of the answers that would deny a move of this demonstration."""
    if not seen or not any((q.row, a) in seen for a in q.named):
        return 0.0
    return float(sum(p for r, p in zip(evaluation.answers, evaluation.probability, strict=True)
                     if denies(q, r, seen)))
