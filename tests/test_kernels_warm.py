"""kernels.warm_up() loads (or compiles) every version of the compiled kernels a learner
uses, read-only arrays included: a service's session after it adds none (numba would compile
one in the session's first turn, on the first run after an install: docs/commands.md)."""

from __future__ import annotations

import numpy as np
import pytest
from taskpref.schemas.files import default_task_path, default_user_paths, load_task, load_users
from taskpref.services.core import kernels, portable
from taskpref.services.learner.config import LearnerConfig, new_learner
from taskpref.services.sim.experiment import ground_truth, run_session
from taskpref.services.sim.teachers import DeterministicTeacher


def _versions() -> dict[str, int]:
    """How many versions each kernel holds in this process (loaded or compiled)."""
    return {f"{m.__name__}.{n}": len(getattr(m, n).signatures) for m in (kernels, portable)
            for n in dir(m) if hasattr(getattr(m, n), "signatures")}


@pytest.mark.parametrize("strategy", ["A", "T"])
def test_a_learners_session_needs_no_kernel_warm_up_left_out(strategy):
    kernels.warm_up()
    before = _versions()
    assert any(before.values()), before  # the inner ones live inside their callers
    task = load_task(default_task_path())
    user = load_users(default_user_paths(), task)[0]
    rng = np.random.default_rng(1)
    truth = ground_truth(task, user, 200, rng)
    demos = [user.demonstrate(task, rng) for _ in range(2)]
    learner = new_learner(task, LearnerConfig(robot="warm", strategy=strategy), "s")
    run_session(task, truth, demos, learner, DeterministicTeacher(truth, task.memberships))
    assert learner.questions_asked > 0  # answers were folded in: the update kernels ran
    assert _versions() == before
