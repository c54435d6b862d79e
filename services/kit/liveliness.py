"""Liveliness in one place: waiting for peers' tokens, and what the capture and the dialogue
(and the page's process) do when learners come and go.

A learner holds `taskpref/<robot>/alive/learner` and, among several, its member token
`.../alive/learner/<instance>` (services/learner/ring.py). A token that comes is a learner
(re)started: ask it at once. A token that goes may be the session's learner, whose sessions
another one takes over in a moment (services/learner/replicas.py, shared.py): ask again every
`every_s` for up to `for_s`, until the learners answer.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence

from taskpref.schemas.keys import alive_key
from taskpref.schemas.topology import LEARNER

from .bus import GONE, Bus

__all__ = ["LearnerWatch", "wait_for_peers"]

log = logging.getLogger("taskpref.liveliness")


class LearnerWatch:
    """Which keys are learners' tokens, and when to ask the learners again."""

    def __init__(self, robot: str, *, for_s: float = 10.0, every_s: float = 0.25):
        self.key = alive_key(robot, LEARNER)
        self.for_s = for_s
        self.every_s = every_s
        self._until = 0.0
        self._asked_s = 0.0

    def is_token(self, key: str) -> bool:
        """A learner's token: the service's or a member's."""
        return key == self.key or key.startswith(self.key + "/")

    def came(self, payload: bytes, now_s: float) -> bool:
        """A token event: True if a learner came (ask it now); a token gone starts asking
        again for a while (`due`)."""
        if payload != GONE:
            return True
        self._until = now_s + self.for_s
        return False

    def due(self, now_s: float) -> bool:
        """Whether to ask the learners again now (call `answered` once they have)."""
        if now_s >= self._until or now_s - self._asked_s < self.every_s:
            return False
        self._asked_s = now_s
        return True

    def answered(self) -> None:
        self._until = 0.0


def wait_for_peers(
    bus: Bus,
    keys: Sequence[str],
    stop: threading.Event,
    timeout_s: float,
    *,
    slice_s: float = 0.5,
    who: str = "service",
) -> str | None:
    """Wait until every liveliness key is held; None, or why not (the keys missing).

    The bus's wait_for_liveliness (TimeoutError naming the keys missing) is called in slices
    so that a stop signal is heard within `slice_s`.
    timeout_s <= 0: no limit (a line in the log every 30 s says who is awaited).
    """
    if not keys:
        return None
    start = time.monotonic()
    deadline = start + timeout_s if timeout_s > 0 else float("inf")
    said = start
    while True:
        try:
            bus.wait_for_liveliness(keys, max(0.05, min(slice_s, deadline - time.monotonic())))
            return None
        except TimeoutError as exc:
            if time.monotonic() - said >= 30.0:
                said = time.monotonic()
                log.info("%s: still waiting for %s", who, str(exc).rpartition(" on: ")[2])
            if stop.is_set() or time.monotonic() >= deadline:
                _, on, missing = str(exc).rpartition(" on: ")  # the runtime names the keys
                return f"no liveliness token after {timeout_s:g} s on: {missing}" if on else (
                    str(exc))
