"""The actions pressed on a page (`taskpref ui`): the capture's own source, fed by the page.

    actions = WebActions(task)
    actions.press(Press(task.index("ham"), demo=0, step=2))   # the page's worker thread
    actions.ready_at, actions.performed, actions.notices       # what the page shows

The page's process (services/ui/teaching.py) hands each press here and reads the state
back; the capture takes the presses when it is ready for them. Nothing here calls the
page: the way goes one way, page to capture. Fed and polled on one worker thread; nothing
here is thread-safe.

A press names where the page stood when it was pressed (the demonstration and step): a
press that arrives after the session has moved on (a second tap, a page that had not yet
shown the new state) is refused with a notice instead of being taken for the next action.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from taskpref.services.core.task import Task

from .sources import PersonActions, Signal

__all__ = ["Press", "WebActions"]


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

    def retracted(self) -> None:
        super().retracted()
        if self.performed:
            self.performed.pop()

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


def _pressed(task: Task, item: int | Signal) -> str:
    if isinstance(item, int):
        return f"the press on {task.actions[item].label!r}"
    return f"the press on {'start' if item is Signal.START else 'end'}"
