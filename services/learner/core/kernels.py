"""Compiled loops of the learning core (numba): the Dirichlet fit, row by row.

The fit's work is small per row (K digammas per Newton step) and a learner fits thousands
of rows, one at a time for an answer and a few hundred at once for a selection; in numpy
each step is some twenty array operations whose call overhead outweighs their arithmetic.
Compiled, a row costs its arithmetic. No fast-math: every operation is IEEE as written, so
the bits are the same on every run and every machine. `cache=True` keeps the machine code
beside the sources, so only the first start after a change compiles (about a second).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["FIT_OK", "FIT_INFEASIBLE", "FIT_NOT_FINITE", "FIT_NO_CONVERGENCE", "fit_rows",
           "digamma"]

FIT_OK, FIT_INFEASIBLE, FIT_NOT_FINITE, FIT_NO_CONVERGENCE = 0, 1, 2, 3


@njit(cache=True, nogil=True)
def digamma(x: float) -> float:
    """psi(x) for x > 0, to a few ulp (the algorithm of Cephes' psi, as scipy's).

    Below 10, psi(x) = psi(x + m) - sum_i 1 / (x + i), the sum kept as one fraction (one
    division instead of m; every term is positive, so nothing cancels); from 10 on the
    asymptotic series to x^-14, whose next term is below 5e-17.
    """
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
    asymptotic series at y = x + 4 to y^-7.
    """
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
    psi(x) ~ log x - 1/2x, sum_k m_k t_k = sum_k m_k log m_k - (K - 1) / (2 s)."""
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
    for i in range(k):
        a[i] = a[i] / total * s
    return FIT_OK


@njit(cache=True, nogil=True)
def _newton(t: np.ndarray, a: np.ndarray, g: np.ndarray, w: np.ndarray, tol: float,
            max_iter: int) -> int:
    """Newton's method from a (K,), in place; returns FIT_OK or FIT_NO_CONVERGENCE.

    With w = 1 / psi'(a) the Sherman-Morrison step is (g - b) w, g the gradient and
    b = sum(g w) / (sum(w) - 1 / psi'(a0)); the step is halved until alpha stays positive.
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
        b = gw / (ws - _inverse_trigamma(a0))
        for i in range(k):
            g[i] = (g[i] - b) * w[i]  # now the step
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
        quadratic = change < 1e-5 and change <= 10.0 * previous * previous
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
