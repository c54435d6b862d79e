"""The other learners' sessions, as each of them last wrote them: replicas over the bus.

A learner writes a session's snapshot (store.py, snapshot.py) after every change of it, and,
with other learners live that do not share its snapshot root, tells them the same snapshot
as a query with no reply awaited (Bus.tell):

    taskpref/<robot>/rpc/replica?session=<session>;instance=<instance>      payload: its JSON
    taskpref/<robot>/rpc/replica?session=<session>;instance=<instance>;gone  (let go: archived)

Every learner keeps the latest replica of each session another learner holds, as bytes (it
decodes one only to take the session over); when that learner archives the session, only
its name and the learner are kept, so that a later run of the session goes back there.
When the member token of a replica's learner goes (ring.py), the live learner the
session's name goes to resumes the session from the replica exactly as after a restart: the
model, the random streams, the pending question, the stream windows taken from the capture
and the dialogue, the next sequence number of every output key, the outbox. So learners on
hosts that share no storage (or run with --no-snapshots) take over each other's sessions.

A replica is told before the outputs of the change it records are published, and zenoh
keeps one session's messages in order on a link: a peer that saw an output was told its
state first. Pure bookkeeping here; the service decides (service.py).

Why the state rather than the session's inputs, learned again: the inputs alone do not say
how the capture's and the dialogue's streams interleaved at the learner, when a question
timed out, or how far the outputs were numbered; a recorder may not run, and the capture and
the dialogue keep only what they sent since the last turn ended (and lose that when they
restart). The learner that holds the session has all of it.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from dataclasses import dataclass

from taskpref.schemas import keys

__all__ = ["GONE", "Replica", "Replicas", "replica_selector", "parse_replica"]

log = logging.getLogger("taskpref.learner")

GONE = "gone"


def replica_selector(robot: str, session: str, instance: str, *, gone: bool = False) -> str:
    """The selector a replica (or its end) is told on."""
    tail = f";{GONE}" if gone else ""
    return f"{keys.ROOT}/{robot}/rpc/replica?session={session};instance={instance}{tail}"


@dataclass(frozen=True)
class Replica:
    """A session's snapshot as its learner last told it (JSON bytes, not decoded yet; empty:
    the learner said it holds the session, and told nothing yet). archived: the learner let
    the session go into its archive (a later run of the session goes on there)."""

    session: str
    instance: str
    payload: bytes
    archived: bool = False


def parse_replica(parameters: str, payload: bytes | None) -> tuple[str, str, bytes | None]:
    """(session, instance, payload or None for gone) of a told replica; ValueError names what
    is wrong with it."""
    fields: dict[str, str] = {}
    for part in parameters.replace("&", ";").split(";"):
        name, _, value = part.partition("=")
        if name.strip():
            fields[name.strip()] = value.strip()
    session = keys.check_name("session", fields.get("session", ""))
    instance = keys.check_name("instance", fields.get("instance", ""))
    if GONE in fields:
        return session, instance, None
    if not payload:
        raise ValueError(f"replica of session {session!r} from learner instance {instance!r}"
                         " has no payload")
    return session, instance, payload


class Replicas:
    """The latest replica per session of the other learners (thread-safe: told on transport
    threads, read on the worker's).

    me:    this learner's instance (its own replicas, told to every learner, are ignored).
    limit: replicas kept; beyond, the least recently told is dropped (logged once).
    """

    def __init__(self, me: str, limit: int = 10_000):
        self.me = me
        self.limit = limit
        self.dropped = 0
        self._lock = threading.Lock()
        self._by_session: OrderedDict[str, Replica] = OrderedDict()

    def told(self, session: str, instance: str, payload: bytes | None) -> bool:
        """A replica (payload None: the session let go); False if it is this learner's."""
        if instance == self.me:
            return False
        with self._lock:
            self._by_session.pop(session, None)
            # An archived session keeps its name's place: it stays that learner's.
            self._by_session[session] = Replica(session, instance, payload or b"",
                                                archived=payload is None)
            if len(self._by_session) > self.limit:
                self._by_session.popitem(last=False)
                if not self.dropped:
                    log.warning("learner: more than %d sessions of other learners; the replicas"
                                " told least recently are dropped", self.limit)
                self.dropped += 1
        return True

    def claimed(self, session: str, instance: str) -> None:
        """The instance holds the session (its rpc/status said so) and has not told its
        state here yet: the session is not to be started here meanwhile."""
        if instance == self.me:
            return
        with self._lock:
            if session not in self._by_session:
                self._by_session[session] = Replica(session, instance, b"")

    def holder(self, session: str) -> str | None:
        """The instance whose replica of the session is here, if any."""
        with self._lock:
            replica = self._by_session.get(session)
            return None if replica is None else replica.instance

    def peek(self, session: str) -> bytes:
        """The session's replica (KeyError if there is none), left here."""
        with self._lock:
            return self._by_session[session].payload

    def take(self, session: str) -> Replica | None:
        """The session's replica, removed (this learner goes on with the session)."""
        with self._lock:
            return self._by_session.pop(session, None)

    def forget(self, session: str) -> None:
        with self._lock:
            self._by_session.pop(session, None)

    def orphans(self, live: frozenset[str]) -> list[Replica]:
        """The replicas of live sessions whose learner is not live."""
        with self._lock:
            return [r for r in self._by_session.values()
                    if r.instance not in live and not r.archived]

    def __len__(self) -> int:
        with self._lock:
            return len(self._by_session)
