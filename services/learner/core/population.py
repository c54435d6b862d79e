"""A population prior: a new person starts from what earlier people did (docs/learning.md).

The prior of a row is the task's prior plus `strength` times the row's frequencies over the
earlier people's counts (nothing for a row nobody took). The strength is the one, from a fixed
grid, under which each earlier person's demonstrations are most likely given the others (leave
one person out, Dirichlet-multinomial marginal likelihood), so people who differ get a weak
prior and people who agree a strong one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy import special

from .task import Task

__all__ = ["STRENGTHS", "PopulationPrior", "fit_population_prior", "counts_of"]

STRENGTHS = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)


def counts_of(k: int, demonstrations: Sequence[Sequence[int]]) -> tuple[np.ndarray, np.ndarray]:
    """Start (K,) and transition (K, K) counts of demonstrations (action indices)."""
    start, trans = np.zeros(k), np.zeros((k, k))
    for demo in demonstrations:
        if demo:
            start[demo[0]] += 1
        for a, b in zip(demo, demo[1:], strict=False):
            trans[a, b] += 1
    return start, trans


def _log_evidence(alpha: np.ndarray, counts: np.ndarray) -> float:
    """log Dirichlet-multinomial marginal likelihood of the counts, summed over rows (..., K)."""
    a0, n0 = alpha.sum(-1), counts.sum(-1)
    return float(np.sum(special.gammaln(a0) - special.gammaln(a0 + n0))
                 + np.sum(special.gammaln(alpha + counts) - special.gammaln(alpha)))


def _frequencies(counts: np.ndarray) -> np.ndarray:
    """Rows of counts (..., K) as frequencies; a row nobody took stays 0 (adds nothing)."""
    total = counts.sum(-1, keepdims=True)
    return np.divide(counts, total, out=np.zeros_like(counts), where=total > 0)


@dataclass(frozen=True)
class PopulationPrior:
    """The fitted prior: strength, and each strength's held-out log likelihood (S,)."""

    task: Task
    strength: float
    strengths: tuple[float, ...]
    log_likelihood: np.ndarray


def fit_population_prior(
    task: Task, people: Sequence[Sequence[Sequence[int]]], strengths: Sequence[float] = STRENGTHS
) -> PopulationPrior:
    """The task with a prior fitted to `people` (each a list of demonstrations).

    With fewer than two people there is nothing to hold out: the task's prior is kept.
    """
    if len(people) < 2:
        return PopulationPrior(task, 0.0, (0.0,), np.zeros(1))
    counts = [counts_of(task.k, p) for p in people]
    total_s = sum(c[0] for c in counts)
    total_t = sum(c[1] for c in counts)
    scores = np.zeros(len(strengths))
    for s_start, s_trans in counts:
        m_start, m_trans = _frequencies(total_s - s_start), _frequencies(total_t - s_trans)
        for n, strength in enumerate(strengths):
            scores[n] += _log_evidence(task.start_prior + strength * m_start, s_start)
            scores[n] += _log_evidence(task.transition_prior + strength * m_trans, s_trans)
    best = float(strengths[int(np.argmax(scores))])
    m_start, m_trans = _frequencies(total_s), _frequencies(total_t)
    fitted = replace(task, start_prior=task.start_prior + best * m_start,
                     transition_prior=task.transition_prior + best * m_trans)
    return PopulationPrior(fitted, best, tuple(float(s) for s in strengths), scores)
