"""Scoring the pool and choosing the question (method §5, Algorithm 3).

Both criteria are "lower is better" scores, so the threshold learner compares one tau:
- "entropy": Delta H_q = sum_r p(r|q) H(Dir(alpha'_r)) - H(Dir(alpha))   (the paper, eq. 3)
- "mutual_information": -I(theta; r), which needs no posterior fit.
- "risk": sum_r p(r|q) R(alpha'_r) - R(alpha), R the expected KL(theta || posterior mean)
  (dirichlet.mean_risk): the answer's expected gain in the measure the learner is judged by.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from . import dirichlet
from .engine import PosteriorEngine, QueryEvaluation
from .model import TaskModel
from .questions import Question
from .strategies import DEFAULT_CRITERION, Criterion, check_tau, tau_range

__all__ = ["Criterion", "DEFAULT_CRITERION", "PoolScores", "score_pool", "tau_range",
           "check_tau", "TIE", "AS_GOOD"]

# Relative width of a tie between scores: far above rounding (~1e-14 here), far below the
# exact engine's accuracy (~1e-8).
TIE = 1e-12
# Relative distance from the best score within which a question is as good as the best: the
# exact engine's accuracy. Symmetric questions score apart by the posterior fits' residuals
# (up to ~1e-11), which another CPU's rounding reorders (docs/numerics.md, "Near ties").
AS_GOOD = 1e-8


@dataclass(frozen=True)
class PoolScores:
    """Scores of a pool: questions (Q), scores (Q,), and each question's evaluation."""

    questions: list[Question]
    scores: np.ndarray
    evaluations: list[QueryEvaluation]

    def best(self, allowed: np.ndarray | None = None, prefer: Question | None = None) -> int:
        """Index of the lowest score (first one on ties), among `allowed` (Q,) if given.

        Scores within TIE of the lowest are ties: questions that are symmetric under the
        model score the same up to rounding, and which one rounding favours should not
        decide what is asked. prefer: a question of the pool taken instead when it is
        allowed and scores within AS_GOOD of the lowest (relearning follows the recorded
        choice among questions the engine cannot tell apart).
        """
        scores = self.scores if allowed is None else np.where(allowed, self.scores, np.inf)
        low = float(np.min(scores))
        if not np.isfinite(low):
            return int(np.argmin(scores))
        if prefer is not None and prefer in self.questions:
            n = self.questions.index(prefer)
            if scores[n] <= low + AS_GOOD * max(1.0, abs(low)):
                return n
        return int(np.argmax(scores <= low + TIE * max(1.0, abs(low))))


def score_pool(
    model: TaskModel, pool: list[Question], engine: PosteriorEngine, criterion: Criterion
) -> PoolScores:
    """Evaluate every question; questions on the same row share one engine call.

    An engine with `evaluate_rows` (the exact engine) takes all rows in one call and fits
    every posterior of the pool in one batch.
    """
    by_row: dict[int | None, list[int]] = defaultdict(list)
    for n, q in enumerate(pool):
        by_row[q.row].append(n)
    if not pool:
        return PoolScores(questions=pool, scores=np.empty(0), evaluations=[])
    fit = criterion is not Criterion.MUTUAL_INFORMATION
    measure = dirichlet.mean_risk if criterion is Criterion.RISK else dirichlet.entropy
    rows = [(model.row(row).copy(), [pool[n].row_query() for n in idx])
            for row, idx in by_row.items()]
    evaluate_rows = getattr(engine, "evaluate_rows", None)
    if evaluate_rows is not None:
        per_row = evaluate_rows(rows, fit=fit, information=not fit)
    else:
        per_row = [engine.evaluate(alpha, queries, fit=fit, information=not fit)
                   for alpha, queries in rows]
    evaluations: list[QueryEvaluation | None] = [None] * len(pool)
    for idx, results in zip(by_row.values(), per_row, strict=True):
        for n, r in zip(idx, results, strict=True):
            evaluations[n] = r
    order = [n for idx in by_row.values() for n in idx]
    if fit:
        # One entropy call for every prior row and one for every posterior of the pool.
        h_prior = measure(np.stack([alpha for alpha, _ in rows]))
        prior_of = np.concatenate([np.full(len(idx), r) for r, idx in enumerate(by_row.values())])
        h_post = measure(np.concatenate([evaluations[n].posterior for n in order]))
        sizes = np.array([evaluations[n].probability.size for n in order])
        prob = np.concatenate([evaluations[n].probability for n in order])
        weighted = np.add.reduceat(prob * h_post, np.concatenate([[0], np.cumsum(sizes)[:-1]]))
        scores = np.empty(len(pool))
        scores[order] = weighted - h_prior[prior_of]
    else:
        scores = np.array([-evaluations[n].mutual_information for n in range(len(pool))])
    return PoolScores(questions=pool, scores=scores, evaluations=evaluations)  # type: ignore[arg-type]
