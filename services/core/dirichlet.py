"""Dirichlet distributions: entropy, sampling in log space, and the moment-matching fit.

Every function is batched over leading axes; the last axis is the K components.
"""

from __future__ import annotations

import numpy as np
from scipy import special

from . import kernels

__all__ = [
    "entropy",
    "mean_risk",
    "mean",
    "expected_log",
    "fit_expected_log",
    "fit_near",
    "sample",
    "sample_components",
    "sample_log",
    "kl_categorical",
    "trigamma",
    "FitError",
    "PRIOR_RANGE",
    "PRIOR_ROW_TOTAL",
]

# The priors a task may give (schemas/task_file.py refuses others): every fit of a learner
# started there converges to its tolerance. Below, components a factor 1e8 under a row's
# largest drop out of the fit's Hessian; above, a row's total alpha times the rounding
# outgrows the fit's tolerance (tests/test_dirichlet.py, docs/learning.md "Priors").
PRIOR_RANGE = (1e-4, 1e3)
PRIOR_ROW_TOTAL = 1e4


class FitError(ValueError):
    """The expected log-probabilities cannot be matched by any Dirichlet."""


def mean(alpha: np.ndarray) -> np.ndarray:
    """Posterior mean alpha / sum(alpha); shape (..., K) -> (..., K)."""
    alpha = np.asarray(alpha, dtype=float)
    return alpha / alpha.sum(axis=-1, keepdims=True)


def expected_log(alpha: np.ndarray) -> np.ndarray:
    """E[log theta_k] = psi(alpha_k) - psi(alpha_0); shape (..., K) -> (..., K)."""
    alpha = np.asarray(alpha, dtype=float)
    return special.digamma(alpha) - special.digamma(alpha.sum(axis=-1, keepdims=True))


def entropy(alpha: np.ndarray) -> np.ndarray:
    """Differential entropy of Dir(alpha) in nats; shape (..., K) -> (...).

    H = sum ln Gamma(a_k) - ln Gamma(a_0) + (a_0 - K) psi(a_0) - sum (a_k - 1) psi(a_k).
    """
    alpha = np.asarray(alpha, dtype=float)
    k = alpha.shape[-1]
    a0 = alpha.sum(axis=-1)
    return (
        special.gammaln(alpha).sum(axis=-1)
        - special.gammaln(a0)
        + (a0 - k) * special.digamma(a0)
        - ((alpha - 1.0) * special.digamma(alpha)).sum(axis=-1)
    )


def mean_risk(alpha: np.ndarray) -> np.ndarray:
    """E[KL(theta || mean)] under Dir(alpha), in nats: how far, in the measure the learner is
    judged by, the truth may lie from the point estimate. Shape (..., K) -> (...).

    E[theta_k log theta_k] = m_k (psi(a_k + 1) - psi(a_0 + 1)), m = alpha / a_0.
    """
    alpha = np.asarray(alpha, dtype=float)
    a0 = alpha.sum(axis=-1, keepdims=True)
    m = alpha / a0
    return (m * (special.digamma(alpha + 1.0) - special.digamma(a0 + 1.0) - np.log(m))).sum(-1)


def kl_categorical(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """KL(p || q) between categorical distributions; shape (..., K) -> (...).

    Terms with p_k = 0 contribute nothing; q is a posterior mean, so never 0.
    """
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(p > 0, p * (np.log(p) - np.log(q)), 0.0)
    return terms.sum(axis=-1)


def sample_log(alpha: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n samples of log theta with theta ~ Dir(alpha); shape (K,) -> (n, K)."""
    return sample(alpha, n, rng)[1]


def sample(alpha: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n samples of theta ~ Dir(alpha) and of log theta; shape (K,) -> (n, K), (n, K).

    The transposed views of sample_components (same draws).
    """
    theta, log_theta = sample_components(alpha, n, rng)
    return theta.T, log_theta.T


def sample_components(
    alpha: np.ndarray, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """n samples of theta ~ Dir(alpha) and of log theta, component-major: (K,) -> (K, n) x 2.

    Sampling in log space: numpy's Dirichlet returns exact zeros when alpha is small, and
    log 0 would poison every weighted mean. Gamma(a) for a < 1 is drawn as
    Gamma(a + 1) * U^(1/a) (Marsaglia-Tsang boost), kept as logs. Each component's gammas
    are drawn with a scalar shape, which numpy does faster than with a broadcast array.
    """
    alpha = np.asarray(alpha, dtype=float)
    if alpha.ndim != 1 or np.any(alpha <= 0) or not np.all(np.isfinite(alpha)):
        raise ValueError(f"alpha must be a finite positive vector, got {alpha!r}")
    boosted = alpha < 1.0
    g = np.empty((alpha.size, n))
    for k, a in enumerate(alpha):
        rng.standard_gamma(a + 1.0 if boosted[k] else a, size=n, out=g[k])
    if not boosted.any():
        # Gamma(a >= 1) draws are far from underflow: normalise directly.
        g /= g.sum(axis=0)
        return g, np.log(g)
    log_g = np.log(g, out=g)
    u = rng.random(size=(int(boosted.sum()), n))
    # log U / a; U == 0 has probability ~2^-53, the clip keeps it finite.
    log_g[boosted] += np.log(np.maximum(u, np.finfo(float).tiny)) / alpha[boosted, None]
    # Normalise in log space; the column maximum keeps exp() from underflowing.
    log_g -= log_g.max(axis=0)
    theta = np.exp(log_g)
    total = theta.sum(axis=0)
    theta /= total
    log_g -= np.log(total)
    return theta, log_g


def trigamma(x: np.ndarray) -> np.ndarray:
    """psi'(x) for x > 0, elementwise; relative error below 2e-10.

    For a Newton Hessian, where its accuracy sets the convergence rate and not the fixed
    point (the compiled fit has its own, kernels._inverse_trigamma). scipy's polygamma(1, x)
    goes through the Hurwitz zeta; four steps of psi'(x) = psi'(x + 1) + 1/x^2 and the
    asymptotic series at x + 4 are over ten times faster.
    """
    x = np.asarray(x, dtype=float)
    acc = np.zeros_like(x)
    for i in range(4):
        acc += 1.0 / (x + i) ** 2
    iy = 1.0 / (x + 4.0)
    iy2 = iy * iy
    series = 1.0 / 6 - iy2 * (1.0 / 30 - iy2 * (1.0 / 42 - iy2 * (1.0 / 30 - iy2 * 5.0 / 66)))
    return acc + iy + 0.5 * iy2 + iy * iy2 * series


def initial_guess(target: np.ndarray) -> np.ndarray:
    """Minka's (2000) starting point: mean ~ exp(target), precision from psi(x) ~ log x - 1/2x.

    With that expansion, sum_k m_k t_k = sum_k m_k log m_k - (K - 1) / (2 s), which gives s.
    Newton then converges in 5 to 7 steps where starting at the prior took up to 12.
    """
    target = np.asarray(target, dtype=float)
    return _start_and_logsumexp(target)[0]


def _start_and_logsumexp(target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """initial_guess(target) and logsumexp(target) (..., 1), from one exponential.

    With m = exp(t - lse), sum_k m_k (log m_k - t_k) = -lse: the gap is the log-sum-exp.
    """
    top = target.max(axis=-1, keepdims=True)
    m = np.exp(target - top)
    total = m.sum(axis=-1, keepdims=True)
    m /= total
    lse = top + np.log(total)
    s = (target.shape[-1] - 1) / (2.0 * np.maximum(-lse, 1e-12))
    m *= s
    return m, lse


def fit_expected_log(
    target: np.ndarray,
    init: np.ndarray | None = None,
    *,
    tol: float = 1e-11,
    max_iter: int = 100,
) -> np.ndarray:
    """The Dirichlet alpha' with psi(alpha'_k) - psi(alpha'_0) = target_k (Minka 2000).

    Newton's method on the log-likelihood, whose Hessian diag(-psi'(a)) + psi'(a0) 11^T
    is inverted in O(K) by Sherman-Morrison; the fixed-point psi^-1 iteration is slow
    when alpha is large, Newton is not. Steps are halved until alpha stays positive.
    Each row stops when its largest relative step is below tol, or when Newton is plainly
    quadratic (the step is below 1e-5 and at most 10 times the square of the one before)
    and the next step, estimated from the last two, would be below tol; so a row's result
    does not depend on the rows fitted with it. Compiled, row by row (kernels.fit_rows).

    target: (..., K) expected log-probabilities of a distribution on the simplex.
    init:   (..., K) starting point; default Minka's approximation (initial_guess).
    Returns (..., K).
    """
    target = np.asarray(target, dtype=float)
    k = target.shape[-1]
    flat_t = np.ascontiguousarray(target.reshape(-1, k))
    start = flat_t if init is None else np.ascontiguousarray(
        np.broadcast_to(np.asarray(init, dtype=float), target.shape).reshape(-1, k))
    out = np.empty_like(flat_t)
    status = np.empty(flat_t.shape[0], dtype=np.int64)
    kernels.fit_rows(flat_t, start, init is not None, float(tol), int(max_iter), out, status)
    if status.any():
        if np.any(status == kernels.FIT_NOT_FINITE):
            raise FitError("expected log-probabilities must be finite")
        if np.any(status == kernels.FIT_INFEASIBLE):
            raise FitError("expected log-probabilities are not those of a proper distribution")
        if np.any(status == kernels.FIT_DEGENERATE):
            raise FitError("no Dirichlet fit in floating point: some components are a factor"
                           " 1e8 and more below the largest")
        raise FitError(f"Dirichlet fit did not converge in {max_iter} Newton steps")
    return out.reshape(target.shape)


def fit_near(target: np.ndarray, priors: np.ndarray, prior_row: np.ndarray, *,
             tol: float = 1e-11, max_iter: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """fit_expected_log() of posteriors near their priors, started near them
    (kernels.fit_rows_near); the same fixed point and tolerance.

    target: (B, K); priors: (P, K); prior_row: (B,) each target's prior.
    Returns alpha' (B, K) and (B,) whether each row was fitted (a row no Dirichlet matches
    is left undefined: the caller decides what it becomes).
    """
    target = np.ascontiguousarray(target, dtype=float)
    out = np.empty_like(target)
    status = np.empty(target.shape[0], dtype=np.int64)
    kernels.fit_rows_near(target, np.ascontiguousarray(priors, dtype=float),
                          np.ascontiguousarray(prior_row, dtype=np.int64), float(tol),
                          int(max_iter), out, status)
    return out, status == kernels.FIT_OK
