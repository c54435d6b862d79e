"""The page's person as the capture's action source and the dialogue's answerer.

`WebActions` is an `ActionSource` (capture) and `WebAnswerer` an `Answerer` (dialogue): the
capture and dialogue services publish what the person presses exactly as they publish a
terminal's lines, so the messages, keys and streams are theirs. Both are fed and polled on
the worker thread of `Teaching` (services/ui/teaching.py); nothing here is thread-safe.

A press names where the page stood when it was pressed (the demonstration and step, or the
question): a press that arrives after the session has moved on (a second tap, a page that
had not yet shown the new state) is refused with a notice instead of being taken for the
next action or the next question's answer.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from taskpref.services.capture import PersonActions, Signal
from taskpref.services.core.task import Task
from taskpref.services.dialogue import Answer, Closing, Prompt

__all__ = ["Press", "WebActions", "WebAnswerer"]


@dataclass(frozen=True)
class Press:
    """A press on the page: START, END or an action index, at (demo, step) as the page saw
    it."""

    item: int | Signal
    demo: int
    step: int


class WebActions(PersonActions):
    """The actions pressed on the page, taken when the capture is ready for them.

    ready_at: (demo, step) the capture waits for now, None while a turn is open.
    performed: the ids of the actions performed in this demonstration, in order.
    notices: what the person should be told (presses refused), oldest first.
    """

    def __init__(self, task: Task):
        super().__init__(task)
        self.ready_at: tuple[int, int] | None = None
        self.performed: list[str] = []
        self.notices: list[str] = []
        self._presses: deque[Press] = deque()

    def press(self, press: Press) -> None:
        self._presses.append(press)

    def prompt(self, demo: int, step: int) -> None:
        self.ready_at = (demo, step)

    def skip_to(self, demo: int, step: int) -> None:
        super().skip_to(demo, step)
        self.performed = []  # done before a restart: the page has not seen them

    def next(self) -> int | Signal | None:
        item = super().next()
        if item is not None:
            self.ready_at = None  # until the capture prompts again
        if item is Signal.START or item is Signal.END:
            self.performed = []
        elif isinstance(item, int):
            self.performed.append(self.task.ids[item])
        return item

    def _take(self) -> int | Signal | None:
        while self._presses:
            p = self._presses.popleft()
            if (p.demo, p.step) != self.ready_at:
                self._refuse(f"{_pressed(self.task, p.item)} came after the robot had moved on;"
                             " not taken")
                continue
            return p.item
        return None

    def _refuse(self, why: str) -> None:
        self.notices.append(why)


class WebAnswerer(Closing):
    """The questions shown on the page, and the answers pressed there.

    current: the question on the page (the latest asked and not withdrawn), or None.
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

    def errors(self) -> list:
        return []  # the person is told on the page (`notices`)


def _pressed(task: Task, item: int | Signal) -> str:
    if isinstance(item, int):
        return f"the press on {task.actions[item].label!r}"
    return f"the press on {'start' if item is Signal.START else 'end'}"
