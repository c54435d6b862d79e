"""Which questions a person finds sensible (docs/learning.md, "Questions a person finds
sensible"): the rules the learner keeps and the simulation's classifier of odd questions
checks.

A question about the row of action r asks what follows r. In a demonstration under way or
just seen, the actions done up to r's last step there cannot follow r again unless the task
lets them repeat, so a question offering one of them as what follows is about something done
before the step it asks about. A row not yet done in a demonstration under way asks about a
step still to come, after everything done so far; after a demonstration, a row it never
reached is about no step of it. Start questions come before everything.
"""

from __future__ import annotations

from collections.abc import Sequence

from .questions import Question
from .task import Task

__all__ = ["done_before", "names_done", "moves_seen", "denies"]


def done_before(task: Task, done: Sequence[int], row: int | None, ended: bool) -> set[int]:
    """The actions of `done` (this demonstration, in order) done before the step a question
    about `row` asks about, less those the task lets repeat."""
    if row is None:
        return set()
    if row in done:
        last = len(done) - 1 - done[::-1].index(row)
        before = done[: last + 1]
    elif ended:
        return set()
    else:
        before = done
    return {a for a in before if not task.actions[a].repeatable}


def names_done(task: Task, q: Question, done: Sequence[int], ended: bool) -> bool:
    """Whether `q` offers, as what follows its row, an action done before that step."""
    before = done_before(task, done, q.row, ended)
    return bool(before) and any(a in before for a in q.named)


def moves_seen(done: Sequence[int]) -> set[tuple[int | None, int]]:
    """The moves (row, next action) of a demonstration: (None, first), then each pair."""
    if not done:
        return set()
    return {(None, done[0])} | {(a, b) for a, b in zip(done, done[1:], strict=False)}


def denies(q: Question, answer: str, seen: set[tuple[int | None, int]]) -> bool:
    """Whether `answer` says that a move this demonstration made never happens: "never"
    (yes to "... never ...", the "how often?" answer never) about it, or "neither" of two
    choices one of which it made."""
    if q.is_frequency:
        return q.adverb == "never" and answer == "yes" and (q.row, q.post) in seen
    if q.is_level:
        return answer == "never" and (q.row, q.post) in seen
    return answer == "neither" and any((q.row, c) in seen for c in q.choices)
