"""The simulation experiment (method §7): ground truth, sessions, tau, reproducibility."""

import math
from dataclasses import replace

import numpy as np
import pytest
from taskpref.schemas.files import default_user_paths, load_users
from taskpref.services.core.exact_engine import ExactEngine
from taskpref.services.core.learner import Learner, LearnerOptions
from taskpref.services.core.population import counts_of, fit_population_prior
from taskpref.services.sim.experiment import (
    ExperimentConfig,
    TeacherConfig,
    _Job,
    _streams,
    _world,
    calibrate_tau,
    ground_truth,
    held_out_log_loss,
    run_experiment,
    run_session,
)
from taskpref.services.sim.teachers import DeterministicTeacher
from taskpref.services.sim.virtual_users import Do, RecordedUser, VirtualUser
from tiers import slow

RECIPE = ("bread", "butter", "ham", "cheese", "serve")
CONFIG = ExperimentConfig(seeds=(0,), demonstrations=3, strategies=("P", "A", "T"))
SMALL = ExperimentConfig(seeds=(3,), demonstrations=1, strategies=("P", "A", "T"))


@pytest.fixture(scope="module")
def users(task):
    users = {u.name: u for u in load_users(default_user_paths(), task)}
    return [users["classic"], users["deli"]]


@pytest.fixture(scope="module")
@slow  # a whole experiment, every strategy on two users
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
    one = LearnerOptions(step_questions=1, review_questions=0)
    defaults = LearnerOptions()
    asked = defaults.step_questions * (len(RECIPE) - 1) + defaults.review_questions
    for strategy, options, per_demo in (("P", defaults, 0), ("A", one, len(RECIPE) - 1),
                                        ("A", defaults, asked)):
        learner = Learner(task, engine, strategy=strategy, options=options,
                          rng=np.random.default_rng(0))
        loss: list[float] = []
        kl, questions, scores = run_session(task, truth, demos, learner, teacher,
                                            held_out=demos, held_out_loss=loss)
        assert kl.shape == questions.shape == (2,) and len(loss) == 2
        np.testing.assert_allclose(loss[-1], held_out_log_loss(learner.model, demos))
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


@pytest.mark.processes  # a second job is a worker process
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
    assert calibrate_tau([-1.0, -3.0, -2.0, -4.0, -5.0], quantile=0.25) == -4.0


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
        {"tau_quantile": 1.0},
    ):
        with pytest.raises(ValueError):
            ExperimentConfig(**kw)
    with pytest.raises(ValueError):
        TeacherConfig(kind="oracle")
    with pytest.raises(ValueError):
        TeacherConfig(kind="expert", slip_rate=0.1)


# -- real people: recorded users, held-out log-loss, a population prior ----------------------


def orders_of_people(task, n):
    """n people with distinct recorded orders (so an order names its person)."""
    middle = [a for a in task.ids if a not in ("bread", "serve")]
    rng = np.random.default_rng(7)
    orders = set()
    while len(orders) < n:
        orders.add(("bread", *(middle[i] for i in rng.permutation(len(middle))[:4])))
    return RecordedUser("people", tuple(f"P{i:02d}" for i in range(n)), tuple(sorted(orders)))


def test_held_out_people_are_left_out_of_demonstrations_and_truth(task):
    user = orders_of_people(task, 30)
    config = ExperimentConfig(seeds=(0,), demonstrations=10, strategies=("P",))
    job = _Job(task, user, (), 0, 0, "P", None, config)
    truth, demos, held, earlier = _world(job, _streams(0, 0))
    assert len(held) == 6 and len(demos) == 10 and len(earlier) == 30 - 6 - 10
    shown = {tuple(d) for d in demos}
    assert len(shown) == 10  # each person at most once
    assert not shown & {tuple(h) for h in held}
    assert not {tuple(e[0]) for e in earlier} & ({tuple(h) for h in held} | shown)
    counts = counts_of(task.k, [user.recorded(task, i) for i in range(30)])
    counts -= counts_of(task.k, held)
    np.testing.assert_array_equal(truth.start, 1 + counts[0])
    np.testing.assert_array_equal(truth.transitions, 1 + counts[1:])


@pytest.mark.slow
def test_recorded_user_experiment_reports_log_loss(task):
    config = ExperimentConfig(seeds=(0, 1), demonstrations=4, strategies=("P", "A"))
    result = run_experiment(task, [orders_of_people(task, 20)], config)
    for strategy in ("P", "A"):
        loss = result.curves(strategy)["held_out_log_loss_mean"]
        assert np.all(np.isfinite(loss)) and loss.shape == (4,)
        # Everyone starts with the bread and ends with serve: better than uniform at once.
        assert np.all(loss < math.log(task.k))
    assert np.all(result.curves("P")["held_out_log_loss_mean"] > 0)


@pytest.mark.slow
def test_held_out_log_loss_of_a_sure_model_is_near_zero_and_uniform_is_log_k(task):
    recipe = [task.index(a) for a in RECIPE]
    uniform = ground_truth(task, VirtualUser("none", (Do("serve"),)), 0, np.random.default_rng(0))
    assert held_out_log_loss(uniform, [recipe]) == pytest.approx(math.log(task.k))
    sure = ground_truth(task, VirtualUser("fixed", tuple(Do(a) for a in RECIPE)), 10**6,
                        np.random.default_rng(0))
    assert 0 < held_out_log_loss(sure, [recipe]) < 1e-4


def test_population_prior_strength_follows_agreement(task):
    recipe = [task.index(a) for a in RECIPE]
    alike = [[recipe]] * 6
    fitted = fit_population_prior(task, alike)
    taken = [0] + [1 + a for a in recipe[:-1]]  # pi and the rows the recipe leaves
    assert np.all(fitted.strength[taken] == max(fitted.strengths))
    assert fitted.task.transition_prior[recipe[0], recipe[1]] > 10
    np.testing.assert_array_equal(fitted.task.transition_prior[recipe[-1]], np.ones(task.k))
    people = orders_of_people(task, 6)  # all start with bread, then go their own ways
    differ = fit_population_prior(task, [[people.recorded(task, i)] for i in range(6)])
    assert differ.strength[0] == max(differ.strengths)
    assert differ.strength[1 + recipe[0]] < max(differ.strengths)
    assert fit_population_prior(task, alike[:1]).task is task


def test_population_prior_starts_people_who_agree_close_to_the_truth(task, users):
    alike = RecordedUser("alike", tuple(f"P{i}" for i in range(20)), (RECIPE[:-1],) * 20)
    config = ExperimentConfig(seeds=(0,), demonstrations=2, strategies=("P",),
                              population_prior=True)
    plain = run_experiment(task, [alike], replace(config, population_prior=False))
    fitted = run_experiment(task, [alike], config)
    assert np.all(fitted.curves("P")["kl_mean"] < 0.5 * plain.curves("P")["kl_mean"])
    # Virtual users take the other users as earlier people.
    assert run_experiment(task, users, config).curves("P")["kl_mean"].shape == (2,)
