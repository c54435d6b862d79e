"""Numbers across machines (docs/numerics.md): how far another machine's rounding moves a
session's models, against the tolerance relearning allows."""

from __future__ import annotations

import math

import numpy as np
import pytest
from system_support import TASK_PATH, USER_PATH
from taskpref.schemas.files import load_task, load_user
from taskpref.services.capture.service import demonstrations
from taskpref.services.core import ExactEngine, portable
from taskpref.services.core.quadrature import Grid, default_grid
from taskpref.services.dialogue.answerers import VirtualTeacher
from taskpref.services.learner.service import LearnerConfig, new_learner
from taskpref.tools.recordings.relearn import TOLERANCE

SEED, DEMOS = 3, 30


def _off_by_a_bit(values: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A third of the values one unit in the last place up or down, as another CPU's log
    would leave them."""
    out = values.copy()
    pick = rng.random(out.size) < 1 / 3
    out[pick] = np.nextafter(out[pick], np.where(rng.random(pick.sum()) < 0.5, np.inf, -np.inf))
    return out


def _session(grid: Grid) -> tuple[np.ndarray, list[str]]:
    """Strategy A (a question at every step) over DEMOS demonstrations of the deli user."""
    task = load_task(TASK_PATH)
    user = load_user(USER_PATH, task)
    engine = ExactEngine(task.memberships, grid)
    learner = new_learner(task, LearnerConfig(strategy="A", engine="exact", seed=SEED), "s",
                          engine=engine)
    teacher = VirtualTeacher(task, user, SEED).teacher
    asked = []
    for demo in demonstrations(task, user, SEED, DEMOS):
        learner.begin_demonstration()
        for action in demo:
            turn = learner.observe(action)
            if turn.question is not None:
                asked.append(repr(turn.question))
                learner.answer(turn.question, teacher.answer(turn.question))
    alphas = np.concatenate([np.ravel(learner.model.start), np.ravel(learner.model.transitions)])
    return alphas, asked


@pytest.mark.slow
def test_another_cpus_rounding_moves_a_long_session_far_less_than_the_tolerance():
    grid = default_grid()
    rng = np.random.default_rng(1)
    other = Grid(x=grid.x, gl_weight=grid.gl_weight, log_x=_off_by_a_bit(grid.log_x, rng),
                 log_1mx=_off_by_a_bit(grid.log_1mx, rng), eps=grid.eps)
    assert not np.array_equal(other.log_x, grid.log_x)
    here, asked_here = _session(grid)
    there, asked_there = _session(other)
    assert len(asked_here) > 100 and asked_there == asked_here
    relative = np.abs(here - there) / np.maximum(here, there)
    # Measured 4.3e-14 on 2026-12-22: four orders of magnitude inside the tolerance.
    assert 0 < relative.max() < TOLERANCE / 1e3, relative.max()


def test_the_portable_functions_are_the_c_librarys_bit_for_bit():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-745, 710, 20_000), [0.0, -0.0, 1e-320, 709.9, 710.0, 1e308]])
    positive = np.abs(x) + 1e-300
    small = rng.uniform(-0.999999, 20.0, 20_000)
    for ours, theirs, values in ((portable.exp, math.exp, x), (portable.log, math.log, positive),
                                 (portable.log1p, math.log1p, small)):
        expected = np.array([_or_inf(theirs, v) for v in values])
        assert ours(values).tobytes() == expected.tobytes(), ours.__name__
    with np.errstate(all="raise"):  # no warning either
        assert portable.exp(1000.0) == np.inf and portable.log(0.0) == -np.inf
        assert np.isnan(portable.log(-1.0)) and portable.log1p(-1.0) == -np.inf
        assert np.isnan(portable.log1p(-2.0))
    assert portable.exp(np.float64(0.5)).shape == () and portable.log(np.ones((2, 3))).shape == (
        2, 3)
    out = np.empty((4, 6))[:, ::2]  # not contiguous: written all the same
    assert portable.exp(np.zeros((4, 3)), out=out) is out and np.all(out == 1.0)


def _or_inf(f, v: float) -> float:
    try:
        return f(v)
    except OverflowError:
        return math.inf


def test_the_grid_an_update_reads_is_made_of_the_c_librarys_logs():
    grid = default_grid()
    inner = slice(1, grid.n - 1)
    assert grid.log_gl_weight[inner].tobytes() == np.array(
        [math.log(w) for w in grid.gl_weight[inner]]).tobytes()
    # Nodes below 0.96 are made from x itself (above, from 1 - x, for precision).
    low = [n for n in range(1, grid.n - 1) if grid.x[n] < 0.95]
    assert len(low) > grid.n // 2
    assert [grid.log_x[n] for n in low] == [math.log(grid.x[n]) for n in low]
    assert [grid.log_1mx[n] for n in low] == [math.log1p(-grid.x[n]) for n in low]
