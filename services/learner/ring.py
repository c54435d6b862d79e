"""Which learner a session belongs to: rendezvous hashing over the live learners.

Each learner process is an *instance* with a name (`--instance`, default "main") and holds,
besides the service's token taskpref/<robot>/alive/learner, a member token

    taskpref/<robot>/alive/learner/<instance>

Every learner watches those tokens. A session that no learner holds yet goes to the live
instance of highest weight hash(instance, session) (highest-random-weight, or rendezvous,
hashing): every learner computes the same owner from the same set, without talking to the
others, and when an instance goes only its sessions change owner (each to the instance of
next highest weight); when one comes, it takes only the new sessions it wins. What a learner
already holds stays there (ownership is sticky: shared.py, replicas.py).

Pure logic and a thread-safe view; the liveliness events come from the process (main.py).
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Iterable

from taskpref.schemas import keys
from taskpref.schemas.topology import LEARNER

__all__ = ["DEFAULT_INSTANCE", "member_key", "member_prefix", "weight", "owner", "Membership"]

DEFAULT_INSTANCE = "main"


def member_prefix(robot: str) -> str:
    """taskpref/<robot>/alive/learner: the member tokens are one chunk below."""
    return keys.alive_key(robot, LEARNER)


def member_key(robot: str, instance: str) -> str:
    """taskpref/<robot>/alive/learner/<instance>."""
    return f"{member_prefix(robot)}/{keys.check_name('instance', instance)}"


def weight(instance: str, session: str) -> int:
    """The instance's weight for the session: 64 bits of BLAKE2b, the same on every host."""
    digest = hashlib.blake2b(f"{instance}\x00{session}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def owner(session: str, instances: Iterable[str]) -> str | None:
    """The instance of highest weight for the session (ties, never seen, by name); None if
    there is none."""
    return max(instances, key=lambda i: (weight(i, session), i), default=None)


class Membership:
    """The live learner instances as this one sees them; `version` moves on every change.

    me: this instance, always counted live (a learner that sees no token yet owns all).
    """

    def __init__(self, robot: str, me: str = DEFAULT_INSTANCE):
        self.robot = robot
        self.me = keys.check_name("instance", me)
        self.version = 0
        self._live: set[str] = set()
        self._prefix = member_prefix(robot) + "/"
        self._lock = threading.Lock()

    def instance_of(self, token_key: str) -> str | None:
        """The instance a member token's key names, or None for another key."""
        if not token_key.startswith(self._prefix):
            return None
        name = token_key[len(self._prefix):]
        return name if name and "/" not in name else None

    def changed(self, token_key: str, alive: bool) -> bool:
        """A member token appeared or went (a liveliness event); True if the view changed."""
        instance = self.instance_of(token_key)
        if instance is None or instance == self.me:
            return False
        with self._lock:
            if alive == (instance in self._live):
                return False
            (self._live.add if alive else self._live.discard)(instance)
            self.version += 1
            return True

    def live(self) -> frozenset[str]:
        with self._lock:
            return frozenset(self._live | {self.me})

    def owner(self, session: str) -> str:
        """The live instance a new session goes to."""
        return owner(session, self.live())
