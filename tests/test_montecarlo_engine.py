"""The paper's Monte-Carlo engine: reproducibility, threads, the literal per-answer variant,
effective sample sizes, refusals, and the general (non-product) membership path."""

import re

import numpy as np
import pytest
from taskpref.services.core import dirichlet
from taskpref.services.core.engine import ChoiceQuery, FrequencyQuery, PosteriorError
from taskpref.services.core.exact_engine import ExactEngine
from taskpref.services.core.memberships import (
    CHOICE_ANSWERS,
    DEFAULT_ADVERBS,
    Memberships,
    Rising,
)
from taskpref.services.core.montecarlo_engine import MonteCarloEngine

DEFAULT = Memberships.default()
N = 200_000


def _queries(k, adverbs=DEFAULT_ADVERBS):
    return [FrequencyQuery(c, f) for c in range(k) for f in adverbs] + [
        ChoiceQuery(i, j) for i in range(k) for j in range(k) if i != j
    ]


def _engine(seed, n=N, memberships=DEFAULT, **kw):
    return MonteCarloEngine(memberships, n_samples=n, rng=np.random.default_rng(seed), **kw)


def _prob_se(p, n):
    """Standard error of a mean of weights in [0, 1] with mean p: Var(w) <= p (1 - p)."""
    return np.sqrt(np.maximum(p * (1 - p), 1e-12) / n)


def _assert_agree(a, b, n_a, n_b, label, rel_factor=8.0, min_ess=2e4):
    """Two Monte-Carlo results agree within their sampling error.

    p(r|q): 6 standard errors of the difference. alpha': the relative error of a weighted
    fit is ~ 1/sqrt(ESS) (about 1.3/sqrt(ESS) measured), compared where both ESS >= min_ess.
    """
    se = np.sqrt(_prob_se(a.probability, n_a) ** 2 + _prob_se(b.probability, n_b) ** 2)
    assert np.all(np.abs(a.probability - b.probability) <= 6 * se + 1e-12), (
        f"{label}: {a.probability} vs {b.probability}"
    )
    for r, answer in enumerate(a.answers):
        ess = min(a.effective_samples[r], b.effective_samples[r])
        if ess < min_ess:
            continue
        rel = np.max(np.abs(a.posterior[r] / b.posterior[r] - 1))
        assert rel <= rel_factor / np.sqrt(ess), f"{label} {answer}: rel {rel:.4f}, ESS {ess:.0f}"


# -- reproducibility and threads ----------------------------------------------------------


@pytest.mark.parametrize("threads", [1, 2])
def test_same_seed_gives_identical_results(threads):
    alpha = np.array([0.4, 1.0, 3.0, 0.8])
    queries = _queries(4)
    a = _engine(17, threads=threads).evaluate(alpha, queries)
    b = _engine(17, threads=threads).evaluate(alpha, queries)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.probability, y.probability)
        assert np.array_equal(x.posterior, y.posterior)
        assert np.array_equal(x.effective_samples, y.effective_samples)
        assert x.mutual_information == y.mutual_information


def test_different_seeds_give_different_results():
    alpha = np.array([1.0, 1.0, 1.0])
    q = [FrequencyQuery(0, "sometimes")]
    a = _engine(1).evaluate(alpha, q)[0]
    b = _engine(2).evaluate(alpha, q)[0]
    assert not np.array_equal(a.probability, b.probability)


def test_one_and_two_threads_agree_statistically():
    alpha = np.array([1.0, 2.0, 0.5, 3.0])
    queries = _queries(4)
    one = _engine(3, threads=1).evaluate(alpha, queries)
    two = _engine(4, threads=2).evaluate(alpha, queries)
    for q, a, b in zip(queries, one, two, strict=True):
        _assert_agree(a, b, N, N, str(q))
        assert a.mutual_information == pytest.approx(b.mutual_information, abs=0.01)


def test_the_agreement_check_can_fail():
    # The statistical comparison above is tight enough to see a change of prior.
    queries = _queries(4)
    a = _engine(3, threads=1).evaluate(np.array([1.0, 2.0, 0.5, 3.0]), queries)
    b = _engine(4, threads=2).evaluate(np.array([1.0, 2.2, 0.5, 3.0]), queries)
    with pytest.raises(AssertionError):
        for q, x, y in zip(queries, a, b, strict=True):
            _assert_agree(x, y, N, N, str(q))


# -- the literal per-question-and-answer version -------------------------------------------


def test_fresh_samples_agree_with_shared_samples_on_a_uniform_prior():
    alpha = np.ones(5)
    queries = _queries(5)[:15] + [ChoiceQuery(0, 1), ChoiceQuery(2, 4), ChoiceQuery(3, 0)]
    n_fresh = 50_000
    literal = _engine(8, n=n_fresh, fresh_samples=True)
    assert literal.name == "literal"
    fresh = literal.evaluate(alpha, queries)
    shared = _engine(9).evaluate(alpha, queries)
    for q, a, b in zip(queries, fresh, shared, strict=True):
        assert a.probability.sum() == pytest.approx(1.0, abs=1e-12)
        assert np.all(a.effective_samples <= n_fresh * (1 + 1e-9))
        # Each answer's p(r|q) comes from its own draw, then normalised: the SE of the
        # normalising sum adds about as much again, hence the factor 2.
        se = np.sqrt(2 * _prob_se(a.probability, n_fresh) ** 2 + _prob_se(b.probability, N) ** 2)
        assert np.all(np.abs(a.probability - b.probability) <= 6 * se), str(q)
        for r, answer in enumerate(a.answers):
            ess = min(a.effective_samples[r], b.effective_samples[r])
            if ess >= 5e3:
                rel = np.max(np.abs(a.posterior[r] / b.posterior[r] - 1))
                assert rel <= 8 / np.sqrt(ess), f"{q} {answer}: {rel:.4f} at ESS {ess:.0f}"
        assert a.mutual_information == pytest.approx(b.mutual_information, abs=0.01)


# -- effective samples, refusals, the fit itself --------------------------------------------


def test_effective_samples_are_reported_and_at_most_n():
    alpha = np.array([0.3, 1.0, 5.0, 2.0])
    for q, res in zip(_queries(4), _engine(5).evaluate(alpha, _queries(4)), strict=True):
        ess = res.effective_samples
        assert ess is not None and ess.shape == (len(res.answers),), str(q)
        assert np.all(np.isfinite(ess))
        assert np.all(ess >= 0.0)
        assert np.all(ess <= N * (1 + 1e-9)), f"{q}: {ess}"


def test_effective_samples_posterior_and_probability_match_a_hand_computation():
    # With threads=1 the row's N samples are dirichlet.sample(alpha, N, rng): recompute
    # every answer's weights, ESS = (sum w)^2 / sum w^2, p(r|q) and the weighted fit by hand.
    alpha = np.array([0.6, 2.0, 1.0, 4.0])
    n = 50_000
    queries = [FrequencyQuery(1, "never"), FrequencyQuery(3, "sometimes"), ChoiceQuery(0, 2)]
    got = _engine(21, n=n, threads=1).evaluate(alpha, queries)
    theta, log_theta = dirichlet.sample(alpha, n, np.random.default_rng(21))
    for q, res in zip(queries, got, strict=True):
        if isinstance(q, FrequencyQuery):
            yes = np.clip(DEFAULT.frequency[q.adverb](theta[:, q.component]), 0, 1)
            w = np.stack([yes, 1 - yes])
        else:
            w = np.moveaxis(DEFAULT.choice_matrix(theta[:, q.first], theta[:, q.second]), -1, 0)
        sums = w.sum(axis=1)
        np.testing.assert_allclose(res.probability, sums / sums.sum(), rtol=1e-9)
        np.testing.assert_allclose(res.effective_samples, sums**2 / (w**2).sum(axis=1),
                                   rtol=1e-6)
        targets = (w @ log_theta) / sums[:, None]
        np.testing.assert_allclose(res.posterior, dirichlet.fit_expected_log(targets),
                                   rtol=1e-7)


def test_update_refuses_an_answer_with_too_few_effective_samples():
    # "always" on one of six uniform components: P(theta_0 > 0.85) = 0.15^5 ~ 8e-5, so a
    # thousand samples (or ten thousand) leave a handful of effective ones.
    engine = _engine(0, n=1000, min_effective_samples=100)
    query = FrequencyQuery(0, "always")
    with pytest.raises(PosteriorError) as info:
        engine.update(np.ones(6), query, "yes")
    message = str(info.value)
    found = re.search(r"([0-9.]+) effective samples", message)
    assert found, message
    assert float(found.group(1)) < 100.0
    assert "yes" in message


def test_update_returns_the_fitted_posterior_when_enough_samples():
    alpha = np.array([1.0, 2.0, 3.0])
    query = ChoiceQuery(0, 2)
    for answer in ("either", "second"):
        updated = _engine(13, n=20_000, threads=1).update(alpha, query, answer)
        res = _engine(13, n=20_000, threads=1).evaluate(alpha, [query], information=False)[0]
        assert res.effective_samples[res.answer_index(answer)] >= 100
        np.testing.assert_array_equal(updated, res.posterior[res.answer_index(answer)])


def test_selection_keeps_the_prior_for_an_answer_below_the_ess_floor():
    alpha = np.ones(6)
    res = _engine(0, n=1000, min_effective_samples=100).evaluate(
        alpha, [FrequencyQuery(0, "always")]
    )[0]
    yes = res.answer_index("yes")
    assert res.effective_samples[yes] < 100
    np.testing.assert_array_equal(res.posterior[yes], alpha)
    assert res.probability.sum() == pytest.approx(1.0)


def test_constructor_rejects_bad_arguments():
    with pytest.raises(ValueError):
        MonteCarloEngine(DEFAULT, n_samples=1, rng=np.random.default_rng(0))
    with pytest.raises(ValueError):
        MonteCarloEngine(DEFAULT, n_samples=100, rng=np.random.default_rng(0), threads=0)


@pytest.mark.parametrize("seed", range(6))
def test_impossible_choice_answers_keep_probabilities_and_information_valid(seed):
    # A row after ~100 observations of one transition. On choice queries whose second action
    # is the dominant one, "neither" (L(p1) L(p2)) is ~1e-17; the product-form sums
    # reach it by subtraction, which must not give a negative p(r|q) nor a nan MI.
    alpha = np.array([100.0, 1.0, 1.0, 1.0])
    queries = [ChoiceQuery(i, j) for i in range(4) for j in range(4) if i != j]
    for q, res in zip(queries, _engine(seed, n=100_000).evaluate(alpha, queries), strict=True):
        assert np.all(res.probability >= 0.0), f"{q}: {res.probability}"
        assert res.probability.sum() == pytest.approx(1.0, abs=1e-12)
        assert np.isfinite(res.mutual_information), f"{q}: MI {res.mutual_information}"
        assert 0.0 <= res.mutual_information <= np.log(4)


# -- product form and the general path ------------------------------------------------------


def test_product_and_general_paths_agree_on_the_same_samples():
    # Without `present` the engine weighs all four answers explicitly; with it, it derives
    # them from per-component sums. Same seed, same samples: same numbers up to rounding.
    general = Memberships(frequency=DEFAULT.frequency, choice=DEFAULT.choice)
    assert general.present is None
    alpha = np.array([0.5, 2.0, 1.0, 6.0])
    queries = [ChoiceQuery(i, j) for i in range(4) for j in range(4) if i != j]
    a = _engine(2, n=50_000, threads=1).evaluate(alpha, queries)
    b = _engine(2, n=50_000, threads=1, memberships=general).evaluate(alpha, queries)
    for q, x, y in zip(queries, a, b, strict=True):
        np.testing.assert_allclose(x.probability, y.probability, rtol=1e-8, atol=1e-14,
                                   err_msg=str(q))
        ok = y.effective_samples >= 100
        np.testing.assert_allclose(x.effective_samples[ok], y.effective_samples[ok], rtol=1e-6,
                                   err_msg=str(q))
        np.testing.assert_allclose(x.posterior[ok], y.posterior[ok], rtol=1e-7, err_msg=str(q))
        assert x.mutual_information == pytest.approx(y.mutual_information, rel=1e-8, abs=1e-12)


def _soft_choice():
    """Non-product DQ memberships: the preferred action is the clearly larger one."""
    h = Rising(0.15, 0.03)

    def lead(d):
        return 1.0 / (1.0 + np.exp(-np.asarray(d) / 0.05))

    return {
        "either": lambda p1, p2: h(p1) * h(p2) * np.exp(-np.abs(p1 - p2) / 0.1),
        "first": lambda p1, p2: h(p1) * lead(p1 - p2),
        "second": lambda p1, p2: h(p2) * lead(p2 - p1),
        "neither": lambda p1, p2: (1 - h(p1)) * (1 - h(p2)),
    }


def test_non_product_choice_memberships_agree_with_the_exact_engine():
    mem = Memberships(frequency=DEFAULT.frequency, choice=_soft_choice())
    assert mem.present is None and set(mem.choice) == set(CHOICE_ANSWERS)
    alpha = np.array([0.7, 2.0, 1.0, 3.0, 0.4])
    queries = [ChoiceQuery(i, j) for i in range(5) for j in range(5) if i != j]
    mc = _engine(6, memberships=mem).evaluate(alpha, queries)
    exact = ExactEngine(mem).evaluate(alpha, queries)
    for q, m, e in zip(queries, mc, exact, strict=True):
        assert m.probability.sum() == pytest.approx(1.0, abs=1e-12)
        se = _prob_se(e.probability, N)
        assert np.all(np.abs(m.probability - e.probability) <= 6 * se + 1e-9), str(q)
        for r, answer in enumerate(m.answers):
            if m.effective_samples[r] >= 2e4:
                rel = np.max(np.abs(m.posterior[r] / e.posterior[r] - 1))
                assert rel <= 6 / np.sqrt(m.effective_samples[r]), f"{q} {answer}: {rel:.4f}"
        assert m.mutual_information == pytest.approx(e.mutual_information, abs=0.01)


def test_monte_carlo_agrees_with_exact_on_default_memberships_at_moderate_n():
    alpha = np.array([0.3, 1.0, 4.0, 2.0])
    queries = _queries(4)
    mc = _engine(10).evaluate(alpha, queries)
    exact = ExactEngine(DEFAULT).evaluate(alpha, queries)
    for q, m, e in zip(queries, mc, exact, strict=True):
        se = _prob_se(e.probability, N)
        assert np.all(np.abs(m.probability - e.probability) <= 6 * se + 1e-9), str(q)
        for r, answer in enumerate(m.answers):
            if m.effective_samples[r] >= 2e4:
                rel = np.max(np.abs(m.posterior[r] / e.posterior[r] - 1))
                assert rel <= 6 / np.sqrt(m.effective_samples[r]), f"{q} {answer}: {rel:.4f}"


def test_a_how_often_query_has_every_graded_answer_as_the_exact_engine_gives_them():
    """The "how often?" answers (LEVEL_ANSWERS, eleven of them) in both engines: the same
    answers in the same order, probabilities within the sampling error."""
    from taskpref.services.core.engine import LevelQuery
    from taskpref.services.core.memberships import LEVEL_ANSWERS

    memberships = Memberships.default()
    alpha = np.array([0.5, 3.0, 0.5, 1.0])
    query = LevelQuery(component=1)
    exact = ExactEngine(memberships).evaluate(alpha.copy(), [query], fit=False,
                                              information=False)[0]
    sampled = MonteCarloEngine(memberships, n_samples=200_000,
                               rng=np.random.default_rng(0)).evaluate(
        alpha.copy(), [query], fit=False, information=False)[0]
    assert exact.answers == sampled.answers == LEVEL_ANSWERS and len(LEVEL_ANSWERS) == 11
    np.testing.assert_allclose(sampled.probability, exact.probability, atol=0.005)
    assert abs(exact.probability.sum() - 1.0) < 1e-3
