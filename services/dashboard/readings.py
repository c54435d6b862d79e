"""What the panels show, computed from the messages: pure functions, no Rerun.

    bits = expected_kl_bits(alpha)                    # (K,) uncertainty of each row, in bits
    edges = chain_edges(start, matrix, ChainRule())   # [(row or None, next, p)] to draw
    kl = kl_from_truth(truth, start_mean, transition_mean)   # KL(truth || model), nats
    top = top_questions(pool, asked_id, 5)            # the best few, the asked one kept

docs/dashboard.md says what each reading means.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.special import digamma
from taskpref.services.core.dirichlet import kl_categorical
from taskpref.services.core.model import TaskModel

__all__ = ["ChainRule", "chain_edges", "expected_kl_bits", "kl_from_truth", "top_questions"]


def expected_kl_bits(alpha: np.ndarray) -> np.ndarray:
    """E[KL(theta || mean)] under Dir(alpha), in bits, (..., K) -> (...): how far a row's
    true distribution may still be from the learned mean; also what one more observed
    action after it would teach (the mutual information of theta and that action). About
    (K - 1) / (2 ln2 * sum(alpha)) for a concentrated row, so it halves as the evidence
    doubles, whether the evidence is observed or told."""
    alpha = np.asarray(alpha, dtype=np.float64)
    total = alpha.sum(axis=-1, keepdims=True)
    mean = alpha / total
    nats = (mean * (digamma(alpha + 1.0) - digamma(total + 1.0) - np.log(mean))).sum(axis=-1)
    return np.maximum(nats, 0.0) / np.log(2.0)


@dataclass(frozen=True)
class ChainRule:
    """Which transitions the Markov-chain panel draws.

    threshold None (adaptive): the `top` most likely next actions of each row (and of pi),
    among those above the row's floor (the least likely value: what nobody has shown yet)
    and at least `relative` times the row's best, so a row draws nothing until something
    was seen or told. threshold p: every transition of probability >= p, a fixed rule.
    """

    top: int = 2
    threshold: float | None = None
    relative: float = 0.5

    def __post_init__(self):
        if self.top < 1:
            raise ValueError(f"chain edges per row must be at least 1, got {self.top}")
        if self.threshold is not None and not 0.0 < self.threshold <= 1.0:
            raise ValueError(f"chain threshold must be in (0, 1], got {self.threshold}")

    def describe(self) -> str:
        if self.threshold is not None:
            return f"transitions >= {self.threshold:g}"
        return f"each row's {self.top} likeliest (>= {self.relative:g} x its best)"


def chain_edges(start: np.ndarray, matrix: np.ndarray, rule: ChainRule,
                skip_rows: Sequence[int] = ()) -> list[tuple[int | None, int, float]]:
    """[(row, next, probability)] of pi (row None) and each row of T (K, K) under `rule`.
    skip_rows: rows never to draw (the end action's: nothing follows it)."""
    edges: list[tuple[int | None, int, float]] = []
    rows = [(None, np.asarray(start, float))]
    rows += [(i, np.asarray(r, float)) for i, r in enumerate(matrix) if i not in skip_rows]
    for row, p in rows:
        if rule.threshold is not None:
            picked = [j for j in range(p.size) if p[j] >= rule.threshold]
        else:
            floor = p.min()
            order = np.argsort(-p, kind="stable")[:rule.top]
            picked = [int(j) for j in order
                      if p[j] > floor + 1e-12 and p[j] >= rule.relative * p.max()]
        edges += [(row, int(j), float(p[j])) for j in picked]
    return edges


def kl_from_truth(truth: TaskModel, start_mean: np.ndarray, transition_mean: np.ndarray
                  ) -> float:
    """KL(truth || model) on posterior means: of pi plus the sum over the rows of T, the
    model's means (K,) and (K, K) as published, in the truth's action order."""
    return float(kl_categorical(truth.start_mean, start_mean)
                 + kl_categorical(truth.transition_mean, transition_mean).sum())


def top_questions(pool: Sequence[tuple[str, float]], asked: str | None,
                  n: int) -> list[tuple[int, str, float]]:
    """[(rank from 1, question id, score)] of the n best (lowest) scores, and the asked
    question at its own rank if it is not among them."""
    ranked = sorted(pool, key=lambda s: s[1])
    out = [(r + 1, qid, score) for r, (qid, score) in enumerate(ranked[:n])]
    if asked is not None and all(qid != asked for _, qid, _ in out):
        out += [(r + 1, qid, score) for r, (qid, score) in enumerate(ranked) if qid == asked]
    return out
