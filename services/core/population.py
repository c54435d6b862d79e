"""A population prior: a new person starts from what earlier people did (docs/learning.md).

The prior of a row (pi or T[i]) is the task's prior plus a strength times the row's
frequencies over the earlier people's counts (nothing for a row nobody took). Each row's
strength is the one, from a fixed grid, under which each earlier person's counts on that row
are most likely given the others' (leave one person out, Dirichlet-multinomial marginal
likelihood): a row on which people agree gets a strong prior, one on which they differ a weak
one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy import special

from .task import Task

__all__ = ["STRENGTHS", "PopulationPrior", "fit_population_prior", "counts_of"]

STRENGTHS = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)


def counts_of(k: int, demonstrations: Sequence[Sequence[int]]) -> np.ndarray:
    """(K + 1, K) counts of demonstrations (action indices): row 0 the starts, row 1 + i T[i]."""
    counts = np.zeros((k + 1, k))
    for demo in demonstrations:
        if demo:
            counts[0, demo[0]] += 1
        for a, b in zip(demo, demo[1:], strict=False):
            counts[1 + a, b] += 1
    return counts


def _log_evidence(alpha: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """log Dirichlet-multinomial marginal likelihood per row: (..., R, K) -> (..., R)."""
    a0, n0 = alpha.sum(-1), counts.sum(-1)
    return (special.gammaln(a0) - special.gammaln(a0 + n0)
            + np.sum(special.gammaln(alpha + counts) - special.gammaln(alpha), axis=-1))


def _frequencies(counts: np.ndarray) -> np.ndarray:
    """Rows of counts (..., K) as frequencies; a row nobody took stays 0 (adds nothing)."""
    total = counts.sum(-1, keepdims=True)
    return np.divide(counts, total, out=np.zeros_like(counts), where=total > 0)


@dataclass(frozen=True)
class PopulationPrior:
    """The fitted prior.

    task:           the task with the fitted prior.
    strength:       (K + 1,) strength per row (row 0 pi, row 1 + i T[i]).
    log_likelihood: (S, K + 1) held-out log likelihood of every grid strength on every row.
    frequencies:    (K + 1, K) each row's frequencies over all the people (0: nobody took it).
    held_out:       the held-out log likelihood of all the people's demonstrations (each
                    person's given the others', leave one person out) at the chosen strengths.
    plain:          the same under the task's prior alone.
    people, demonstrations: how many it was fitted to.
    """

    task: Task
    strength: np.ndarray
    strengths: tuple[float, ...]
    log_likelihood: np.ndarray
    frequencies: np.ndarray | None = None
    held_out: float = 0.0
    plain: float = 0.0
    people: int = 0
    demonstrations: int = 0


def fit_population_prior(
    task: Task, people: Sequence[Sequence[Sequence[int]]], strengths: Sequence[float] = STRENGTHS,
    progress: Callable[[int], None] | None = None,
) -> PopulationPrior:
    """The task with a prior fitted to `people` (each a list of demonstrations).

    With fewer than two people there is nothing to hold out: the task's prior is kept.
    progress: called with the number of people held out so far, after each.
    """
    k = task.k
    n_demos = sum(len(p) for p in people)
    if len(people) < 2:
        return PopulationPrior(task, np.zeros(k + 1), (0.0,), np.zeros((1, k + 1)),
                               people=len(people), demonstrations=n_demos)
    base = np.vstack([task.start_prior, task.transition_prior])  # (K + 1, K)
    grid = np.asarray(strengths, float)[:, None, None]           # (S, 1, 1)
    counts = [counts_of(k, p) for p in people]
    total = sum(counts)
    scores = np.zeros((grid.shape[0], k + 1))
    plain = 0.0
    for n, own in enumerate(counts, 1):
        scores += _log_evidence(base + grid * _frequencies(total - own), own)
        plain += float(_log_evidence(base, own).sum())
        if progress is not None:
            progress(n)
    chosen = np.argmax(scores, axis=0)                           # (K + 1,)
    best = grid[chosen, 0, 0]
    frequencies = _frequencies(total)
    prior = base + best[:, None] * frequencies
    fitted = replace(task, start_prior=prior[0], transition_prior=prior[1:])
    held_out = float(scores[chosen, np.arange(k + 1)].sum())
    return PopulationPrior(fitted, best, tuple(float(s) for s in strengths), scores,
                           frequencies, held_out, plain, len(people), n_demos)
