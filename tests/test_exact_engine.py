"""The exact (quadrature) posterior engine: method §4's identity, agreement with Monte-Carlo at
N = 10^7, information, determinism, hard priors, custom memberships and the grid itself."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import special
from taskpref.services.core.engine import ChoiceQuery, FrequencyQuery
from taskpref.services.core.exact_engine import ExactEngine
from taskpref.services.core.memberships import (
    CHOICE_ANSWERS,
    DEFAULT_ADVERBS,
    Falling,
    Memberships,
    PiecewiseLinear,
    Rising,
)
from taskpref.services.core.montecarlo_engine import MonteCarloEngine
from taskpref.services.core.quadrature import beta_weights, default_grid, make_grid

DEFAULT = Memberships.default()


@pytest.fixture(scope="module")
def exact():
    return ExactEngine(DEFAULT)


def _constant(value):
    return lambda p1, p2: np.full(np.broadcast(p1, p2).shape, value)


def _bumped(alpha, k):
    out = np.array(alpha, dtype=float)
    out[k] += 1.0
    return out


def _all_queries(k, adverbs=DEFAULT_ADVERBS):
    """Every frequency query and every ordered choice pair of a K-row."""
    freq = [FrequencyQuery(c, f) for c in range(k) for f in adverbs]
    choice = [ChoiceQuery(i, j) for i in range(k) for j in range(k) if i != j]
    return freq + choice


# -- method §4's exact check: weights theta_k give alpha + e_k ---------------------------------

# "yes" to "identity" weighs theta_k; "first" weighs theta_first, "second" theta_second.
IDENTITY = Memberships(
    frequency={"identity": lambda p: p, "never": Falling(0.07, 0.015)},
    choice={
        "first": lambda p1, p2: p1,
        "second": lambda p1, p2: p2,
        "either": _constant(0.01),
        "neither": _constant(0.02),
    },
)

IDENTITY_BATTERY = {
    "below_one": [0.3, 0.5, 0.2, 0.8, 0.4],
    "uniform": [1.0] * 5,
    "around_50": [50.0, 48.0, 52.0, 49.0, 51.0],
    "dominant": [30.0, 1.0, 1.0, 1.0, 1.0],
    "mixed": [0.5, 2.0, 10.0, 1.0, 0.2],
    "narrow": [3000.0, 1000.0, 1000.0, 500.0, 500.0],  # the grid's fallback rule
    # One rare component among large ones: Beta(0.2, 150) for theta_0.
    "rare_among_large": [0.2, 50.0, 50.0, 50.0],
}


@pytest.fixture(scope="module")
def identity_engine():
    return ExactEngine(IDENTITY)


@pytest.mark.parametrize("name", IDENTITY_BATTERY)
def test_frequency_weight_theta_k_gives_alpha_plus_e_k(identity_engine, name):
    alpha = np.array(IDENTITY_BATTERY[name])
    queries = [FrequencyQuery(k, "identity") for k in range(alpha.size)]
    for k, res in enumerate(identity_engine.evaluate(alpha, queries)):
        yes = res.answer_index("yes")
        np.testing.assert_allclose(res.posterior[yes], _bumped(alpha, k), rtol=1e-6,
                                   err_msg=f"{name}, component {k}")
        assert res.probability[yes] == pytest.approx(alpha[k] / alpha.sum(), rel=1e-6)


@pytest.mark.parametrize("name", IDENTITY_BATTERY)
def test_choice_weight_theta_first_gives_alpha_plus_e_first(identity_engine, name):
    alpha = np.array(IDENTITY_BATTERY[name])
    k = alpha.size
    queries = [ChoiceQuery(i, j) for i in range(k) for j in range(k) if i != j]
    a0 = alpha.sum()
    for q, res in zip(queries, identity_engine.evaluate(alpha, queries), strict=True):
        first, second = res.answer_index("first"), res.answer_index("second")
        np.testing.assert_allclose(res.posterior[first], _bumped(alpha, q.first), rtol=1e-6,
                                   err_msg=f"{name}, {q}, first")
        np.testing.assert_allclose(res.posterior[second], _bumped(alpha, q.second), rtol=1e-6,
                                   err_msg=f"{name}, {q}, second")
        # Not normalised pointwise: p(r|q) = E[M_r] / sum_r E[M_r].
        total = (alpha[q.first] + alpha[q.second]) / a0 + 0.03
        assert res.probability[first] == pytest.approx(alpha[q.first] / a0 / total, rel=1e-6)
        assert res.probability[res.answer_index("either")] == pytest.approx(0.01 / total,
                                                                            rel=1e-6)


def test_piecewise_linear_identity_also_gives_alpha_plus_e_k():
    mem = Memberships(
        frequency={"linear": PiecewiseLinear(((0.0, 0.0), (1.0, 1.0)))},
        choice=IDENTITY.choice,
    )
    engine = ExactEngine(mem)
    alpha = np.array([0.4, 3.0, 1.0, 7.0])
    for k, res in enumerate(engine.evaluate(alpha, [FrequencyQuery(k, "linear")
                                                    for k in range(4)])):
        np.testing.assert_allclose(res.posterior[0], _bumped(alpha, k), rtol=1e-6)


# -- the main requirement: exact == Monte-Carlo at N = 10^7 --------------------------------

MC_BATTERY = {
    "below_one": [0.3, 0.5, 0.2, 0.8, 0.4, 0.6],
    "uniform": [1.0] * 6,
    "around_50": [50.0, 45.0, 55.0, 48.0, 52.0, 50.0],
    "dominant": [30.0, 1.0, 1.0, 1.0, 1.0, 1.0],
    "mixed": [0.5, 2.0, 10.0, 1.0, 0.2, 5.0],
}
MC_SEEDS = {"below_one": 101, "uniform": 102, "around_50": 103, "dominant": 104, "mixed": 105}
K6 = 6
# Every frequency query with each default adverb, every unordered choice pair, and the pairs
# with the first component (the dominant one in "dominant") in second place too: the
# stick-breaking integral treats first and second differently.
MC_QUERIES = (
    [FrequencyQuery(c, f) for c in range(K6) for f in DEFAULT_ADVERBS]
    + [ChoiceQuery(i, j) for i in range(K6) for j in range(i + 1, K6)]
    + [ChoiceQuery(j, 0) for j in range(1, K6)]
)
# The relative Monte-Carlo error of a weighted mean is ~ 1 / sqrt(ESS) (measured: 0.8 to
# 1.2 / sqrt(ESS) per component of alpha', unbiased, over 60 seeds at N = 10^6). The 1%
# bound therefore holds where the sampler's own noise is well below it (ESS >= 10^5, noise
# ~0.3%); between ESS 10^4 and 10^5 the bound is 1% plus four standard errors, so that it
# tests the engine and not the sampler's luck. Below 10^4 only p(r|q) is compared.
MIN_ESS = 1e4
STRICT_ESS = 1e5
ALPHA_RTOL = 0.01


def _alpha_rtol(ess: float) -> float:
    return ALPHA_RTOL if ess >= STRICT_ESS else ALPHA_RTOL + 4.0 / np.sqrt(ess)
PROB_ATOL = 0.002
MI_ATOL = 0.003


@pytest.fixture(scope="module")
def mc_pairs(exact):
    """name -> (exact results, MC results), computed once per prior (the slow part)."""
    cache = {}

    def get(name):
        if name not in cache:
            alpha = np.array(MC_BATTERY[name])
            mc = MonteCarloEngine(DEFAULT, n_samples=10_000_000,
                                  rng=np.random.default_rng(MC_SEEDS[name]))
            cache[name] = (exact.evaluate(alpha, MC_QUERIES), mc.evaluate(alpha, MC_QUERIES))
        return cache[name]

    return get


@pytest.mark.slow
@pytest.mark.parametrize("name", MC_BATTERY)
def test_exact_matches_monte_carlo_at_ten_million(mc_pairs, name):
    exact_res, mc_res = mc_pairs(name)
    failures = []
    for q, e, m in zip(MC_QUERIES, exact_res, mc_res, strict=True):
        assert e.answers == m.answers
        np.testing.assert_allclose(e.probability, m.probability, rtol=0, atol=PROB_ATOL,
                                   err_msg=f"{name}, {q}: p(r|q)")
        for r, answer in enumerate(e.answers):
            if m.effective_samples[r] < MIN_ESS:
                continue
            rel = np.max(np.abs(e.posterior[r] / m.posterior[r] - 1.0))
            if rel > _alpha_rtol(m.effective_samples[r]):
                failures.append(
                    f"{q} {answer}: rel {rel:.4f}, ESS {m.effective_samples[r]:.0f}, "
                    f"p {e.probability[r]:.2e}, exact {np.round(e.posterior[r], 4)}, "
                    f"mc {np.round(m.posterior[r], 4)}"
                )
    assert not failures, f"{name}: alpha' off by more than the bound:\n" + "\n".join(failures)


@pytest.mark.slow
def test_the_ess_filter_leaves_most_pairs_compared(mc_pairs):
    # The comparison above means little if the filter drops most answers. Over the battery
    # at least 80% of the (query, answer) pairs are compared, and 70% on every prior (the
    # dominant one makes many choice answers nearly impossible).
    covered = total = 0
    for name in MC_BATTERY:
        ess = np.concatenate([m.effective_samples for m in mc_pairs(name)[1]])
        assert np.mean(ess >= MIN_ESS) >= 0.7, f"{name}: {np.mean(ess >= MIN_ESS):.2f}"
        covered += int(np.sum(ess >= MIN_ESS))
        total += ess.size
    assert covered >= 0.8 * total, f"{covered}/{total}"


@pytest.mark.slow
@pytest.mark.parametrize("name", MC_BATTERY)
def test_mutual_information_agrees_with_monte_carlo(mc_pairs, name):
    exact_res, mc_res = mc_pairs(name)
    for q, e, m in zip(MC_QUERIES, exact_res, mc_res, strict=True):
        bound = np.log(len(e.answers))
        for res in (e, m):
            assert 0.0 <= res.mutual_information <= bound + 1e-12, f"{name}, {q}"
        assert e.mutual_information == pytest.approx(m.mutual_information, abs=MI_ATOL), (
            f"{name}, {q}"
        )


@pytest.mark.parametrize("name", ["rare_among_large"])
def test_rare_component_among_large_ones_matches_monte_carlo(exact, name):
    # theta_0 ~ Beta(0.2, 150): most of its mass sits near 0 with an x^-0.8 singularity.
    alpha = np.array(IDENTITY_BATTERY[name])
    queries = [FrequencyQuery(0, f) for f in DEFAULT_ADVERBS] + [
        ChoiceQuery(0, 1), ChoiceQuery(1, 0), FrequencyQuery(1, "sometimes")
    ]
    mc = MonteCarloEngine(DEFAULT, n_samples=1_000_000, rng=np.random.default_rng(7))
    for q, e, m in zip(queries, exact.evaluate(alpha, queries), mc.evaluate(alpha, queries),
                       strict=True):
        np.testing.assert_allclose(e.probability, m.probability, atol=0.002, err_msg=str(q))
        for r, answer in enumerate(e.answers):
            if m.effective_samples[r] >= MIN_ESS:
                np.testing.assert_allclose(e.posterior[r], m.posterior[r], rtol=0.02,
                                           err_msg=f"{q} {answer}")


# -- determinism, normalisation, improbable answers ----------------------------------------


def test_exact_engine_is_deterministic(exact):
    alpha = np.array([0.3, 2.0, 7.0, 1.0, 0.6])
    queries = _all_queries(5)
    a = exact.evaluate(alpha, queries)
    b = exact.evaluate(alpha, queries)
    c = ExactEngine(Memberships.default()).evaluate(alpha, queries)
    for x, y, z in zip(a, b, c, strict=True):
        for other in (y, z):
            assert np.array_equal(x.probability, other.probability)
            assert np.array_equal(x.posterior, other.posterior)
            assert x.mutual_information == other.mutual_information


@pytest.mark.parametrize("alpha", [[1.0, 2.0, 0.5, 4.0], [0.2, 50.0, 50.0, 50.0],
                                   [3000.0, 1000.0, 1000.0, 500.0, 500.0],
                                   # small priors beside a count (docs/learning.md, "Priors")
                                   [1.02, 0.02, 0.02, 0.021, 0.019], [0.05, 2.05, 0.05, 0.05],
                                   [1e-3, 1e-3, 3.001, 1e-3], [1e-4, 1.0001, 1e-4, 2e-4]])
def test_update_is_the_evaluated_posterior(exact, identity_engine, alpha):
    # update() integrates only the answer given, in another order of the same sums (and
    # falls back to evaluate() for Betas too narrow for the grid): equal to rounding. The
    # identity memberships are not of the product form: the general tables.
    alpha = np.array(alpha)
    for engine in (exact, identity_engine):
        adverbs = engine.memberships.adverbs
        queries = [FrequencyQuery(k, f) for k in range(alpha.size) for f in adverbs]
        queries += [ChoiceQuery(3, 1), ChoiceQuery(1, 3), ChoiceQuery(0, 2), ChoiceQuery(2, 0)]
        for q in queries:
            res = engine.evaluate(alpha, [q])[0]
            for r, answer in enumerate(res.answers):
                np.testing.assert_allclose(engine.update(alpha, q, answer), res.posterior[r],
                                           rtol=1e-10, err_msg=f"{q} {answer}")


def test_queries_evaluated_together_or_alone_agree(exact):
    alpha = np.array([0.7, 3.0, 12.0, 1.0, 2.0])
    queries = _all_queries(5)
    together = exact.evaluate(alpha, queries)
    for q, res in zip(queries, together, strict=True):
        alone = exact.evaluate(alpha, [q])[0]
        np.testing.assert_allclose(alone.probability, res.probability, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(alone.posterior, res.posterior, rtol=1e-10)


@pytest.mark.parametrize(
    "alpha",
    [[0.2, 50.0, 50.0, 50.0], [0.05, 0.05, 0.05], [1.0] * 9, [500.0, 1.0, 1.0, 1.0],
     [0.05, 500.0, 500.0, 500.0], [3000.0, 1000.0, 1000.0]],
)
def test_probabilities_sum_to_one_and_posteriors_stay_valid(exact, alpha):
    alpha = np.array(alpha)
    for q, res in zip(_all_queries(alpha.size), exact.evaluate(alpha, _all_queries(alpha.size)),
                      strict=True):
        assert res.probability.sum() == pytest.approx(1.0, abs=1e-12), str(q)
        assert np.all(res.probability >= 0.0)
        assert res.posterior.shape == (len(res.answers), alpha.size)
        assert np.all(np.isfinite(res.posterior)), str(q)
        assert np.all(res.posterior > 0.0), str(q)
        assert 0.0 <= res.mutual_information <= np.log(len(res.answers)) + 1e-12


def test_a_very_improbable_answer_still_gets_a_valid_posterior(exact):
    alpha = np.array([0.2, 50.0, 50.0, 50.0])
    res = exact.evaluate(alpha, [FrequencyQuery(0, "always")])[0]
    yes = res.answer_index("yes")
    assert 0.0 < res.probability[yes] < 1e-10
    post = res.posterior[yes]
    assert np.all(np.isfinite(post)) and np.all(post > 0)
    # "always" pulls theta_0 up, however unlikely it was.
    assert post[0] / post.sum() > alpha[0] / alpha.sum()


# -- a very concentrated Beta: the local fallback rule -------------------------------------

NARROW = {"3000_1000_1000": [3000.0, 1000.0, 1000.0], "steep_parts": [1500.0, 700.0, 8500.0]}


@pytest.mark.slow
@pytest.mark.parametrize("name", NARROW)
def test_very_concentrated_prior_uses_the_fallback_and_matches_monte_carlo(exact, name):
    alpha = np.array(NARROW[name])
    a0 = alpha.sum()
    # The grid cannot hold these Betas (so the engine's local rule is what is tested here).
    grid_total = beta_weights(alpha, a0 - alpha, default_grid()).total
    assert np.all(np.abs(grid_total - 1.0) > 1e-7)
    queries = _all_queries(3)
    mc = MonteCarloEngine(DEFAULT, n_samples=1_000_000, rng=np.random.default_rng(31))
    covered = 0
    for q, e, m in zip(queries, exact.evaluate(alpha, queries), mc.evaluate(alpha, queries),
                       strict=True):
        np.testing.assert_allclose(e.probability, m.probability, atol=0.002, err_msg=str(q))
        assert 0.0 <= e.mutual_information <= np.log(len(e.answers))
        # The Monte-Carlo MI can be nan here (its own bug: tests/test_montecarlo_engine.py,
        # test_impossible_choice_answers_keep_probabilities_and_information_valid).
        if np.isfinite(m.mutual_information):
            assert e.mutual_information == pytest.approx(m.mutual_information, abs=0.003)
        for r, answer in enumerate(e.answers):
            assert np.all(np.isfinite(e.posterior[r])) and np.all(e.posterior[r] > 0)
            if m.effective_samples[r] >= MIN_ESS:
                covered += 1
                np.testing.assert_allclose(e.posterior[r], m.posterior[r], rtol=0.02,
                                           err_msg=f"{q} {answer}")
    assert covered >= 20


# -- custom memberships --------------------------------------------------------------------

OFTEN = PiecewiseLinear(((0.0, 0.0), (0.2, 0.0), (0.5, 1.0), (1.0, 1.0)))
RARELY = PiecewiseLinear(((0.0, 0.0), (0.02, 1.0), (0.15, 1.0), (0.3, 0.0), (1.0, 0.0)))


def _scaled_choice(scale):
    return {
        r: (lambda fn: lambda p1, p2: scale * fn(p1, p2))(DEFAULT.choice[r])
        for r in CHOICE_ANSWERS
    }


def test_piecewise_linear_adverbs_are_normalised_and_match_monte_carlo():
    mem = Memberships(frequency={"often": OFTEN, "rarely": RARELY, "never": Falling(0.07, 0.015)},
                      choice=DEFAULT.choice, present=DEFAULT.present)
    engine = ExactEngine(mem)
    alpha = np.array([0.5, 1.0, 3.0, 1.5])
    queries = [FrequencyQuery(c, f) for c in range(4) for f in mem.adverbs]
    mc = MonteCarloEngine(mem, n_samples=200_000, rng=np.random.default_rng(5))
    for q, e, m in zip(queries, engine.evaluate(alpha, queries), mc.evaluate(alpha, queries),
                       strict=True):
        assert e.probability.sum() == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(e.probability, m.probability, atol=0.01, err_msg=str(q))
        for r in range(2):
            if m.effective_samples[r] >= 2e4:
                np.testing.assert_allclose(e.posterior[r], m.posterior[r], rtol=0.03,
                                           err_msg=str(q))
    # The p(yes) of a piecewise-linear adverb is a plain 1-D integral: check one directly.
    # Kinks inside a Gauss-Legendre panel cost ~1e-5 here, ten times below the MC noise at
    # N = 10^7 (the bar method §4 sets).
    x = np.linspace(0.0, 1.0, 200_001)
    a, b = alpha[2], alpha.sum() - alpha[2]
    dens = np.exp((a - 1) * np.log(x[1:-1]) + (b - 1) * np.log1p(-x[1:-1]) - special.betaln(a, b))
    direct = np.trapezoid(OFTEN(x[1:-1]) * dens, x[1:-1])
    got = engine.evaluate(alpha, [FrequencyQuery(2, "often")])[0].probability[0]
    assert got == pytest.approx(direct, abs=1e-4)


@pytest.mark.parametrize("scale", [0.5, 3.0])
def test_scaled_choice_memberships_give_the_same_answers(exact, scale):
    mem = Memberships(frequency=DEFAULT.frequency, choice=_scaled_choice(scale))
    assert mem.present is None
    scaled = ExactEngine(mem)
    for alpha in ([1.0] * 5, [0.4, 2.0, 9.0, 1.0, 0.3], [30.0, 1.0, 1.0, 1.0, 1.0]):
        alpha = np.array(alpha)
        queries = [ChoiceQuery(i, j) for i in range(5) for j in range(5) if i != j]
        for q, s, d in zip(queries, scaled.evaluate(alpha, queries),
                           exact.evaluate(alpha, queries), strict=True):
            assert s.probability.sum() == pytest.approx(1.0, abs=1e-12)
            np.testing.assert_allclose(s.probability, d.probability, rtol=1e-9, atol=1e-15,
                                       err_msg=str(q))
            np.testing.assert_allclose(s.posterior, d.posterior, rtol=1e-8, err_msg=str(q))
            assert s.mutual_information == pytest.approx(d.mutual_information, abs=1e-10)


def test_other_present_shapes_are_accepted():
    mem = Memberships.from_shapes(
        {"never": Falling(0.1, 0.03), "always": Rising(0.8, 0.03)}, Rising(0.25, 0.05)
    )
    engine = ExactEngine(mem)
    alpha = np.array([2.0, 0.5, 1.0, 6.0])
    for res in engine.evaluate(alpha, _all_queries(4, mem.adverbs)):
        assert res.probability.sum() == pytest.approx(1.0, abs=1e-12)
        assert np.all(np.isfinite(res.posterior)) and np.all(res.posterior > 0)


# -- the quadrature grid alone --------------------------------------------------------------

BETA_PARAM = st.floats(np.log(0.05), np.log(300.0), allow_nan=False).map(np.exp)


@settings(max_examples=300, deadline=None)
@given(BETA_PARAM, BETA_PARAM)
def test_grid_beta_weights_integrate_mass_and_log_moments(a, b):
    w = beta_weights(np.array([a]), np.array([b]), default_grid())
    assert abs(w.total[0] - 1.0) <= 1e-7
    e_log_x = special.digamma(a) - special.digamma(a + b)
    e_log_1mx = special.digamma(b) - special.digamma(a + b)
    assert w.log_x.sum() == pytest.approx(e_log_x, abs=1e-6)
    assert w.log_1mx.sum() == pytest.approx(e_log_1mx, abs=1e-6)


@pytest.mark.parametrize("a, b", [(0.05, 0.05), (0.2, 150.0), (0.1, 300.0), (300.0, 0.1),
                                  (1.0, 1.0), (300.0, 300.0), (0.5, 2.0)])
def test_grid_beta_weights_at_the_corners(a, b):
    w = beta_weights(np.array([a]), np.array([b]), default_grid())
    assert abs(w.total[0] - 1.0) <= 1e-7, f"Beta({a}, {b}) mass {w.total[0]!r}"
    assert w.log_x.sum() == pytest.approx(special.digamma(a) - special.digamma(a + b), abs=1e-6)


def test_grid_first_moment_is_right():
    # A smooth check that does not go through the singular log terms.
    g = default_grid()
    a, b = np.array([0.3, 2.0, 40.0]), np.array([5.0, 2.0, 60.0])
    w = beta_weights(a, b, g)
    np.testing.assert_allclose(w.mass @ g.x, a / (a + b), rtol=1e-7)


def test_expected_log_targets_are_those_of_the_prior_for_a_flat_membership():
    # A membership that ignores theta leaves the prior unchanged.
    mem = Memberships(frequency={"flat": lambda p: np.full(np.shape(p), 0.5)},
                      choice={r: _constant(1.0) for r in CHOICE_ANSWERS})
    engine = ExactEngine(mem)
    alpha = np.array([0.3, 4.0, 1.0, 20.0])
    for res in engine.evaluate(alpha, [FrequencyQuery(1, "flat"), ChoiceQuery(0, 3)]):
        np.testing.assert_allclose(res.probability, 1.0 / len(res.answers), rtol=1e-9)
        for post in res.posterior:
            np.testing.assert_allclose(post, alpha, rtol=1e-6)
        assert res.mutual_information == pytest.approx(0.0, abs=1e-6)


# -- engines share their tables; several rows in one call ---------------------------------


def test_engines_of_equal_memberships_share_tables_and_results():
    a, b = ExactEngine(Memberships.default()), ExactEngine(Memberships.default())
    assert a._tables is b._tables
    other = ExactEngine(Memberships.default(present_center=0.2))
    assert other._tables is not a._tables
    alpha = np.array([0.5, 2.0, 4.0, 1.0])
    queries = _all_queries(4)
    for q, x, y, z in zip(queries, a.evaluate(alpha, queries), b.evaluate(alpha, queries),
                          other.evaluate(alpha, queries), strict=True):
        np.testing.assert_array_equal(x.posterior, y.posterior)
        # Choice answers depend on "present" (H), frequency answers do not.
        assert np.array_equal(x.probability, z.probability) != isinstance(q, ChoiceQuery)


def test_several_rows_in_one_call_match_one_row_at_a_time(exact):
    rows = [(np.array([1.0, 3.0, 2.0, 1.0, 5.0]), _all_queries(5)),
            (np.array([0.3, 40.0, 1.0, 2.0, 0.8]), _all_queries(5)[::3]),
            (np.array([2.0, 2.0, 2.0, 2.0, 2.0]), [ChoiceQuery(1, 4)])]
    together = exact.evaluate_rows(rows)
    assert [len(r) for r in together] == [len(q) for _, q in rows]
    for (alpha, queries), results in zip(rows, together, strict=True):
        for q, one, many in zip(queries, exact.evaluate(alpha, queries), results, strict=True):
            np.testing.assert_array_equal(one.probability, many.probability, err_msg=str(q))
            assert one.mutual_information == many.mutual_information
            # Each row of the batched fit stops on its own: the same bits alone or together.
            np.testing.assert_array_equal(one.posterior, many.posterior, err_msg=str(q))
    assert exact.evaluate_rows([]) == []


def test_remembered_evaluations_are_the_computed_ones():
    remembering, plain = ExactEngine(DEFAULT), ExactEngine(DEFAULT, memo_size=0)
    alpha = np.array([0.7, 3.0, 12.0, 1.0, 2.0])
    queries = _all_queries(5)
    first = remembering.evaluate(alpha, queries[::2])
    again = remembering.evaluate(alpha, queries)  # half remembered, half new
    assert all(a is b for a, b in zip(first, again[::2], strict=True))
    assert remembering.evaluate(alpha + 1.0, queries[:1])[0] is not again[0]
    for q, got, ref in zip(queries, again, plain.evaluate(alpha, queries), strict=True):
        np.testing.assert_array_equal(got.probability, ref.probability, err_msg=str(q))
        np.testing.assert_array_equal(got.posterior, ref.posterior, err_msg=str(q))
        assert got.mutual_information == ref.mutual_information
    # Handed out again, so nobody may change them.
    with pytest.raises(ValueError):
        again[0].posterior[0, 0] = 1.0
    small = ExactEngine(DEFAULT, memo_size=3)
    kept = small.evaluate(alpha, queries[:5])
    assert small.evaluate(alpha, queries[4:5])[0] is kept[4]
    assert small.evaluate(alpha, queries[:1])[0] is not kept[0]  # forgotten: the oldest go


# -- accuracy against a much finer grid ------------------------------------------------------

FINE_BATTERY = [[1.0, 3.0, 2.0, 1.0, 5.0], [0.3, 0.7, 4.0, 12.0, 1.0],
                [25.0, 1.0, 1.0, 2.0, 40.0], [0.05, 2.0, 0.5, 8.0, 0.9]]


def test_default_grid_is_within_its_tolerance_of_a_much_finer_grid(exact):
    # The default grid's error budget: p(r|q) within 1e-9, posteriors within 5e-7 relative
    # (measured here: 1.2e-7 at alpha_0 = 69, where the fit amplifies the quadrature's
    # error by about alpha_0), for evaluate() and for update() alike.
    fine = ExactEngine(DEFAULT, make_grid(eps=1e-13, ratio=2.0, middle_panels=70, order=12))
    queries = _all_queries(5)
    for alpha in map(np.array, FINE_BATTERY):
        for q, got, ref in zip(queries, exact.evaluate(alpha, queries),
                               fine.evaluate(alpha, queries), strict=True):
            np.testing.assert_allclose(got.probability, ref.probability, rtol=0, atol=1e-9,
                                       err_msg=f"{alpha} {q}")
            np.testing.assert_allclose(got.posterior, ref.posterior, rtol=5e-7,
                                       err_msg=f"{alpha} {q}")
            answer = ref.answers[int(np.argmin(ref.probability))]
            np.testing.assert_allclose(exact.update(alpha, q, answer),
                                       ref.posterior[ref.answer_index(answer)], rtol=5e-7,
                                       err_msg=f"{alpha} {q} {answer}")
