"""The capture's sources of actions: who demonstrates, as the service sees them.

`VirtualActions` draws a virtual user's demonstrations (`demonstrations`); a person's come
through a `PersonActions`: `TerminalActions` here (typed, one per line), `WebActions` (the
page's presses: web.py) and `GivenActions` (bare ids another program gives: given.py). The
service (service.py) asks a source for the next action and reports what it refused.
"""

from __future__ import annotations

import logging
import sys
from enum import StrEnum
from typing import Protocol, TextIO

import numpy as np
from taskpref.schemas.topology import CAPTURE
from taskpref.services.core.task import Task
from taskpref.services.kit.terminal import LineReader
from taskpref.services.sim.experiment import seed_streams
from taskpref.services.sim.virtual_users import VirtualUser

__all__ = ["ActionSource", "PersonActions", "Signal", "TerminalActions", "VirtualActions",
           "demonstrations"]

log = logging.getLogger(__name__)


def demonstrations(task: Task, user: VirtualUser, seed: int, n: int) -> list[list[int]]:
    """The user's first n demonstrations for a seed, as action indices.

    Drawn from `seed_streams(seed).demos`: the same sequences as the simulation experiment's
    for that seed and its first user, and the same wherever this is called.
    """
    rng = np.random.default_rng(seed_streams(seed).demos)
    return [user.demonstrate(task, rng) for _ in range(n)]


# -- action sources ------------------------------------------------------------------------


class Signal(StrEnum):
    START = "start"  # a demonstration begins (DemoStarted before its first action)
    END = "end"  # the demonstration is over
    QUIT = "quit"  # no more demonstrations
    UNDO = "undo"  # the last action was a mistake: take it back


class ActionSource(Protocol):
    def next(self) -> int | Signal | None:
        """The next action index, END, QUIT, or None when nothing is available yet."""
        ...

    def prompt(self, demo: int, step: int) -> None:
        """The capture is ready for the action `step` of `demo` (a person may be told)."""
        ...

    def skip_to(self, demo: int, step: int) -> None:
        """The session resumes at action `step` of `demo`: what comes before is done."""
        ...

    def errors(self) -> list:
        """Inputs refused since the last call (InputError of given.py), for the capture to
        report; most sources refuse nothing or tell the person themselves."""
        ...

    def retracted(self) -> None:
        """The last action given was taken back (the capture's `retract`)."""
        ...


class VirtualActions:
    """Plays given demonstrations: their actions, END after each, then QUIT."""

    def __init__(self, demos: list[list[int]]):
        self._demos = demos
        self._items: list[int | Signal] = [x for demo in demos for x in (*demo, Signal.END)]
        self._items.append(Signal.QUIT)
        self._next = 0

    def skip_to(self, demo: int, step: int) -> None:
        """Continue at action `step` of demonstration `demo` (a resumed session)."""
        if demo >= len(self._demos):
            self._next = len(self._items) - 1  # QUIT
            return
        before = sum(len(d) + 1 for d in self._demos[:demo])  # each with its END
        self._next = before + min(step, len(self._demos[demo]))

    def next(self) -> int | Signal:
        item = self._items[min(self._next, len(self._items) - 1)]
        self._next += 1
        return item

    def prompt(self, demo: int, step: int) -> None:
        pass

    def errors(self) -> list:
        return []

    def retracted(self) -> None:
        self._next -= 1  # given again: a virtual user's demonstration is what it is


class PersonActions:
    """A person's actions as they come (typed at a terminal, pressed on a page).

    Subclasses give `_take` (the next item given, None when none is there now) and may give
    `_refuse` (tell the person why an item was not taken) and `_exhausted` (what `next`
    says when nothing is there: None to wait, QUIT when the input has ended).

    END finishes the demonstration: it performs the task's end action first if it has one,
    so that every demonstration ends with it as a virtual user's do; the end action itself
    is followed by END. END with nothing demonstrated is refused. UNDO (the last action was
    a mistake) goes to the capture, which takes the action back (`retracted`).
    """

    nothing_yet = "nothing demonstrated yet: do an action first"

    def __init__(self, task: Task):
        self.task = task
        self._end_next = False  # the end action was performed: END comes next
        self._performed = 0  # actions performed in this demonstration

    def next(self) -> int | Signal | None:
        if self._end_next:
            self._end_next = False
            self._performed = 0
            return Signal.END
        while (item := self._take()) is not None:
            if item is Signal.START:
                self._performed = 0
                return item
            if item is Signal.END:
                if not self._performed:
                    self._refuse(self.nothing_yet)
                    continue
                if self.task.end_index is None:
                    self._performed = 0
                    return Signal.END
                item = self.task.end_index
            if isinstance(item, int):
                self._performed += 1
                self._end_next = self.task.is_end(item)
            return item
        return self._exhausted()

    def skip_to(self, demo: int, step: int) -> None:
        """A resumed session: the person goes on from there (nothing to skip)."""
        self._performed = step

    def retracted(self) -> None:
        self._performed = max(0, self._performed - 1)
        self._end_next = False

    def prompt(self, demo: int, step: int) -> None:
        pass

    def errors(self) -> list:
        return []

    def _take(self) -> int | Signal | None:
        raise NotImplementedError

    def _refuse(self, why: str) -> None:
        log.info("%s: %s", CAPTURE, why)

    def _exhausted(self) -> Signal | None:
        return None


class TerminalActions(PersonActions):
    """A person types the actions, one per line: a number, an action id or its label.

    "end" (or the task's end action) finishes the demonstration (see PersonActions).
    "quit" (or the end of input) stops. "?" shows the actions again.
    """

    nothing_yet = "nothing demonstrated yet: type an action first"

    def __init__(self, task: Task, lines: LineReader, out: TextIO | None = None):
        super().__init__(task)
        self.lines = lines
        self.out = out if out is not None else sys.stdout
        self._shown = False

    def _take(self) -> int | Signal | None:
        while (line := self.lines.get()) is not None:
            item = self.parse(line)
            if item is not None:
                return item
        return None

    def _refuse(self, why: str) -> None:
        self._print(why)

    def _exhausted(self) -> Signal | None:
        return Signal.QUIT if self.lines.eof else None

    def parse(self, line: str) -> int | Signal | None:
        text = line.strip().casefold()
        if not text:
            return None
        if text in ("?", "help"):
            self.show_actions()
            return None
        if text in ("quit", "q"):
            return Signal.QUIT
        if text == "end":
            return Signal.END
        if text == "undo":
            return Signal.UNDO
        if text.isdigit() and 1 <= int(text) <= self.task.k:
            return int(text) - 1
        for n, a in enumerate(self.task.actions):
            if text in (a.id.casefold(), a.label.casefold()):
                return n
        self._print(f"{line.strip()!r} is not an action; type 1-{self.task.k}, 'end' or 'quit'")
        return None

    def prompt(self, demo: int, step: int) -> None:
        if not self._shown:
            self._shown = True
            self.show_actions()
        self._print(f"demonstration {demo + 1}, action {step + 1}: ", end="")

    def show_actions(self) -> None:
        rows = [f"  {n}. {a.label} ({a.id})" for n, a in enumerate(self.task.actions, 1)]
        rows.append("  end: finish the demonstration   undo: take the last action back"
                    "   quit: stop")
        self._print(f"actions of {self.task.name}:\n" + "\n".join(rows))

    def _print(self, text: str, end: str = "\n") -> None:
        print(text, end=end, file=self.out, flush=True)
