"""A fixed quadrature grid on [0, 1] and the Beta weights that integrate against it.

The exact engine integrates memberships, which are fixed functions of p, against Beta
densities that change with every answer. On a fixed grid the memberships are evaluated
once, and a new Beta only costs its density at the nodes: E[g(x)] = sum_k m_k g(x_k).

The grid is composite Gauss-Legendre: uniform panels in the middle, fine enough for the
steepest default membership (width 0.015), and geometrically graded panels towards 0 and
1, where a Beta density with alpha < 1 and the log terms are singular. The last sliver
[0, eps] (and [1 - eps, 1]) is a pseudo-node at x = 0 (x = 1) whose mass is the exact
Beta mass from the regularised incomplete beta and whose log-moment is that of the power
law x^(a - 1) dominating there: E[log x | x < eps] = log eps - 1/a.

Logs and exponentials are the C library's (portable.py): an answer's update reads the
grid, so its bits do not depend on numpy's SIMD loops (docs/numerics.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import special

from . import portable

__all__ = ["Grid", "BetaWeights", "beta_weights", "default_grid"]


@dataclass(frozen=True)
class Grid:
    """Nodes x (n,) including the pseudo-nodes x[0] = 0 and x[-1] = 1, and GL weights.

    log_x, log_1mx: (n,) logs at the nodes (finite placeholders at the pseudo-nodes,
    whose log-moments are computed analytically by beta_weights).
    """

    x: np.ndarray
    gl_weight: np.ndarray
    log_x: np.ndarray
    log_1mx: np.ndarray
    eps: float
    # (n,) log of the GL weights (-inf at the pseudo-nodes, whose weight is 0).
    log_gl_weight: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        log_w = portable.log(self.gl_weight)
        log_w.setflags(write=False)
        object.__setattr__(self, "log_gl_weight", log_w)

    @property
    def n(self) -> int:
        return self.x.size


def _panels(edges: np.ndarray, order: int) -> tuple[np.ndarray, np.ndarray]:
    t, w = np.polynomial.legendre.leggauss(order)
    lo, hi = edges[:-1, None], edges[1:, None]
    half = (hi - lo) / 2
    return (lo + half * (t + 1)).ravel(), (half * w).ravel()


def make_grid(
    *, eps: float = 1e-10, graded_to: float = 0.04, ratio: float = 3.5, middle_panels: int = 23,
    order: int = 8,
) -> Grid:
    """Build the grid (442 nodes by default).

    With the defaults, Beta(a, b) for a, b in [0.05, 300] integrates to 1 within 6e-9 and
    E[log x] is right within 8e-8 (tests/test_exact_engine.py checks both).
    """
    n_graded = int(np.ceil(np.log(graded_to / eps) / np.log(ratio)))
    graded = np.geomspace(eps, graded_to, n_graded + 1)
    middle = np.linspace(graded_to, 1.0 - graded_to, middle_panels + 1)
    left_x, left_w = _panels(graded, order)
    mid_x, mid_w = _panels(middle, order)
    # The right end mirrors the left; computing 1 - x from the small side keeps precision.
    right_small = left_x[::-1]
    x = np.concatenate([[0.0], left_x, mid_x, 1.0 - right_small, [1.0]])
    w = np.concatenate([[0.0], left_w, mid_w, left_w[::-1], [0.0]])
    log, log1p = portable.log, portable.log1p
    log_x = np.concatenate([[0.0], log(left_x), log(mid_x), log1p(-right_small), [0.0]])
    log_1mx = np.concatenate([[0.0], log1p(-left_x), log1p(-mid_x), log(right_small), [0.0]])
    for arr in (x, w, log_x, log_1mx):
        arr.setflags(write=False)
    return Grid(x=x, gl_weight=w, log_x=log_x, log_1mx=log_1mx, eps=eps)


_DEFAULT: Grid | None = None


def default_grid() -> Grid:
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = make_grid()
    return _DEFAULT


@dataclass(frozen=True)
class BetaWeights:
    """Quadrature weights of B Beta distributions on a grid of n nodes.

    moments: (B, 3, n), the rows mass, log_x, log_1mx below, side by side.
    mass:    (B, n) with sum_k mass[b, k] g(x_k) ~ E[g(x)].
    log_x:   (B, n) with sum_k log_x[b, k] g(x_k) ~ E[g(x) log x].
    log_1mx: (B, n) with sum_k log_1mx[b, k] g(x_k) ~ E[g(x) log(1 - x)].
    total:   (B,) sum of mass, 1 up to the quadrature error (a health check).
    """

    moments: np.ndarray

    @property
    def mass(self) -> np.ndarray:
        return self.moments[:, 0]

    @property
    def log_x(self) -> np.ndarray:
        return self.moments[:, 1]

    @property
    def log_1mx(self) -> np.ndarray:
        return self.moments[:, 2]

    @property
    def total(self) -> np.ndarray:
        return self.mass.sum(axis=1)

    def stacked(self) -> np.ndarray:
        """(B, 3, n): mass, log_x, log_1mx."""
        return self.moments

    def take(self, index: np.ndarray) -> BetaWeights:
        """The weights of the Betas at `index` (B',)."""
        return BetaWeights(self.moments[index])


def beta_weights(a: np.ndarray, b: np.ndarray, grid: Grid) -> BetaWeights:
    """Weights of Beta(a, b) on the grid; a, b: (B,) -> BetaWeights of (B, n)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    n = grid.n
    moments = np.empty((a.size, 3, n))
    mass = moments[:, 0]
    inner = slice(1, n - 1)
    # The node weights enter as logs, so one exp gives weight x density.
    log_mass = np.multiply.outer(a - 1.0, grid.log_x[inner])
    log_mass += np.multiply.outer(b - 1.0, grid.log_1mx[inner])
    log_mass += grid.log_gl_weight[inner]
    log_mass -= special.betaln(a, b)[:, None]
    mass[:, inner] = portable.exp(log_mass, out=log_mass)
    eps = grid.eps
    m0 = special.betainc(a, b, eps)
    m1 = special.betainc(b, a, eps)
    mass[:, 0] = m0
    mass[:, -1] = m1
    np.multiply(mass, grid.log_x, out=moments[:, 1])
    np.multiply(mass, grid.log_1mx, out=moments[:, 2])
    # Slivers: the density is a power law there; E[log(1 - x)] over [0, eps] is ~ -eps a/(a+1).
    moments[:, 1, 0] = m0 * (math.log(eps) - 1.0 / a)
    moments[:, 2, 0] = -m0 * eps * a / (a + 1.0)
    moments[:, 2, -1] = m1 * (math.log(eps) - 1.0 / b)
    moments[:, 1, -1] = -m1 * eps * b / (b + 1.0)
    return BetaWeights(moments)
