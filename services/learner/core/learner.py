"""Learners P, A, R and T (SPEC 6): watch each action, maybe ask, fold the answer in.

    learner = Learner(task, ExactEngine(task.memberships), strategy="T", tau=-0.29,
                      rng=np.random.default_rng(0))
    turn = learner.observe(task.index("bread"))     # passive update, then a question or none
    if turn.question is not None:
        reply = learner.answer(turn.question, "yes")  # model updated, robot's feedback line
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from .engine import PosteriorEngine, PosteriorError, QueryEvaluation
from .model import TaskModel
from .questions import DONT_KNOW, Question, question_pool
from .selection import Criterion, PoolScores, score_pool
from .task import Task
from .wording import APOLOGY_LINE, feedback_line, no_question_line

__all__ = ["Strategy", "Learner", "LearnerState", "Turn", "Reply", "PAPER_TAU"]

# The paper's threshold, tied to its memberships and its 9-action task.
PAPER_TAU = -0.29


class Strategy(StrEnum):
    PASSIVE = "P"
    ACTIVE = "A"
    RANDOM = "R"
    THRESHOLD = "T"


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
class LearnerState:
    """A learner's state beyond its task, engine and random streams: plain data, so that a
    service can store it and a restarted one continue bit for bit (`Learner.restore`).

    start_alpha (K,), transition_alpha (K, K): the model's Dirichlet parameters.
    previous: the action just done (None at the start of a demonstration).
    pending: the question waiting for its answer and p(r|q) over its answers, or None.
    """

    start_alpha: np.ndarray
    transition_alpha: np.ndarray
    previous: int | None
    questions_asked: int
    last_family: str | None
    pending: tuple[Question, QueryEvaluation] | None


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
    rng:       Generator for R's choices and the feedback lines.
    """

    def __init__(
        self,
        task: Task,
        engine: PosteriorEngine,
        *,
        strategy: Strategy | str = Strategy.ACTIVE,
        criterion: Criterion | str = Criterion.ENTROPY,
        tau: float = PAPER_TAU,
        alternate_families: bool = False,
        rng: np.random.Generator,
    ):
        self.task = task
        self.engine = engine
        self.strategy = Strategy(strategy)
        self.criterion = Criterion(criterion)
        self.tau = float(tau)
        self.alternate_families = alternate_families
        self.rng = rng
        self.model = TaskModel.from_prior(task)
        self.previous: int | None = None
        self.questions_asked = 0
        self._last_family: str | None = None
        self._pending: tuple[Question, QueryEvaluation] | None = None

    # -- the demonstration stream ---------------------------------------------------------

    def begin_demonstration(self) -> None:
        self.previous = None
        self._pending = None

    def observe(self, action: int) -> Turn:
        """Count the action (before any question about it), then choose what to ask."""
        if not 0 <= action < self.task.k:
            raise ValueError(f"action index {action} outside 0..{self.task.k - 1}")
        previous = self.previous
        self.model.observe(previous, action)
        # After the end action the next action starts a new demonstration.
        self.previous = None if self.task.is_end(action) else action
        self._pending = None
        pool = question_pool(self.task, previous, action)
        if self.strategy is Strategy.PASSIVE or not pool:
            return Turn(question=None)
        if self.strategy is Strategy.RANDOM:
            q = pool[int(self.rng.integers(len(pool)))]
            # Only p(r|q) is needed, to tell an expected answer from a surprising one.
            evaluation = self.engine.evaluate(
                self.model.row(q.row).copy(), [q.row_query()], fit=False, information=False
            )[0]
            return self._ask(q, evaluation, None, None, None)
        scores = score_pool(self.model, pool, self.engine, self.criterion)
        best = scores.best(self._allowed(pool))
        best_score = float(scores.scores[best])
        if self.strategy is Strategy.THRESHOLD and best_score > self.tau:
            return Turn(None, None, best_score, scores, line=no_question_line(self.rng))
        return self._ask(pool[best], scores.evaluations[best], best_score, best_score, scores)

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
            posterior = self.engine.update(row, question.row_query(), answer)
        except PosteriorError as exc:
            # The answer is kept out rather than folded in badly; the caller reports it.
            return Reply(answer, expected, feedback_line(expected, self.rng), False, str(exc))
        self.model.set_row(question.row, posterior)
        return Reply(answer, expected, feedback_line(expected, self.rng), updated=True)

    def predict_next(self) -> tuple[int, float]:
        """Most likely next action given what was just done, and its probability."""
        return self.model.predict_next(self.previous)

    @property
    def pending(self) -> Question | None:
        return None if self._pending is None else self._pending[0]

    def state(self) -> LearnerState:
        """Everything `restore` needs (the arrays are copies)."""
        return LearnerState(
            start_alpha=self.model.start.copy(),
            transition_alpha=self.model.transitions.copy(),
            previous=self.previous,
            questions_asked=self.questions_asked,
            last_family=self._last_family,
            pending=self._pending,
        )

    def restore(self, state: LearnerState) -> None:
        """Continue from `state` (its task must be this learner's)."""
        k = self.task.k
        start = np.array(state.start_alpha, dtype=float)
        transitions = np.array(state.transition_alpha, dtype=float)
        if start.shape != (k,) or transitions.shape != (k, k):
            raise ValueError(f"alphas must have shapes ({k},) and ({k}, {k}); got"
                             f" {start.shape} and {transitions.shape}")
        if state.previous is not None and not 0 <= state.previous < k:
            raise ValueError(f"previous action {state.previous} outside 0..{k - 1}")
        self.model = TaskModel(start, transitions)
        self.previous = state.previous
        self.questions_asked = int(state.questions_asked)
        self._last_family = state.last_family
        self._pending = state.pending

    # -- internals --------------------------------------------------------------------------

    def _allowed(self, pool: list[Question]) -> np.ndarray | None:
        if not self.alternate_families or self._last_family is None:
            return None
        allowed = np.array([q.family != self._last_family for q in pool])
        return allowed if allowed.any() else None

    def _ask(self, q, evaluation, score, best_score, scores) -> Turn:
        self._pending = (q, evaluation)
        self.questions_asked += 1
        self._last_family = q.family
        return Turn(question=q, score=score, best_score=best_score, scores=scores,
                    evaluation=evaluation)
