"""The exact posterior engine: 1-D and 2-D quadrature instead of Monte-Carlo samples.

A frequency query weighs theta_j only, and theta_j ~ Beta(alpha_j, alpha_0 - alpha_j);
a choice query weighs (theta_i, theta_j) = (u, (1 - u) v) with u and v independent Betas
(method §4). Both integrals run on one fixed grid (quadrature.py), so the memberships are
tabulated once per engine: M_f(x_k) for frequency queries and M_r(u_k, (1 - u_k) v_l) for
choice queries. A row then costs its Beta weights plus, for choice queries, one matrix
product per distinct first choice: E[w g(u) h(v)] = (m_u g)^T G_r (m_v h).

Betas too concentrated for the grid (its weights no longer sum to 1) fall back to a
Gauss-Legendre rule placed on mean +- 14 sd, with the memberships evaluated directly.
The result has no sampling noise: the same inputs give the same bits.

Over 600 lines, as one piece: the engine and the tables it tabulates once per memberships
(`_Tables`, the choice tables of each membership kind, the row plans and the local rule) are
used by nothing else and each other only; apart, their private parts would be shared across
modules.
"""

from __future__ import annotations

import numpy as np
from scipy import special

from . import dirichlet, kernels, portable
from .blas import single_blas_thread
from .engine import (
    ChoiceQuery,
    FrequencyQuery,
    LevelQuery,
    QueryEvaluation,
    RowQuery,
    answers_of,
    entropy_of_probabilities,
    targets_choice,
    targets_frequency,
)
from .memberships import Memberships
from .quadrature import BetaWeights, Grid, beta_weights, default_grid

__all__ = ["ExactEngine", "DEFAULT_MEMO_SIZE"]

# Query evaluations an engine remembers: a few review pools' worth (one is up to ~300
# questions at K = 9), a few hundred kilobytes.
DEFAULT_MEMO_SIZE = 2048

# Grid weights whose total mass is this far from 1 mean the Beta is too narrow for the grid.
# The fit amplifies a relative error by about the row's total alpha, so the tolerance
# shrinks with it; on the grid's working range the error is below 6e-9.
_MASS_TOLERANCE = 1e-5
# Below this, an answer is impossible under the prior; its posterior is left at the prior.
_TINY = 1e-300
# The fit's tolerance and step limit (dirichlet.fit_expected_log's defaults).
_FIT_TOL, _FIT_MAX_ITER = 1e-11, 100


def _binary_entropy(m: np.ndarray) -> np.ndarray:
    m = np.clip(m, 0.0, 1.0)
    return -(special.xlogy(m, m) + special.xlogy(1.0 - m, 1.0 - m))


def _level_entropy(levels: np.ndarray) -> np.ndarray:
    """Entropy of the graded answer at each node: levels (L, n) normalised over axis 0."""
    total = levels.sum(axis=0)
    return entropy_of_probabilities((levels / np.where(total > 0, total, 1.0)).T)


class ExactEngine:
    """Quadrature posteriors for one task's memberships.

    memberships: the task's membership functions (any vectorised callables).
    grid:        the quadrature grid; the default reaches ~1e-8 on the accuracy tests' battery.
    """

    name = "exact"

    def __init__(self, memberships: Memberships, grid: Grid | None = None, *,
                 memo_size: int = DEFAULT_MEMO_SIZE):
        self.memberships = memberships
        self.grid = grid or default_grid()
        # Evaluations by (row alpha, query, fit, information): a learner scores the same
        # questions on unchanged rows again and again (the other row of a step after an
        # answer, every row of a demonstration when reviewing it). A query's result does not
        # depend on the queries or rows evaluated with it, so a remembered one is the same
        # bits as a new one. 0 remembers nothing (the benchmark of one selection).
        self._memo: dict[tuple, QueryEvaluation] = {}
        self._memo_size = int(memo_size)
        # Tabulating the memberships is most of an engine's set-up; engines of equal
        # memberships on one grid share the tables (they are read-only).
        self._tables = _Tables.of(memberships, self.grid)
        self._adverbs = self._tables.adverbs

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
        return self.evaluate_rows([(alpha, queries)], fit=fit, information=information)[0]

    def evaluate_rows(
        self,
        rows: list[tuple[np.ndarray, list[RowQuery]]],
        *,
        fit: bool = True,
        information: bool = True,
    ) -> list[list[QueryEvaluation]]:
        """evaluate() of several rows, [(alpha (K,), queries)], with one batched fit for all."""
        if not rows:
            return []
        if self._memo_size <= 0:
            return self._evaluate_rows(rows, fit, information)
        rows = [(np.asarray(alpha, dtype=float), queries) for alpha, queries in rows]
        keys = [[(alpha.tobytes(), q, fit, information) for q in queries]
                for alpha, queries in rows]
        known = [[self._memo.get(key) for key in row_keys] for row_keys in keys]
        missing = [(alpha, [q for q, hit in zip(queries, hits, strict=True) if hit is None])
                   for (alpha, queries), hits in zip(rows, known, strict=True)]
        todo = [n for n, (_, queries) in enumerate(missing) if queries]
        fresh = iter(self._evaluate_rows([missing[n] for n in todo], fit, information))
        results = []
        for n, (row_keys, hits) in enumerate(zip(keys, known, strict=True)):
            new = iter(next(fresh) if todo and todo[0] == n else ())
            if todo and todo[0] == n:
                todo.pop(0)
            out = []
            for key, hit in zip(row_keys, hits, strict=True):
                if hit is None:
                    hit = next(new)
                    self._remember(key, hit)
                out.append(hit)
            results.append(out)
        return results

    def _remember(self, key: tuple, evaluation: QueryEvaluation) -> None:
        """Keep an evaluation; the oldest kept goes first (what a learner asks again is what
        it asked lately)."""
        self._memo[key] = evaluation
        if len(self._memo) > self._memo_size:
            del self._memo[next(iter(self._memo))]

    def _evaluate_rows(self, rows: list[tuple[np.ndarray, list[RowQuery]]], fit: bool,
                       information: bool) -> list[list[QueryEvaluation]]:
        if not rows:
            return []
        with single_blas_thread():
            plans = [_RowPlan(np.asarray(alpha, dtype=float), queries) for alpha, queries in rows]
            # Every Beta of every row in one call: each row's K marginals
            # theta_k ~ Beta(alpha_k, alpha_0 - alpha_k), which the frequency queries and the
            # first choices integrate against, then its choice queries' v-Betas.
            a = np.concatenate([x for p in plans for x in p.beta_a])
            b = np.concatenate([x for p in plans for x in p.beta_b])
            weights = beta_weights(a, b, self.grid)
            narrow = _needs_local_rule(a, b, weights)
            starts = np.cumsum([0] + [p.alpha.size + p.second.size for p in plans])
            y = self._u_products(plans, weights, starts, information)
            moments = []
            for plan, start, y_plan in zip(plans, starts, y, strict=False):
                k, n_choice = plan.alpha.size, plan.second.size
                marginal = slice(start, start + k)
                v = slice(start + k, start + k + n_choice)
                groups = self._moments(plan, BetaWeights(weights.moments[marginal]),
                                       narrow[marginal], BetaWeights(weights.moments[v]),
                                       narrow[v], information, y_plan)
                moments.append((plan.alpha, plan.queries, groups))
            return _finish(moments, fit)

    def _u_products(self, plans: list[_RowPlan], weights: BetaWeights, starts: np.ndarray,
                    information: bool) -> list[tuple | None]:
        """Every row's first choices times the tables in one product (u_products_of_rows;
        None for a row without choice queries): one large product streams the tables once, where a
        row with a single first choice (a PDQ row) would stream them for six vectors."""
        with_choice = [(p, start) for p, start in zip(plans, starts, strict=False) if p.choice]
        if not with_choice:
            return [None] * len(plans)
        y = iter(self._tables.choice.u_products_of_rows(
            [weights.moments[start + p.firsts] for p, start in with_choice], information))
        return [next(y) if p.choice else None for p in plans]

    def _moments(self, plan: _RowPlan, marginals: BetaWeights, narrow: np.ndarray,
                 v_w: BetaWeights, v_narrow: np.ndarray, information: bool,
                 u_products: tuple | None):
        groups = []
        queries = plan.queries
        if plan.freq:
            groups.append((plan.freq, *self._frequency(
                plan.alpha, [queries[n] for n in plan.freq], marginals, narrow)))
        if plan.level:
            groups.append((plan.level, *self._levels(
                plan.alpha, [queries[n] for n in plan.level], marginals, narrow)))
        if plan.choice:
            groups.append((plan.choice, *self._choice(
                plan.alpha, plan.first_idx, plan.first, plan.second, marginals, narrow, v_w,
                v_narrow, information, u_products)))
        return groups

    def update(self, alpha: np.ndarray, query: RowQuery, answer: str) -> np.ndarray:
        """Posterior alpha' (K,) after `answer` to `query` on the row Dir(alpha).

        Only the answer given is integrated and fitted: one table instead of every
        answer's, the u-moments weighed by the answer's u-factor times the table first,
        then the query's v-moments; compiled in one call (kernels.choice_update,
        kernels.frequency_update). The same quadrature as evaluate(), in another order, so
        the two agree to rounding.
        """
        alpha = np.ascontiguousarray(alpha, dtype=float)
        r = answers_of(query).index(answer)
        a0 = alpha.sum()
        if isinstance(query, FrequencyQuery | LevelQuery):
            a, b = alpha[[query.component]], a0 - alpha[[query.component]]
        else:
            i, j = query.first, query.second
            a = np.array([alpha[i], alpha[j]])
            b = np.array([a0 - alpha[i], a0 - alpha[i] - alpha[j]])
        # The Betas' special functions from scipy (as beta_weights), the rest compiled.
        g = self.grid
        betaln, m0, m1 = special.betaln(a, b), special.betainc(a, b, g.eps), special.betainc(
            b, a, g.eps)
        out = np.empty_like(alpha)
        if isinstance(query, FrequencyQuery | LevelQuery):
            weight = (self._tables.freq_w[self._adverbs[query.adverb], r]
                      if isinstance(query, FrequencyQuery) else self._tables.level_w[r])  # (n,)
            status = kernels.frequency_update(
                alpha, query.component, weight, betaln[0], m0[0], m1[0], g.log_x, g.log_1mx,
                g.log_gl_weight, g.eps, _FIT_TOL, _FIT_MAX_ITER, out)
        else:
            u_factor, tables, column = self._tables.choice.answer_factors(r)
            status = kernels.choice_update(
                alpha, i, j, u_factor, tables, column, betaln, m0, m1, g.log_x, g.log_1mx,
                g.log_gl_weight, g.eps, _FIT_TOL, _FIT_MAX_ITER, out)
        if status == kernels.UPDATE_NARROW:
            return self.evaluate(alpha, [query], information=False)[0].posterior[r].copy()
        if status != kernels.FIT_OK:
            # Impossible under the prior, or no Dirichlet matches: nothing is learned.
            return alpha.copy()
        return out

    # -- frequency queries (1-D) --------------------------------------------------------

    def _frequency(self, alpha: np.ndarray, queries: list[FrequencyQuery],
                   marginals: BetaWeights, narrow: np.ndarray):
        """Moments of frequency queries: z (Q, 2), E[answer entropy] (Q,), targets(z).

        marginals: the K components' Beta weights; narrow: (K,) those the grid misses.
        """
        comp = np.array([q.component for q in queries])
        adv = np.array([self._adverbs[q.adverb] for q in queries])
        a0 = alpha.sum()
        weights = marginals.take(comp)
        bad = narrow[comp]
        s = weights.stacked()  # (Q, 3, n)
        moments = np.einsum("qcn,qrn->qrc", s, self._tables.freq_w[adv])  # (Q, 2, 3)
        e_h = np.einsum("qn,qn->q", weights.mass, self._tables.freq_h[adv])
        for q in np.flatnonzero(bad):
            x, w = _local_rule(alpha[comp[q]], a0 - alpha[comp[q]])
            fn = self.memberships.frequency[queries[q].adverb]
            yes = np.clip(fn(x), 0, 1)
            ws = np.stack([yes, 1.0 - yes])
            moments[q] = np.einsum("rn,cn->rc", ws, w.stacked()[0])
            e_h[q] = np.einsum("n,n->", w.mass[0], _binary_entropy(yes))
        return (
            moments[..., 0], e_h,
            lambda z: targets_frequency(alpha, comp, z, moments[..., 1], moments[..., 2]),
        )

    def _levels(self, alpha: np.ndarray, queries: list[LevelQuery], marginals: BetaWeights,
                narrow: np.ndarray):
        """Moments of "how often?" queries: z (Q, L), E[answer entropy] (Q,), targets(z);
        the 1-D integrals of _frequency with the L levels' weights."""
        comp = np.array([q.component for q in queries])
        a0 = alpha.sum()
        weights = marginals.take(comp)
        s = weights.stacked()  # (Q, 3, n)
        moments = np.einsum("qcn,rn->qrc", s, self._tables.level_w)  # (Q, L, 3)
        e_h = weights.mass @ self._tables.level_h
        for q in np.flatnonzero(narrow[comp]):
            x, w = _local_rule(alpha[comp[q]], a0 - alpha[comp[q]])
            levels = self.memberships.level_vector(x)  # (L, nodes)
            moments[q] = np.einsum("rn,cn->rc", levels, w.stacked()[0])
            e_h[q] = np.einsum("n,n->", w.mass[0], _level_entropy(levels))
        return (
            moments[..., 0], e_h,
            lambda z: targets_frequency(alpha, comp, z, moments[..., 1], moments[..., 2]),
        )

    # -- choice queries (2-D) -----------------------------------------------------------

    def _choice(self, alpha: np.ndarray, first_idx: np.ndarray, first: np.ndarray,
                second: np.ndarray, marginals: BetaWeights, narrow: np.ndarray,
                v_w: BetaWeights, v_narrow: np.ndarray, information: bool,
                u_products: tuple[np.ndarray, np.ndarray | None]):
        """Moments of choice queries (first, second: (Q,)): z (Q, 4), E[answer entropy] (Q,),
        targets(z). v_w, v_narrow: the queries' v-Betas and those the grid misses;
        u_products: the distinct first choices' products (u_products_of_rows), first_idx (Q,)
        into them."""
        a0 = alpha.sum()
        # prod[q, v-moment, u-moment, answer] = (u-moment of first)^T G_answer (v-moment of q).
        prod, e_h = self._tables.choice.contract(*u_products, first_idx, v_w.stacked())
        z, e_u, e_1mu = prod[:, 0, 0], prod[:, 0, 1], prod[:, 0, 2]
        e_v, e_1mv = prod[:, 1, 0], prod[:, 2, 0]
        if e_h is None:
            e_h = np.zeros(len(first))
        bad = narrow[first] | v_narrow
        if bad.any():
            z, e_u, e_1mu, e_v, e_1mv, e_h = (np.array(m) for m in (z, e_u, e_1mu, e_v, e_1mv, e_h))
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
        # numpy's own sums, not BLAS: the same bits on any CPU (an answer's update may come
        # here, docs/numerics.md).
        z, e_u, e_1mu = np.einsum("crv,v->cr", y, sv[0])
        return (
            z, e_u, e_1mu, np.einsum("rv,v->r", y[0], sv[1]), np.einsum("rv,v->r", y[0], sv[2]),
            np.einsum("u,uv,v->", su[0], h, sv[0]),
        )


class _RowPlan:
    """One row's queries sorted into frequency and choice queries, and the Betas they need.

    beta_a, beta_b: the row's K marginals, then one v-Beta per choice query,
    v = theta_second / (1 - theta_first) ~ Beta(alpha_second, alpha_0 - alpha_first -
    alpha_second).
    """

    def __init__(self, alpha: np.ndarray, queries: list[RowQuery]):
        self.alpha, self.queries = alpha, queries
        self.freq = [n for n, q in enumerate(queries) if isinstance(q, FrequencyQuery)]
        self.level = [n for n, q in enumerate(queries) if isinstance(q, LevelQuery)]
        # Choice queries grouped by first choice (stable): each group's v-moments lie
        # together, as the products by first choice take them.
        self.choice = sorted((n for n, q in enumerate(queries) if isinstance(q, ChoiceQuery)),
                             key=lambda n: queries[n].first)
        self.first = np.array([queries[n].first for n in self.choice], dtype=int)
        self.second = np.array([queries[n].second for n in self.choice], dtype=int)
        self.firsts, self.first_idx = np.unique(self.first, return_inverse=True)
        a0 = alpha.sum()
        self.beta_a = (alpha, alpha[self.second])
        self.beta_b = (a0 - alpha, a0 - alpha[self.first] - alpha[self.second])


class _ChoiceTables:
    """The choice tables G_r(u_k, v_l) (4 answers) and the answer entropy's, and their products.

    Every table and every moment vector has one sign (weights >= 0, log-weights <= 0), so
    the products below never cancel: a tiny p(r|q) keeps its relative precision. (A
    low-rank factorisation of the tables would be cheaper, but its factors have both signs
    and lose exactly that.)
    """

    def answer_factors(self, r: int) -> tuple[np.ndarray, np.ndarray, int]:
        """Answer r's membership as a u-factor (n,) times a table (n, n) over (u, v): the
        u-factor, the tables side by side (n, m) and the table's first column."""
        raise NotImplementedError

    def u_products_of_rows(self, su: list[np.ndarray], information: bool
                           ) -> list[tuple[np.ndarray, np.ndarray | None]]:
        """Each row's first choices' u-moments su (I_r, 3, n) times the tables:
        [(answers (I_r, 3, 4, n), entropy (I_r, n) of the mass row, None without
        information)]."""
        raise NotImplementedError

    @staticmethod
    def contract(answers: np.ndarray, entropy: np.ndarray | None, first_idx: np.ndarray,
                 sv: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """All moment pairs of every query: (Q, 3 v-moments, 3 u-moments, 4 answers), and the
        expected answer entropy (Q,) (None without the entropy products).

        answers, entropy: u_products_of_rows() of each distinct first choice; first_idx:
        (Q,) into them; sv: (Q, 3, n) v-moments of each query.
        """
        n_first, n = answers.shape[0], answers.shape[-1]
        y = answers.reshape(n_first, 12, n)
        # Queries grouped by first choice: one (3 Q_i, n) @ (n, 12) product per group,
        # instead of copying a first's products out to each of its queries.
        grouped = bool(np.all(first_idx[1:] >= first_idx[:-1]))  # as a _RowPlan has them
        order = None if grouped else np.argsort(first_idx, kind="stable")
        bounds = np.searchsorted(first_idx if grouped else first_idx[order],
                                 np.arange(n_first + 1))
        sv_sorted = sv if grouped else sv[order]
        out = np.empty((first_idx.size, 3, 12))
        e_h = None if entropy is None else np.empty(first_idx.size)
        for g in range(n_first):
            lo, hi = bounds[g], bounds[g + 1]
            if lo < hi:
                np.matmul(sv_sorted[lo:hi], y[g].T, out=out[lo:hi])
                if e_h is not None:
                    # einsum: one dot per query, whose rounding does not depend on Q_i (a
                    # matrix-vector product's would).
                    np.einsum("qn,n->q", sv_sorted[lo:hi, 0], entropy[g], out=e_h[lo:hi])
        if not grouped:
            result = np.empty_like(out)
            result[order] = out
            out = result
            if e_h is not None:
                e_h[order] = e_h.copy()
        return out.reshape(first_idx.size, 3, 3, 4), e_h


class _GeneralChoiceTables(_ChoiceTables):
    """Any choice memberships: the four answers' (n, n) tables side by side, (n, 4 n), and
    the answer entropy's (n, n)."""

    def __init__(self, memberships: Memberships, x: np.ndarray):
        u, v = x[:, None], x[None, :]
        m = memberships.choice_matrix(np.broadcast_to(u, (x.size, x.size)), (1.0 - u) * v)
        total = m.sum(axis=-1, keepdims=True)
        self.entropy = entropy_of_probabilities(m / np.where(total > 0, total, 1.0))
        self.n = x.size
        # [u, answer * n + v]
        self.stack = np.ascontiguousarray(m.transpose(0, 2, 1).reshape(self.n, -1))
        self._ones = np.ones(self.n)
        for arr in (self.entropy, self.stack, self._ones):
            arr.setflags(write=False)

    def answer_factors(self, r: int) -> tuple[np.ndarray, np.ndarray, int]:
        return self._ones, self.stack, r * self.n

    def u_products_of_rows(self, su, information):
        out = []
        for x in su:
            n_first = x.shape[0]
            answers = (x.reshape(-1, self.n) @ self.stack).reshape(n_first, 3, 4, self.n)
            out.append((answers, x[:, 0] @ self.entropy if information else None))
        return out


class _ProductChoiceTables(_ChoiceTables):
    """The product form M_r = A(theta_first) B(theta_second), A, B in {H, L = 1 - H}.

    With theta_first = u and theta_second = (1 - u) v, the u-factor moves to the moments:
    G_either = diag(H(u)) H2, first = diag(H(u)) L2, second = diag(L(u)) H2, neither =
    diag(L(u)) L2, with H2 = H((1 - u) v). Two tables instead of four: half the memory
    streamed per product, the same flops. Given theta the answer is two independent
    "present?" judgements, so the answer entropy is hb(H(u)) + hb(H2).
    """

    def __init__(self, memberships: Memberships, x: np.ndarray):
        present = memberships.present
        self.n = x.size
        self.h_u = np.clip(present(x), 0.0, 1.0)
        self.l_u = 1.0 - self.h_u
        h2 = np.clip(present((1.0 - x[:, None]) * x[None, :]), 0.0, 1.0)
        self.stack = np.ascontiguousarray(np.concatenate([h2, 1.0 - h2], axis=1))  # (n, 2n)
        self.hb_u = _binary_entropy(self.h_u)
        self.hb2 = _binary_entropy(h2)
        # Nodes up to the last where L(u) > 0 (L is 0 beyond, exactly).
        self._l_support = int(np.flatnonzero(self.l_u > 0)[-1]) + 1 if np.any(self.l_u > 0) else 1
        for arr in (self.h_u, self.l_u, self.stack, self.hb_u, self.hb2):
            arr.setflags(write=False)

    def answer_factors(self, r: int) -> tuple[np.ndarray, np.ndarray, int]:
        # CHOICE_ANSWERS order: either = H H2, first = H L2, second = L H2, neither = L L2.
        u_factor = self.h_u if r in (0, 1) else self.l_u
        return u_factor, self.stack, 0 if r in (0, 2) else self.n

    def u_products_of_rows(self, su, information):
        # The answer tables' products of every row in one: it streams the tables once for
        # all rows. Rows ordered (first, u-moment, u-factor), columns (table, v): the
        # product is (first, u-moment, answer, v) in CHOICE_ANSWERS order, as it comes.
        # The entropy products stay per row: a single first choice's is a matrix-vector
        # product, whose rounding differs from a matrix product's, and a row's result
        # should not depend on the rows evaluated with it.
        # L(u) = 1 - H(u) is exactly 0 above some u (H rounds to 1): the L-rows' product
        # stops there, a third fewer terms, the same sums.
        sizes = [x.shape[0] for x in su]
        n_first, n, m = sum(sizes), self.n, self._l_support
        every = np.concatenate(su)
        answers = np.empty((n_first, 3, 4, n))
        flat = answers.reshape(n_first * 3, 4 * n)
        flat[:, :2 * n] = (every * self.h_u).reshape(-1, n) @ self.stack
        flat[:, 2 * n:] = (every[..., :m] * self.l_u[:m]).reshape(-1, m) @ self.stack[:m]
        bounds = np.cumsum([0, *sizes])
        out = []
        for x, lo, hi in zip(su, bounds[:-1], bounds[1:], strict=True):
            entropy = None
            if information:
                mass = x[:, 0]
                entropy = mass @ self.hb2
                entropy += (mass @ self.hb_u)[:, None]
            out.append((answers[lo:hi], entropy))
        return out


class _Tables:
    """Memberships tabulated on a grid: what an ExactEngine computes once.

    freq_w: (F, 2, n) weights of yes / no; freq_h: (F, n) answer entropies;
    choice: the (4 answers + entropy) tables on the (u, v) tensor grid.
    """

    _cache: list[tuple[Memberships, Grid, _Tables]] = []
    _CACHE_SIZE = 8

    def __init__(self, memberships: Memberships, grid: Grid):
        x = grid.x
        self.adverbs = {f: i for i, f in enumerate(memberships.adverbs)}
        m_yes = np.stack([np.clip(memberships.frequency[f](x), 0, 1) for f in self.adverbs])
        self.freq_w = np.stack([m_yes, 1.0 - m_yes], axis=1)
        self.freq_h = _binary_entropy(m_yes)
        # The "how often?" levels: weights (L, n), the answer's entropy given theta (n,).
        self.level_w = memberships.level_vector(x)
        self.level_h = _level_entropy(self.level_w)
        self.choice = (
            _ProductChoiceTables(memberships, x) if memberships.present is not None
            else _GeneralChoiceTables(memberships, x)
        )
        for arr in (self.freq_w, self.freq_h, self.level_w, self.level_h):
            arr.setflags(write=False)

    @classmethod
    def of(cls, memberships: Memberships, grid: Grid) -> _Tables:
        for mem, g, tables in cls._cache:
            if g is grid and _same(mem, memberships):
                return tables
        tables = cls(memberships, grid)
        cls._cache = [(memberships, grid, tables), *cls._cache[: cls._CACHE_SIZE - 1]]
        return tables


def _same(a: Memberships, b: Memberships) -> bool:
    """Equal memberships (callables compare by value when they are dataclasses, else by
    identity); anything whose comparison fails is taken as different."""
    try:
        return bool(a is b or a == b)
    except Exception:
        return False


def _finish(rows, fit) -> list[list[QueryEvaluation]]:
    """Normalise p(r|q), take the information, and fit every (query, answer) in one batch.

    rows: [(alpha (K,), queries, groups)], groups: [(indices into queries, z (Q, R),
    E[answer entropy] (Q,), targets(z) -> (Q, R, K))].
    """
    packed = []  # (row, group index list, prob, mi, possible, targets)
    for r, (_, _, groups) in enumerate(rows):
        for idx, z, e_h, targets_of in groups:
            z = np.maximum(z, 0.0)
            total = z.sum(axis=1, keepdims=True)
            prob = z / np.where(total > 0, total, 1.0)
            mi = np.maximum(entropy_of_probabilities(prob) - e_h, 0.0)
            possible = z > _TINY
            t = targets_of(np.where(possible, z, 1.0)) if fit else None
            packed.append((r, idx, prob, mi, possible, t))
    posteriors = []
    if fit and packed:
        # Impossible answers (z ~ 0) keep the prior: nothing about them can be learned.
        flat = np.concatenate([t[possible] for _, _, _, _, possible, t in packed])
        prior_row = np.concatenate(
            [np.full(int(possible.sum()), r) for r, _, _, _, possible, _ in packed])
        # Each posterior starts near its prior; one that no Dirichlet matches keeps it.
        priors = np.stack([alpha for alpha, _, _ in rows])
        fitted, ok = dirichlet.fit_near(flat, priors, prior_row)
        fitted[~ok] = priors[prior_row[~ok]]
        start = 0
        for r, _, _, _, possible, t in packed:
            post = np.broadcast_to(rows[r][0], t.shape).copy()
            count = int(possible.sum())
            post[possible] = fitted[start:start + count]
            start += count
            posteriors.append(post)
    results: list[list[QueryEvaluation | None]] = [[None] * len(q) for _, q, _ in rows]
    # Read-only: an engine hands the same evaluation to every caller that asks again.
    for arr in [p[2] for p in packed] + posteriors:
        arr.setflags(write=False)
    for g, (r, idx, prob, mi, _, _) in enumerate(packed):
        queries = rows[r][1]
        for row, n in enumerate(idx):
            results[r][n] = QueryEvaluation(
                answers=answers_of(queries[n]),
                probability=prob[row],
                posterior=posteriors[g][row] if fit else None,
                mutual_information=float(mi[row]),
            )
    return results  # type: ignore[return-value]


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
    log_x, log_1mx = portable.log(x), portable.log1p(-x)
    mass = gl * portable.exp((a - 1) * log_x + (b - 1) * log_1mx - special.betaln(a, b))
    return x, BetaWeights(np.stack([mass, mass * log_x, mass * log_1mx])[None])

