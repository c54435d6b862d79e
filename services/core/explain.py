""""What have you learned?": the model in plain English, as a person would say it.

    You started by taking the bread every time so far (3 of 3).
    After taking the bread, you spread butter 2 of 3 times and spread mayo once.
    After adding ham, you add cheese every time so far (2 of 2), and I am fairly sure of it.
    I have not seen yet what you do after adding salami or adding tomato.
    I would still ask you how you start, and what you do after taking the bread.

Each sentence says what was seen (the observed counts of pi and of each row of T, the end
action's row excepted) and how sure the robot is: the posterior mean of the action seen most
often, which includes the answers to questions. A row whose most likely action has a
posterior mean below `sure` is one the robot would still ask about; "fairly sure" from
`sure`, "sure" from `very_sure` (docs/dashboard.md, "What have you learned?").

counts: the observed counts, a TaskModel with start (K,) and transitions (K, K) of whole
numbers. Without them the counts are read off the model as its evidence beyond the prior
(alpha minus prior, rounded): exact for a learner that asked nothing.
"""

from __future__ import annotations

import numpy as np

from .model import TaskModel
from .task import Task

__all__ = ["explain", "explain_lines", "observed_counts", "NOTHING_YET"]

NOTHING_YET = "I have not seen anything yet: show me how you do it."


def observed_counts(task: Task, demonstrations: list[list[int]]) -> TaskModel:
    """The counts of starts (K,) and transitions (K, K) in demonstrations of action indices."""
    counts = TaskModel(np.zeros(task.k), np.zeros((task.k, task.k)))
    for actions in demonstrations:
        counts.observe_demonstration(list(actions))
    return counts


def explain_lines(
    task: Task,
    model: TaskModel,
    counts: TaskModel | None = None,
    *,
    sure: float = 0.5,
    very_sure: float = 0.75,
    max_items: int = 3,
    max_asks: int = 3,
) -> list[str]:
    """What was seen, row by row, and what the robot would still ask about.

    sure, very_sure: posterior means of the most-seen action for "fairly sure" and "sure".
    max_items: at most this many next actions per sentence; max_asks: rows named as still
    to ask about (the least sure first).
    """
    if counts is None:
        counts = _evidence(task, model)
    acts = task.actions
    lines: list[str] = []
    unseen: list[str] = []
    start_unsure = False
    asks: list[tuple[float, str]] = []  # (posterior mean of the most-seen action, after-words)

    start = _seen(counts.start)
    if start:
        lines.append(f"You started {_tally(start, lambda j: 'by ' + acts[j].after, max_items)}"
                     f"{_sureness(model.start_mean, start, sure, very_sure)}.")
        p = float(model.start_mean[start[0][0]])
        start_unsure = p < sure
    for i, action in enumerate(acts):
        if task.is_end(i):
            continue
        seen = _seen(counts.transitions[i])
        if not seen:
            unseen.append(action.after)
            continue
        mean = model.transition_mean[i]
        lines.append(f"After {action.after}, you "
                     f"{_tally(seen, lambda j: acts[j].imperative, max_items, present=True)}"
                     f"{_sureness(mean, seen, sure, very_sure)}.")
        p = float(mean[seen[0][0]])
        if p < sure:
            asks.append((p, action.after))
    if not lines:
        return [NOTHING_YET]
    if unseen:
        lines.append(f"I have not seen yet what you do after {_join(unseen, 'or')}.")
    if start_unsure or asks:
        asks.sort(key=lambda a: a[0])  # the least sure first (a stable sort: task order)
        topics = ["how you start"] if start_unsure else []
        if asks:
            topics.append(f"what you do after {_join([a for _, a in asks[:max_asks]], 'or')}")
        more = len(asks) - max_asks
        lines.append(f"I would still ask you {_join(topics, 'and')}"
                     f"{f' (and {more} more)' if more > 0 else ''}.")
    return lines


def explain(task: Task, model: TaskModel, counts: TaskModel | None = None, **options) -> str:
    """explain_lines joined into one paragraph, as the robot would say it."""
    return " ".join(explain_lines(task, model, counts, **options))


def _evidence(task: Task, model: TaskModel) -> TaskModel:
    start = np.maximum(np.rint(model.start - np.asarray(task.start_prior, float)), 0)
    rows = np.maximum(np.rint(model.transitions - np.asarray(task.transition_prior, float)), 0)
    return TaskModel(start, rows)


def _seen(row: np.ndarray) -> list[tuple[int, int]]:
    """[(action index, count)] of the actions seen, most often first (task order on ties)."""
    row = np.asarray(row)
    order = np.argsort(-row, kind="stable")
    return [(int(j), int(row[j])) for j in order if row[j] >= 1]


def _tally(seen: list[tuple[int, int]], words, max_items: int, present: bool = False) -> str:
    """'<words> every time so far (3 of 3)' or '<a> 2 of 3 times and <b> once'."""
    total = sum(c for _, c in seen)
    (first, c), *rest = seen
    if not rest:
        if total == 1:
            return f"{words(first)} the one time I saw (1 of 1)"
        return f"{words(first)} every time so far ({c} of {total})"
    parts = [f"{words(first)} {c} of {total} times" if c > 1 else f"{words(first)} once"]
    parts += [f"{words(j)} {_times(n)}" for j, n in rest[:max_items - 1]]
    others = sum(n for _, n in rest[max_items - 1:])
    if others:
        parts.append(f"something else {_times(others)}")
    return _join(parts, "and")


def _sureness(mean: np.ndarray, seen: list[tuple[int, int]], sure: float,
              very_sure: float) -> str:
    p = float(mean[seen[0][0]])
    if p >= very_sure:
        return f", and I am sure of it ({_percent(p)})"
    if p >= sure:
        return f", and I am fairly sure of it ({_percent(p)})"
    return ""


def _times(n: int) -> str:
    return {1: "once", 2: "twice"}.get(n, f"{n} times")


def _percent(p: float) -> str:
    n = round(100 * p)
    return ">99%" if n >= 100 and p < 1.0 else f"{n}%"


def _join(words: list[str], conjunction: str) -> str:
    if len(words) == 1:
        return words[0]
    return f"{', '.join(words[:-1])} {conjunction} {words[-1]}"
