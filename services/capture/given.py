"""Actions another program gives: bare action ids, one per line or per sample.

A perception program (an object detector that sees "ham added", a ROS 2 node) says only
which action it saw; the capture keeps the rest: the demonstration and step counters, the
demonstrations' starts and ends, and the turn-taking with the learner (docs/robots.md).

    actions = GivenActions(task)
    bus.subscribe(keys.observed, lambda key, payload: actions.give(payload, key))   # any thread
    read_lines(sys.stdin.buffer, actions, "stdin")                                  # a thread

An item is UTF-8 text, surrounding whitespace ignored, and one of:
- an action id of the task (exactly as the task file spells it): that action;
- `end`: the demonstration is over (the task's end action is taken first if it has one, as
  for a person, see PersonActions); performing the end action itself ends it too;
- `quit`: no more demonstrations (as does the end of a stream).
An action id wins over the two words. An item may be pinned to where the capture stands:
`DEMO:STEP ITEM` (`0:3 ham`, both counted from 0) is taken only as the action `STEP` of
demonstration `DEMO`; should it come again (a program that gives an action again because it
could not tell whether it arrived, the ROS 2 node restarted, ...) or for another place, it
is refused (`duplicate`, `out_of_window`), never taken for the next action.
A blank item is ignored. Anything else is refused,
with one error naming where it came from (`where`: the key, the topic, "stdin line 7") and
why; the refusals are handed to the capture (`errors()`), which publishes each as an
ErrorReported, and to `on_refused` at once (the ROS 2 node says it on its own error topic).

Items are taken in the order given, when the capture is ready for them: an action that comes
while the learner takes its turn waits (up to `limit` of them; more are refused).
"""

from __future__ import annotations

import re
import threading
from collections import deque
from collections.abc import Callable
from typing import BinaryIO

from taskpref.schemas.messages import ErrorCode
from taskpref.services.core.task import Task
from taskpref.services.kit.boundary import InputError, Refused, quoted, text_item

from .sources import PersonActions, Signal

__all__ = ["END_WORD", "QUIT_WORD", "LIMIT", "GivenActions", "parse_item", "read_lines"]

END_WORD = "end"
QUIT_WORD = "quit"
LIMIT = 1000  # actions waiting for the learner's turns; more are refused
_PIN = re.compile(r"^(\d{1,9}):(\d{1,9})\s+(\S+)$")

Pin = tuple[int, int]  # (demo, step) an item is given for


def parse_pinned(task: Task, payload: bytes | str) -> tuple[int | Signal, Pin | None] | None:
    """(item, where it is pinned or None), None for a blank item; Refused says why not."""
    text = text_item(payload)
    if not text:
        return None
    pinned = _PIN.match(text)
    if pinned is None:
        return parse_item(task, text), None
    return parse_item(task, pinned[3]), (int(pinned[1]), int(pinned[2]))


def parse_item(task: Task, payload: bytes | str) -> int | Signal | None:
    """An action index, END, QUIT, or None for a blank item; Refused says why not."""
    text = text_item(payload)
    if not text:
        return None
    if text in task.ids:
        return task.ids.index(text)
    if text == END_WORD:
        return Signal.END
    if text == QUIT_WORD:
        return Signal.QUIT
    ids = ", ".join(task.ids)
    raise Refused(f"{quoted(text)} is not an action id of task {task.name!r} ({ids}; or"
                  f" {END_WORD!r}, {QUIT_WORD!r})", ErrorCode.UNKNOWN_ACTION)


class GivenActions(PersonActions):
    """The capture's source of actions given as bare ids (thread-safe `give`).

    on_refused: called with each InputError as it happens (on the giver's thread).
    limit: how many actions may wait for the learner's turns.
    """

    nothing_yet = "'end' with nothing demonstrated yet: give an action first"

    def __init__(self, task: Task, *, on_refused: Callable[[InputError], None] | None = None,
                 limit: int = LIMIT):
        super().__init__(task)
        self.on_refused = on_refused
        self.wake: Callable[[], None] | None = None  # told when an item is given (Inbox.wake)
        self.limit = limit
        self.given = 0  # items taken in (not refused)
        self._lock = threading.Lock()
        self._items: deque[tuple[int | Signal, str, Pin | None]] = deque()
        self._ready_at: Pin | None = None  # where the capture stands, as it last said
        self._errors: list[InputError] = []
        self._where = ""  # where the item being taken came from
        self._ended = False

    def give(self, payload: bytes | str, where: str) -> None:
        """One item from `where`; any thread."""
        try:
            parsed = parse_pinned(self.task, payload)
        except Refused as r:
            self.refused(InputError(where, r.reason, r.code))
            return
        if parsed is None:
            return
        with self._lock:
            full = len(self._items) >= self.limit
            if not full:
                self._items.append((parsed[0], where, parsed[1]))
                self.given += 1
        if full:
            self.refused(InputError(where, f"{self.limit} actions are already waiting for the"
                                           " learner's turns; this one is dropped",
                                    ErrorCode.OUT_OF_WINDOW))
        elif self.wake is not None:
            self.wake()

    def end_of_input(self) -> None:
        """The stream ended: QUIT once every item given is taken."""
        with self._lock:
            self._ended = True
        if self.wake is not None:
            self.wake()

    def refused(self, error: InputError) -> None:
        with self._lock:
            self._errors.append(error)
        if self.on_refused is not None:
            self.on_refused(error)
        if self.wake is not None:
            self.wake()

    def errors(self) -> list[InputError]:
        with self._lock:
            errors, self._errors = self._errors, []
        return errors

    @property
    def waiting(self) -> int:
        with self._lock:
            return len(self._items)

    def prompt(self, demo: int, step: int) -> None:
        self._ready_at = (demo, step)

    def _take(self) -> int | Signal | None:
        while True:
            with self._lock:
                if not self._items:
                    return None
                item, self._where, pin = self._items.popleft()
            if pin is None or pin == self._ready_at:
                return item
            at = self._ready_at or (0, 0)
            self.refused(InputError(
                self._where, f"given for demonstration {pin[0]} step {pin[1]}; the capture is"
                f" at demonstration {at[0]} step {at[1]}: not taken",
                ErrorCode.DUPLICATE if pin < at else ErrorCode.OUT_OF_WINDOW))

    def _refuse(self, why: str) -> None:
        self.refused(InputError(self._where, why, ErrorCode.MALFORMED))

    def _exhausted(self) -> Signal | None:
        with self._lock:
            return Signal.QUIT if self._ended and not self._items else None


def read_lines(stream: BinaryIO, actions: GivenActions, name: str) -> threading.Thread:
    """Give `actions` each line of a binary stream, on a daemon thread of its own (a blocked
    read cannot be interrupted: the thread ends with the process); the end of the stream is
    the end of input. Each line is named "<name> line <n>" in errors."""

    def run() -> None:
        try:
            for n, line in enumerate(iter(stream.readline, b""), 1):
                actions.give(line, f"{name} line {n}")
        except (OSError, ValueError):  # closed stream
            pass
        finally:
            actions.end_of_input()

    thread = threading.Thread(target=run, name=f"{name}-reader", daemon=True)
    thread.start()
    return thread
