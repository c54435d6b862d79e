"""Compiled loops of the learning core (numba): the Dirichlet fit, row by row, and an
answer's update.

The fit's work is small per row (K digammas per Newton step) and a learner fits thousands
of rows, one at a time for an answer and a few hundred at once for a selection; in numpy
each step is some twenty array operations whose call overhead outweighs their arithmetic.
Compiled, a row costs its arithmetic; an answer's update is one call here too. No
fast-math: every operation is IEEE as written, so the bits are the same on every run and
every machine. `cache=True` keeps the machine code beside the sources, so only the first
start after a change compiles (several seconds; `make` does it at install, warm_up()).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import portable

__all__ = ["FIT_OK", "FIT_INFEASIBLE", "FIT_NOT_FINITE", "FIT_NO_CONVERGENCE", "FIT_DEGENERATE",
           "fit_rows",
           "fit_rows_near", "frequency_update", "choice_update", "digamma", "warm_up"]

FIT_OK, FIT_INFEASIBLE, FIT_NOT_FINITE, FIT_NO_CONVERGENCE, FIT_DEGENERATE = 0, 1, 2, 3, 4
# A start component below this is where Minka's expansion fails (see _start).
_SMALL_START = 1e-3
_EULER = 0.5772156649015329  # -psi(1)


@njit(cache=True, nogil=True)
def digamma(x: float) -> float:
    """psi(x) for x > 0, within 2e-15 of scipy's (absolute below 1, relative above; the
    algorithm of Cephes' psi).

    Below 10, psi(x) = psi(x + m) - sum_i 1 / (x + i), the sum kept as one fraction (one
    division instead of m; every term is positive, so nothing cancels); from 10 on the
    asymptotic series to x^-14, whose next term is below 5e-17. psi(0) is taken as -inf
    (the limit from above).
    """
    if not x > 0.0:
        return -math.inf
    num, den = 0.0, 1.0
    while x < 10.0:
        num = num * x + den
        den *= x
        x += 1.0
    f = 1.0 / (x * x)
    series = f * (1.0 / 12 - f * (1.0 / 120 - f * (1.0 / 252 - f * (
        1.0 / 240 - f * (1.0 / 132 - f * (691.0 / 32760 - f * (1.0 / 12)))))))
    return math.log(x) - 0.5 / x - series - num / den


@njit(cache=True, nogil=True)
def _inverse_trigamma(x: float) -> float:
    """1 / psi'(x), to a relative 1e-8: the Hessian sets Newton's rate, not its fixed point.

    Two pairs of psi'(x) = psi'(x + 1) + 1 / x^2, each pair over one division, then the
    asymptotic series at y = x + 4 to y^-7. Below 1e-8 it is x^2 (psi'(x) = 1 / x^2 +
    psi'(x + 1): 2e-16 relative apart), where the pairs' x^4 would underflow.
    """
    if x < 1e-8:
        return x * x
    p = x * (x + 1.0)
    acc = (2.0 * p + 1.0) / (p * p)
    p += 4.0 * x + 6.0  # (x + 2)(x + 3)
    acc += (2.0 * p + 1.0) / (p * p)
    iy = 1.0 / (x + 4.0)
    iy2 = iy * iy
    acc += iy * (1.0 + 0.5 * iy + iy2 * (1.0 / 6 - iy2 * (1.0 / 30 - iy2 * (1.0 / 42))))
    return 1.0 / acc


@njit(cache=True, nogil=True)
def _start(t: np.ndarray, a: np.ndarray) -> int:
    """Minka's starting point into a (K,): the mean ~ exp(t), the precision s from
    psi(x) ~ log x - 1/2x, sum_k m_k t_k = sum_k m_k log m_k - (K - 1) / (2 s).

    That expansion holds for large alphas; for small ones psi(x) ~ -1/x, and a component
    of 0.02 starts some 1e-18 (or 0, exp underflowing), where Newton, doubling it per step,
    does not arrive in time and the Hessian loses it. When a component starts below
    _SMALL_START, one sweep of Minka's fixed point, a_k = psi^-1(t_k + psi(a_0)), puts
    every component near its place (method §4).
    """
    k = t.size
    top = t[0]
    for i in range(k):
        if not math.isfinite(t[i]):
            return FIT_NOT_FINITE
        top = max(top, t[i])
    total = 0.0
    for i in range(k):
        a[i] = math.exp(t[i] - top)
        total += a[i]
    lse = top + math.log(total)
    # A feasible target has sum exp(t_k) < 1 (Jensen); at equality the fit is degenerate.
    if lse >= 0.0:
        return FIT_INFEASIBLE
    s = (k - 1) / (2.0 * max(-lse, 1e-12))
    low = math.inf
    for i in range(k):
        a[i] = a[i] / total * s
        low = min(low, a[i])
    if low < _SMALL_START:
        a0 = 0.0
        for i in range(k):
            a0 += a[i]
        psi0 = digamma(a0)
        for i in range(k):
            a[i] = _inverse_digamma(t[i] + psi0)
    return FIT_OK


@njit(cache=True, nogil=True)
def _inverse_digamma(y: float) -> float:
    """psi^-1(y) to a few digits (a start): Minka's x = exp(y) + 1/2 above -2.22, else
    -1 / (y - psi(1)), then three Newton steps, each kept positive."""
    x = math.exp(y) + 0.5 if y >= -2.22 else -1.0 / (y + _EULER)
    for _ in range(3):
        new = x - (digamma(x) - y) * _inverse_trigamma(x)
        x = new if new > 0.0 else 0.5 * x
    return x


@njit(cache=True, nogil=True)
def _newton(t: np.ndarray, a: np.ndarray, g: np.ndarray, w: np.ndarray, tol: float,
            max_iter: int) -> int:
    """Newton's method from a (K,), in place; returns FIT_OK, FIT_NO_CONVERGENCE or
    FIT_DEGENERATE.

    With w = 1 / psi'(a) the Sherman-Morrison step is (g - b) w, g the gradient and
    b = sum(g w) / (sum(w) - 1 / psi'(a0)); the step is halved until alpha stays positive.
    The denominator is negative for any alpha (the log-likelihood is concave); it rounds to
    0 or above only when components a factor 1e8 and more below the largest no longer
    count in it (their w ~ a^2 vanishes beside its): the row is then FIT_DEGENERATE.
    The row stops when its largest relative step is below tol, or when Newton is plainly
    quadratic (the step below 1e-5 and at most 10 times the square of the one before) and
    the next step, about change^3 / previous^2, would be below tol.
    """
    k = t.size
    previous = math.inf
    for _ in range(max_iter):
        a0 = 0.0
        for i in range(k):
            a0 += a[i]
        psi0 = digamma(a0)
        gw, ws = 0.0, 0.0
        for i in range(k):
            g[i] = t[i] - digamma(a[i]) + psi0
            w[i] = _inverse_trigamma(a[i])
            gw += g[i] * w[i]
            ws += w[i]
        den = ws - _inverse_trigamma(a0)
        if not den < 0.0:
            return FIT_DEGENERATE
        b = gw / den
        for i in range(k):
            g[i] = (g[i] - b) * w[i]  # now the step
            if not math.isfinite(g[i]):
                return FIT_DEGENERATE
        scale = 1.0
        while True:
            inside = True
            for i in range(k):
                if a[i] + scale * g[i] <= 0.0:
                    inside = False
                    break
            if inside:
                break
            scale *= 0.5
        change = 0.0
        for i in range(k):
            new = a[i] + scale * g[i]
            change = max(change, abs(new - a[i]) / new)
            a[i] = new
        # Quadratic needs a step before to compare with (a first step, however small,
        # proves nothing).
        quadratic = change < 1e-5 and change <= 10.0 * previous * previous < math.inf
        if change < tol or (quadratic and change * change * change < tol * previous * previous):
            return FIT_OK
        previous = change
    return FIT_NO_CONVERGENCE


@njit(cache=True, nogil=True)
def fit_rows(t: np.ndarray, start: np.ndarray, use_start: bool, tol: float, max_iter: int,
             out: np.ndarray, status: np.ndarray) -> None:
    """The Dirichlet of every row of t (B, K) with psi(a_k) - psi(a_0) = t_k, into out (B, K).

    start (B, K): the starting points if use_start, else Minka's; status (B,): FIT_* per row.
    Each row stops on its own test: its bits do not depend on the rows fitted with it.
    """
    k = t.shape[1]
    g = np.empty(k)
    w = np.empty(k)
    for r in range(t.shape[0]):
        a = out[r]
        code = _start(t[r], a)
        if code == FIT_OK and use_start:
            a[:] = start[r]
        if code == FIT_OK:
            code = _newton(t[r], a, g, w, tol, max_iter)
        status[r] = code



# A linearised start is taken when it moves no component of the prior by more than this
# (relative); farther out Minka's start converges as fast.
_NEAR = 0.1


@njit(cache=True, nogil=True)
def fit_rows_near(t: np.ndarray, priors: np.ndarray, prior_row: np.ndarray, tol: float,
                  max_iter: int, out: np.ndarray, status: np.ndarray) -> None:
    """fit_rows() of posteriors near their priors: t (B, K), each the target of a posterior
    of the prior priors[prior_row[b]] (priors (P, K)).

    An answer moves a row by about one count, so one Newton step from the prior, whose
    digammas and 1 / psi' are the prior's (computed once per prior), lands close: started
    there Newton needs one to two steps fewer. A row moved farther starts at Minka's point.
    The start is a function of the row and its prior only: bits do not depend on the batch.
    """
    n_prior, k = priors.shape
    expected = np.empty((n_prior, k))
    weight = np.empty((n_prior, k))
    denominator = np.empty(n_prior)
    for p in range(n_prior):
        a0 = 0.0
        for i in range(k):
            a0 += priors[p, i]
        psi0 = digamma(a0)
        ws = 0.0
        for i in range(k):
            expected[p, i] = digamma(priors[p, i]) - psi0
            weight[p, i] = _inverse_trigamma(priors[p, i])
            ws += weight[p, i]
        denominator[p] = ws - _inverse_trigamma(a0)
    g = np.empty(k)
    w = np.empty(k)
    for r in range(t.shape[0]):
        a = out[r]
        code = _start(t[r], a)
        if code == FIT_OK:
            p = prior_row[r]
            gw = 0.0
            for i in range(k):
                gw += (t[r, i] - expected[p, i]) * weight[p, i]
            # A degenerate prior (see _newton) has no linearised start.
            near = denominator[p] < 0.0
            b = gw / denominator[p] if near else 0.0
            for i in range(k):
                g[i] = priors[p, i] + (t[r, i] - expected[p, i] - b) * weight[p, i]
                if not (g[i] > 0.0 and abs(g[i] - priors[p, i]) <= _NEAR * priors[p, i]):
                    near = False
            if near:
                a[:] = g
            code = _newton(t[r], a, g, w, tol, max_iter)
        status[r] = code


# -- an answer's update (exact_engine.ExactEngine.update) -----------------------------------

UPDATE_NARROW, UPDATE_IMPOSSIBLE = 10, 11
# Below this, an answer is impossible under the prior (as exact_engine._TINY).
_TINY = 1e-300
# Grid weights this far from a total mass of 1 mean a Beta too narrow for the grid (as
# exact_engine._MASS_TOLERANCE; the caller then integrates on a local rule).
_MASS_TOLERANCE = 1e-5


@njit(cache=True, nogil=True)
def _beta_moments(a: float, b: float, betaln: float, m0: float, m1: float, log_x: np.ndarray,
                  log_1mx: np.ndarray, log_gl: np.ndarray, eps: float, out: np.ndarray) -> bool:
    """quadrature.beta_weights of one Beta(a, b) into out (3, n): mass, mass log x,
    mass log(1 - x); m0, m1 the slivers' masses (regularised incomplete betas at eps).
    Returns whether the grid holds the Beta (its mass sums to 1 within the tolerance)."""
    n = log_x.size
    total = m0 + m1
    for k in range(1, n - 1):
        m = math.exp((a - 1.0) * log_x[k] + (b - 1.0) * log_1mx[k] + log_gl[k] - betaln)
        out[0, k] = m
        out[1, k] = m * log_x[k]
        out[2, k] = m * log_1mx[k]
        total += m
    out[0, 0], out[0, n - 1] = m0, m1
    # Slivers: the density is a power law there; E[log(1 - x)] over [0, eps] ~ -eps a/(a+1).
    out[1, 0] = m0 * (math.log(eps) - 1.0 / a)
    out[2, 0] = -m0 * eps * a / (a + 1.0)
    out[2, n - 1] = m1 * (math.log(eps) - 1.0 / b)
    out[1, n - 1] = -m1 * eps * b / (b + 1.0)
    tolerance = min(1e-6, _MASS_TOLERANCE / (a + b))
    return not (abs(total - 1.0) > tolerance and a > 1.0 and b > 1.0)


@njit(cache=True, nogil=True)
def _fit_target(t: np.ndarray, out: np.ndarray, tol: float, max_iter: int) -> int:
    code = _start(t, out)
    if code != FIT_OK:
        return code
    return _newton(t, out, np.empty(t.size), np.empty(t.size), tol, max_iter)


@njit(cache=True, nogil=True)
def frequency_update(alpha: np.ndarray, component: int, weight: np.ndarray, betaln: float,
                     m0: float, m1: float, log_x: np.ndarray, log_1mx: np.ndarray,
                     log_gl: np.ndarray, eps: float, tol: float, max_iter: int,
                     out: np.ndarray) -> int:
    """The posterior (K,) into out after a frequency answer whose membership on the grid
    is weight (n,), theta_component ~ Beta(alpha_c, alpha_0 - alpha_c) (method §4).

    betaln, m0, m1: that Beta's log normaliser and slivers' masses. Returns FIT_OK, a
    fit's FIT_* failure, UPDATE_NARROW (the grid misses the Beta) or UPDATE_IMPOSSIBLE.
    """
    k = alpha.size
    a0 = 0.0
    for i in range(k):
        a0 += alpha[i]
    a, b = alpha[component], a0 - alpha[component]
    s = np.empty((3, log_x.size))
    if not _beta_moments(a, b, betaln, m0, m1, log_x, log_1mx, log_gl, eps, s):
        return UPDATE_NARROW
    z, e_log, e_log1m = 0.0, 0.0, 0.0
    for n in range(log_x.size):
        z += s[0, n] * weight[n]
        e_log += s[1, n] * weight[n]
        e_log1m += s[2, n] * weight[n]
    if not z > _TINY:
        return UPDATE_IMPOSSIBLE
    # E_post[log theta]: the component from the 1-D moments, the rest scaled by 1 - x.
    t = np.empty(k)
    shift = e_log1m / z - digamma(b)
    for i in range(k):
        t[i] = shift + digamma(alpha[i])
    t[component] = e_log / z
    return _fit_target(t, out, tol, max_iter)


@njit(cache=True, nogil=True)
def choice_update(alpha: np.ndarray, first: int, second: int, u_factor: np.ndarray,
                  tables: np.ndarray, column: int, betaln: np.ndarray, m0: np.ndarray,
                  m1: np.ndarray,
                  log_x: np.ndarray, log_1mx: np.ndarray, log_gl: np.ndarray, eps: float,
                  tol: float, max_iter: int, out: np.ndarray) -> int:
    """The posterior (K,) into out after a choice answer whose membership on the (u, v) grid
    is u_factor (n,) times the table tables[:, column:column + n] (tables: (n, m), C order),
    with theta_first = u ~ Beta(alpha_f, alpha_0 -
    alpha_f), theta_second = (1 - u) v, v ~ Beta(alpha_s, alpha_0 - alpha_f - alpha_s).

    betaln, m0, m1: (2,) those Betas' log normalisers and slivers' masses. The u-moments
    times the table first, row by row (each row added to three accumulators, which the
    compiler vectorises), then the v-moments. Returns as frequency_update().
    """
    k, n = alpha.size, log_x.size
    a0 = 0.0
    for i in range(k):
        a0 += alpha[i]
    rest = a0 - alpha[first] - alpha[second]
    su = np.empty((3, n))
    sv = np.empty((3, n))
    if not _beta_moments(alpha[first], a0 - alpha[first], betaln[0], m0[0], m1[0], log_x,
                         log_1mx, log_gl, eps, su):
        return UPDATE_NARROW
    if not _beta_moments(alpha[second], rest, betaln[1], m0[1], m1[1], log_x, log_1mx,
                         log_gl, eps, sv):
        return UPDATE_NARROW
    r0, r1, r2 = np.zeros(n), np.zeros(n), np.zeros(n)
    for u in range(n):
        c0 = su[0, u] * u_factor[u]
        c1 = su[1, u] * u_factor[u]
        c2 = su[2, u] * u_factor[u]
        row = tables[u, column:column + n]  # a slice: unit stride, no index wrap-around
        for v in range(n):
            x = row[v]
            r0[v] += c0 * x
            r1[v] += c1 * x
            r2[v] += c2 * x
    z, e_v, e_1mv, e_u, e_1mu = 0.0, 0.0, 0.0, 0.0, 0.0
    for v in range(n):
        z += r0[v] * sv[0, v]
        e_v += r0[v] * sv[1, v]
        e_1mv += r0[v] * sv[2, v]
        e_u += r1[v] * sv[0, v]
        e_1mu += r2[v] * sv[0, v]
    if not z > _TINY:
        return UPDATE_IMPOSSIBLE
    # E_post[log theta]: first = u, second = (1 - u) v, the rest scaled by (1 - u)(1 - v).
    t = np.empty(k)
    shift = (e_1mu + e_1mv) / z - digamma(rest)
    for i in range(k):
        t[i] = shift + digamma(alpha[i])
    t[first] = e_u / z
    t[second] = (e_1mu + e_v) / z
    return _fit_target(t, out, tol, max_iter)


def warm_up() -> None:
    """Load every kernel's machine code now (from the cache, or compiled): a process that
    forks workers does it once for all of them."""
    portable.warm_up()
    n = 5
    x = np.linspace(0.1, 0.9, n)
    logs = np.log(x)
    out = np.empty(3)
    alpha = np.ones(3)
    fit_rows(np.full((1, 3), -1.5), np.ones((1, 3)), False, 1e-11, 100, np.empty((1, 3)),
             np.empty(1, dtype=np.int64))
    fit_rows_near(np.full((1, 3), -1.5), np.ones((1, 3)), np.zeros(1, dtype=np.int64), 1e-11,
                  100, np.empty((1, 3)), np.empty(1, dtype=np.int64))
    grid = np.ones((n, n))
    # The learner passes the quadrature's nodes, weights and logs read-only (quadrature.py):
    # each kernel takes both kinds of array, and numba compiles a version for each, so both
    # are loaded (or compiled) here, not in a session's first turn.
    frozen = [a.copy() for a in (x, logs, grid)]
    for a in frozen:
        a.flags.writeable = False
    for xs, ls, g in ((x, logs, grid), tuple(frozen)):
        frequency_update(alpha, 0, xs, 0.0, 0.0, 0.0, ls, ls, ls, 1e-10, 1e-11, 100, out)
        choice_update(alpha, 0, 1, xs, g, 0, np.zeros(2), np.zeros(2), np.zeros(2),
                      ls, ls, ls, 1e-10, 1e-11, 100, out)
