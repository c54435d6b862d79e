"""The query pool: the paper's in-context questions (method §2, Tables 1 and 2 of the paper),
and the project's wider vocabulary (docs/learning.md, "The vocabulary").

At step s with current action a_s and previous action a_{s-1} (None at s = 1):

    PFQ  "After a_{s-1}, do you f a_s?"            row T[a_{s-1}]   |F|
    FFQ  "After a_s, do you f a_post?"             row T[a_s]       (K-1)|F|
    PDQ  "After a_{s-1}, do you prefer a_s or c?"  row T[a_{s-1}]   K-2
    FDQ  "After a_s, do you prefer c1 or c2?"      row T[a_s]       (K-1)(K-2)/2 unordered
    SFQ  "Do you f start with a_s?"                row pi           |F|      (s = 1 only)
    SDQ  "Do you prefer to start with a_s or c?"   row pi           K-1      (s = 1 only)

and beyond the paper, when the vocabulary asks for them:

    FHQ  "After a_pre, how often do you a_post?"   row T[a_pre]     eleven graded answers
    SHQ  "How often do you start by a_post?"       row pi           eleven graded answers
    FFQ / FHQ with a_post = a_pre: "After a_s, do you f a_s again?" (the self-transition)

The paper's pool repeats no action (a_pre = a_post, or c1 = c2 = a_pre), asks nothing after
the end action, and none has the end action as a_pre; `Vocabulary.again` lets a question
follow an action with itself. `row_pool` is every question about one row, in context or not.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from .engine import ChoiceQuery, FrequencyQuery, LevelQuery, RowQuery
from .memberships import CHOICE_ANSWERS, LEVEL_ANSWERS
from .task import Task

__all__ = ["Kind", "Question", "Vocabulary", "question_pool", "row_pool", "DONT_KNOW",
           "FREQUENCY_KINDS", "CHOICE_KINDS", "LEVEL_KINDS", "AGAIN"]

DONT_KNOW = "dont_know"
# Which actions a question may follow with themselves (Vocabulary.again).
AGAIN = ("none", "repeatable", "all")


class Kind(StrEnum):
    PFQ = "PFQ"
    FFQ = "FFQ"
    PDQ = "PDQ"
    FDQ = "FDQ"
    SFQ = "SFQ"
    SDQ = "SDQ"
    FHQ = "FHQ"
    SHQ = "SHQ"


FREQUENCY_KINDS = frozenset({Kind.PFQ, Kind.FFQ, Kind.SFQ})
CHOICE_KINDS = frozenset({Kind.PDQ, Kind.FDQ, Kind.SDQ})
LEVEL_KINDS = frozenset({Kind.FHQ, Kind.SHQ})


@dataclass(frozen=True)
class Question:
    """One question of the pool.

    pre:     index of a_pre, or None for start questions (they touch pi).
    post:    frequency and "how often?" questions: the action asked about.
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
        """A yes / no question with an adverb."""
        return self.kind in FREQUENCY_KINDS

    @property
    def is_level(self) -> bool:
        """A "how often?" question with graded answers."""
        return self.kind in LEVEL_KINDS

    @property
    def is_again(self) -> bool:
        """Whether the question asks if an action follows itself."""
        return self.pre is not None and self.post == self.pre

    @property
    def family(self) -> str:
        """"FQ" or "DQ": the user study alternated between the two ("how often?" is FQ)."""
        return "DQ" if self.kind in CHOICE_KINDS else "FQ"

    @property
    def row(self) -> int | None:
        """The Dirichlet the answer updates: None for pi, else the row T[pre]."""
        return self.pre

    @property
    def answers(self) -> tuple[str, ...]:
        """Possible answers, "I don't know" included."""
        if self.is_frequency:
            given = ("yes", "no")
        else:
            given = LEVEL_ANSWERS if self.is_level else CHOICE_ANSWERS
        return given + (DONT_KNOW,)

    @property
    def named(self) -> tuple[int, ...]:
        """The actions the question names as what may come (pre aside)."""
        return self.choices if self.kind in CHOICE_KINDS else (self.post,)

    @property
    def content(self) -> tuple:
        """What the question asks of which row, whatever its words: "After ham, do you
        always add cheese?" asked at ham's step (FFQ) or at cheese's (PFQ) is one question;
        so are both orders of a choice."""
        if self.kind in CHOICE_KINDS:
            return (self.row, "choice", frozenset(self.choices))
        return (self.row, self.row_query())

    def row_query(self) -> RowQuery:
        """What the question asks of its row, for the posterior engines."""
        if self.is_frequency:
            return FrequencyQuery(self.post, self.adverb)
        if self.is_level:
            return LevelQuery(self.post)
        return ChoiceQuery(*self.choices)


@dataclass(frozen=True)
class Vocabulary:
    """Which questions a pool holds (docs/learning.md, "The vocabulary").

    adverbs:   the yes / no adverbs asked, in the task's order (None: all of the task's).
    choices:   "X or Y?" questions.
    how_often: "how often?" questions with graded answers (FHQ, SHQ; LEVEL_ANSWERS).
    again:     which actions a question may follow with themselves: "none" (the paper),
               "repeatable" (those the task marks repeatable) or "all".

    The default is the paper's vocabulary.
    """

    adverbs: tuple[str, ...] | None = None
    choices: bool = True
    how_often: bool = False
    again: str = "none"

    def __post_init__(self):
        if self.again not in AGAIN:
            raise ValueError(f"again must be one of {', '.join(AGAIN)}, got {self.again!r}")

    def adverbs_of(self, task: Task) -> tuple[str, ...]:
        """The adverbs asked; ValueError names one the task lacks."""
        if self.adverbs is None:
            return task.adverbs
        unknown = [a for a in self.adverbs if a not in task.adverbs]
        if unknown:
            raise ValueError(f"adverb {unknown[0]!r} is not one of the task's: "
                             f"{', '.join(task.adverbs)}")
        return tuple(a for a in task.adverbs if a in self.adverbs)

    def allows_again(self, task: Task, action: int) -> bool:
        return self.again == "all" or (self.again == "repeatable"
                                       and task.actions[action].repeatable)


PAPER_VOCABULARY = Vocabulary()


def question_pool(task: Task, previous: int | None, current: int,
                  vocabulary: Vocabulary = PAPER_VOCABULARY) -> list[Question]:
    """Every question in context at a step; empty after the end action.

    With the paper's vocabulary the paper's pool, in its order; the wider vocabulary's
    questions follow those of the same row.
    """
    if task.is_end(current):
        return []
    k = task.k
    adverbs = vocabulary.adverbs_of(task)
    others = [a for a in range(k) if a != current]
    again = vocabulary.allows_again(task, current)
    pool: list[Question] = []
    if previous is None:
        pool += [Question(Kind.SFQ, post=current, adverb=f) for f in adverbs]
        if vocabulary.choices:
            pool += [Question(Kind.SDQ, choices=(current, c)) for c in others]
        if vocabulary.how_often:
            pool.append(Question(Kind.SHQ, post=current))
    elif previous != current and not task.is_end(previous):
        pool += [Question(Kind.PFQ, pre=previous, post=current, adverb=f) for f in adverbs]
        if vocabulary.choices:
            pool += [
                Question(Kind.PDQ, pre=previous, choices=(current, c))
                for c in range(k)
                if c not in (previous, current)
            ]
        if vocabulary.how_often:
            pool.append(Question(Kind.FHQ, pre=previous, post=current))
    pool += [Question(Kind.FFQ, pre=current, post=a, adverb=f) for a in others for f in adverbs]
    if vocabulary.choices:
        pool += [
            Question(Kind.FDQ, pre=current, choices=(c1, c2))
            for n, c1 in enumerate(others)
            for c2 in others[n + 1 :]
        ]
    if again:
        pool += [Question(Kind.FFQ, pre=current, post=current, adverb=f) for f in adverbs]
    if vocabulary.how_often:
        posts = others + [current] if again else others
        pool += [Question(Kind.FHQ, pre=current, post=a) for a in posts]
    return pool


def row_pool(task: Task, row: int | None,
             vocabulary: Vocabulary = PAPER_VOCABULARY) -> list[Question]:
    """Every question about one row (None: the start), whatever the step: FFQ, FDQ and FHQ
    after `row` (SFQ, SDQ and SHQ for the start); empty for the end action's row."""
    if row is not None and task.is_end(row):
        return []
    k = task.k
    adverbs = vocabulary.adverbs_of(task)
    if row is None:
        pool = [Question(Kind.SFQ, post=a, adverb=f) for a in range(k) for f in adverbs]
        if vocabulary.choices:
            pool += [Question(Kind.SDQ, choices=(c1, c2))
                     for c1 in range(k) for c2 in range(c1 + 1, k)]
        if vocabulary.how_often:
            pool += [Question(Kind.SHQ, post=a) for a in range(k)]
        return pool
    posts = [a for a in range(k) if a != row or vocabulary.allows_again(task, row)]
    others = [a for a in range(k) if a != row]
    pool = [Question(Kind.FFQ, pre=row, post=a, adverb=f) for a in posts for f in adverbs]
    if vocabulary.choices:
        pool += [Question(Kind.FDQ, pre=row, choices=(c1, c2))
                 for n, c1 in enumerate(others) for c2 in others[n + 1:]]
    if vocabulary.how_often:
        pool += [Question(Kind.FHQ, pre=row, post=a) for a in posts]
    return pool
