"""The classifier of odd questions, run on every simulated session (docs/learning.md, "Odd
questions"), and the teaching time a session costs the person.

A question asked is odd when it
- repeats one already answered (the same question of its row, in whichever words);
- is about an action done before the step it asks about, where the task lets it not repeat
  (taskpref.services.core.sensible.names_done);
- offers only implausible moves: every action it offers as what follows its row is one
  nobody in the teacher's data ever made there (the truth's count of that move is 0; its
  alpha is the prior's 1), and this demonstration did not make it either;
- is answered with a denial of what this person just did: "never" or "neither" about a move
  of this demonstration (taskpref.services.core.sensible.denies).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

from taskpref.services.core.model import TaskModel
from taskpref.services.core.questions import DONT_KNOW, Question
from taskpref.services.core.sensible import denies, moves_seen, names_done
from taskpref.services.core.task import Task

__all__ = ["ODD_KINDS", "Asked", "classify", "odd_counts", "SECONDS", "answer_seconds",
           "teaching_seconds"]

ODD_KINDS = ("repeat", "done", "implausible", "denial")

# Seconds of a person's time (docs/learning.md, "Teaching time"): one action demonstrated,
# and one answer by its kind of question.
SECONDS = {"action": 6.0, "yes_no": 3.0, "choice": 4.0, "how_often": 4.0}


@dataclass(frozen=True)
class Asked:
    """One question asked in a session.

    demo:   the demonstration's number (0-based).
    done:   the demonstration's actions up to the question (all of them in the question
            phase after it).
    ended:  asked after the demonstration, in its question phase.
    """

    demo: int
    done: tuple[int, ...]
    ended: bool
    question: Question
    answer: str


def _implausible(q: Question, truth: TaskModel, seen: set) -> bool:
    row = truth.row(q.row)
    return all(row[a] <= 1.0 and (q.row, a) not in seen for a in q.named)


def classify(task: Task, truth: TaskModel, asked: Sequence[Asked]) -> list[frozenset[str]]:
    """The odd kinds (ODD_KINDS) of each question asked, in order; truth: the teacher's
    model, alpha 1 plus the counts of its data."""
    answered: set[tuple] = set()
    out = []
    for a in asked:
        q, kinds = a.question, set()
        if q.content in answered:
            kinds.add("repeat")
        if names_done(task, q, a.done, a.ended):
            kinds.add("done")
        seen = moves_seen(a.done)
        if _implausible(q, truth, seen):
            kinds.add("implausible")
        if denies(q, a.answer, seen):
            kinds.add("denial")
        if a.answer != DONT_KNOW:
            answered.add(q.content)
        out.append(frozenset(kinds))
    return out


def odd_counts(kinds: Sequence[frozenset[str]]) -> dict[str, int]:
    """{"asked", "odd" (any kind), and each kind}: counts over a session's questions."""
    c = Counter(k for ks in kinds for k in ks)
    return {"asked": len(kinds), "odd": sum(1 for ks in kinds if ks),
            **{k: c[k] for k in ODD_KINDS}}


def answer_seconds(q: Question) -> float:
    if q.is_frequency:
        return SECONDS["yes_no"]
    return SECONDS["how_often"] if q.is_level else SECONDS["choice"]


def teaching_seconds(actions: int, questions: Sequence[Question]) -> float:
    """A person's time for `actions` demonstrated actions and answers to `questions`."""
    return actions * SECONDS["action"] + sum(answer_seconds(q) for q in questions)
