"""Membership functions: how a word ("always", "butter or mayo?") maps onto probabilities.

A frequency adverb f has M_f(p) on [0, 1]; a disambiguation answer r has M_r(p1, p2) on
p1 + p2 <= 1. Any vectorised callable of that signature is accepted; the classes here
are the shapes a task file can name. Defaults follow Figure 2 of Racca & Kyrki (2018).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from . import portable

__all__ = [
    "FrequencyFn",
    "ChoiceFn",
    "Rising",
    "Falling",
    "Window",
    "PiecewiseLinear",
    "Remainder",
    "ProductChoice",
    "Memberships",
    "CHOICE_ANSWERS",
    "DEFAULT_ADVERBS",
    "LEVEL_ANSWERS",
    "default_levels",
]

FrequencyFn = Callable[[np.ndarray], np.ndarray]
ChoiceFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

# Order of the disambiguation answers everywhere in the code base.
CHOICE_ANSWERS = ("either", "first", "second", "neither")
DEFAULT_ADVERBS = ("never", "sometimes", "always")
# The graded answers of a "how often?" question (docs/learning.md, "The vocabulary"), from
# the lowest probability to the highest: never, about k times in 10 (k = 1..9), always.
LEVEL_ANSWERS = ("never", *(f"{k}in10" for k in range(1, 10)), "always")


def _logistic(z: np.ndarray) -> np.ndarray:
    """1 / (1 + exp(-z)); twice as fast as scipy's expit, and exp overflow gives exactly 0."""
    return _logistic_affine(z, 1.0, 0.0)


def _logistic_affine(p: np.ndarray, scale: float, offset: float) -> np.ndarray:
    """1 / (1 + exp(-(scale p + offset))), in one buffer (no temporaries)."""
    p = np.asarray(p, dtype=float)
    e = np.multiply(p, -scale, out=np.empty_like(p))  # a real array even for 0-d input
    e -= offset
    portable.exp(e, out=e)  # the C library's: the same bits on any CPU (docs/numerics.md)
    e += 1.0
    return np.reciprocal(e, out=e)


@dataclass(frozen=True)
class Rising:
    """sigma((p - center) / width): near 0 below center, near 1 above."""

    center: float
    width: float

    def __call__(self, p: np.ndarray) -> np.ndarray:
        return _logistic_affine(p, 1.0 / self.width, -self.center / self.width)


@dataclass(frozen=True)
class Falling:
    """1 - sigma((p - center) / width): near 1 below center, near 0 above."""

    center: float
    width: float

    def __call__(self, p: np.ndarray) -> np.ndarray:
        return _logistic_affine(p, -1.0 / self.width, self.center / self.width)


@dataclass(frozen=True)
class Window:
    """Rising at `low`, falling at `high`: for adverbs such as "often" or "rarely"."""

    low: float
    high: float
    width_low: float
    width_high: float

    def __call__(self, p: np.ndarray) -> np.ndarray:
        return Rising(self.low, self.width_low)(p) * Falling(self.high, self.width_high)(p)


@dataclass(frozen=True)
class PiecewiseLinear:
    """Linear interpolation through (p, m) points: any measured shape."""

    points: tuple[tuple[float, float], ...]

    def __call__(self, p: np.ndarray) -> np.ndarray:
        xs, ys = zip(*self.points, strict=True)
        return np.interp(np.asarray(p, dtype=float), xs, ys)


@dataclass(frozen=True)
class Remainder:
    """1 minus the other adverbs, clipped to [0, 1] ("sometimes" in the paper)."""

    others: tuple[FrequencyFn, ...]

    def __call__(self, p: np.ndarray) -> np.ndarray:
        total = sum(f(p) for f in self.others)
        return np.clip(1.0 - total, 0.0, 1.0)


@dataclass(frozen=True)
class ProductChoice:
    """The paper's DQ memberships: each offered action is clearly present (H) or not (L = 1 - H).

    either = H(p1) H(p2), first = H(p1) L(p2), second = L(p1) H(p2), neither = L(p1) L(p2).
    """

    present: FrequencyFn
    answer: str

    def __call__(self, p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
        h1, h2 = self.present(p1), self.present(p2)
        first = h1 if self.answer in ("either", "first") else 1.0 - h1
        second = h2 if self.answer in ("either", "second") else 1.0 - h2
        return first * second


def _product_choice(present: FrequencyFn) -> dict[str, ChoiceFn]:
    return {r: ProductChoice(present, r) for r in CHOICE_ANSWERS}


# The "how often?" answers' default edges: "about k in 10" between (k - 0.5) / 10 and
# (k + 0.5) / 10, never below 0.05 and always above 0.95; each edge a sigmoid this wide.
LEVEL_EDGES = tuple((k + 0.5) / 10 for k in range(10))
LEVEL_WIDTH = 0.02


def default_levels(edges: tuple[float, ...] = LEVEL_EDGES,
                   width: float = LEVEL_WIDTH) -> dict[str, FrequencyFn]:
    """The "how often?" answers' memberships: never below the first edge, always above the
    last, and "about k times in 10" between edges k - 1 and k (docs/learning.md, "The
    vocabulary": ten grades placed a probability far closer than the five words did)."""
    inner = {f"{k}in10": Window(edges[k - 1], edges[k], width, width) for k in range(1, 10)}
    return {"never": Falling(edges[0], width), **inner, "always": Rising(edges[-1], width)}


@dataclass(frozen=True)
class Memberships:
    """All membership functions of a task.

    frequency: adverb -> M_f(p), in the order the adverbs are offered.
    choice:    "either" | "first" | "second" | "neither" -> M_r(p1, p2).
    present:   set when `choice` is the product form built from this H(p); engines then
               evaluate H once per component instead of once per pair.
    levels:    the "how often?" answers (LEVEL_ANSWERS) -> M_l(p), like the choice answers
               not normalised (the defaults sum to 1 within 1e-3 at every p).
    """

    frequency: Mapping[str, FrequencyFn]
    choice: Mapping[str, ChoiceFn]
    present: FrequencyFn | None = field(default=None, compare=False)
    levels: Mapping[str, FrequencyFn] = field(default_factory=default_levels)

    def __post_init__(self):
        if not self.frequency:
            raise ValueError("at least one frequency adverb is needed")
        missing = set(CHOICE_ANSWERS) - set(self.choice)
        if missing:
            raise ValueError(f"choice memberships lack {sorted(missing)}")
        if tuple(self.levels) != LEVEL_ANSWERS:
            raise ValueError(f"levels must be {', '.join(LEVEL_ANSWERS)} in this order, got "
                             f"{', '.join(self.levels)}")

    @property
    def adverbs(self) -> tuple[str, ...]:
        return tuple(self.frequency)

    @classmethod
    def default(
        cls,
        *,
        present_center: float = 0.15,
        present_width: float = 0.02,
        never: tuple[float, float] = (0.07, 0.015),
        always: tuple[float, float] = (0.85, 0.025),
    ) -> Memberships:
        """Figure 2 of the paper, as read off in method §3."""
        m_never = Falling(*never)
        m_always = Rising(*always)
        present = Rising(present_center, present_width)
        return cls(
            frequency={
                "never": m_never,
                "sometimes": Remainder((m_never, m_always)),
                "always": m_always,
            },
            choice=_product_choice(present),
            present=present,
        )

    @classmethod
    def from_shapes(
        cls, frequency: Mapping[str, FrequencyFn], present: FrequencyFn,
        levels: Mapping[str, FrequencyFn] | None = None,
    ) -> Memberships:
        """Frequency adverbs given explicitly; DQ memberships built from `present`."""
        return cls(frequency=dict(frequency), choice=_product_choice(present), present=present,
                   levels=default_levels() if levels is None else dict(levels))

    def level_vector(self, p: np.ndarray) -> np.ndarray:
        """M_l(p) of the levels, clipped to [0, 1]; shape (...,) -> (L, ...)."""
        return np.stack([np.clip(self.levels[a](p), 0.0, 1.0) for a in LEVEL_ANSWERS])

    def choice_matrix(self, p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
        """All DQ memberships at (p1, p2) in CHOICE_ANSWERS order; shape (...,) -> (..., 4).

        Not normalised: the posterior after answer r is proportional to M_r itself, and
        p(r|q) is normalised over the answers where it is computed.
        """
        return np.stack([self.choice[r](p1, p2) for r in CHOICE_ANSWERS], axis=-1)

    def frequency_vector(self, adverbs: Sequence[str], p: np.ndarray) -> np.ndarray:
        """M_f(p) for each adverb; shape (...,) -> (len(adverbs), ...)."""
        return np.stack([self.frequency[f](p) for f in adverbs])
