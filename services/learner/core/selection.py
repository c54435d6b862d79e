"""Scoring the pool and choosing the question (SPEC 5, Algorithm 3).

Both criteria are "lower is better" scores, so the threshold learner compares one tau:
- "entropy": Delta H_q = sum_r p(r|q) H(Dir(alpha'_r)) - H(Dir(alpha))   (the paper, eq. 3)
- "mutual_information": -I(theta; r), which needs no posterior fit.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from . import dirichlet
from .engine import PosteriorEngine, QueryEvaluation
from .model import TaskModel
from .questions import Question

__all__ = ["Criterion", "PoolScores", "score_pool"]


class Criterion(StrEnum):
    ENTROPY = "entropy"
    MUTUAL_INFORMATION = "mutual_information"


@dataclass(frozen=True)
class PoolScores:
    """Scores of a pool: questions (Q), scores (Q,), and each question's evaluation."""

    questions: list[Question]
    scores: np.ndarray
    evaluations: list[QueryEvaluation]

    def best(self, allowed: np.ndarray | None = None) -> int:
        """Index of the lowest score (first one on ties), among `allowed` (Q,) if given."""
        scores = self.scores if allowed is None else np.where(allowed, self.scores, np.inf)
        return int(np.argmin(scores))


def score_pool(
    model: TaskModel, pool: list[Question], engine: PosteriorEngine, criterion: Criterion
) -> PoolScores:
    """Evaluate every question; questions on the same row share one engine call."""
    by_row: dict[int | None, list[int]] = defaultdict(list)
    for n, q in enumerate(pool):
        by_row[q.row].append(n)
    evaluations: list[QueryEvaluation | None] = [None] * len(pool)
    scores = np.empty(len(pool))
    fit = criterion is Criterion.ENTROPY
    for row, idx in by_row.items():
        alpha = model.row(row).copy()
        results = engine.evaluate(
            alpha, [pool[n].row_query() for n in idx], fit=fit, information=not fit
        )
        if fit:
            h_prior = dirichlet.entropy(alpha)
            post = np.concatenate([r.posterior for r in results])
            h_post = dirichlet.entropy(post)
            start = 0
            for n, r in zip(idx, results, strict=True):
                stop = start + r.probability.size
                scores[n] = r.probability @ h_post[start:stop] - h_prior
                start = stop
        else:
            for n, r in zip(idx, results, strict=True):
                scores[n] = -r.mutual_information
        for n, r in zip(idx, results, strict=True):
            evaluations[n] = r
    return PoolScores(questions=pool, scores=scores, evaluations=evaluations)  # type: ignore[arg-type]
