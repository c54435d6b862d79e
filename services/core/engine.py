"""What a posterior engine computes, whichever way it integrates.

A question touches one Dirichlet row (pi or T[a_pre]). On that row it is either a
frequency query about one component or a choice query about two. For each answer r an
engine gives p(r|q) and the projected posterior alpha'_r (method §4), and for the
question the mutual information I(theta; r) (method §5).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy import special

from .memberships import CHOICE_ANSWERS, LEVEL_ANSWERS

__all__ = [
    "FrequencyQuery",
    "ChoiceQuery",
    "LevelQuery",
    "RowQuery",
    "QueryEvaluation",
    "PosteriorEngine",
    "PosteriorError",
    "FREQUENCY_ANSWERS",
    "answers_of",
    "targets_frequency",
    "targets_choice",
    "entropy_of_probabilities",
]

FREQUENCY_ANSWERS = ("yes", "no")


class PosteriorError(RuntimeError):
    """An engine cannot produce a trustworthy posterior (e.g. too few effective samples)."""


@dataclass(frozen=True)
class FrequencyQuery:
    """M_adverb(theta[component]): "do you <adverb> <component>?" on one row."""

    component: int
    adverb: str


@dataclass(frozen=True)
class ChoiceQuery:
    """M_r(theta[first], theta[second]): "do you prefer <first> or <second>?" on one row."""

    first: int
    second: int


@dataclass(frozen=True)
class LevelQuery:
    """M_l(theta[component]) for the graded answers l: "how often do you <component>?"."""

    component: int


RowQuery = FrequencyQuery | ChoiceQuery | LevelQuery


def answers_of(query: RowQuery) -> tuple[str, ...]:
    if isinstance(query, FrequencyQuery):
        return FREQUENCY_ANSWERS
    return LEVEL_ANSWERS if isinstance(query, LevelQuery) else CHOICE_ANSWERS


@dataclass(frozen=True)
class QueryEvaluation:
    """Outcome of one query on one row.

    answers:      R answer names (without "dont_know", which changes nothing).
    probability:  (R,) p(r|q), summing to 1.
    posterior:    (R, K) projected alpha'_r, or None when fitting was not requested.
    mutual_information: I(theta; r) in nats.
    effective_samples:  (R,) effective sample size per answer (Monte-Carlo only).
    """

    answers: tuple[str, ...]
    probability: np.ndarray
    posterior: np.ndarray | None
    mutual_information: float
    effective_samples: np.ndarray | None = None

    def answer_index(self, answer: str) -> int:
        return self.answers.index(answer)


class PosteriorEngine(Protocol):
    """Computes posteriors and information of queries on one Dirichlet row."""

    name: str

    def evaluate(
        self,
        alpha: np.ndarray,
        queries: list[RowQuery],
        *,
        fit: bool = True,
        information: bool = True,
    ) -> list[QueryEvaluation]:
        """Evaluate every query on the row Dir(alpha); alpha: (K,).

        fit:         compute the posteriors alpha'_r (the entropy criterion needs them).
        information: compute I(theta; r); an engine may report 0 when this is False.
        """
        ...

    def update(self, alpha: np.ndarray, query: RowQuery, answer: str) -> np.ndarray:
        """The posterior alpha' (K,) after `answer`."""
        ...


def entropy_of_probabilities(p: np.ndarray) -> np.ndarray:
    """Shannon entropy in nats along the last axis; 0 log 0 = 0."""
    p = np.asarray(p, dtype=float)
    return -special.xlogy(p, p).sum(axis=-1)


def targets_frequency(
    alpha: np.ndarray, component: np.ndarray, z: np.ndarray, e_log: np.ndarray, e_log1m: np.ndarray
) -> np.ndarray:
    """E_post[log theta_k] for frequency queries from the 1-D moments (method §4).

    alpha: (K,); component: (Q,); z, e_log, e_log1m: (Q, R) moments E[w], E[w log x],
    E[w log(1 - x)] with x = theta_component. Returns (Q, R, K).
    """
    a0 = alpha.sum()
    rest = special.digamma(alpha)[None, :] - special.digamma(a0 - alpha[component])[:, None]
    t = (e_log1m / z)[:, :, None] + rest[:, None, :]
    q_idx = np.arange(component.size)
    t[q_idx, :, component] = e_log / z
    return t


def targets_choice(
    alpha: np.ndarray,
    first: np.ndarray,
    second: np.ndarray,
    z: np.ndarray,
    e_log_u: np.ndarray,
    e_log_1mu: np.ndarray,
    e_log_v: np.ndarray,
    e_log_1mv: np.ndarray,
) -> np.ndarray:
    """E_post[log theta_k] for choice queries from the 2-D moments (method §4).

    theta_first = u, theta_second = (1 - u) v, the rest scaled by (1 - u)(1 - v).
    alpha: (K,); first, second: (Q,); moments: (Q, R). Returns (Q, R, K).
    """
    a0 = alpha.sum()
    rest_total = a0 - alpha[first] - alpha[second]
    rest = special.digamma(alpha)[None, :] - special.digamma(rest_total)[:, None]
    t = ((e_log_1mu + e_log_1mv) / z)[:, :, None] + rest[:, None, :]
    q_idx = np.arange(first.size)
    t[q_idx, :, first] = e_log_u / z
    t[q_idx, :, second] = (e_log_1mu + e_log_v) / z
    return t
