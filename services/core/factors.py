"""A learner's state beyond its model (the actions done, the rows to refine, the answers
folded in as factors) as JSON-able data with action ids, and back: what a snapshot of a
session keeps of its learner (services/learner/snapshot.py).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .learner import AnswerFactor, LearnerState
from .questions import Kind, Question
from .task import Task

__all__ = ["factors_from_plain", "factors_to_plain"]


def factors_to_plain(task: Task, state: LearnerState) -> dict:
    """The state beyond the model and the pending question, as JSON-able data with action ids.

    {"done": [id, ...], "stale": [id or None, ...], "reviewed": n, "answers": [{"kind",
    "pre", "post", "adverb", "choices", "answer", "site": [K floats] or None}, ...]}
    """
    ids = task.ids

    def name(i):
        return None if i is None else ids[i]

    return {
        "done": [ids[a] for a in state.done],
        "stale": [name(r) for r in state.stale],
        "reviewed": state.reviewed,
        "answers": [
            {"kind": str(f.question.kind), "pre": name(f.question.pre),
             "post": name(f.question.post), "adverb": f.question.adverb,
             "choices": None if f.question.choices is None else [ids[c] for c in
                                                                 f.question.choices],
             "answer": f.answer, "site": None if f.site is None else [float(x) for x in f.site],
             "mass": f.mass}
            for f in state.answers
        ],
    }


def factors_from_plain(task: Task, state: LearnerState, plain: dict) -> LearnerState:
    """`state` with the parts `factors_to_plain` wrote; ValueError names what does not fit."""
    index = task.index

    def row(name):
        return None if name is None else index(name)

    try:
        answers = []
        for n, a in enumerate(plain.get("answers", [])):
            choices = a["choices"]
            q = Question(Kind(a["kind"]), pre=row(a["pre"]), post=row(a["post"]),
                         adverb=a["adverb"],
                         choices=None if choices is None else (index(choices[0]),
                                                               index(choices[1])))
            if a["answer"] not in q.answers:
                raise ValueError(f"answers[{n}]: {q.kind} takes no answer {a['answer']!r}")
            site = None if a["site"] is None else np.array(a["site"], float)
            if site is not None and (site.shape != (task.k,) or not np.all(np.isfinite(site))):
                raise ValueError(f"answers[{n}]: site must be {task.k} finite numbers")
            answers.append(AnswerFactor(q, a["answer"], site, float(a.get("mass", 0.0))))
        return replace(
            state,
            done=tuple(index(a) for a in plain.get("done", [])),
            stale=tuple(row(r) for r in plain.get("stale", [])),
            reviewed=int(plain.get("reviewed", 0)),
            answers=tuple(answers),
        )
    except (KeyError, TypeError, IndexError) as exc:
        raise ValueError(f"not a learner's factors: {exc!r}") from None
