"""The in-context query pool (method §2, Tables 1 and 2 of the paper).

At step s with current action a_s and previous action a_{s-1} (None at s = 1):

    PFQ  "After a_{s-1}, do you f a_s?"            row T[a_{s-1}]   |F|
    FFQ  "After a_s, do you f a_post?"             row T[a_s]       (K-1)|F|
    PDQ  "After a_{s-1}, do you prefer a_s or c?"  row T[a_{s-1}]   K-2
    FDQ  "After a_s, do you prefer c1 or c2?"      row T[a_s]       (K-1)(K-2)/2 unordered
    SFQ  "Do you f start with a_s?"                row pi           |F|      (s = 1 only)
    SDQ  "Do you prefer to start with a_s or c?"   row pi           K-1      (s = 1 only)

No question repeats an action, none is asked after the end action, and none has the end
action as a_pre.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from .engine import ChoiceQuery, FrequencyQuery, RowQuery
from .memberships import CHOICE_ANSWERS
from .task import Task

__all__ = ["Kind", "Question", "question_pool", "DONT_KNOW", "FREQUENCY_KINDS", "CHOICE_KINDS"]

DONT_KNOW = "dont_know"


class Kind(StrEnum):
    PFQ = "PFQ"
    FFQ = "FFQ"
    PDQ = "PDQ"
    FDQ = "FDQ"
    SFQ = "SFQ"
    SDQ = "SDQ"


FREQUENCY_KINDS = frozenset({Kind.PFQ, Kind.FFQ, Kind.SFQ})
CHOICE_KINDS = frozenset({Kind.PDQ, Kind.FDQ, Kind.SDQ})


@dataclass(frozen=True)
class Question:
    """One question of the pool.

    pre:     index of a_pre, or None for start questions (they touch pi).
    post:    frequency questions: the action asked about.
    adverb:  frequency questions: the adverb f.
    choices: choice questions: (c1, c2) in the order they are worded.
    """

    kind: Kind
    pre: int | None = None
    post: int | None = None
    adverb: str | None = None
    choices: tuple[int, int] | None = None

    @property
    def is_frequency(self) -> bool:
        return self.kind in FREQUENCY_KINDS

    @property
    def family(self) -> str:
        """"FQ" or "DQ": the user study alternated between the two."""
        return "FQ" if self.is_frequency else "DQ"

    @property
    def row(self) -> int | None:
        """The Dirichlet the answer updates: None for pi, else the row T[pre]."""
        return self.pre

    @property
    def answers(self) -> tuple[str, ...]:
        """Possible answers, "I don't know" included."""
        return (("yes", "no") if self.is_frequency else CHOICE_ANSWERS) + (DONT_KNOW,)

    def row_query(self) -> RowQuery:
        """What the question asks of its row, for the posterior engines."""
        if self.is_frequency:
            return FrequencyQuery(self.post, self.adverb)
        return ChoiceQuery(*self.choices)


def question_pool(task: Task, previous: int | None, current: int) -> list[Question]:
    """Every question in context at a step; empty after the end action."""
    if task.is_end(current):
        return []
    k = task.k
    adverbs = task.adverbs
    others = [a for a in range(k) if a != current]
    pool: list[Question] = []
    if previous is None:
        pool += [Question(Kind.SFQ, post=current, adverb=f) for f in adverbs]
        pool += [Question(Kind.SDQ, choices=(current, c)) for c in others]
    elif previous != current and not task.is_end(previous):
        pool += [Question(Kind.PFQ, pre=previous, post=current, adverb=f) for f in adverbs]
        pool += [
            Question(Kind.PDQ, pre=previous, choices=(current, c))
            for c in range(k)
            if c not in (previous, current)
        ]
    pool += [Question(Kind.FFQ, pre=current, post=a, adverb=f) for a in others for f in adverbs]
    pool += [
        Question(Kind.FDQ, pre=current, choices=(c1, c2))
        for n, c1 in enumerate(others)
        for c2 in others[n + 1 :]
    ]
    return pool
