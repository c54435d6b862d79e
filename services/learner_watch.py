"""What the capture and the dialogue (and the page's process) do when learners come and go.

A learner holds `taskpref/<robot>/alive/learner` and, among several, its member token
`.../alive/learner/<instance>` (services/learner/ring.py). A token that comes is a learner
(re)started: ask it at once. A token that goes may be the session's learner, whose sessions
another one takes over in a moment (services/learner/replicas.py, shared.py): ask again every
`every_s` for up to `for_s`, until the learners answer.
"""

from __future__ import annotations

from taskpref.schemas.keys import alive_key

from .bus import GONE

__all__ = ["LearnerWatch"]


class LearnerWatch:
    """Which keys are learners' tokens, and when to ask the learners again."""

    def __init__(self, robot: str, *, for_s: float = 10.0, every_s: float = 0.25):
        self.key = alive_key(robot, "learner")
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
