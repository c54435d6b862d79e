"""Several learners of one robot: which one holds a session, and taking a dead one's over.

Each session is held by one learner (ring.py); the others drop its input and do not answer
its queries. Every change of a session is also told to the other live learners
(rpc/replica, replicas.py), so that when its learner dies the one its name now goes to
resumes it from that replica (or from the dead learner's folder of a shared snapshot root,
shared.py) and carries on numbering its outputs. A learner that comes back while another
went on with one of its sessions, or two learners that both hold one after a network split,
settle who keeps it: the one further on in it.

`Cluster` decides; the service holds the sessions and does what it is asked (`Host`). A
learner alone (no ring) holds every session, and its cluster does nothing. Called under the
service's lock, except `receive_replica` (transport threads) and `statuses` (a query out).
"""

from __future__ import annotations

import logging
import threading
from typing import Any, Protocol

import msgspec
from taskpref.schemas import keys
from taskpref.services.core import Task
from taskpref.services.kit.bus import Bus, query_json_all

from .config import LearnerConfig
from .replicas import Replicas, parse_replica, replica_selector
from .ring import Membership
from .ring import owner as ring_owner
from .shared import Located, SharedSnapshots
from .snapshot import SessionSnapshot, SnapshotError, decode_snapshot
from .store import SessionStore

__all__ = ["Host", "Cluster"]

log = logging.getLogger("taskpref.learner")

UNKNOWN_SESSION = keys.UNKNOWN_SESSION


class Host(Protocol):
    """What the cluster asks of the service that holds the sessions (under its lock)."""

    def holds(self, name: str) -> bool:
        """The session is live here (in memory)."""

    def held(self) -> list[str]:
        """The live sessions here."""

    def snapshot_data(self, name: str) -> bytes:
        """A live session's snapshot as it stands now, encoded (what a replica holds)."""

    def next_seq(self, name: str, channel: str) -> int:
        """The next sequence number of one of a live session's output channels."""

    def go_on(self, snap: SessionSnapshot) -> None:
        """Resume a session taken over from another learner, and announce it."""

    def keep(self, snap: SessionSnapshot) -> None:
        """Hold a finished session taken over, in memory (no snapshot directory)."""

    def let_go(self, name: str) -> None:
        """Another learner goes on with a session held here: drop it, set its file aside."""


class Cluster:
    """The other learners as this one sees them, and what it holds of theirs.

    ring:   the live learners (None: this learner holds every session).
    shared: the snapshot root this learner shares with others (with a snapshot directory).
    """

    def __init__(self, bus: Bus, task: Task, config: LearnerConfig, store: SessionStore,
                 host: Host, *, ring: Membership | None = None,
                 shared: SharedSnapshots | None = None):
        self.bus = bus
        self.task = task
        self.config = config
        self.store = store
        self.host = host
        self.ring = ring
        self.shared = shared if config.snapshot_dir is not None else None
        # The other learners' sessions as they last wrote them (replicas.py).
        self.replicas = (None if ring is None else
                         Replicas(config.instance, limit=8 * config.max_live_sessions))
        self._elsewhere: dict[str, int] = {}  # session -> ring version it was found another's
        self._orphans_checked: tuple[int, float] | None = None  # (ring version, clock)
        self._told_version: int | None = None  # the ring's when every session was last told
        self._replicate_at: tuple[int | None, bool] = (None, False)  # ring version, replicate?
        self._conflicts: set[str] = set()  # held here, and told by another learner too
        self._conflicts_lock = threading.Lock()  # added to on transport threads

    # -- which learner a session belongs to (ring.py, shared.py) -----------------------------

    def mine(self, name: str | None, *, adopt: bool) -> bool:
        """Whether this learner answers for the session: it holds it (in memory or in its
        folder), or no live learner holds it and it goes here (rendezvous hashing: over the
        live learners for a new session, over those sharing the snapshot root for a dead
        one's). With `adopt`, a dead learner's session that goes here is taken now (its
        snapshot moved here, resumed and announced); without, it is not this learner's yet.
        A name that is no session (an unparsable key) goes where "unknown" goes."""
        name = name or UNKNOWN_SESSION
        if self.ring is None or self.host.holds(name):
            return True
        version = self.ring.version
        if self._elsewhere.get(name) == version:
            return False
        where = self._locate(name)
        holder = None if self.replicas is None else self.replicas.holder(name)
        if where is None and holder is not None:  # told by its learner (replicas.py)
            if holder in self.ring.live():
                mine = False  # sticky: it stays with the learner that has it
            elif self.ring.owner(name) == self.ring.me:
                return adopt and self._take_replica(name)  # not yet, without adopt
            else:
                mine = False
        elif where is None:
            mine = self.ring.owner(name) == self.ring.me
        elif where.instance == self.ring.me:
            mine = True
        elif self.shared.alive(where.instance):
            mine = False  # sticky: it stays with the learner that has it
        elif ring_owner(name, self.shared.sharers()) == self.ring.me:
            return adopt and self._take_over(where, name)  # not yet, without adopt
        else:
            mine = False
        if not mine:
            if len(self._elsewhere) >= 100_000:
                self._elsewhere.clear()
            self._elsewhere[name] = version
        return mine

    def _locate(self, name: str) -> Located | None:
        """Whose folder holds the session's snapshot: of the shared root, or this learner's
        own archive (its live ones are in memory)."""
        if self.shared is not None:
            return self.shared.locate(name)
        return Located(self.ring.me, True) if self.store.has_archived(name) else None

    def tick(self, now_s: float) -> None:
        """Take dead learners' sessions, tell newcomers, settle sessions held twice."""
        self._adopt_orphans(now_s)
        self._tell_newcomers()
        self._settle_conflicts()

    def _adopt_orphans(self, now_s: float) -> None:
        """After a change of the live learners (and every few seconds), take the live
        sessions of dead learners that go here, so that they go on before a peer asks:
        from the shared snapshot root, else from the replicas they told."""
        if self.ring is None:
            return
        checked = self._orphans_checked
        if checked is not None and checked[0] == self.ring.version and now_s < checked[1] + 5:
            return
        self._orphans_checked = (self.ring.version, now_s)
        orphans = [] if self.shared is None else self.shared.orphans()
        if orphans:
            sharers = self.shared.sharers()
            for instance, name in orphans:
                if ring_owner(name, sharers) == self.ring.me:
                    self._take_over(Located(instance, False), name)
        if self.replicas is not None:
            live = self.ring.live()
            for replica in self.replicas.orphans(live):
                name = replica.session
                if not self.host.holds(name) and ring_owner(name, live) == self.ring.me \
                        and (self.shared is None or self.shared.locate(name) is None):
                    self._take_replica(name)

    def _take_over(self, where: Located, name: str) -> bool:
        """Move a dead learner's snapshot of the session here and go on with it."""
        if not self.shared.adopt(where, name):
            return False
        self._elsewhere.pop(name, None)
        log.warning("learner: session %s taken over from learner instance %s, which is gone",
                    name, where.instance)
        if where.archived:
            return True  # revived from this learner's archive when a message names it
        snap = self.store.read_live(name)
        if snap is None:
            return True  # unusable (logged): the session starts fresh here
        if snap.finished:
            self.store.archive(name)
            return True
        self.host.go_on(snap)
        return True

    def _take_replica(self, name: str) -> bool:
        """Go on with a dead learner's session from the replica it told (replicas.py): as
        after a restart, its outbox published again, then ModelUpdated(restore)."""
        replica = self.replicas.take(name)
        if replica is None:
            return False
        self._elsewhere.pop(name, None)
        if replica.archived:
            log.warning("learner: session %s was archived by learner instance %s, which is"
                        " gone; it starts fresh here (its state is in that learner's folder)",
                        name, replica.instance)
            return True
        if not replica.payload:
            log.error("learner: learner instance %s held session %s and is gone without"
                      " having told its state; the session starts fresh here",
                      replica.instance, name)
            return True
        told = f"the replica of session {name} told by learner instance {replica.instance}"
        try:
            snap = decode_snapshot(replica.payload, self.task, told)
            if snap.session != name:
                raise SnapshotError(told, f"holds session {snap.session!r}")
        except SnapshotError as exc:
            log.error("learner: %s; the session starts fresh here", exc)
            return True
        log.warning("learner: session %s taken over from learner instance %s, which is gone"
                    " (from the state it told: no shared snapshot)", name, replica.instance)
        self.store.save(name, replica.payload)  # this learner's now: a restart goes on with it
        if snap.finished:
            if self.store.enabled:
                self.store.archive(name)
            else:
                self.host.keep(snap)  # in memory only: kept while there is room
            return True
        self.host.go_on(snap)
        return True

    # -- joining: the sessions the other learners hold now ---------------------------------------

    def statuses(self) -> list[dict[str, Any]]:
        """The other live learners' rpc/status replies (none if nothing is told them)."""
        if not self.replicating():
            return []
        return query_json_all(self.bus, keys.rpc_key(self.config.robot, "status"),
                              service=self.config.service, timeout_s=5.0)

    def claim(self, statuses: list[dict[str, Any]]) -> None:
        """The sessions the other learners hold (their rpc/status): none of them is started
        here while its replica is on the way; and one resumed here from this learner's own
        snapshot that another learner went on with meanwhile (it took it over while this
        one was down) stays there, this snapshot set aside, before anything of it is
        published again."""
        for status in statuses:
            instance = status.get("instance")
            if not isinstance(instance, str) or instance == self.ring.me:
                continue
            for entry in status.get("sessions", []):
                name = entry.get("session") if isinstance(entry, dict) else None
                if not _is_session_name(name):
                    continue
                self.replicas.claimed(name, instance)
                if self.host.holds(name):
                    log.warning("learner: session %s, resumed from this learner's snapshot,"
                                " went on at learner instance %s meanwhile; it stays there,"
                                " and this snapshot is set aside", name, instance)
                    self.host.let_go(name)

    # -- replicas: the other learners told every session held here (replicas.py) -----------

    def receive_replica(self, key: str, parameters: str, payload: bytes | None = None) -> None:
        """rpc/replica: another learner's session as it last wrote it (no reply). Kept as
        bytes; decoded only if this learner takes the session over."""
        try:
            if payload is not None and (why := self.bus.payload_limit.exceeded_by(len(payload))):
                raise ValueError(why)
            session, instance, data = parse_replica(parameters, payload)
        except ValueError as exc:
            log.warning("learner: %s?%s: replica refused: %s", key, parameters[:200], exc)
            return None
        if self.replicas.told(session, instance, data) and data is not None \
                and self.host.holds(session):
            with self._conflicts_lock:
                self._conflicts.add(session)
        return None

    def tell(self, name: str, data: bytes | None) -> None:
        """The session's snapshot (None: let go) to the other learners."""
        selector = replica_selector(self.config.robot, name, self.config.instance,
                                    gone=data is None)
        try:
            self.bus.tell(selector, data or b"")
        except Exception as exc:  # a replica missed is a takeover from an older one
            log.warning("learner: could not tell the other learners session %s: %s", name, exc)

    def replicating(self) -> bool:
        """Whether changes are told to the other learners: some live one does not share this
        one's snapshot root (those that do take a dead one's sessions from its folder).
        Asked of the locks once per change of the live learners (a learner takes its lock
        before its member token comes, and loses both as it dies)."""
        if self.replicas is None:
            return False
        version = self.ring.version
        if self._replicate_at[0] != version:
            others = self.ring.live() - {self.ring.me}
            sharing = set() if self.shared is None or not others else set(
                self.shared.sharers())
            self._replicate_at = (version, bool(others - sharing))
        return self._replicate_at[1]

    def _tell_newcomers(self) -> None:
        """When the live learners change, every one of them is told every session held here
        (a learner that came, or came back, knows none of them yet)."""
        if self.replicas is None or self.ring.version == self._told_version:
            return
        self._told_version = self.ring.version
        if not self.replicating():
            return
        for name in self.host.held():
            self.tell(name, self.host.snapshot_data(name))

    def _settle_conflicts(self) -> None:
        """A session held here of which another live learner told a replica (a learner back
        before its sessions were taken, a network split): the one further on in it keeps it
        (more question messages numbered), a tie goes where the ring gives it; the other
        sets its snapshot aside and lets the session go."""
        if self.replicas is None:
            return
        with self._conflicts_lock:
            names, self._conflicts = self._conflicts, set()
        for name in names:
            holder = self.replicas.holder(name)
            if not self.host.holds(name) or holder is None or holder not in self.ring.live():
                continue
            try:
                theirs = msgspec.json.decode(self.replicas.peek(name), type=_Progress).sent
            except (msgspec.DecodeError, msgspec.ValidationError, TypeError):
                continue
            mine_at, theirs_at = self.host.next_seq(name, "question"), theirs.get("question", 0)
            keeps = (self.ring.me if mine_at > theirs_at else holder if theirs_at > mine_at
                     else ring_owner(name, {self.ring.me, holder}))
            if keeps == self.ring.me:
                self.replicas.forget(name)
                self.tell(name, self.host.snapshot_data(name))
                continue
            log.warning("learner: session %s is held by learner instance %s too, further on"
                        " or where the ring gives it; it goes on there, and this learner's"
                        " snapshot of it is set aside", name, holder)
            self.host.let_go(name)

    def replica_count(self) -> int:
        """The replicas of other learners' sessions held here."""
        return 0 if self.replicas is None else len(self.replicas)


class _Progress(msgspec.Struct):
    """How far a replica's session is: the next sequence number of each output channel."""

    sent: dict[str, int] = {}


def _is_session_name(name: Any) -> bool:
    try:
        keys.check_name("session", name)
    except (ValueError, TypeError):
        return False
    return True
