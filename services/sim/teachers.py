"""Simulated teachers that answer from a ground-truth model (method §7)."""

from __future__ import annotations

import numpy as np
from taskpref.services.core.memberships import Memberships
from taskpref.services.core.model import TaskModel
from taskpref.services.core.questions import DONT_KNOW, Question

__all__ = ["DeterministicTeacher", "NoisyTeacher", "answer_weights"]


def answer_weights(question: Question, truth: TaskModel, memberships: Memberships) -> np.ndarray:
    """Membership of each non-"I don't know" answer at the ground truth's point estimate.

    Frequency questions: (yes, no) = (M_f(p), 1 - M_f(p)); choice questions: the four
    M_r(p1, p2) in CHOICE_ANSWERS order. Shape (R,).
    """
    row = truth.start_mean if question.row is None else truth.transition_mean[question.row]
    if question.is_frequency:
        m = float(np.clip(memberships.frequency[question.adverb](row[question.post]), 0, 1))
        return np.array([m, 1.0 - m])
    if question.is_level:
        return memberships.level_vector(np.array(row[question.post])).astype(float)
    c1, c2 = question.choices
    return np.asarray(memberships.choice_matrix(np.array(row[c1]), np.array(row[c2])), float)


class DeterministicTeacher:
    """The paper's expert: FQ "yes" iff M_f(p) >= 0.5; DQ (and "how often?") the answer of
    largest membership."""

    def __init__(self, truth: TaskModel, memberships: Memberships):
        self.truth = truth
        self.memberships = memberships

    def answer(self, question: Question) -> str:
        w = answer_weights(question, self.truth, self.memberships)
        if question.is_frequency:
            return "yes" if w[0] >= 0.5 else "no"
        return question.answers[int(np.argmax(w))]


class NoisyTeacher:
    """A fallible person: answers drawn with probability M, slips, and "I don't know"s.

    slip_rate:      probability of replacing the drawn answer by another one, uniformly.
    dont_know_rate: probability of answering "I don't know" instead.
    sample:         draw answers with probability M (else answer as the expert would).
    """

    def __init__(
        self,
        truth: TaskModel,
        memberships: Memberships,
        rng: np.random.Generator,
        *,
        slip_rate: float = 0.0,
        dont_know_rate: float = 0.0,
        sample: bool = True,
    ):
        for name, value in (("slip_rate", slip_rate), ("dont_know_rate", dont_know_rate)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        self.truth = truth
        self.memberships = memberships
        self.rng = rng
        self.slip_rate = slip_rate
        self.dont_know_rate = dont_know_rate
        self.sample = sample
        self._expert = DeterministicTeacher(truth, memberships)

    def answer(self, question: Question) -> str:
        if self.rng.random() < self.dont_know_rate:
            return DONT_KNOW
        answers = question.answers[:-1]  # without "I don't know"
        if self.sample:
            w = answer_weights(question, self.truth, self.memberships)
            chosen = answers[int(self.rng.choice(len(answers), p=w / w.sum()))]
        else:
            chosen = self._expert.answer(question)
        if self.rng.random() < self.slip_rate:
            others = [a for a in answers if a != chosen]
            chosen = others[int(self.rng.integers(len(others)))]
        return chosen
