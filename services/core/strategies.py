"""The learners' strategies and question criteria, and the range of tau: names and numbers
only, importing nothing (the command line's options and a learner's configuration are
made of them before the core itself is imported: docs/development.md, "Layers").
"""

from __future__ import annotations

import math
from enum import StrEnum

__all__ = ["Criterion", "DEFAULT_CRITERION", "PAPER_TAU", "Strategy", "check_tau", "tau_range"]

# The paper's threshold, tied to its memberships and its 9-action task.
PAPER_TAU = -0.29


class Strategy(StrEnum):
    PASSIVE = "P"
    ACTIVE = "A"
    RANDOM = "R"
    THRESHOLD = "T"


class Criterion(StrEnum):
    ENTROPY = "entropy"
    MUTUAL_INFORMATION = "mutual_information"
    RISK = "risk"


DEFAULT_CRITERION = Criterion.ENTROPY  # the paper's, the learner's unless told otherwise


def tau_range(criterion: Criterion | str) -> tuple[float, float]:
    """(lowest, highest) threshold learner T can act on under `criterion`. Every score is an
    expected change that is below 0 when the answer is expected to help, so a tau above 0
    would ask questions expected to teach nothing; -I(theta; r) is at least -ln(the most
    answers a question has, "I don't know" aside); Delta H and the risk's change have no
    floor."""
    if Criterion(criterion) is Criterion.MUTUAL_INFORMATION:
        from .memberships import CHOICE_ANSWERS

        return (-math.log(len(CHOICE_ANSWERS)), 0.0)
    return (-math.inf, 0.0)


def check_tau(tau: float, criterion: Criterion | str) -> float:
    """`tau` as a float; ValueError saying the range when it is not a finite number in
    tau_range(criterion)."""
    low, high = tau_range(criterion)
    if isinstance(tau, bool) or not isinstance(tau, int | float) or not math.isfinite(tau):
        raise ValueError(f"expected a finite number, got {tau!r}")
    if not low <= tau <= high:
        where = f"at most {high:g}" if low == -math.inf else f"from {low:.4g} to {high:g}"
        raise ValueError(f"expected tau {where} (the {Criterion(criterion)} criterion's scores"
                         f" a question is asked on; lower is better), got {tau!r}")
    return float(tau)
