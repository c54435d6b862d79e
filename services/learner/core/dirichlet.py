"""Dirichlet distributions: entropy, sampling in log space, and the moment-matching fit.

Every function is batched over leading axes; the last axis is the K components.
"""

from __future__ import annotations

import numpy as np
from scipy import special

__all__ = [
    "entropy",
    "mean_risk",
    "mean",
    "expected_log",
    "fit_expected_log",
    "sample",
    "sample_components",
    "sample_log",
    "kl_categorical",
    "trigamma",
    "FitError",
]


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

    Only the Newton Hessian uses it, where its accuracy sets the convergence rate and not
    the fixed point. scipy's polygamma(1, x) goes through the Hurwitz zeta and dominated
    the fit's run time; four steps of psi'(x) = psi'(x + 1) + 1/x^2 and the asymptotic
    series at x + 4 are over ten times faster.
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


# Rows per block of the fit: a block's temporaries stay in the CPU cache, and a block stops
# iterating when its own rows have converged.
_FIT_BLOCK_ELEMENTS = 16384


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
    A block of rows stops when its largest relative step is below tol, or when Newton is
    plainly quadratic (the step is below 1e-5 and at most 10 times the square of the one
    before) and the next step, estimated from the last two, would be below tol.

    target: (..., K) expected log-probabilities of a distribution on the simplex.
    init:   (..., K) starting point; default Minka's approximation (initial_guess).
    Returns (..., K).
    """
    target = np.asarray(target, dtype=float)
    if not np.all(np.isfinite(target)):
        raise FitError("expected log-probabilities must be finite")
    k = target.shape[-1]
    flat_t = target.reshape(-1, k)
    start, lse = _start_and_logsumexp(flat_t)
    # A feasible target satisfies sum exp(t_k) < 1 (Jensen); at equality the fit is degenerate.
    if np.any(lse >= 0.0):
        raise FitError("expected log-probabilities are not those of a proper distribution")
    if init is not None:
        start = np.array(np.broadcast_to(init, target.shape), dtype=float).reshape(-1, k)
    out = np.empty_like(flat_t)
    rows = max(1, _FIT_BLOCK_ELEMENTS // k)
    # One row's weights by the zeta (an answer's update); a batch's by the series, whatever
    # its size, so that a row's bits do not depend on the rows fitted with it.
    zeta = flat_t.shape[0] == 1 and k + 1 < _SMALL_WEIGHT
    for lo in range(0, flat_t.shape[0], rows):
        out[lo:lo + rows] = _newton(flat_t[lo:lo + rows], start[lo:lo + rows], tol, max_iter,
                                    zeta)
    return out.reshape(target.shape)


def _newton(t: np.ndarray, a: np.ndarray, tol: float, max_iter: int, zeta: bool) -> np.ndarray:
    """Newton iterations for one block: t, a (B, K) -> alpha' (B, K).

    With w = 1 / psi'(a) the Sherman-Morrison step is a += (g - b) w, where g is the
    gradient and b = sum(g w) / (sum(w) - 1 / psi'(a0)). Each row stops on its own test and
    leaves the block, so a row's result does not depend on the rows fitted with it (an
    engine may remember it and hand it out again). zeta: 1 / psi' by the Hurwitz zeta.
    """
    single = a.shape[0] == 1
    out = a if single else np.empty_like(a)
    rows = np.arange(a.shape[0])  # the active rows' places in out
    previous = np.full(a.shape[0], np.inf)
    k = a.shape[1]
    # [a, a0] side by side: one digamma and one weight call per step instead of two
    # (elementwise, so the same bits; the calls' overhead dominates at small K).
    both = np.empty((a.shape[0], k + 1))
    for _ in range(max_iter):
        both[:, :k] = a
        a.sum(axis=1, keepdims=True, out=both[:, k:])
        psi = special.digamma(both)
        g = t - psi[:, :k]
        g += psi[:, k:]
        w_both = _newton_weight(both, zeta)
        w = np.ascontiguousarray(w_both[:, :k])
        b = np.einsum("bk,bk->b", g, w)[:, None] / (w.sum(axis=1, keepdims=True)
                                                   - w_both[:, k:])
        g -= b
        g *= w  # now the step
        new = a + g
        if np.any(new <= 0):
            # Halve the step where it would leave the positive orthant.
            bad = np.any(new <= 0, axis=1)
            scale = np.ones((a.shape[0], 1))
            while bad.any():
                scale[bad] *= 0.5
                new = np.where(bad[:, None], a + scale * g, new)
                bad = np.any(new <= 0, axis=1)
            g = new - a
        np.abs(g, out=g)
        g /= new
        a = new
        if single:  # an answer's update: the same test on plain floats, cheaper
            change, last = float(g.max()), float(previous[0])
            quadratic = change < 1e-5 and change <= 10.0 * last * last
            if change < tol or (quadratic and change**3 < tol * last * last):
                return a
            previous[0] = change
            continue
        change = g.max(axis=1)
        # Quadratic convergence: the next step would be about change^3 / previous^2.
        quadratic = (change < 1e-5) & (change <= 10.0 * previous * previous)
        done = (change < tol) | (quadratic & (change**3 < tol * previous * previous))
        if done.all():
            out[rows] = a
            return out
        if done.any():
            out[rows[done]] = a[done]
            going = ~done
            rows, a, t, change = rows[going], a[going], t[going], change[going]
            both = np.empty((a.shape[0], k + 1))
        previous = change
    raise FitError(f"Dirichlet fit did not converge in {max_iter} Newton steps")


# Below this many elements 1 / psi' is one zeta call (about 0.3 us per element, against a
# few us per call of each of the series' operations).
_SMALL_WEIGHT = 64


def _newton_weight(x: np.ndarray, zeta: bool) -> np.ndarray:
    """1 / psi'(x), to a relative 1e-8: the Hessian sets Newton's rate, not its fixed point.

    Pairs of recurrence terms share a division, 1/x^2 + 1/(x+1)^2 = (2p + 1) / p^2 with
    p = x (x + 1), and the asymptotic series at y = x + 4 stops at y^-7. Below
    _SMALL_WEIGHT elements (one row: an answer's update) the call overhead of those twenty
    operations outweighs their work, and scipy's Hurwitz zeta, psi'(x) = zeta(2, x), in one
    call is faster.
    """
    if zeta:
        return np.reciprocal(special.zeta(2.0, x))
    p = x * (x + 1.0)
    acc = (2.0 * p + 1.0) / (p * p)
    p += 4.0 * x + 6.0  # (x + 2)(x + 3)
    acc += (2.0 * p + 1.0) / (p * p)
    iy = 1.0 / (x + 4.0)
    iy2 = iy * iy
    series = iy2 * (1.0 / 6 - iy2 * (1.0 / 30 - iy2 * (1.0 / 42)))
    series += 1.0
    series += 0.5 * iy
    series *= iy
    acc += series
    return np.reciprocal(acc, out=acc)
