"""The simulation experiment (SPEC 7): ground truth, sessions, tau calibration, reproducibility."""

import math
from dataclasses import replace

import numpy as np
import pytest
from taskpref.schemas.files import default_task_path, default_user_paths, load_task, load_users
from taskpref.services.learner.core.exact_engine import ExactEngine
from taskpref.services.learner.core.experiment import (
    ExperimentConfig,
    TeacherConfig,
    calibrate_tau,
    ground_truth,
    run_experiment,
    run_session,
)
from taskpref.services.learner.core.learner import Learner
from taskpref.services.learner.core.teachers import DeterministicTeacher
from taskpref.services.learner.core.virtual_users import Do, VirtualUser

RECIPE = ("bread", "butter", "ham", "cheese", "serve")
CONFIG = ExperimentConfig(seeds=(0,), demonstrations=3, strategies=("P", "A", "T"))
SMALL = ExperimentConfig(seeds=(3,), demonstrations=1, strategies=("P", "A", "T"))


@pytest.fixture(scope="module")
def task():
    return load_task(default_task_path())


@pytest.fixture(scope="module")
def users(task):
    users = {u.name: u for u in load_users(default_user_paths(), task)}
    return [users["classic"], users["deli"]]


@pytest.fixture(scope="module")
def result(task, users):
    return run_experiment(task, users, CONFIG)


@pytest.fixture(scope="module")
def fixed_user():
    return VirtualUser("fixed", tuple(Do(a) for a in RECIPE))


def test_ground_truth_of_a_deterministic_user(task, fixed_user):
    truth = ground_truth(task, fixed_user, 200, np.random.default_rng(0))
    recipe = [task.index(a) for a in RECIPE]
    assert truth.start[recipe[0]] == 201 and truth.start.sum() == 209
    assert truth.start_mean[recipe[0]] == pytest.approx(201 / 209)
    for a, b in zip(recipe, recipe[1:], strict=False):
        assert truth.transitions[a, b] == 201
        assert truth.transition_mean[a, b] == pytest.approx(201 / 209)
        assert truth.transition_mean[a, b] > 0.95
    # Only the recipe's transitions were counted; unvisited rows stay uniform (alpha = 1).
    assert truth.transitions.sum() == 81 + 200 * (len(recipe) - 1)
    for row in set(range(task.k)) - set(recipe[:-1]):
        np.testing.assert_array_equal(truth.transitions[row], np.ones(task.k))


def test_ground_truth_ignores_the_task_prior(task, fixed_user):
    strong = type(task)(
        task.name, task.actions, task.end_action, task.memberships,
        start_prior=np.full(task.k, 50.0),
    )
    truth = ground_truth(strong, fixed_user, 10, np.random.default_rng(0))
    assert truth.start.sum() == task.k + 10


def test_run_session_counts_questions_per_demonstration(task, fixed_user):
    truth = ground_truth(task, fixed_user, 200, np.random.default_rng(0))
    demos = [fixed_user.demonstrate(task, np.random.default_rng(0)) for _ in range(2)]
    teacher = DeterministicTeacher(truth, task.memberships)
    engine = ExactEngine(task.memberships)
    for strategy, per_demo in (("P", 0), ("A", len(RECIPE) - 1)):
        learner = Learner(task, engine, strategy=strategy, rng=np.random.default_rng(0))
        kl, questions, scores = run_session(task, truth, demos, learner, teacher)
        assert kl.shape == questions.shape == (2,)
        np.testing.assert_array_equal(questions, [per_demo, per_demo])
        assert len(scores) == questions.sum()
        assert np.all(np.isfinite(kl)) and np.all(kl > 0)
        np.testing.assert_allclose(kl[-1], learner.model.kl_from(truth))
        assert kl[1] < kl[0]


def test_run_session_scores_each_actions_prediction(task, fixed_user):
    """A fixed recipe: the passive learner foresees nothing in its first demonstration (every
    row is still its prior) and all of it in the second (each row was seen once)."""
    truth = ground_truth(task, fixed_user, 200, np.random.default_rng(0))
    demos = [fixed_user.demonstrate(task, np.random.default_rng(0)) for _ in range(2)]
    learner = Learner(task, ExactEngine(task.memberships), strategy="P",
                      rng=np.random.default_rng(0))
    scored: list[tuple[float, float]] = []
    run_session(task, truth, demos, learner, DeterministicTeacher(truth, task.memberships),
                scored)
    (hit1, loss1), (hit2, loss2) = scored
    assert (hit1, hit2) == (0.0, 1.0)
    np.testing.assert_allclose(loss1, np.log(task.k))
    assert loss2 == pytest.approx(-np.log(2 / (task.k + 1)))  # (1 + 1) / (K + 1) each


def test_sessions_for_each_strategy_and_user(result, users):
    keys = sorted((s.strategy, s.user) for s in result.sessions)
    assert keys == sorted((s, u.name) for s in CONFIG.strategies for u in users)
    for s in result.sessions:
        assert s.seed == 0
        assert s.kl.shape == s.questions.shape == (3,)
        assert np.all(np.isfinite(s.kl)) and np.all(s.kl > 0)
    for user in users:
        assert len(result.of("P", user.name)) == 1
    curves = result.curves("A")
    assert all(v.shape == (3,) for v in curves.values())


def test_passive_asks_nothing_and_active_asks(result):
    for s in result.of("P"):
        np.testing.assert_array_equal(s.questions, np.zeros(3))
        assert s.best_scores == ()
    for s in result.of("A"):
        # At least bread, a spread and a meat before "serve" in both recipes.
        assert np.all(s.questions >= 3)
        assert len(s.best_scores) == s.questions.sum()


def test_tau_is_half_the_best_score_of_active(result):
    scores = [x for s in result.of("A") for x in s.best_scores]
    assert scores
    assert result.tau == pytest.approx(0.5 * min(scores), rel=1e-12)
    assert result.tau == calibrate_tau(scores)
    assert result.tau < 0
    for s in result.of("T"):
        assert all(x <= result.tau for x in s.best_scores)
        assert len(s.best_scores) == s.questions.sum()


def assert_same(first, second):
    assert first.tau == second.tau
    assert len(first.sessions) == len(second.sessions)
    for a, b in zip(first.sessions, second.sessions, strict=True):
        assert (a.user, a.strategy, a.seed) == (b.user, b.strategy, b.seed)
        np.testing.assert_array_equal(a.kl, b.kl)
        np.testing.assert_array_equal(a.questions, b.questions)
        assert a.best_scores == b.best_scores


@pytest.fixture(scope="module")
def small(task, users):
    """A short calibrated run on one user, the reference for reproducibility and jobs."""
    return run_experiment(task, users[:1], SMALL)


def test_experiment_is_reproducible(task, users, small):
    assert [s.strategy for s in small.sessions] == ["P", "A", "T"]
    assert_same(small, run_experiment(task, users[:1], SMALL))
    other = run_experiment(task, users[:1], replace(SMALL, seeds=(4,), strategies=("P",)))
    assert not np.array_equal(other.of("P")[0].kl, small.of("P")[0].kl)


def test_two_jobs_give_the_same_results(task, users, small):
    assert_same(small, run_experiment(task, users[:1], SMALL, jobs=2))


def test_questions_help_from_the_first_demonstration(result):
    # Same demonstrations for both learners: A differs from P only by its answered questions.
    for user in ("classic", "deli"):
        (p,), (a,) = result.of("P", user), result.of("A", user)
        assert a.kl[0] < p.kl[0]


def test_calibrate_tau():
    with pytest.raises(ValueError):
        calibrate_tau([])
    assert calibrate_tau([-1.0, -3.0, -2.0]) == -1.5
    assert calibrate_tau([-1.0, -3.0], fraction=0.25) == -0.75


def test_given_tau_is_used_as_is(task, users):
    config = ExperimentConfig(seeds=(0,), demonstrations=1, strategies=("T",), tau=-0.4)
    result = run_experiment(task, users[:1], config)
    assert result.tau == -0.4
    assert [s.strategy for s in result.sessions] == ["T"]
    (t,) = result.sessions
    assert t.questions.sum() > 0
    assert all(x <= -0.4 for x in t.best_scores)
    never = run_experiment(
        task, users[:1], ExperimentConfig(seeds=(0,), demonstrations=1, strategies=("T",),
                                          tau=-math.inf))
    assert never.tau == -math.inf
    np.testing.assert_array_equal(never.sessions[0].questions, [0])


def test_config_validation():
    for kw in (
        {"strategies": ("P", "X")},
        {"engine": "magic"},
        {"criterion": "luck"},
        {"demonstrations": 0},
        {"seeds": ()},
        {"tau_fraction": 0.0},
        {"tau_fraction": 1.5},
    ):
        with pytest.raises(ValueError):
            ExperimentConfig(**kw)
    with pytest.raises(ValueError):
        TeacherConfig(kind="oracle")
    with pytest.raises(ValueError):
        TeacherConfig(kind="expert", slip_rate=0.1)
