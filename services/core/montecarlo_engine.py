"""The paper's Monte-Carlo posterior engine (Algorithm 2), with samples shared per row.

Draw N samples of the row's Dirichlet, weigh each by the membership of the answer, and
match the weighted mean of log theta (method §4); p(r|q) is the mean weight (eq. 4). One
draw serves every question and answer on the row, which is what makes selection fast;
with `fresh_samples=True` every question and answer draws its own N samples, exactly as
the paper's Algorithm 3 reads (the benchmark's baseline).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy import special

from . import dirichlet
from .blas import single_blas_thread
from .engine import (
    ChoiceQuery,
    FrequencyQuery,
    LevelQuery,
    PosteriorError,
    QueryEvaluation,
    RowQuery,
    answers_of,
    entropy_of_probabilities,
)
from .memberships import LEVEL_ANSWERS, Falling, Memberships, Remainder, Rising

LEVELS = len(LEVEL_ANSWERS)  # the answers of a "how often?" query

__all__ = ["MonteCarloEngine"]

# Samples per chunk: one chunk's weights for a whole pool stay in the CPU cache.
_CHUNK = 4096

def _binary_entropy(m: np.ndarray) -> np.ndarray:
    return -(special.xlogy(m, m) + special.xlogy(1.0 - m, 1.0 - m))


class MonteCarloEngine:
    """Importance-weighted Dirichlet samples.

    memberships:  the task's membership functions.
    n_samples:    N, samples per row (paper: 10^5).
    rng:          the random Generator; the engine's only source of randomness.
    min_effective_samples: below this effective sample size an answer's weighted fit is
                  refused: selection treats it as uninformative, an update raises.
    fresh_samples: draw new samples for every question and answer (literal Algorithm 3).
    threads:      the N samples of a row are drawn and weighed in this many threads, each
                  with its own stream spawned from `rng` (same rng and threads, same bits).
    """

    def __init__(
        self,
        memberships: Memberships,
        *,
        n_samples: int = 100_000,
        rng: np.random.Generator,
        min_effective_samples: float = 100.0,
        fresh_samples: bool = False,
        threads: int = 2,
    ):
        if n_samples < 2:
            raise ValueError(f"n_samples must be at least 2, got {n_samples}")
        if threads < 1:
            raise ValueError(f"threads must be at least 1, got {threads}")
        self.memberships = memberships
        self.n_samples = int(n_samples)
        self.rng = rng
        self.min_effective_samples = float(min_effective_samples)
        self.fresh_samples = fresh_samples
        self.threads = 1 if fresh_samples else int(threads)
        self.name = "literal" if fresh_samples else "montecarlo"

    def evaluate(
        self,
        alpha: np.ndarray,
        queries: list[RowQuery],
        *,
        fit: bool = True,
        information: bool = True,
    ) -> list[QueryEvaluation]:
        """Evaluate queries on the row Dir(alpha); alpha: (K,)."""
        alpha = np.asarray(alpha, dtype=float)
        if self.fresh_samples:
            return [self._evaluate_fresh(alpha, q, fit, information) for q in queries]
        layout = _Layout(queries, self.memberships)
        moments = self._moments(alpha, layout, fit, information)
        return self._results(alpha, layout, moments, fit, information)

    def update(self, alpha: np.ndarray, query: RowQuery, answer: str) -> np.ndarray:
        """Posterior alpha' after `answer`.

        An improbable answer leaves few effective samples; the draw is repeated once with
        ten times N before giving up with PosteriorError (the model then stays as it was).
        """
        for n in (self.n_samples, 10 * self.n_samples):
            engine = self if n == self.n_samples else _with_samples(self, n)
            result = engine.evaluate(alpha, [query], information=False)[0]
            r = result.answer_index(answer)
            if result.effective_samples[r] >= self.min_effective_samples:
                return result.posterior[r]
        raise PosteriorError(
            f"answer {answer!r} to {query} has {result.effective_samples[r]:.1f} effective"
            f" samples even with {n} draws (N = {self.n_samples}, retried at 10 N; minimum"
            f" {self.min_effective_samples:g}); raise n_samples or use the exact engine"
        )

    # -- internals ----------------------------------------------------------------------

    def _moments(self, alpha, layout: _Layout, fit: bool, information: bool) -> _Moments:
        """Draw the row's samples (split over threads) and accumulate the weighted moments."""
        if self.threads == 1:
            samples = dirichlet.sample_components(alpha, self.n_samples, self.rng)
            # The products here are small: BLAS threads cost more than they bring.
            with single_blas_thread():
                return _accumulate(self.memberships, layout, *samples, fit, information)
        parts = np.full(self.threads, self.n_samples // self.threads)
        parts[: self.n_samples % self.threads] += 1
        streams = self.rng.spawn(self.threads)

        def work(n: int, rng: np.random.Generator) -> _Moments:
            samples = dirichlet.sample_components(alpha, int(n), rng)
            return _accumulate(self.memberships, layout, *samples, fit, information)

        # Our threads share the cores; BLAS threads on top would only contend with them.
        with single_blas_thread(), ThreadPoolExecutor(max_workers=self.threads) as pool:
            partial = list(pool.map(work, parts, streams))
        return _Moments.combine(partial)

    def _results(self, alpha, layout: _Layout, m: _Moments, fit: bool, information: bool):
        ess = np.where(m.squares > 0, m.sums**2 / np.where(m.squares > 0, m.squares, 1.0), 0.0)
        posteriors = None
        if fit:
            posteriors = np.broadcast_to(alpha, (layout.n_rows, alpha.size)).copy()
            ok = ess >= self.min_effective_samples
            if ok.any():
                targets = m.weighted_log[ok] / m.sums[ok, None]
                posteriors[ok], refused = _fit_rows(targets, alpha)
                ess[np.flatnonzero(ok)[refused]] = 0.0  # refused: keeps the prior, fails update
        results = []
        for n_q, (q, rows) in enumerate(zip(layout.queries, layout.rows, strict=True)):
            sums = m.sums[rows]
            prob = sums / sums.sum()
            mi = entropy_of_probabilities(prob) - m.answer_h[n_q] / m.n if information else 0.0
            results.append(
                QueryEvaluation(
                    answers=answers_of(q),
                    probability=prob,
                    posterior=None if posteriors is None else posteriors[rows],
                    mutual_information=max(float(mi), 0.0),
                    effective_samples=ess[rows],
                )
            )
        return results

    def _evaluate_fresh(self, alpha, q: RowQuery, fit: bool, information: bool):
        """Algorithm 3 as written: every answer gets its own N samples and its own fit."""
        per_answer = [
            self._evaluate_once(alpha, q, fit, information) for _ in answers_of(q)
        ]
        # p(r|q) from each answer's own samples, normalised (eq. 4).
        z = np.array([res.probability[r] for r, res in enumerate(per_answer)])
        return QueryEvaluation(
            answers=answers_of(q),
            probability=z / z.sum(),
            posterior=np.stack([res.posterior[r] for r, res in enumerate(per_answer)])
            if fit else None,
            mutual_information=float(np.mean([res.mutual_information for res in per_answer])),
            effective_samples=np.array(
                [res.effective_samples[r] for r, res in enumerate(per_answer)]
            ),
        )

    def _evaluate_once(self, alpha, q: RowQuery, fit: bool, information: bool):
        """One question on one fresh draw of N samples."""
        layout = _Layout([q], self.memberships)
        return self._results(alpha, layout, self._moments(alpha, layout, fit, information),
                             fit, information)[0]


def _with_samples(engine: MonteCarloEngine, n: int) -> MonteCarloEngine:
    """The same engine (and random stream) with another sample count."""
    return MonteCarloEngine(
        engine.memberships, n_samples=n, rng=engine.rng,
        min_effective_samples=engine.min_effective_samples, threads=engine.threads,
    )


def _fit_rows(targets: np.ndarray, alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fit each target row; rows no Dirichlet matches keep the prior and are flagged."""
    try:
        return dirichlet.fit_expected_log(targets), np.zeros(len(targets), bool)
    except dirichlet.FitError:
        out, refused = np.empty_like(targets), np.zeros(len(targets), bool)
        for n, t in enumerate(targets):
            try:
                out[n] = dirichlet.fit_expected_log(t)
            except dirichlet.FitError:
                out[n], refused[n] = alpha, True
        return out, refused


class _Layout:
    """The queries of one row grouped for vectorised weights.

    Frequency queries (component, adverb) and choice queries (first, second) are each
    evaluated for all queries of their kind at once. Moments are kept per answer row:
    rows[q] (R,) are query q's rows, in its answer order.
    """

    def __init__(self, queries: list[RowQuery], memberships: Memberships):
        self.queries = queries
        self.freq = [n for n, q in enumerate(queries) if isinstance(q, FrequencyQuery)]
        self.choice = [n for n, q in enumerate(queries) if isinstance(q, ChoiceQuery)]
        self.level = [n for n, q in enumerate(queries) if isinstance(q, LevelQuery)]
        self.level_component = np.array([queries[n].component for n in self.level], dtype=int)
        self.component = np.array([queries[n].component for n in self.freq], dtype=int)
        self.components, self.component_slot = np.unique(self.component, return_inverse=True)
        self.adverbs = sorted({queries[n].adverb for n in self.freq})
        self.adverb = np.array([self.adverbs.index(queries[n].adverb) for n in self.freq], int)
        self.first = np.array([queries[n].first for n in self.choice], dtype=int)
        self.second = np.array([queries[n].second for n in self.choice], dtype=int)
        # Row blocks: [yes | no] for frequency queries, then [either|first|second|neither],
        # then the levels of "how often?" queries (LEVEL_ANSWERS).
        nf, nc, nl = len(self.freq), len(self.choice), len(self.level)
        self.n_rows = 2 * nf + 4 * nc + LEVELS * nl
        self.rows: list[np.ndarray] = [np.empty(0, int)] * len(queries)
        for i, n in enumerate(self.freq):
            self.rows[n] = np.array([i, nf + i])
        for i, n in enumerate(self.choice):
            self.rows[n] = 2 * nf + i + nc * np.arange(4)
        for i, n in enumerate(self.level):
            self.rows[n] = 2 * nf + 4 * nc + i + nl * np.arange(LEVELS)


@dataclass
class _Moments:
    """Sums over samples: of weights (R,), squared weights (R,), weights x log theta (R, K),
    and of the answer-distribution entropy per query (Q,); n samples in all."""

    n: int
    sums: np.ndarray
    squares: np.ndarray
    weighted_log: np.ndarray
    answer_h: np.ndarray

    @classmethod
    def combine(cls, parts: list[_Moments]) -> _Moments:
        return cls(
            n=sum(p.n for p in parts),
            sums=sum(p.sums for p in parts),
            squares=sum(p.squares for p in parts),
            weighted_log=sum(p.weighted_log for p in parts),
            answer_h=sum(p.answer_h for p in parts),
        )


def _accumulate(
    memberships: Memberships,
    layout: _Layout,
    theta: np.ndarray,
    log_theta: np.ndarray,
    fit: bool,
    information: bool,
) -> _Moments:
    """Moments of every answer over samples theta (K, N), a cache-sized chunk at a time."""
    k, n = theta.shape
    product = memberships.present is not None and len(layout.queries) > 1
    raw = _RawSums.zeros(layout, k, product)
    # log theta and a row of ones: one product gives weighted log-sums and sums.
    lt1 = np.ones((k + 1, min(n, _CHUNK)))
    for start in range(0, n, _CHUNK):
        stop = min(start + _CHUNK, n)
        c = stop - start
        lt1[:k, :c] = log_theta[:, start:stop]
        # Components as rows, so gathering a query's component is a contiguous copy.
        raw.add(memberships, layout, theta[:, start:stop], lt1[:, :c].T, product, information)
    raw.n = n
    return raw.assemble(layout, product)


@dataclass
class _RawSums:
    """Additive sums from which every answer's moments follow.

    Frequency queries: yes-weights Y (Qf, chunk); "no" is 1 - Y.
    Product-form choice queries: H (K, chunk) per component and E = H_i H_j per pair; the
    other answers are H_i - E, H_j - E and 1 - H_i - H_j + E, so their sums, squared
    sums and log-sums come from E and per-component sums (Gram matrices of H and H^2)
    without forming them: a third of the work. Other choice memberships: all four rows.
    Arrays with a trailing K + 1 axis hold sums of w * [log theta_1..K, 1].
    """

    n: int
    total: np.ndarray  # (K+1,)
    fy: np.ndarray  # (Qf, K+1)
    y2: np.ndarray  # (Qf,)
    hy: np.ndarray  # (Qf,)
    fe: np.ndarray  # (Qd, K+1)    product form: E = H_i H_j
    fh: np.ndarray  # (K, K+1)
    s2: np.ndarray  # (K,)          sum H^2
    h2h: np.ndarray  # (K, K)       sum H_a^2 H_b
    h2h2: np.ndarray  # (K, K)      sum H_a^2 H_b^2
    hh: np.ndarray  # (K,)          sum of the binary entropy of H
    fd: np.ndarray  # (4 Qd, K+1)  general form, answer-major
    d2: np.ndarray  # (4 Qd,)
    hd: np.ndarray  # (Qd,)
    fl: np.ndarray = None  # (L Ql, K+1)  "how often?" queries, answer-major (L levels)
    l2: np.ndarray = None  # (5 Ql,)
    hl: np.ndarray = None  # (Ql,)

    @classmethod
    def zeros(cls, layout: _Layout, k: int, product: bool) -> _RawSums:
        nf, nc = len(layout.freq), len(layout.choice)
        npr, ngen = (nc, 0) if product else (0, nc)
        z = np.zeros
        nl = len(layout.level)
        return cls(0, z(k + 1), z((nf, k + 1)), z(nf), z(nf), z((npr, k + 1)), z((k, k + 1)),
                   z(k), z((k, k)), z((k, k)), z(k), z((4 * ngen, k + 1)), z(4 * ngen), z(ngen),
                   z((LEVELS * nl, k + 1)), z(LEVELS * nl), z(nl))

    def add(self, memberships, layout, theta_t, lt1, product, information) -> None:
        self.total += lt1.sum(axis=0)
        if layout.freq:
            # Only the components asked about: (F, C, chunk), every (adverb, component)
            # pair summed and the asked ones picked from the sums, not from the samples.
            m = _frequency_memberships(memberships, layout.adverbs, theta_t[layout.components])
            m = m.reshape(-1, m.shape[-1])
            pick = layout.adverb * layout.components.size + layout.component_slot
            self.fy += (m @ lt1)[pick]
            self.y2 += np.einsum("qc,qc->q", m, m)[pick]
            if information:
                self.hy += _binary_entropy(m).sum(axis=1)[pick]
        if layout.level:
            m = memberships.level_vector(theta_t[layout.level_component])  # (5, Ql, chunk)
            self.fl += m.reshape(-1, m.shape[-1]) @ lt1
            self.l2 += np.einsum("rqc,rqc->rq", m, m).ravel()
            if information:
                p = m / np.where((t := m.sum(axis=0, keepdims=True)) > 0, t, 1.0)
                self.hl += -special.xlogy(p, p).sum(axis=(0, 2))
        if not layout.choice:
            return
        if product:
            h = memberships.present(theta_t)  # (K, chunk)
            e = h[layout.first] * h[layout.second]
            self.fe += e @ lt1
            self.fh += h @ lt1
            h2 = h * h
            self.s2 += h2.sum(axis=1)
            self.h2h += h2 @ h.T
            self.h2h2 += h2 @ h2.T
            if information:
                self.hh += _binary_entropy(h).sum(axis=1)
            return
        m = memberships.choice_matrix(theta_t[layout.first], theta_t[layout.second])
        d = np.moveaxis(m, -1, 0).reshape(-1, theta_t.shape[1])  # (4 Qd, chunk)
        self.fd += d @ lt1
        self.d2 += np.einsum("qc,qc->q", d, d)
        if information:
            p = m / np.where((t := m.sum(axis=-1, keepdims=True)) > 0, t, 1.0)
            self.hd += -special.xlogy(p, p).sum(axis=(1, 2))

    def combine(self, other: _RawSums) -> _RawSums:
        return _RawSums(*(getattr(self, f) + getattr(other, f) for f in self.__dataclass_fields__))

    def assemble(self, layout: _Layout, product: bool) -> _Moments:
        """Per-answer moments in the layout's row order [yes | no | either|first|second|neither]."""
        nf, nc = len(layout.freq), len(layout.choice)
        n = float(self.n)
        rows = np.zeros((layout.n_rows, self.total.size))
        squares = np.zeros(layout.n_rows)
        answer_h = np.zeros(len(layout.queries))
        rows[:nf], rows[nf : 2 * nf] = self.fy, self.total - self.fy
        squares[:nf] = self.y2
        squares[nf : 2 * nf] = n - 2 * self.fy[:, -1] + self.y2
        answer_h[layout.freq] = self.hy
        base = 2 * nf
        if nc and product:
            i, j = layout.first, layout.second
            e, hi, hj = self.fe, self.fh[i], self.fh[j]
            blocks = (e, hi - e, hj - e, self.total - hi - hj + e)
            s1i, s1j, s2i, s2j = hi[:, -1], hj[:, -1], self.s2[i], self.s2[j]
            a2b, ab2, a2b2 = self.h2h[i, j], self.h2h[j, i], self.h2h2[i, j]
            sq = (
                a2b2,
                s2i - 2 * a2b + a2b2,
                s2j - 2 * ab2 + a2b2,
                n - 2 * s1j + s2j - 2 * s1i + 4 * e[:, -1] - 2 * ab2 + s2i - 2 * a2b + a2b2,
            )
            scale = s1i + s1j + 1.0
            for r in range(4):
                rows[base + r * nc : base + (r + 1) * nc] = blocks[r]
                # A sum far below the terms it was subtracted from has lost its digits:
                # report no effective samples rather than noise.
                lost = blocks[r][:, -1] < 1e-9 * scale
                squares[base + r * nc : base + (r + 1) * nc] = np.where(lost, np.inf, sq[r])
                # Rounding can leave such a sum a hair below zero; a weight sum is not.
                rows[base + r * nc : base + (r + 1) * nc, -1] = np.maximum(blocks[r][:, -1], 0.0)
            # Given theta the answer is two independent "present?" judgements.
            answer_h[layout.choice] = self.hh[i] + self.hh[j]
        elif nc:
            rows[base:base + 4 * nc], squares[base:base + 4 * nc] = self.fd, self.d2
            answer_h[layout.choice] = self.hd
        if layout.level:
            rows[base + 4 * nc:], squares[base + 4 * nc:] = self.fl, self.l2
            answer_h[layout.level] = self.hl
        k = self.total.size - 1
        return _Moments(self.n, rows[:, k], squares, rows[:, :k], answer_h)


def _frequency_memberships(memberships: Memberships, adverbs: list[str], theta: np.ndarray):
    """(F, K, chunk) clipped M_f(theta) for the adverbs; a Remainder reuses the others."""
    out = np.empty((len(adverbs), *theta.shape))
    done: dict[str, np.ndarray] = {}
    names = {id(fn): f for f, fn in memberships.frequency.items()}

    def value(f: str) -> np.ndarray:
        if f not in done:
            fn = memberships.frequency[f]
            others = [names.get(id(o)) for o in fn.others] if isinstance(fn, Remainder) else None
            if others is not None and None not in others:
                done[f] = np.clip(1.0 - sum(value(o) for o in others), 0.0, 1.0)
            elif isinstance(fn, Rising | Falling):
                done[f] = fn(theta)  # a logistic: in [0, 1] already
            else:
                done[f] = np.clip(fn(theta), 0.0, 1.0)
        return done[f]

    for n, f in enumerate(adverbs):
        out[n] = value(f)
    return out
