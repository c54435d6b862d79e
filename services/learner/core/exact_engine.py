"""The exact posterior engine: 1-D and 2-D quadrature instead of Monte-Carlo samples.

A frequency query weighs theta_j only, and theta_j ~ Beta(alpha_j, alpha_0 - alpha_j);
a choice query weighs (theta_i, theta_j) = (u, (1 - u) v) with u and v independent Betas
(SPEC 4). Both integrals run on one fixed grid (quadrature.py), so the memberships are
tabulated once per engine: M_f(x_k) for frequency queries and M_r(u_k, (1 - u_k) v_l) for
choice queries. A row then costs its Beta weights plus, for choice queries, one matrix
product per distinct first choice: E[w g(u) h(v)] = (m_u g)^T G_r (m_v h).

Betas too concentrated for the grid (its weights no longer sum to 1) fall back to a
Gauss-Legendre rule placed on mean +- 14 sd, with the memberships evaluated directly.
The result has no sampling noise: the same inputs give the same bits.
"""

from __future__ import annotations

import numpy as np
from scipy import special

from . import dirichlet
from .blas import single_blas_thread
from .engine import (
    ChoiceQuery,
    FrequencyQuery,
    QueryEvaluation,
    RowQuery,
    answers_of,
    entropy_of_probabilities,
    targets_choice,
    targets_frequency,
)
from .memberships import Memberships
from .quadrature import BetaWeights, Grid, beta_weights, default_grid

__all__ = ["ExactEngine"]

# Grid weights whose total mass is this far from 1 mean the Beta is too narrow for the grid.
# The fit amplifies a relative error by about the row's total alpha, so the tolerance
# shrinks with it; on the grid's working range the error is below 6e-9.
_MASS_TOLERANCE = 1e-5
# Below this, an answer is impossible under the prior; its posterior is left at the prior.
_TINY = 1e-300


def _binary_entropy(m: np.ndarray) -> np.ndarray:
    m = np.clip(m, 0.0, 1.0)
    return -(special.xlogy(m, m) + special.xlogy(1.0 - m, 1.0 - m))


class ExactEngine:
    """Quadrature posteriors for one task's memberships.

    memberships: the task's membership functions (any vectorised callables).
    grid:        the quadrature grid; the default reaches ~1e-8 on the SPEC battery.
    """

    name = "exact"

    def __init__(self, memberships: Memberships, grid: Grid | None = None):
        self.memberships = memberships
        self.grid = grid or default_grid()
        x = self.grid.x
        # Frequency tables: (F, 2, n) weights of yes / no, and (F, n) answer entropies.
        self._adverbs = {f: i for i, f in enumerate(memberships.adverbs)}
        m_yes = np.stack([np.clip(memberships.frequency[f](x), 0, 1) for f in self._adverbs])
        self._freq_w = np.stack([m_yes, 1.0 - m_yes], axis=1)
        self._freq_h = _binary_entropy(m_yes)
        # Choice tables on the (u, v) tensor grid: (4, n, n) weights, (n, n) answer entropy.
        u, v = x[:, None], x[None, :]
        m = memberships.choice_matrix(np.broadcast_to(u, (x.size, x.size)), (1.0 - u) * v)
        self._choice_w = np.ascontiguousarray(np.moveaxis(m, -1, 0))
        total = m.sum(axis=-1, keepdims=True)
        self._choice_h = entropy_of_probabilities(m / np.where(total > 0, total, 1.0))
        # One matrix holding [G_either | G_first | G_second | G_neither | G_entropy] side by side.
        n = x.size
        self._choice_stack = np.concatenate(
            [self._choice_w.transpose(1, 0, 2).reshape(n, 4 * n), self._choice_h], axis=1
        )

    # -- public API -------------------------------------------------------------------

    def evaluate(
        self,
        alpha: np.ndarray,
        queries: list[RowQuery],
        *,
        fit: bool = True,
        information: bool = True,
    ) -> list[QueryEvaluation]:
        """Evaluate queries on the row Dir(alpha); alpha: (K,), returns one result per query.

        Without `information` the mutual information is reported as 0 for choice queries.
        """
        with single_blas_thread():
            return self._evaluate(np.asarray(alpha, dtype=float), queries, fit, information)

    def _evaluate(self, alpha: np.ndarray, queries: list[RowQuery], fit: bool, information: bool):
        freq = [n for n, q in enumerate(queries) if isinstance(q, FrequencyQuery)]
        choice = [n for n, q in enumerate(queries) if isinstance(q, ChoiceQuery)]
        groups = []
        if freq:
            groups.append((freq, *self._frequency(alpha, [queries[n] for n in freq])))
        if choice:
            groups.append(
                (choice, *self._choice(alpha, [queries[n] for n in choice], information))
            )
        return _finish(alpha, queries, groups, fit)

    def update(self, alpha: np.ndarray, query: RowQuery, answer: str) -> np.ndarray:
        """Posterior alpha' (K,) after `answer` to `query` on the row Dir(alpha)."""
        result = self.evaluate(alpha, [query])[0]
        return result.posterior[result.answer_index(answer)]

    # -- frequency queries (1-D) --------------------------------------------------------

    def _frequency(self, alpha: np.ndarray, queries: list[FrequencyQuery]):
        """Moments of frequency queries: z (Q, 2), E[answer entropy] (Q,), targets(z)."""
        comp = np.array([q.component for q in queries])
        adv = np.array([self._adverbs[q.adverb] for q in queries])
        a0 = alpha.sum()
        weights = beta_weights(alpha[comp], a0 - alpha[comp], self.grid)
        bad = _needs_local_rule(alpha[comp], a0 - alpha[comp], weights)
        s = weights.stacked()  # (Q, 3, n)
        moments = np.einsum("qcn,qrn->qrc", s, self._freq_w[adv])  # (Q, 2, 3)
        e_h = np.einsum("qn,qn->q", weights.mass, self._freq_h[adv])
        for q in np.flatnonzero(bad):
            x, w = _local_rule(alpha[comp[q]], a0 - alpha[comp[q]])
            fn = self.memberships.frequency[queries[q].adverb]
            yes = np.clip(fn(x), 0, 1)
            ws = np.stack([yes, 1.0 - yes])
            moments[q] = ws @ w.stacked()[0].T
            e_h[q] = w.mass[0] @ _binary_entropy(yes)
        return (
            moments[..., 0], e_h,
            lambda z: targets_frequency(alpha, comp, z, moments[..., 1], moments[..., 2]),
        )

    # -- choice queries (2-D) -----------------------------------------------------------

    def _choice(self, alpha: np.ndarray, queries: list[ChoiceQuery], information: bool = True):
        """Moments of choice queries: z (Q, 4), E[answer entropy] (Q,), targets(z)."""
        first = np.array([q.first for q in queries])
        second = np.array([q.second for q in queries])
        a0 = alpha.sum()
        n = self.grid.n
        firsts, first_idx = np.unique(first, return_inverse=True)
        u_w = beta_weights(alpha[firsts], a0 - alpha[firsts], self.grid)
        v_w = beta_weights(alpha[second], a0 - alpha[first] - alpha[second], self.grid)
        # (I*3, n) @ (n, 5n): every first choice's u-moments against every answer table.
        # Without the information, the entropy table's fifth of the product is skipped.
        tables = 5 if information else 4
        stack = self._choice_stack[:, : tables * n]
        y = (u_w.stacked().reshape(-1, n) @ stack).reshape(firsts.size, 3, tables, n)
        y = y[first_idx]  # (Q, 3 u-moments, 5 tables, n)
        sv = v_w.stacked()  # (Q, 3 v-moments, n)
        w_y = y[:, :, :4]
        z = np.einsum("qrn,qn->qr", w_y[:, 0], sv[:, 0])
        e_u = np.einsum("qrn,qn->qr", w_y[:, 1], sv[:, 0])
        e_1mu = np.einsum("qrn,qn->qr", w_y[:, 2], sv[:, 0])
        e_v = np.einsum("qrn,qn->qr", w_y[:, 0], sv[:, 1])
        e_1mv = np.einsum("qrn,qn->qr", w_y[:, 0], sv[:, 2])
        e_h = np.einsum("qn,qn->q", y[:, 0, 4], sv[:, 0]) if information else np.zeros(len(first))
        bad = _needs_local_rule(alpha[firsts], a0 - alpha[firsts], u_w)[first_idx] | (
            _needs_local_rule(alpha[second], a0 - alpha[first] - alpha[second], v_w)
        )
        for q in np.flatnonzero(bad):
            i, j = first[q], second[q]
            z[q], e_u[q], e_1mu[q], e_v[q], e_1mv[q], e_h[q] = self._choice_local(
                alpha[i], a0 - alpha[i], alpha[j], a0 - alpha[i] - alpha[j]
            )
        return (
            z, e_h,
            lambda zz: targets_choice(alpha, first, second, zz, e_u, e_1mu, e_v, e_1mv),
        )

    def _choice_local(self, au: float, bu: float, av: float, bv: float):
        """One choice query on Beta-adapted nodes, memberships evaluated directly."""
        xu, wu = _local_rule(au, bu) if not _fits_grid(au, bu, self.grid) else _grid_rule(
            au, bu, self.grid)
        xv, wv = _local_rule(av, bv) if not _fits_grid(av, bv, self.grid) else _grid_rule(
            av, bv, self.grid)
        u, v = xu[:, None], xv[None, :]
        m = self.memberships.choice_matrix(np.broadcast_to(u, (xu.size, xv.size)), (1.0 - u) * v)
        total = m.sum(axis=-1, keepdims=True)
        h = entropy_of_probabilities(m / np.where(total > 0, total, 1.0))
        su, sv = wu.stacked()[0], wv.stacked()[0]  # (3, nu), (3, nv)
        y = np.einsum("cu,uvr->crv", su, m)  # (3, 4, nv)
        return (
            y[0] @ sv[0], y[1] @ sv[0], y[2] @ sv[0], y[0] @ sv[1], y[0] @ sv[2],
            su[0] @ h @ sv[0],
        )


def _finish(alpha, queries, groups, fit) -> list[QueryEvaluation]:
    """Normalise p(r|q), take the information, and fit every (query, answer) in one batch.

    groups: (indices into queries, z (Q, R), E[answer entropy] (Q,), targets(z) -> (Q, R, K)).
    """
    results: list[QueryEvaluation | None] = [None] * len(queries)
    packed = []
    for idx, z, e_h, targets_of in groups:
        z = np.maximum(z, 0.0)
        total = z.sum(axis=1, keepdims=True)
        prob = z / np.where(total > 0, total, 1.0)
        mi = np.maximum(entropy_of_probabilities(prob) - e_h, 0.0)
        possible = z > _TINY
        t = targets_of(np.where(possible, z, 1.0)) if fit else None
        packed.append((idx, prob, mi, possible, t))
    posteriors = {}
    if fit:
        # Impossible answers (z ~ 0) keep the prior: nothing about them can be learned.
        flat = [t[possible] for _, _, _, possible, t in packed]
        fitted = _fit_or_prior(np.concatenate(flat), alpha) if flat else None
        start = 0
        for g, (_, _, _, possible, t) in enumerate(packed):
            post = np.broadcast_to(alpha, t.shape).copy()
            count = int(possible.sum())
            post[possible] = fitted[start:start + count]
            start += count
            posteriors[g] = post
    for g, (idx, prob, mi, _, _) in enumerate(packed):
        for row, n in enumerate(idx):
            results[n] = QueryEvaluation(
                answers=answers_of(queries[n]),
                probability=prob[row],
                posterior=posteriors[g][row] if fit else None,
                mutual_information=float(mi[row]),
            )
    return results  # type: ignore[return-value]


def _fit_or_prior(targets: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Fit every target; one that no Dirichlet matches keeps the prior (reported by the caller)."""
    try:
        return dirichlet.fit_expected_log(targets)
    except dirichlet.FitError:
        out = np.empty_like(targets)
        for n, t in enumerate(targets):
            try:
                out[n] = dirichlet.fit_expected_log(t)
            except dirichlet.FitError:
                out[n] = alpha
        return out


def _needs_local_rule(a: np.ndarray, b: np.ndarray, weights: BetaWeights) -> np.ndarray:
    """(B,) Betas the grid misses: too narrow for it. The local rule needs a, b > 1 (no
    endpoint singularity); below that the grid stays the better of the two."""
    tolerance = np.minimum(1e-6, _MASS_TOLERANCE / (a + b))
    return (np.abs(weights.total - 1.0) > tolerance) & (a > 1.0) & (b > 1.0)


def _fits_grid(a: float, b: float, grid: Grid) -> bool:
    w = beta_weights(np.array([a]), np.array([b]), grid)
    return not bool(_needs_local_rule(np.array([a]), np.array([b]), w)[0])


def _grid_rule(a: float, b: float, grid: Grid) -> tuple[np.ndarray, BetaWeights]:
    return grid.x, beta_weights(np.array([a]), np.array([b]), grid)


def _local_rule(a: float, b: float, panels: int = 12, order: int = 10):
    """Gauss-Legendre on mean +- 14 sd for a narrow Beta (a, b > 1, so no endpoint singularity)."""
    mean = a / (a + b)
    sd = np.sqrt(a * b / ((a + b) ** 2 * (a + b + 1)))
    lo, hi = max(mean - 14 * sd, 0.0), min(mean + 14 * sd, 1.0)
    t, w = np.polynomial.legendre.leggauss(order)
    edges = np.linspace(lo, hi, panels + 1)
    half = (edges[1:] - edges[:-1])[:, None] / 2
    x = (edges[:-1, None] + half * (t + 1)).ravel()
    gl = (half * w).ravel()
    log_x, log_1mx = np.log(x), np.log1p(-x)
    mass = gl * np.exp((a - 1) * log_x + (b - 1) * log_1mx - special.betaln(a, b))
    weights = BetaWeights(
        mass=mass[None, :], log_x=(mass * log_x)[None, :], log_1mx=(mass * log_1mx)[None, :]
    )
    return x, weights

