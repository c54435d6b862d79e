""""What have you learned?": the model in plain English, as a pure function of (task, model).

    You always start by taking the bread (97%).
    After adding ham you usually add cheese (71%), sometimes serve the sandwich (20%).
    I am not sure yet what comes after adding salami or adding tomato.

For the start distribution pi and for every row of T (the end action's row excepted: nothing
follows it) the sentence names the most likely next actions, most likely first, with the
posterior mean as a percentage and the adverb whose membership M_f(p) is largest among the
task's adverbs — so the words follow the task file ("usually" exists only if the task
defines it). A row whose evidence (its total alpha minus the prior's) is below
`min_evidence`, or in which no action reaches `min_probability`, is a row the learner is
not sure about yet.
"""

from __future__ import annotations

import numpy as np
from taskpref.services.learner.core import Task, TaskModel

__all__ = ["explain", "explain_lines", "pick_adverb"]

NOTHING_YET = "I have not learned anything yet."


def pick_adverb(task: Task, p: float) -> str:
    """The task's adverb with the largest membership at p (the first one on ties)."""
    memberships = [float(task.memberships.frequency[f](np.array(p))) for f in task.adverbs]
    return task.adverbs[int(np.argmax(memberships))]


def explain_lines(
    task: Task,
    model: TaskModel,
    *,
    min_evidence: float = 2.0,
    min_probability: float = 0.1,
    max_items: int = 3,
) -> list[str]:
    """One sentence for pi, one per row the learner is sure of, one for the rows it is not.

    min_evidence:    pseudo-counts beyond the prior a row needs (about two observations).
    min_probability: actions below this posterior mean are left out of a sentence.
    max_items:       at most this many next actions per sentence.
    """
    acts = task.actions
    lines: list[str] = []
    unsure: list[str] = []

    items = _likely(task, model.start, task.start_prior, min_evidence, min_probability, max_items)
    if items:
        first, *rest = items
        text = f"You {first[0]} start by {acts[first[1]].after} ({first[2]})"
        text += "".join(f", {adv} by {acts[j].after} ({pct})" for adv, j, pct in rest)
        lines.append(text + ".")
    start_unsure = not items

    for i, action in enumerate(acts):
        if task.is_end(i):
            continue
        items = _likely(
            task, model.transitions[i], task.transition_prior[i],
            min_evidence, min_probability, max_items,
        )
        if not items:
            unsure.append(action.after)
            continue
        said = ", ".join(f"{adv} {acts[j].imperative} ({pct})" for adv, j, pct in items)
        lines.append(f"After {action.after} you {said}.")

    if not lines:
        return [NOTHING_YET]
    if start_unsure:
        lines.insert(0, "I am not sure yet how you start.")
    if unsure:
        lines.append(f"I am not sure yet what comes after {_join(unsure)}.")
    return lines


def explain(task: Task, model: TaskModel, **options) -> str:
    """explain_lines joined into one paragraph, as the robot would say it."""
    return " ".join(explain_lines(task, model, **options))


def _likely(task, alpha, prior, min_evidence, min_probability, max_items):
    """[(adverb, action index, percentage text)] for a row, or [] if it is still unsure."""
    alpha = np.asarray(alpha, float)
    if alpha.sum() - float(np.sum(prior)) < min_evidence:
        return []
    p = alpha / alpha.sum()
    order = np.argsort(-p, kind="stable")[:max_items]
    out = []
    for j in order:
        if p[j] < min_probability:
            break
        adverb = pick_adverb(task, float(p[j]))
        if adverb == "never":
            break
        out.append((adverb, int(j), _percent(float(p[j]))))
    return out


def _percent(p: float) -> str:
    n = round(100 * p)
    if n >= 100 and p < 1.0:
        return ">99%"
    if n <= 0 < p:
        return "<1%"
    return f"{n}%"


def _join(words: list[str]) -> str:
    return words[0] if len(words) == 1 else f"{', '.join(words[:-1])} or {words[-1]}"
