"""The user-preference model: a Markov chain with a Dirichlet on pi and on every row of T."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import dirichlet
from .task import Task

__all__ = ["TaskModel"]


@dataclass
class TaskModel:
    """Dirichlet hyperparameters of a Markov chain over K actions.

    start:       (K,) alpha of pi, the first-action distribution.
    transitions: (K, K) row i is alpha of T[i], the next-action distribution after i.
    """

    start: np.ndarray
    transitions: np.ndarray

    @classmethod
    def from_prior(cls, task: Task) -> TaskModel:
        return cls(np.array(task.start_prior, float), np.array(task.transition_prior, float))

    def copy(self) -> TaskModel:
        return TaskModel(self.start.copy(), self.transitions.copy())

    @property
    def k(self) -> int:
        return self.start.size

    # -- learning from demonstration (method §1) ------------------------------------------

    def observe(self, previous: int | None, current: int) -> None:
        """Count one observed action: a start if `previous` is None, else a transition."""
        if previous is None:
            self.start[current] += 1.0
        else:
            self.transitions[previous, current] += 1.0

    def observe_demonstration(self, actions: list[int]) -> None:
        previous = None
        for a in actions:
            self.observe(previous, a)
            previous = a

    # -- rows, as touched by questions ---------------------------------------------------

    def row(self, row: int | None) -> np.ndarray:
        """alpha of pi (row None) or of T[row]; a view, (K,)."""
        return self.start if row is None else self.transitions[row]

    def set_row(self, row: int | None, alpha: np.ndarray) -> None:
        alpha = np.asarray(alpha, float)
        if alpha.shape != (self.k,) or not np.all(np.isfinite(alpha)) or np.any(alpha <= 0):
            raise ValueError(f"row alpha must be {self.k} finite positive numbers, got {alpha}")
        self.row(row)[:] = alpha

    # -- point estimates and summaries ---------------------------------------------------

    @property
    def start_mean(self) -> np.ndarray:
        """(K,) posterior mean of pi."""
        return dirichlet.mean(self.start)

    @property
    def transition_mean(self) -> np.ndarray:
        """(K, K) posterior mean of T."""
        return dirichlet.mean(self.transitions)

    def entropies(self) -> tuple[float, np.ndarray]:
        """Dirichlet entropy of pi and of each row of T: (float, (K,))."""
        return float(dirichlet.entropy(self.start)), dirichlet.entropy(self.transitions)

    def total_entropy(self) -> float:
        h_start, h_rows = self.entropies()
        return h_start + float(h_rows.sum())

    def kl_from(self, truth: TaskModel) -> float:
        """KL(theta_truth || theta) on posterior means: KL of pi plus the sum over rows of T."""
        return float(
            dirichlet.kl_categorical(truth.start_mean, self.start_mean)
            + dirichlet.kl_categorical(truth.transition_mean, self.transition_mean).sum()
        )

    def predict_next(self, current: int | None) -> tuple[int, float]:
        """The most likely next action and its probability (first action if current is None)."""
        p = self.start_mean if current is None else self.transition_mean[current]
        best = int(np.argmax(p))
        return best, float(p[best])
