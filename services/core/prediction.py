"""How well the model foresaw an action: its prediction, scored before the action is counted.

A measure of learning that needs no ground truth (a real person teaches): before each
observed action the model predicts the next action from the previous one (the posterior
mean of pi at a demonstration's start, else of T[previous]); the prediction is a hit if it
is the observed action and the model preferred it to every other one (a model that cannot
choose, as under a uniform prior, does not hit by luck), and the log-loss is -ln of the
probability the model gave to the observed action (docs/dashboard.md, "Prediction").

    p = score_prediction(model, previous, observed)   # model as it was before `observed`
    p.hit, p.log_loss                                  # True, 0.36 (nats)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import dirichlet
from .model import TaskModel

__all__ = ["Prediction", "score_prediction", "running_hit_rate"]


@dataclass(frozen=True)
class Prediction:
    """predicted: the action index the model found most likely (the first one on ties).
    predicted_probability: its posterior-mean probability. observed_probability: the
    posterior-mean probability of the observed action. hit: predicted == observed and no
    other action was as likely.
    log_loss: -ln(observed_probability), in nats (0 for a certain, correct prediction)."""

    predicted: int
    predicted_probability: float
    observed_probability: float
    hit: bool
    log_loss: float


def score_prediction(model: TaskModel, previous: int | None, observed: int) -> Prediction:
    """Score the prediction of `observed` by `model`, the model before `observed` is counted.

    previous: the action before it in the demonstration, None at the start (then pi).
    """
    p = dirichlet.mean(model.row(previous))  # (K,)
    if not 0 <= observed < p.size:
        raise ValueError(f"observed action {observed} is not one of the model's {p.size}")
    predicted = int(np.argmax(p))
    q = float(p[observed])
    unique = int(np.count_nonzero(p == p[predicted])) == 1
    return Prediction(predicted=predicted, predicted_probability=float(p[predicted]),
                      observed_probability=q, hit=unique and predicted == observed,
                      log_loss=-math.log(q))


def running_hit_rate(hits: list[bool]) -> list[float]:
    """(n,) the share of hits among the first 1, 2, ..., n predictions of a demonstration."""
    total = np.cumsum(np.asarray(hits, dtype=float))
    return (total / np.arange(1, total.size + 1)).tolist()
