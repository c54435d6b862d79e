"""Dirichlet helpers: entropy, the Newton moment-matching fit, trigamma, log-space sampling, KL."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy import special, stats
from taskpref.services.core import dirichlet
from taskpref.services.core.dirichlet import FitError


@st.composite
def alphas(draw, low=0.05, high=500.0, k_min=2, k_max=12):
    """alpha with K in k_min..k_max, log-uniform in [low, high] so both ends are hit."""
    k = draw(st.integers(k_min, k_max))
    logs = draw(
        hnp.arrays(float, k, elements=st.floats(np.log(low), np.log(high), allow_nan=False))
    )
    return np.exp(logs)


NUMERIC = settings(max_examples=150, deadline=None)


# -- entropy ------------------------------------------------------------------------------


@NUMERIC
@given(alphas())
def test_entropy_matches_scipy(alpha):
    assert dirichlet.entropy(alpha) == pytest.approx(
        stats.dirichlet(alpha).entropy(), rel=1e-9, abs=1e-12
    )


def test_mean_risk_is_the_expected_kl_from_the_mean():
    alpha = np.array([2.0, 3.0, 5.0])
    theta = np.random.default_rng(0).dirichlet(alpha, 400_000)
    m = alpha / alpha.sum()
    sampled = np.mean(np.sum(theta * np.log(theta / m), axis=1))
    assert dirichlet.mean_risk(alpha) == pytest.approx(sampled, rel=1e-2)
    np.testing.assert_allclose(dirichlet.mean_risk(np.stack([alpha, 2 * alpha])),
                               [dirichlet.mean_risk(alpha), dirichlet.mean_risk(2 * alpha)])


def test_entropy_of_the_uniform_nine_action_row():
    # method §5: H(Dir(1, ..., 1)) for K = 9 is -10.605 nats.
    assert round(float(dirichlet.entropy(np.ones(9))), 3) == -10.605


def test_one_count_more_lowers_the_entropy_by_0368():
    uniform = np.ones(9)
    counted = uniform.copy()
    counted[4] += 1.0
    change = float(dirichlet.entropy(counted) - dirichlet.entropy(uniform))
    assert round(change, 3) == -0.368


def test_entropy_is_batched_over_leading_axes():
    rng = np.random.default_rng(3)
    alpha = rng.uniform(0.1, 20.0, size=(4, 3, 7))
    h = dirichlet.entropy(alpha)
    assert h.shape == (4, 3)
    for idx in np.ndindex(4, 3):
        assert h[idx] == pytest.approx(stats.dirichlet(alpha[idx]).entropy(), rel=1e-9)
    # A 1-D input gives a scalar.
    assert np.ndim(dirichlet.entropy(alpha[0, 0])) == 0


# -- moment-matching fit ------------------------------------------------------------------


@NUMERIC
@given(alphas())
def test_fit_recovers_alpha_from_its_expected_logs(alpha):
    fitted = dirichlet.fit_expected_log(dirichlet.expected_log(alpha))
    np.testing.assert_allclose(fitted, alpha, rtol=1e-8)


@pytest.mark.slow
@NUMERIC
@given(alphas(), st.data())
def test_fit_recovers_alpha_from_an_explicit_start(alpha, data):
    # Starting points far from the answer, on either side, including a flat one.
    kind = data.draw(st.sampled_from(["ones", "scaled", "flat_large", "flat_small"]))
    if kind == "ones":
        init = np.ones_like(alpha)
    elif kind == "scaled":
        factors = data.draw(
            hnp.arrays(float, alpha.size, elements=st.floats(0.2, 5.0, allow_nan=False))
        )
        init = alpha * factors
    elif kind == "flat_large":
        init = np.full_like(alpha, 300.0)
    else:
        init = np.full_like(alpha, 0.1)
    fitted = dirichlet.fit_expected_log(dirichlet.expected_log(alpha), init)
    np.testing.assert_allclose(fitted, alpha, rtol=1e-8)


@pytest.mark.parametrize(
    "alpha",
    [
        [0.05, 0.05],
        [0.05] * 12,
        [500.0] * 12,
        [500.0, 0.05, 1.0],
        [0.07, 450.0, 3.0, 0.5, 120.0],
        [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 2.0],
    ],
)
def test_fit_round_trip_at_the_ends_of_the_range(alpha):
    alpha = np.array(alpha)
    target = dirichlet.expected_log(alpha)
    np.testing.assert_allclose(dirichlet.fit_expected_log(target), alpha, rtol=1e-8)
    np.testing.assert_allclose(dirichlet.fit_expected_log(target, np.ones_like(alpha)), alpha,
                               rtol=1e-8)


@pytest.mark.parametrize("prior", [0.05, 0.02, 0.01, 1e-3, 1e-4])
def test_fit_of_rows_at_small_priors(prior):
    """Rows a learner with a small prior fits: components at the prior beside a few counts,
    wiggled as answers move them. Minka's start puts such components near 1e-18 (or 0),
    where Newton did not arrive in 100 steps or divided by zero (docs/learning.md, "Priors")."""
    rng = np.random.default_rng(int(-np.log(prior)))
    alpha = np.full((300, 9), prior)
    alpha[np.arange(300), rng.integers(9, size=300)] += rng.integers(0, 5, size=300)
    alpha *= np.exp(rng.normal(0.0, 0.3, alpha.shape))
    target = dirichlet.expected_log(alpha)
    np.testing.assert_allclose(dirichlet.fit_expected_log(target), alpha, rtol=1e-8)
    fitted, ok = dirichlet.fit_near(target, np.full((1, 9), prior), np.zeros(300, dtype=int))
    assert ok.all()
    np.testing.assert_allclose(fitted, alpha, rtol=1e-8)


def test_fit_of_rows_at_the_largest_priors():
    low, high = dirichlet.PRIOR_RANGE
    rng = np.random.default_rng(5)
    total = dirichlet.PRIOR_ROW_TOTAL
    alpha = np.full((100, 9), total / 9) * np.exp(rng.normal(0.0, 0.01, (100, 9)))
    alpha = np.minimum(alpha, high * 1.1)
    alpha[:, 0] = low  # the smallest beside the largest
    np.testing.assert_allclose(dirichlet.fit_expected_log(dirichlet.expected_log(alpha)), alpha,
                               rtol=1e-8)


def test_a_row_beyond_the_floating_point_is_a_fit_error_not_a_crash():
    # Components 1e-12 beside a count of 3 vanish from the Hessian: no fit, said so.
    alpha = np.array([3.0] + [1e-12] * 8)
    with pytest.raises(FitError, match="1e8 and more below"):
        dirichlet.fit_expected_log(dirichlet.expected_log(alpha))
    fitted, ok = dirichlet.fit_near(dirichlet.expected_log(alpha)[None], alpha[None],
                                    np.zeros(1, dtype=int))
    assert not ok[0]


def test_fit_is_batched():
    rng = np.random.default_rng(11)
    alpha = np.exp(rng.uniform(np.log(0.05), np.log(500.0), size=(5, 2, 6)))
    fitted = dirichlet.fit_expected_log(dirichlet.expected_log(alpha))
    assert fitted.shape == alpha.shape
    np.testing.assert_allclose(fitted, alpha, rtol=1e-8)


def test_initial_guess_is_positive_and_close():
    alpha = np.array([0.5, 3.0, 40.0, 2.0])
    guess = dirichlet.initial_guess(dirichlet.expected_log(alpha))
    assert np.all(guess > 0)
    # Minka's approximation gets the mean nearly right.
    np.testing.assert_allclose(guess / guess.sum(), alpha / alpha.sum(), atol=0.05)


@pytest.mark.parametrize(
    "target",
    [
        np.log([0.5, 0.5]),  # a point mass's logs: logsumexp == 0, degenerate
        np.log([0.3, 0.3, 0.4]),
        np.array([0.0, -1.0, -2.0]),  # logsumexp > 0
        np.array([0.1, 0.2]),
        np.array([-1.0, np.nan, -2.0]),
        np.array([-1.0, -np.inf, -2.0]),
        np.array([-1.0, np.inf]),
    ],
    ids=["sum1-2", "sum1-3", "over", "positive", "nan", "-inf", "+inf"],
)
def test_infeasible_targets_raise_fit_error(target):
    with np.errstate(all="ignore"), pytest.raises(FitError):
        dirichlet.fit_expected_log(target)


def test_one_infeasible_row_in_a_batch_raises():
    good = dirichlet.expected_log(np.array([1.0, 2.0, 3.0]))
    batch = np.stack([good, np.log([0.2, 0.3, 0.5])])
    with pytest.raises(FitError):
        dirichlet.fit_expected_log(batch)


def test_fit_error_is_a_value_error():
    assert issubclass(FitError, ValueError)


def test_fit_near_the_prior_is_the_same_fit_and_flags_what_it_cannot_fit():
    priors = np.array([[1.0, 2.0, 3.0], [0.3, 7.0, 40.0]])
    near = priors + np.array([[0.9, 0.0, 0.0], [0.0, 0.2, -1.0]])  # about one count away
    far = np.array([[30.0, 1.0, 1.0], [0.3, 0.05, 9.0]])  # Minka's start instead
    target = dirichlet.expected_log(np.concatenate([near, far]))
    target = np.concatenate([target, np.log([[0.2, 0.3, 0.5]])])  # no Dirichlet matches it
    prior_row = np.array([0, 1, 0, 1, 0])
    fitted, ok = dirichlet.fit_near(target, priors, prior_row)
    assert ok.tolist() == [True, True, True, True, False]
    np.testing.assert_allclose(fitted[:4], np.concatenate([near, far]), rtol=1e-9)
    np.testing.assert_allclose(fitted[:4], dirichlet.fit_expected_log(target[:4]), rtol=1e-10)
    # A row's result is its own: fitted alone, the same bits.
    alone, _ = dirichlet.fit_near(target[1:2], priors, prior_row[1:2])
    assert np.array_equal(alone[0], fitted[1])


def test_the_compiled_digamma_matches_scipy():
    from taskpref.services.core.kernels import digamma

    x = np.concatenate([np.geomspace(1e-6, 1e8, 4001), np.linspace(0.01, 50, 4001)])
    ours = np.array([digamma(v) for v in x])
    ref = special.digamma(x)
    np.testing.assert_allclose(ours, ref, rtol=2e-15, atol=2e-15)


# -- trigamma -----------------------------------------------------------------------------


def test_trigamma_matches_scipy_on_a_dense_grid():
    x = np.geomspace(1e-4, 1e6, 100_001)
    ref = special.polygamma(1, x)
    np.testing.assert_allclose(dirichlet.trigamma(x), ref, rtol=2e-10, atol=0)


@settings(max_examples=300, deadline=None)
@given(st.floats(np.log(1e-4), np.log(1e6), allow_nan=False))
def test_trigamma_matches_scipy_anywhere(log_x):
    x = float(np.exp(log_x))
    assert float(dirichlet.trigamma(np.array(x))) == pytest.approx(
        float(special.polygamma(1, x)), rel=2e-10, abs=0
    )


def test_trigamma_keeps_the_shape():
    x = np.array([[0.5, 1.0], [2.0, 300.0]])
    assert dirichlet.trigamma(x).shape == (2, 2)


# -- sampling -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "alpha",
    [[0.01, 0.01, 0.01], [0.01, 1.0, 5.0], [0.05] * 8, [0.3, 0.7], [2.0, 3.0, 1.0, 50.0]],
)
def test_log_samples_are_finite_and_consistent_for_tiny_alpha(alpha):
    alpha = np.array(alpha)
    theta, log_theta = dirichlet.sample(alpha, 20_000, np.random.default_rng(0))
    assert theta.shape == log_theta.shape == (20_000, alpha.size)
    assert np.all(np.isfinite(log_theta))
    assert np.all(log_theta <= 0.0)
    np.testing.assert_allclose(theta.sum(axis=1), 1.0, rtol=1e-12)
    # theta is exp(log theta): only values below the double range may underflow to 0
    # (P(theta < 1e-300) is ~1e-3 at alpha = 0.01, so a few can; denormals lose digits).
    np.testing.assert_allclose(theta, np.exp(log_theta), rtol=1e-12, atol=1e-300)
    assert np.all(theta[log_theta > -700.0] > 0.0)
    if alpha.min() >= 0.05:
        assert np.all(theta > 0.0)


def test_numpy_would_have_given_zeros_here():
    # The reason for log-space sampling (method §4): make sure the case above is a real one.
    raw = np.random.default_rng(0).dirichlet([0.01, 0.01, 0.01], size=20_000)
    assert np.any(raw == 0.0)
    log_theta = dirichlet.sample_log(np.array([0.01, 0.01, 0.01]), 20_000,
                                     np.random.default_rng(0))
    assert np.all(np.isfinite(log_theta))


@pytest.mark.parametrize(
    "alpha",
    [[0.01, 0.02, 0.05], [0.2, 0.5, 0.8, 0.3], [1.0] * 6, [3.0, 40.0, 1.5], [0.4, 2.0, 9.0]],
)
def test_sample_moments_match_the_dirichlet(alpha):
    alpha = np.array(alpha)
    n = 200_000
    theta, log_theta = dirichlet.sample(alpha, n, np.random.default_rng(12345))
    # Means of theta: standard error from the Dirichlet variance.
    mean = dirichlet.mean(alpha)
    a0 = alpha.sum()
    se_theta = np.sqrt(mean * (1 - mean) / (a0 + 1) / n)
    assert np.all(np.abs(theta.mean(axis=0) - mean) < 5 * se_theta)
    # Means of log theta: Var[log theta_k] = psi'(a_k) - psi'(a_0).
    var_log = special.polygamma(1, alpha) - special.polygamma(1, a0)
    se_log = np.sqrt(var_log / n)
    assert np.all(np.abs(log_theta.mean(axis=0) - dirichlet.expected_log(alpha)) < 5 * se_log)
    # And the covariance of log theta between components: psi'(a_0) for k != l.
    cov = np.cov(log_theta[:, 0], log_theta[:, 1])[0, 1]
    se_cov = np.sqrt(var_log[0] * var_log[1] / n)
    assert cov == pytest.approx(-special.polygamma(1, a0), abs=6 * se_cov)


def test_sample_log_is_the_log_part_of_sample():
    alpha = np.array([0.3, 2.0, 1.0])
    theta, log_theta = dirichlet.sample(alpha, 1000, np.random.default_rng(7))
    only_log = dirichlet.sample_log(alpha, 1000, np.random.default_rng(7))
    np.testing.assert_array_equal(only_log, log_theta)


def test_sampling_is_reproducible_with_a_seed():
    alpha = np.array([0.5, 1.5, 4.0])
    a = dirichlet.sample(alpha, 500, np.random.default_rng(99))
    b = dirichlet.sample(alpha, 500, np.random.default_rng(99))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


@pytest.mark.parametrize(
    "alpha", [[1.0, 0.0], [1.0, -1.0], [1.0, np.nan], [1.0, np.inf], [[1.0, 2.0]]]
)
def test_sample_rejects_bad_alpha(alpha):
    with pytest.raises(ValueError):
        dirichlet.sample(np.array(alpha), 10, np.random.default_rng(0))


# -- KL -----------------------------------------------------------------------------------


@settings(max_examples=100, deadline=None)
@given(alphas(low=0.05, high=50.0))
def test_kl_of_a_distribution_with_itself_is_zero(alpha):
    p = dirichlet.mean(alpha)
    assert float(dirichlet.kl_categorical(p, p)) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.slow
@settings(max_examples=100, deadline=None)
@given(alphas(low=0.05, high=50.0, k_min=2, k_max=8), st.data())
def test_kl_is_positive_between_different_distributions(alpha, data):
    other = data.draw(
        hnp.arrays(float, alpha.size, elements=st.floats(0.05, 50.0, allow_nan=False))
    )
    p, q = dirichlet.mean(alpha), dirichlet.mean(other)
    kl = float(dirichlet.kl_categorical(p, q))
    if np.max(np.abs(p - q)) > 1e-6:
        assert kl > 0.0
    else:
        assert kl >= -1e-15


def test_kl_hand_computed():
    p = np.array([0.5, 0.5, 0.0])
    q = np.array([0.25, 0.5, 0.25])
    # 0.5 ln(0.5/0.25) + 0.5 ln(1) + 0 (a zero of p contributes nothing) = 0.5 ln 2.
    assert float(dirichlet.kl_categorical(p, q)) == pytest.approx(0.5 * np.log(2.0), rel=1e-14)
    p2 = np.array([0.1, 0.2, 0.7])
    q2 = np.array([0.3, 0.3, 0.4])
    expected = 0.1 * np.log(1 / 3) + 0.2 * np.log(2 / 3) + 0.7 * np.log(7 / 4)
    assert float(dirichlet.kl_categorical(p2, q2)) == pytest.approx(expected, rel=1e-13)


def test_kl_is_batched_and_asymmetric():
    p = np.array([[0.1, 0.9], [0.5, 0.5]])
    q = np.array([[0.5, 0.5], [0.1, 0.9]])
    kl = dirichlet.kl_categorical(p, q)
    assert kl.shape == (2,)
    assert kl[0] != pytest.approx(kl[1])
    assert np.all(kl > 0)


def test_expected_log_and_mean():
    alpha = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(dirichlet.mean(alpha), alpha / 6.0)
    np.testing.assert_allclose(
        dirichlet.expected_log(alpha), special.digamma(alpha) - special.digamma(6.0)
    )
