"""Numbers across machines (docs/numerics.md): how far another machine's rounding moves a
session's models, against the tolerance relearning allows."""

from __future__ import annotations

import numpy as np
from system_support import TASK_PATH, USER_PATH
from taskpref.schemas.files import load_task, load_user
from taskpref.services.capture.service import demonstrations
from taskpref.services.core import ExactEngine
from taskpref.services.core.quadrature import Grid, default_grid
from taskpref.services.dialogue.answerers import VirtualTeacher
from taskpref.services.learner.service import LearnerConfig, new_learner
from taskpref.tools.relearn import TOLERANCE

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
