"""Where the dialogue's answers come from: a virtual teacher, or a person at a terminal.

An answerer is told about each question (`ask`), about questions withdrawn (`withdraw`),
and is polled by the service's worker for the answers ready now (`poll`). Nothing here
blocks the worker: the virtual teacher answers at once, and the terminal's lines are read
by a `LineReader` thread and matched to the question on screen when the worker polls.

Random streams (`seed_streams`): one seed gives the same named streams as
`core.experiment.run_experiment` gives its first user, so a session of the services with
seed s and user u reproduces the experiment's ground truth, demonstrations and teacher.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Protocol, TextIO

import numpy as np
from taskpref.services.core.model import TaskModel
from taskpref.services.core.questions import Question
from taskpref.services.core.task import Task
from taskpref.services.kit.terminal import LineReader
from taskpref.services.sim.experiment import (
    SeedStreams,
    TeacherConfig,
    seed_streams,
    virtual_truth,
)
from taskpref.services.sim.teachers import DeterministicTeacher, NoisyTeacher
from taskpref.services.sim.virtual_users import VirtualUser

from .speech import Closing

__all__ = [
    "SeedStreams",
    "seed_streams",
    "Prompt",
    "Answer",
    "Answerer",
    "VirtualTeacher",
    "virtual_truth",
    "LineReader",
    "TerminalAnswerer",
    "parse_choice",
]


# -- the answerer interface --------------------------------------------------------------


@dataclass(frozen=True)
class Prompt:
    """A question as the answerer sees it.

    options:  (answer id, button text) in display order, as the learner sent them.
    question: the core question (action indices), for teachers that compute their answer.
    """

    session: str
    question_id: str
    text: str
    options: tuple[tuple[str, str], ...]
    question: Question


@dataclass(frozen=True)
class Answer:
    session: str
    question_id: str
    answer: str


class Answerer(Protocol):
    source: str  # AnswerGiven.source: "virtual" | "terminal"

    def ask(self, prompt: Prompt) -> None: ...

    def withdraw(self, session: str, question_id: str) -> None: ...

    def poll(self) -> list[Answer]:
        """Answers ready now, in order; never blocks."""
        ...

    def close(self) -> None: ...


# -- the virtual teacher -----------------------------------------------------------------


class VirtualTeacher(Closing):
    """Answers from a ground truth: a passive learner on `truth_demonstrations` of the user.

    teacher: TeacherConfig ("expert" = DeterministicTeacher, "noisy" = NoisyTeacher with its
    slip and don't-know rates); the truth and the noisy teacher draw from `seed_streams(seed)`.
    """

    source = "virtual"

    def __init__(
        self,
        task: Task,
        user: VirtualUser,
        seed: int,
        teacher: TeacherConfig | None = None,
        *,
        truth_demonstrations: int = 200,
    ):
        teacher = teacher or TeacherConfig()
        streams = seed_streams(seed)
        self.truth: TaskModel = virtual_truth(task, user, seed, truth_demonstrations)
        if teacher.kind == "expert":
            self.teacher = DeterministicTeacher(self.truth, task.memberships)
        else:
            self.teacher = NoisyTeacher(
                self.truth, task.memberships, np.random.default_rng(streams.teacher),
                slip_rate=teacher.slip_rate, dont_know_rate=teacher.dont_know_rate,
            )
        self._ready: list[Answer] = []

    def answer(self, question: Question) -> str:
        return self.teacher.answer(question)

    def ask(self, prompt: Prompt) -> None:
        self._ready.append(
            Answer(prompt.session, prompt.question_id, self.answer(prompt.question))
        )

    def withdraw(self, session: str, question_id: str) -> None:
        self._ready = [
            a for a in self._ready if (a.session, a.question_id) != (session, question_id)
        ]

    def poll(self) -> list[Answer]:
        ready, self._ready = self._ready, []
        return ready


# -- the terminal ------------------------------------------------------------------------


def parse_choice(line: str, options: tuple[tuple[str, str], ...]) -> str | None:
    """An option number (1-based), answer id or button text -> the answer id; None if none."""
    text = line.strip()
    if text.isdigit():
        n = int(text)
        return options[n - 1][0] if 1 <= n <= len(options) else None
    for answer, label in options:
        if text.casefold() in (answer.casefold(), label.casefold()):
            return answer
    return None


class TerminalAnswerer(Closing):
    """A person at a terminal: each question is printed with numbered options; a line answers.

    A line answers the question on screen when the worker polls (the latest question asked
    and not withdrawn). A line typed with no question on screen is dropped, with a notice,
    so an answer meant for a withdrawn question is never sent.
    """

    source = "terminal"

    def __init__(self, lines: LineReader, out: TextIO | None = None):
        self.lines = lines
        self.out = out if out is not None else sys.stdout
        self._open: dict[tuple[str, str], Prompt] = {}  # in the order asked
        self._eof_told = False

    @property
    def current(self) -> Prompt | None:
        return next(reversed(self._open.values()), None)

    def ask(self, prompt: Prompt) -> None:
        self._open[(prompt.session, prompt.question_id)] = prompt
        self._show(prompt)

    def withdraw(self, session: str, question_id: str) -> None:
        was_current = self.current
        prompt = self._open.pop((session, question_id), None)
        if prompt is None:
            return
        self._print(f"(question {question_id} was withdrawn)")
        if prompt is was_current and self.current is not None:
            self._show(self.current)

    def poll(self) -> list[Answer]:
        answers: list[Answer] = []
        while (line := self.lines.get()) is not None:
            if not line.strip():
                continue
            prompt = self.current
            if prompt is None:
                self._print("(no question is waiting for an answer; line ignored)")
                continue
            choice = parse_choice(line, prompt.options)
            if choice is None:
                self._print(f"please type a number from 1 to {len(prompt.options)}")
                continue
            del self._open[(prompt.session, prompt.question_id)]
            answers.append(Answer(prompt.session, prompt.question_id, choice))
            if self.current is not None:
                self._show(self.current)
        if self.lines.eof and not self._eof_told:
            self._eof_told = True
            self._print("(input closed: no more answers from this terminal)")
        return answers

    def _show(self, prompt: Prompt) -> None:
        lines = [f"[{prompt.session} {prompt.question_id}] {prompt.text}"]
        lines += [f"  {n}. {label}" for n, (_, label) in enumerate(prompt.options, 1)]
        self._print("\n".join(lines) + "\n> ", end="")

    def _print(self, text: str, end: str = "\n") -> None:
        print(text, end=end, file=self.out, flush=True)
