"""Where the dialogue's answers come from: a virtual teacher, a person at a terminal or on
the page of `taskpref ui`, or another program (a robot's microphone or GUI) giving bare
answer ids.

An answerer is told about each question (`ask`), about questions withdrawn (`withdraw`),
and is polled by the service's worker for the answers ready now (`poll`) and for the inputs
it refused (`errors`: the service reports each). Nothing here blocks the worker: the virtual
teacher answers at once, the terminal's lines are read by a `LineReader` thread and matched
to the question on screen when the worker polls, and `GivenAnswerer.give` (any thread) only
queues what it is given.

Random streams (`seed_streams`): one seed gives the same named streams as
`core.experiment.run_experiment` gives its first user, so a session of the services with
seed s and user u reproduces the experiment's ground truth, demonstrations and teacher.
"""

from __future__ import annotations

import sys
import threading
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, TextIO

import numpy as np
from taskpref.schemas.messages import ErrorCode
from taskpref.services.core.model import TaskModel
from taskpref.services.core.questions import Question
from taskpref.services.core.task import Task
from taskpref.services.kit.boundary import InputError, Refused, quoted, text_item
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
    "WebAnswerer",
    "GivenAnswerer",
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
    source: str  # AnswerGiven.source: "virtual" | "terminal" | "web" | "zenoh" | "ros2"

    def ask(self, prompt: Prompt) -> None: ...

    def withdraw(self, session: str, question_id: str) -> None: ...

    def poll(self) -> list[Answer]:
        """Answers ready now, in order; never blocks."""
        ...

    def errors(self) -> list[InputError]:
        """Inputs refused since the last call, for the service to report."""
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

    def errors(self) -> list[InputError]:
        return []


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

    def errors(self) -> list[InputError]:
        return []  # the person is told at the terminal

    def _show(self, prompt: Prompt) -> None:
        lines = [f"[{prompt.session} {prompt.question_id}] {prompt.text}"]
        lines += [f"  {n}. {label}" for n, (_, label) in enumerate(prompt.options, 1)]
        self._print("\n".join(lines) + "\n> ", end="")

    def _print(self, text: str, end: str = "\n") -> None:
        print(text, end=end, file=self.out, flush=True)


# -- the page ------------------------------------------------------------------------------


class WebAnswerer(Closing):
    """The questions shown on the page of `taskpref ui`, and the answers pressed there.

    The page's process reads `current` (the question on the page: the latest asked and not
    withdrawn) and `notices` (what the person should be told), and hands each press in with
    `give`; the dialogue takes the answers when it polls. Nothing here calls the page.
    """

    source = "web"

    def __init__(self):
        self._open: dict[tuple[str, str], Prompt] = {}  # in the order asked
        self._given: deque[tuple[str, str]] = deque()  # (question_id, answer)
        self.notices: list[str] = []

    @property
    def current(self) -> Prompt | None:
        return next(reversed(self._open.values()), None)

    def give(self, question_id: str, answer: str) -> None:
        self._given.append((question_id, answer))

    def ask(self, prompt: Prompt) -> None:
        self._open[(prompt.session, prompt.question_id)] = prompt

    def withdraw(self, session: str, question_id: str) -> None:
        self._open.pop((session, question_id), None)

    def poll(self) -> list[Answer]:
        answers = []
        while self._given:
            question_id, answer = self._given.popleft()
            prompt = self.current
            if prompt is None or prompt.question_id != question_id:
                self.notices.append("that answer came after its question was closed; not"
                                    " taken")
                continue
            if answer not in (a for a, _ in prompt.options):
                self.notices.append(f"{answer!r} is not an answer to this question; not taken")
                continue
            del self._open[(prompt.session, prompt.question_id)]
            answers.append(Answer(prompt.session, prompt.question_id, answer))
        return answers

    def errors(self) -> list[InputError]:
        return []  # the person is told on the page (`notices`)


# -- another program ---------------------------------------------------------------------

# Closed questions a GivenAnswerer remembers (what an answer given again may name).
CLOSED_KEPT = 256


class GivenAnswerer(Closing):
    """Bare answer ids another program gives (a robot's microphone or GUI, docs/robots.md).

    `give(session, payload, where)` may be called on any thread: UTF-8 text, surrounding
    whitespace ignored, one of the open question's answer ids (`yes`, `no`, `either`,
    `first`, `second`, `neither`, `dont_know`, as its options say), optionally after the
    question id and a space (`q3 yes`: taken only while q3 is the session's open question, so
    an answer meant for a closed question is never taken for the next one). A bare id answers
    the session's latest open question. Anything else (not UTF-8, no question open, an id the
    question does not offer, another question's id) is refused: one InputError, handed to
    the service (`errors()`) and to `on_refused` at once; the question stays open. An answer
    pinned to a question this answerer has closed says so: `duplicate` when it is the answer
    already taken (a robot giving it again: its answer raced the question's close),
    `question_closed` otherwise (another answer to an answered question, or one withdrawn);
    the last CLOSED_KEPT closed questions are remembered.

    source: AnswerGiven.source ("zenoh", "ros2").
    """

    def __init__(self, source: str, *, on_refused: Callable[[InputError], None] | None = None):
        self.source = source
        self.on_refused = on_refused
        self.wake: Callable[[], None] | None = None  # told when an answer is given (Inbox.wake)
        self._open: dict[tuple[str, str], Prompt] = {}  # in the order asked (the worker's)
        # (session, question id) -> the answer taken, or None: withdrawn; oldest first
        self._closed: OrderedDict[tuple[str, str], str | None] = OrderedDict()
        self._given: deque[tuple[str, bytes | str, str]] = deque()  # session, payload, where
        self._errors: list[InputError] = []
        self._lock = threading.Lock()

    def current(self, session: str) -> Prompt | None:
        """The session's latest open question."""
        return next((p for (s, _), p in reversed(self._open.items()) if s == session), None)

    def give(self, session: str | None, payload: bytes | str, where: str) -> None:
        """An answer for `session` (None: the key named none; refused when taken)."""
        with self._lock:
            self._given.append((session, payload, where))
        if self.wake is not None:
            self.wake()

    def ask(self, prompt: Prompt) -> None:
        self._open[(prompt.session, prompt.question_id)] = prompt

    def withdraw(self, session: str, question_id: str) -> None:
        if self._open.pop((session, question_id), None) is not None:
            self._close(session, question_id, None)

    def _close(self, session: str, question_id: str, answer: str | None) -> None:
        self._closed[(session, question_id)] = answer
        while len(self._closed) > CLOSED_KEPT:
            self._closed.popitem(last=False)

    def poll(self) -> list[Answer]:
        with self._lock:
            given, self._given = self._given, deque()
        answers = []
        for session, payload, where in given:
            try:
                answer = self._parse(session, payload)
            except Refused as r:
                self.refused(InputError(where, r.reason, r.code, session))
                continue
            if answer is not None:
                del self._open[(answer.session, answer.question_id)]
                self._close(answer.session, answer.question_id, answer.answer)
                answers.append(answer)
        return answers

    def refused(self, error: InputError) -> None:
        with self._lock:
            self._errors.append(error)
        if self.on_refused is not None:
            self.on_refused(error)

    def errors(self) -> list[InputError]:
        with self._lock:
            errors, self._errors = self._errors, []
        return errors

    def _parse(self, session: str | None, payload: bytes | str) -> Answer | None:
        """The answer an item gives; None for a blank one; Refused says why not."""
        text = text_item(payload)
        if not text:
            return None
        if session is None:
            raise Refused("an answer for no session", ErrorCode.BAD_KEY)
        question_id, _, answer = text.rpartition(" ")
        question_id = question_id.strip()
        if (session, question_id) in self._closed:
            taken = self._closed[(session, question_id)]
            if taken is None:
                raise Refused(f"answer {quoted(text)}: question {question_id} was withdrawn",
                              ErrorCode.QUESTION_CLOSED)
            if taken == answer:
                raise Refused(f"answer {quoted(text)}: already taken for question"
                              f" {question_id}", ErrorCode.DUPLICATE)
            raise Refused(f"answer {quoted(text)}: question {question_id} was already"
                          f" answered ({quoted(taken)})", ErrorCode.QUESTION_CLOSED)
        prompt = self.current(session)
        if prompt is None:
            raise Refused(f"answer {quoted(text)}: session {session} has no question open",
                          ErrorCode.UNKNOWN_QUESTION)
        if question_id and question_id != prompt.question_id:
            raise Refused(f"answer {quoted(text)}: the open question is"
                          f" {prompt.question_id}, not {quoted(question_id)}",
                          ErrorCode.QUESTION_CLOSED)
        offered = [a for a, _ in prompt.options]
        if answer not in offered:
            raise Refused(f"{quoted(answer)} is not an answer to question"
                          f" {prompt.question_id} ({', '.join(offered)})",
                          ErrorCode.INVALID_ANSWER)
        return Answer(session, prompt.question_id, answer)
