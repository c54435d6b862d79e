"""Choosing the question from a scored pool: the lowest score, the first one on ties."""

import numpy as np
from taskpref.services.core import Criterion, ExactEngine, Task, TaskModel, score_pool
from taskpref.services.core.questions import question_pool
from taskpref.services.core.selection import AS_GOOD, TIE, PoolScores


def _scores(values):
    return PoolScores(questions=[], scores=np.array(values, dtype=float), evaluations=[])


def test_the_lowest_score_wins():
    assert _scores([0.3, -0.2, -0.1, 0.0]).best() == 1


def test_scores_within_rounding_are_ties_and_the_first_is_asked():
    low = -0.47153667116
    # Rounding-level differences (as between questions symmetric under the model).
    assert _scores([0.1, low + 3e-15, low, low + 1e-15]).best() == 1
    # A real difference, far above the tie width, is not a tie.
    assert _scores([0.1, low + 1e-9, low]).best() == 2
    assert _scores([0.1, low + 0.5 * TIE, low]).best() == 1


def test_allowed_questions_and_non_finite_scores():
    s = _scores([-1.0, -0.5, -0.5])
    assert s.best(np.array([False, True, True])) == 1
    assert _scores([np.inf, np.inf]).best() == 0


def test_symmetric_questions_tie_and_the_first_in_the_pool_is_chosen():
    # A uniform row: every choice question about two other actions is the same question
    # up to relabelling, so they score the same and the first of them is asked.
    task = Task.synthetic(6)
    model = TaskModel.from_prior(task)
    pool = question_pool(task, 0, 1)
    scores = score_pool(model, pool, ExactEngine(task.memberships), Criterion.ENTROPY)
    fdq = [n for n, q in enumerate(pool) if q.kind == "FDQ"]
    spread = np.ptp(scores.scores[fdq])
    assert spread < 1e-12
    allowed = np.zeros(len(pool), bool)
    allowed[fdq] = True
    assert scores.best(allowed) == fdq[0]


def test_an_empty_pool_scores_nothing():
    task = Task.synthetic(4)
    scores = score_pool(TaskModel.from_prior(task), [], ExactEngine(task.memberships),
                        Criterion.ENTROPY)
    assert scores.scores.shape == (0,) and scores.evaluations == []


def test_a_preferred_question_is_taken_only_when_it_scores_as_well_as_the_best():
    """What relearning uses to follow a recording's choice among near-equal questions: the
    preferred question within AS_GOOD of the best is chosen; beyond it, or not allowed, or
    not in the pool, the best is."""
    task = Task.synthetic(4)
    pool = question_pool(task, 0, 1)[:3]
    low = -0.5

    def scored(values):
        return PoolScores(questions=pool, scores=np.array(values), evaluations=[])

    assert scored([low, low + 0.4 * AS_GOOD, 0.0]).best(prefer=pool[1]) == 1
    assert scored([low, low + 3 * AS_GOOD, 0.0]).best(prefer=pool[1]) == 0
    assert scored([low, low, 0.0]).best(np.array([True, False, True]), prefer=pool[1]) == 0
    elsewhere = next(q for q in question_pool(task, 1, 2) if q not in pool)
    assert scored([low, low, 0.0]).best(prefer=elsewhere) == 0
