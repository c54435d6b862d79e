"""How a learner treats answers and which questions it considers: `LearnerOptions`
(docs/learning.md), checked once when made; `watching()` and `paper()` are the learners of
older recordings and of the paper.
"""

from __future__ import annotations

from dataclasses import dataclass

from .questions import AGAIN, PAPER_VOCABULARY, Vocabulary

__all__ = ["SCOPES", "LearnerOptions"]

# What the question phase asks about (LearnerOptions.scope).
SCOPES = ("context", "rows")


@dataclass(frozen=True)
class LearnerOptions:
    """How a learner treats answers and which questions it considers (docs/learning.md).

    answer_model:       "factors" keeps each answer as a likelihood factor whose Dirichlet
                        approximation is refined, expectation-propagation style, against the
                        counts of later demonstrations; "project" folds each answer in once
                        by projection, as the paper does.
    skip_answered:      never ask again a question already answered (its answer is already
                        in the model; asked again it would be counted twice).
    skip_done:          ask nothing about an action already done in this demonstration
                        unless the task marks it repeatable.
    plausibility_floor: ask no question whose every offered move (what follows its row) is
                        predicted below this probability and was not made in this
                        demonstration (0: no floor).
    context_penalty:    added to a question's score for every step its context lies behind
                        the latest one (the teacher's cost of looking back): questions about
                        the previous step while watching, earlier steps when reviewing.
    review_questions:   questions the learner may ask after a demonstration about any of its
                        steps (review()); 0 asks only while watching, as the paper does.
    step_questions:     questions the learner may ask at one step while watching (follow_up()
                        asks the second and later ones); the paper asks 1.
    answer_weight:      how strongly an answer moves its row: the fraction of the projection's
                        shift that is kept (answer_model "factors"; 1 keeps all of it).
    adverbs:            the yes / no adverbs asked (None: every adverb of the task; () none).
    choices:            ask "X or Y?" questions.
    how_often:          ask "how often?" questions with graded answers (never, k in 10, always).
    again:              which actions a question may follow with themselves: "none",
                        "repeatable" (those the task marks) or "all".
    scope:              which rows the question phase after a demonstration asks about:
                        "context" (those in context at some step of it, as the paper's
                        questions are) or "rows" (every row, and the start).
    denial_risk:        ask no question whose answers denying a move of this demonstration
                        ("never", "neither") are likelier than this (1: no such limit).
    min_gain:           ask (learners A and T) only a question whose score is at most
                        -min_gain: the least expected entropy drop worth a person's answer
                        (0: A always asks when a sensible question is left).
    """

    answer_model: str = "factors"
    skip_answered: bool = True
    skip_done: bool = True
    plausibility_floor: float = 0.1
    context_penalty: float = 0.0
    review_questions: int = 6
    step_questions: int = 2
    answer_weight: float = 1.0
    adverbs: tuple[str, ...] | None = None
    choices: bool = True
    how_often: bool = True
    again: str = "repeatable"
    scope: str = "context"
    denial_risk: float = 0.05
    min_gain: float = 0.0

    def __post_init__(self):
        if self.answer_model not in ("factors", "project"):
            raise ValueError(f"answer_model must be 'factors' or 'project', got "
                             f"{self.answer_model!r}")
        if not 0.0 <= self.plausibility_floor < 1.0:
            raise ValueError(f"plausibility_floor must be in [0, 1), got "
                             f"{self.plausibility_floor}")
        if not self.context_penalty >= 0.0:
            raise ValueError(f"context_penalty must be >= 0, got {self.context_penalty}")
        if self.review_questions < 0:
            raise ValueError(f"review_questions must be >= 0, got {self.review_questions}")
        if self.step_questions < 1:
            raise ValueError(f"step_questions must be >= 1, got {self.step_questions}")
        if not 0.0 < self.answer_weight <= 1.0:
            raise ValueError(f"answer_weight must be in (0, 1], got {self.answer_weight}")
        if self.again not in AGAIN:
            raise ValueError(f"again must be one of {', '.join(AGAIN)}, got {self.again!r}")
        if not 0.0 <= self.denial_risk <= 1.0:
            raise ValueError(f"denial_risk must be in [0, 1], got {self.denial_risk}")
        if not 0.0 <= self.min_gain < float("inf"):
            raise ValueError(f"min_gain must be a number >= 0, got {self.min_gain}")
        if self.scope not in SCOPES:
            raise ValueError(f"scope must be one of {', '.join(SCOPES)}, got {self.scope!r}")
        if self.adverbs is not None:
            object.__setattr__(self, "adverbs", tuple(self.adverbs))
        if self.adverbs == () and not (self.choices or self.how_often):
            raise ValueError("the learner needs some questions: adverbs, choices or how_often")

    @property
    def vocabulary(self) -> Vocabulary:
        """The questions the learner's pools hold."""
        return Vocabulary(adverbs=self.adverbs, choices=self.choices,
                          how_often=self.how_often, again=self.again)

    @classmethod
    def watching(cls) -> LearnerOptions:
        """The learner of the recordings made before the question phases and the wider
        vocabulary: one question per action while watching, none after, answers kept whole,
        the paper's questions (answered ones and done actions skipped)."""
        return cls(review_questions=0, step_questions=1, answer_weight=1.0, scope="context",
                   plausibility_floor=0.0, denial_risk=1.0,
                   **_vocabulary_fields(PAPER_VOCABULARY))

    @classmethod
    def live(cls) -> LearnerOptions:
        """The defaults without the question phase after a demonstration: the wider
        vocabulary and the rules of sensible questions, one question per action."""
        return cls(review_questions=0, step_questions=1)

    @classmethod
    def reviewing(cls) -> LearnerOptions:
        """The defaults as a learner service runs them: the wider vocabulary, the rules of
        sensible questions, one question per action while watching and the question phase
        after each demonstration."""
        return cls(step_questions=1)

    @classmethod
    def paper(cls) -> LearnerOptions:
        """The paper's learner: every answer projected once, every in-context question, one
        question per step while watching and none after."""
        return cls(answer_model="project", skip_answered=False, skip_done=False,
                   review_questions=0, step_questions=1, answer_weight=1.0, scope="context",
                   plausibility_floor=0.0, denial_risk=1.0,
                   **_vocabulary_fields(PAPER_VOCABULARY))


def _vocabulary_fields(v: Vocabulary) -> dict:
    return {"adverbs": v.adverbs, "choices": v.choices, "how_often": v.how_often,
            "again": v.again}
