"""Simulated teachers (method §7) and virtual users (stochastic recipe generators)."""

import itertools
from collections import Counter

import numpy as np
import pytest
from taskpref.schemas.files import default_user_paths, load_users
from taskpref.services.core.memberships import CHOICE_ANSWERS
from taskpref.services.core.model import TaskModel
from taskpref.services.core.questions import DONT_KNOW, Kind, Question, question_pool
from taskpref.services.core.task import Action, Task
from taskpref.services.sim.experiment import ground_truth
from taskpref.services.sim.teachers import (
    DeterministicTeacher,
    NoisyTeacher,
    answer_weights,
)
from taskpref.services.sim.virtual_users import AnyOrder, Do, Maybe, OneOf, VirtualUser

N_DRAWS = 4000  # demonstrations per frequency check
N_ANSWERS = 1500  # teacher answers per frequency check


@pytest.fixture(scope="module")
def users(task):
    return load_users(default_user_paths(), task)


# -- the method §3 memberships, written out independently of the code ------------------------


def sigma(z):
    return 1.0 / (1.0 + np.exp(-z))


def m_frequency(adverb, p):
    never = 1.0 - sigma((p - 0.07) / 0.015)
    always = sigma((p - 0.85) / 0.025)
    return {"never": never, "always": always,
            "sometimes": float(np.clip(1.0 - never - always, 0.0, 1.0))}[adverb]


def m_choice(p1, p2):
    """(either, first, second, neither) of method §3."""
    h1, h2 = sigma((p1 - 0.15) / 0.02), sigma((p2 - 0.15) / 0.02)
    return np.array([h1 * h2, h1 * (1 - h2), (1 - h1) * h2, (1 - h1) * (1 - h2)])


def truth_with_row(task, row, probabilities):
    """A truth model whose row (None = pi) has these posterior means; others uniform."""
    probabilities = np.asarray(probabilities, float)
    assert probabilities.shape == (task.k,) and abs(probabilities.sum() - 1) < 1e-12
    truth = TaskModel(np.ones(task.k), np.ones((task.k, task.k)))
    truth.row(row)[:] = 1e6 * probabilities
    np.testing.assert_allclose(
        truth.start_mean if row is None else truth.transition_mean[row], probabilities,
        rtol=1e-12,
    )
    return truth


def row_with(task, p_first, p_second=None):
    """Probabilities with p_first on action 1 (and p_second on 2), the rest spread on 3.."""
    p = np.zeros(task.k)
    p[1] = p_first
    if p_second is not None:
        p[2] = p_second
    rest = list(range(3 if p_second is not None else 2, task.k))
    p[rest] = (1.0 - p.sum()) / len(rest)
    return p


FQ_PROBABILITIES = [0.001, 0.03, 0.06, 0.069, 0.072, 0.1, 0.3, 0.5, 0.8, 0.84, 0.86, 0.9, 0.99]


@pytest.mark.parametrize("row", [None, 0])
def test_deterministic_teacher_frequency_questions(task, row):
    kind = Kind.SFQ if row is None else Kind.FFQ
    answers = Counter()
    for p in FQ_PROBABILITIES:
        truth = truth_with_row(task, row, row_with(task, p))
        teacher = DeterministicTeacher(truth, task.memberships)
        for adverb in task.adverbs:
            q = Question(kind, pre=row, post=1, adverb=adverb)
            m = m_frequency(adverb, p)
            assert abs(m - 0.5) > 1e-6, "test point too close to the decision boundary"
            got = teacher.answer(q)
            assert got == ("yes" if m >= 0.5 else "no"), (adverb, p, m)
            answers[adverb, got] += 1
            np.testing.assert_allclose(
                answer_weights(q, truth, task.memberships), [m, 1 - m], atol=1e-9
            )
    assert all(answers[f, a] > 0 for f in task.adverbs for a in ("yes", "no")), answers


CHOICE_POINTS = [
    ((0.5, 0.4), "either"),
    ((0.6, 0.01), "first"),
    ((0.3, 0.12), "first"),
    ((0.01, 0.6), "second"),
    ((0.14, 0.17), "second"),
    ((0.01, 0.02), "neither"),
    ((0.12, 0.13), "neither"),
    ((0.16, 0.18), "either"),
]


@pytest.mark.parametrize("row", [None, 0])
def test_deterministic_teacher_choice_questions(task, row):
    kind = Kind.SDQ if row is None else Kind.FDQ
    for (p1, p2), expected in CHOICE_POINTS:
        truth = truth_with_row(task, row, row_with(task, p1, p2))
        teacher = DeterministicTeacher(truth, task.memberships)
        m = m_choice(p1, p2)
        assert CHOICE_ANSWERS[int(np.argmax(m))] == expected
        assert teacher.answer(Question(kind, pre=row, choices=(1, 2))) == expected
        # The worded order of the two choices is respected.
        swapped = {"first": "second", "second": "first"}.get(expected, expected)
        assert teacher.answer(Question(kind, pre=row, choices=(2, 1))) == swapped
        np.testing.assert_allclose(
            answer_weights(Question(kind, pre=row, choices=(1, 2)), truth, task.memberships),
            m, atol=1e-9,
        )


@pytest.fixture(scope="module")
def classic_truth(task, users):
    classic = next(u for u in users if u.name == "classic")
    return ground_truth(task, classic, 200, np.random.default_rng(1))


def all_questions(task):
    """Every distinct question of every context, in a fixed order."""
    return list(dict.fromkeys(
        q for previous in (None, *range(task.k)) for current in range(task.k)
        for q in question_pool(task, previous, current)
    ))


def test_noisy_teacher_without_noise_is_the_expert(task, classic_truth):
    expert = DeterministicTeacher(classic_truth, task.memberships)
    noisy = NoisyTeacher(classic_truth, task.memberships, np.random.default_rng(0),
                         slip_rate=0.0, sample=False)
    questions = all_questions(task)
    answers = [expert.answer(q) for q in questions]
    assert [noisy.answer(q) for q in questions] == answers
    assert len(set(answers)) >= 4, "the truth should give varied answers"


def test_dont_know_rate_one(task, classic_truth):
    for sample in (True, False):
        teacher = NoisyTeacher(classic_truth, task.memberships, np.random.default_rng(0),
                               dont_know_rate=1.0, sample=sample)
        assert {teacher.answer(q) for q in all_questions(task)} == {DONT_KNOW}


def test_slip_rate_one_never_gives_the_experts_answer(task, classic_truth):
    expert = DeterministicTeacher(classic_truth, task.memberships)
    teacher = NoisyTeacher(classic_truth, task.memberships, np.random.default_rng(0),
                           slip_rate=1.0, sample=False)
    for q in all_questions(task):
        got = teacher.answer(q)
        assert got != expert.answer(q) and got in q.answers[:-1], q
        if q.is_frequency:
            assert {got, expert.answer(q)} == {"yes", "no"}


def test_noisy_teacher_rejects_bad_rates(task, classic_truth):
    for kw in ({"slip_rate": -0.1}, {"slip_rate": 1.5}, {"dont_know_rate": 2.0}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            NoisyTeacher(classic_truth, task.memberships, np.random.default_rng(0), **kw)


def frequencies(draws, answers):
    counts = Counter(draws)
    assert set(counts) <= set(answers)
    return np.array([counts[a] for a in answers]) / len(draws)


def assert_frequencies(observed, probabilities, n):
    sd = np.sqrt(probabilities * (1 - probabilities) / n)
    assert np.all(np.abs(observed - probabilities) <= 4 * sd + 1e-12), (observed, probabilities)


def test_sampling_teacher_frequencies_match_memberships(task):
    # An FQ whose "always" membership is near 1/2.
    p = 0.855
    truth = truth_with_row(task, 0, row_with(task, p))
    q = Question(Kind.FFQ, pre=0, post=1, adverb="always")
    m = m_frequency("always", p)
    assert 0.3 < m < 0.8
    teacher = NoisyTeacher(truth, task.memberships, np.random.default_rng(3), sample=True)
    observed = frequencies([teacher.answer(q) for _ in range(N_ANSWERS)], ("yes", "no"))
    assert_frequencies(observed, np.array([m, 1 - m]), N_ANSWERS)

    # A DQ whose four answers all have sizeable weight.
    p1, p2 = 0.15, 0.16
    truth = truth_with_row(task, 0, row_with(task, p1, p2))
    q = Question(Kind.FDQ, pre=0, choices=(1, 2))
    m = m_choice(p1, p2)
    assert np.all(m > 0.1)
    teacher = NoisyTeacher(truth, task.memberships, np.random.default_rng(4), sample=True)
    observed = frequencies([teacher.answer(q) for _ in range(N_ANSWERS)], CHOICE_ANSWERS)
    assert_frequencies(observed, m / m.sum(), N_ANSWERS)


def test_sampling_teacher_with_dont_know_rate(task):
    truth = truth_with_row(task, 0, row_with(task, 0.5))
    q = Question(Kind.FFQ, pre=0, post=1, adverb="sometimes")
    teacher = NoisyTeacher(truth, task.memberships, np.random.default_rng(5), dont_know_rate=0.2)
    answers = [teacher.answer(q) for _ in range(N_ANSWERS)]
    observed = frequencies(answers, ("yes", "no", DONT_KNOW))
    m = m_frequency("sometimes", 0.5)
    assert_frequencies(observed, np.array([0.8 * m, 0.8 * (1 - m), 0.2]), N_ANSWERS)


# -- virtual users ------------------------------------------------------------------------


def ids_of(task, demo):
    return [task.ids[a] for a in demo]


def draws(task, user, seed=0, n=N_DRAWS):
    rng = np.random.default_rng(seed)
    return [ids_of(task, user.demonstrate(task, rng)) for _ in range(n)]


def within(count, n, p, sds=3.0):
    return abs(count / n - p) <= sds * np.sqrt(p * (1 - p) / n)


def test_do_steps_are_a_fixed_sequence(task):
    user = VirtualUser("fixed", (Do("bread"), Do("mayo"), Do("ham"), Do("serve")))
    rng = np.random.default_rng(0)
    for _ in range(20):
        demo = user.demonstrate(task, rng)
        assert ids_of(task, demo) == ["bread", "mayo", "ham", "serve"]
        assert all(isinstance(a, int) for a in demo)


def test_end_action_is_appended_once(task):
    user = VirtualUser("open", (Do("bread"), Do("ham")))
    assert ids_of(task, user.demonstrate(task, np.random.default_rng(0))) == [
        "bread", "ham", "serve",
    ]
    user = VirtualUser("maybe-serve", (Do("bread"), Maybe("serve", 0.5)))
    for demo in draws(task, user, n=50):
        assert demo == ["bread", "serve"]
    no_end = Task("plain", tuple(Action(i, i.title(), f"do {i}", f"doing {i}") for i in "xyz"))
    user = VirtualUser("plain", (Do("x"), Do("y")))
    assert ids_of(no_end, user.demonstrate(no_end, np.random.default_rng(0))) == ["x", "y"]


def test_maybe_frequency(task):
    user = VirtualUser("m", (Do("bread"), Maybe("tomato", 0.3), Do("serve")))
    demos = draws(task, user)
    with_tomato = sum(d == ["bread", "tomato", "serve"] for d in demos)
    assert with_tomato + sum(d == ["bread", "serve"] for d in demos) == len(demos)
    assert within(with_tomato, len(demos), 0.3)
    assert not within(with_tomato, len(demos), 0.35)


def test_one_of_weights_and_probability(task):
    user = VirtualUser("o", (Do("bread"), OneOf(("ham", "salami"), (0.7, 0.3))))
    demos = draws(task, user)
    assert all(len(d) == 3 and d[1] in ("ham", "salami") for d in demos)
    assert within(sum(d[1] == "ham" for d in demos), len(demos), 0.7)

    user = VirtualUser("u", (OneOf(("butter", "mayo", "ham")),))
    counts = Counter(d[0] for d in draws(task, user, seed=1))
    assert all(within(counts[a], N_DRAWS, 1 / 3) for a in ("butter", "mayo", "ham")), counts

    user = VirtualUser("p", (Do("bread"), OneOf(("ham", "salami"), (1.0, 0.0), p=0.4)))
    demos = draws(task, user, seed=2)
    assert {tuple(d) for d in demos} == {("bread", "ham", "serve"), ("bread", "serve")}
    assert within(sum(len(d) == 3 for d in demos), len(demos), 0.4)


def test_any_order_permutations_and_inclusion(task):
    acts = ("cheese", "lettuce", "tomato")
    user = VirtualUser("a", (Do("bread"), AnyOrder(acts)))
    demos = draws(task, user)
    orders = Counter(tuple(d[1:4]) for d in demos)
    assert set(orders) == set(itertools.permutations(acts))
    assert all(within(c, N_DRAWS, 1 / 6) for c in orders.values()), orders
    assert all(d[0] == "bread" and d[-1] == "serve" and len(d) == 5 for d in demos)

    user = VirtualUser("b", (AnyOrder(("ham", "cheese"), (1.0, 0.25)),))
    demos = draws(task, user, seed=1)
    assert all("ham" in d for d in demos)
    with_cheese = [d for d in demos if "cheese" in d]
    assert within(len(with_cheese), N_DRAWS, 0.25)
    first = sum(d[0] == "cheese" for d in with_cheese)
    assert within(first, len(with_cheese), 0.5)


def test_check_rejects_unknown_actions_naming_the_step(task):
    good = VirtualUser("good", (Do("bread"), Maybe("ham", 0.2)))
    good.check(task)
    cases = [
        ((Do("bread"), Do("jam")), "step 2", "jam"),
        ((Maybe("peanut", 0.5),), "step 1", "peanut"),
        ((Do("bread"), Do("ham"), OneOf(("ham", "tofu"))), "step 3", "tofu"),
        ((AnyOrder(("cheese", "egg")),), "step 1", "egg"),
    ]
    for steps, where, bad in cases:
        user = VirtualUser("wrong", steps)
        with pytest.raises(ValueError) as info:
            user.check(task)
        message = str(info.value)
        assert where in message and repr(bad) in message and "wrong" in message, message


def test_check_rejects_bad_probabilities(task):
    for steps in (
        (Maybe("ham", 1.5),),
        (Do("bread"), OneOf(("ham", "salami"), p=-0.1)),
        (OneOf(("ham", "salami"), (1.0,)),),
        (AnyOrder(("ham", "cheese"), (0.5, 2.0)),),
    ):
        with pytest.raises(ValueError, match=f"step {len(steps)}"):
            VirtualUser("bad", steps).check(task)


def test_shipped_users(task, users):
    assert len(users) == 4
    for user in users:
        user.check(task)
        for demo in draws(task, user, n=200):
            assert demo[-1] == "serve" and demo.count("serve") == 1
            assert demo[0] == "bread"
