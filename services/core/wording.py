"""Plain-English wording of questions, answers and the robot's feedback (method §2 and §6)."""

from __future__ import annotations

import numpy as np

from .memberships import LEVEL_ANSWERS
from .questions import DONT_KNOW, Kind, Question
from .task import Task

__all__ = [
    "word_question",
    "answer_options",
    "word_answer",
    "EXPECTED_LINES",
    "SURPRISED_LINES",
    "NO_QUESTION_LINES",
    "APOLOGY_LINE",
    "LEVEL_TEXT",
    "feedback_line",
    "no_question_line",
]

EXPECTED_LINES = ("I knew it!", "Okay!", "I was expecting that.")
SURPRISED_LINES = ("Oh really?", "Good to know.", "I was not expecting this.")
NO_QUESTION_LINES = (
    "I don't have questions on this step, please continue.",
    "This passage is clear, please continue.",
)
APOLOGY_LINE = "I'm sorry that my question was not clear."
# The "how often?" answers' button texts (and what a person says).
LEVEL_TEXT = dict(zip(LEVEL_ANSWERS, ("Never", *(f"{k} in 10" for k in range(1, 10)),
                                      "Always"), strict=True))


def word_question(task: Task, q: Question) -> str:
    """The question as the robot says it.

    "never" is worded as a statement to confirm ("..., you never add cheese, am I right?"),
    as in the paper's user study, rather than the ungrammatical "do you never".
    """
    act = task.actions
    match q.kind:
        case Kind.PFQ | Kind.FFQ:
            after = act[q.pre].after
            post = act[q.post].again_phrase if q.is_again else act[q.post].imperative
            if q.adverb == "never":
                return f"After {after}, you never {post}, am I right?"
            return f"After {after}, do you {q.adverb} {post}?"
        case Kind.SFQ:
            post = act[q.post].after
            if q.adverb == "never":
                return f"You never start by {post}, am I right?"
            return f"Do you {q.adverb} start by {post}?"
        case Kind.PDQ | Kind.FDQ:
            c1, c2 = (act[c].imperative for c in q.choices)
            return f"After {act[q.pre].after}, do you prefer to {c1} or {c2}?"
        case Kind.SDQ:
            c1, c2 = (act[c].after for c in q.choices)
            return f"Do you prefer to start by {c1} or by {c2}?"
        case Kind.FHQ:
            after = act[q.pre].after
            if q.is_again:
                return (f"After {after}, about how many times in 10 do you"
                        f" {act[q.post].again_phrase}?")
            return (f"After {after}, about how many times in 10 do you"
                    f" {act[q.post].imperative} next?")
        case Kind.SHQ:
            return f"About how many times in 10 do you start by {act[q.post].after}?"
    raise ValueError(f"unknown question kind {q.kind!r}")


def answer_options(task: Task, q: Question) -> list[tuple[str, str]]:
    """(answer id, button text) for every answer the question accepts, in display order."""
    return [(a, word_answer(task, q, a)) for a in q.answers]


def word_answer(task: Task, q: Question, answer: str) -> str:
    """Button text for one answer id; ValueError names an answer the question does not take."""
    if answer not in q.answers:
        raise ValueError(f"{q.kind} accepts {', '.join(q.answers)}; got {answer!r}")
    if answer == DONT_KNOW:
        return "I don't know"
    if q.is_frequency:
        return answer.capitalize()
    if q.is_level:
        return LEVEL_TEXT[answer]
    c1, c2 = (task.actions[c].label for c in q.choices)
    return {"either": "Either of these", "first": c1, "second": c2,
            "neither": "Neither of these"}[answer]


def feedback_line(expected: bool, rng: np.random.Generator) -> str:
    """What the robot says after an answer it did (or did not) expect."""
    lines = EXPECTED_LINES if expected else SURPRISED_LINES
    return lines[rng.integers(len(lines))]


def no_question_line(rng: np.random.Generator) -> str:
    return NO_QUESTION_LINES[rng.integers(len(NO_QUESTION_LINES))]
