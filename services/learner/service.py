"""The learner service: one `LearnerSession` per session, driven by messages on a Bus.
(Over 600 lines: every part of it holds the one lock over the sessions, below.)

Inputs (`subscriptions`): taskpref/<robot>/*/demo, .../action, .../answer, handed over in
each publisher's order (run_service(ordered=True)). What each input gives, and that every
turn ends with one TurnEnded, is the session machine's (session.py); this module decodes and
routes, numbers and publishes, persists, and answers queries:

    bad input        ->  ErrorReported (with its ErrorCode) on taskpref/<robot>/<session>/error,
                         one warning log line, nothing changed
    tick             ->  QuestionExpired(timeout), TurnEnded(expired) after question_timeout_s
                         unanswered (0, the default: never; a person may think as long as
                         they like); sessions idle for idle_archive_s are archived
    restart          ->  ModelUpdated(restore) once per live session resumed from its
                         snapshot, after its last outbox (below); finished sessions are
                         not announced again

Crash safety: every message's outputs are numbered and written into the session's snapshot
(its "outbox") before they are published, and a restarted learner publishes its last outbox
again (outbox.py). Rejections change nothing, so they write no snapshot (a flood of them
costs no disk).

Sessions: at most `max_live_sessions` are held in memory; beyond that, and after
`idle_archive_s` without input, a session's snapshot moves to the archive (store.py) and
comes back when a message or a query names it, so a session may be resumed another day.

Queryables (`serve`): taskpref/<robot>/rpc/model, rpc/explain, rpc/session (all
`session=<name>`) and rpc/status, answering JSON (queries.py); with other learners,
rpc/replica too. Several learners share a robot's sessions (cluster.py): each session is held
by one of them, and goes on at another when its learner dies.

All state is owned by whoever calls `on_message` and `tick` (the worker thread of
`run_service`); the query handlers, called on transport threads, take the same lock. No
zenoh here: the service sees only the `Bus` protocol, so it is tested on `MemoryBus`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from taskpref.schemas import keys
from taskpref.schemas.messages import ErrorCode, Message, ModelUpdated, now_ns
from taskpref.services.core import ExactEngine, Learner, Strategy, Task, TaskModel
from taskpref.services.kit.boundary import Malformed, RefusalLog, decode
from taskpref.services.kit.bus import Bus
from taskpref.services.kit.versions import machine, software_versions
from taskpref.services.kit.worker import Lanes

from . import queries
from .admission import Admission, OwnersAlive
from .cluster import Cluster
from .config import (
    ENGINES,
    LearnerConfig,
    new_learner,
    session_generators,
    session_seed_sequence,
)
from .outbox import OUTPUT_CHANNELS, Outbox
from .queries import QueryError
from .ring import Membership
from .session import LearnerSession, Out, Refused
from .shared import SharedSnapshots
from .snapshot import SessionSnapshot, encode_snapshot, task_fingerprint
from .store import SessionStore, from_snapshot, to_snapshot

# The service and its inputs, and for those who take them from here: the configuration and
# a session's learner (config.py), the outputs' channels (outbox.py).
__all__ = [
    "LearnerService",
    "INPUT_CHANNELS",
    "ENGINES",
    "LearnerConfig",
    "session_seed_sequence",
    "session_generators",
    "new_learner",
    "OUTPUT_CHANNELS",
]

log = logging.getLogger("taskpref.learner")

INPUT_CHANNELS = ("demo", "action", "answer")
UNKNOWN_SESSION = keys.UNKNOWN_SESSION
# A restarted learner's subscribers are handed what the publishers cache within a heartbeat
# or two (services/runtime/zenoh_bus.py): duplicates this soon after a session's
# resumption are that, not faults.
REDELIVERY_S = 10.0


# -- the service ----------------------------------------------------------------------------


class LearnerService:
    """The learner: sessions of demonstrations and answers in, models and questions out.

    bus:    where messages come from and go to (MemoryBus in tests, Zenoh in the process).
    task:   the task every session learns.
    config: a validated LearnerConfig.
    clock:  monotonic seconds, for question timeouts and uptime (tests inject a fake).
    """

    def __init__(
        self,
        bus: Bus,
        task: Task,
        config: LearnerConfig,
        clock: Callable[[], float] = time.monotonic,
        *,
        task_toml: str | None = None,
        ring: Membership | None = None,
        shared: SharedSnapshots | None = None,
    ):
        self.bus = bus
        self.task = task
        self.config = config
        self.clock = clock
        self.task_toml = task_toml
        self.rejected = 0
        self.malformed_queries = 0  # each a warning line (RefusalLog)
        self.redelivered = 0  # the publishers' caches handed to a restarted learner
        self._resumed_s: dict[str, float] = {}  # session resumed at start -> when
        self._redelivered_to: set[str] = set()
        self.refusals = RefusalLog(log, "learner")
        self._store = SessionStore(config.snapshot_dir, task)
        self._lock = threading.RLock()
        self._sessions: dict[str, LearnerSession] = {}  # least recently active first
        self.admission = Admission(config.new_sessions_per_s, 4 * config.new_sessions_per_s)
        # the secure profile's check of signed epochs (services/runtime/signed.py), or None
        self._verifier = getattr(bus, "verifier", None)
        # a live session's messages before the others' (a flood of new names waits)
        self.lanes = Lanes(group=_session_of, known=self._sessions.__contains__)
        self._exact = ExactEngine(task.memberships) if config.engine == "exact" else None
        self._task_fingerprint = task_fingerprint(task)
        self._config_fingerprint = config.fingerprint()
        self._versions = software_versions()
        self._outbox = Outbox(bus, config.robot, config.service, self._configured_fields)
        self._tau = config.tau if config.strategy == Strategy.THRESHOLD else None
        self._started_s = clock()
        self._next_archive_check_s = self._started_s
        self._restored: list[str] = []
        self._owners = OwnersAlive(bus, config.robot, INPUT_CHANNELS)
        self._outboxes: dict[str, list[tuple[str, bytes]]] = {}  # restored, maybe unpublished
        self._announced = False
        self._finishing: dict[str, float] = {}  # finished session -> when it is archived
        # The other learners (cluster.py): a learner alone (no ring) holds every session.
        self._cluster = Cluster(bus, task, config, self._store, self, ring=ring, shared=shared)
        for snap in self._store.live():
            self._resume(snap)

    @property
    def snapshot_failures(self) -> int:
        return self._store.failures

    # -- wiring -------------------------------------------------------------------------

    @property
    def subscriptions(self) -> list[str]:
        """The key expressions to feed into on_message."""
        return [keys.channel_key(self.config.robot, "*", c) for c in INPUT_CHANNELS]

    def serve(self) -> list[str]:
        """Declare the queryables on the bus; returns their keys."""
        handlers = {"model": self.query_model, "explain": self.query_explain,
                    "status": self.query_status, "session": self.query_session}
        if self._cluster.replicas is not None:
            handlers["replica"] = self.receive_replica
        served = []
        for name, handler in handlers.items():
            key = keys.rpc_key(self.config.robot, name)
            self.bus.serve(key, handler)
            served.append(key)
        return served

    def join(self) -> None:
        """Before serving: which sessions the other live learners hold now (their
        rpc/status; cluster.py, `claim`)."""
        statuses = self._cluster.statuses()
        with self._lock:
            self._cluster.claim(statuses)

    def start(self) -> None:
        """Announce every live session resumed from a snapshot, once (ModelUpdated
        cause=restore), after publishing again the outbox it may not have sent.

        Called by the process once its subscriptions are in place; the first message or tick
        calls it too, so a restored session is always announced before anything else of it.
        """
        with self._lock:
            if self._announced:
                return
            self._announced = True
            for name in self._restored:
                self._announce(name)
            self._restored = []

    def _announce(self, name: str) -> None:
        """A session resumed from a snapshot: its outbox published again, then
        ModelUpdated(restore)."""
        s = self._sessions.get(name)
        if s is None:  # archived meanwhile
            return
        outbox = self._outboxes.pop(name, [])
        if outbox:
            log.info("learner: session %s: publishing again the %d message(s) that may"
                     " not have gone out before the restart", name, len(outbox))
        self._outbox.publish(outbox)
        self._send(s, [("model", ModelUpdated, s.model_fields("restore"))])

    # -- the two entry points of run_service ----------------------------------------------

    takes_sources = True  # on_message is told who published each message (kit/worker.py)

    def on_message(self, key: str, payload: bytes, source: str | None = None) -> None:
        """Handle one message; bad input is reported on the error key and never raised.
        source: who published it (the Zenoh session; None: not known): a publisher's
        stream is only its owner's (session.py, "Owners")."""
        with self._lock:
            self.start()
            if not self._cluster.mine(_session_of(key), adopt=True):
                return  # another learner's session: it answers
            session = None
            try:
                channel, message = self._decode(key, payload)
                session = message.session
                self._take(channel, message, source)
            except Refused as refused:
                session = getattr(refused, "session", session)
                if not self._redelivered(session, refused.code):
                    self._reject(key, session, refused.code, refused.reason)
            except Exception as exc:  # a bug must not stop the service; state was rolled back
                log.exception("learner: internal error on %s", key)
                self._report(key, session, ErrorCode.INTERNAL,
                             f"internal error, message dropped: {exc!r}")

    def _redelivered(self, session: str | None, code: ErrorCode) -> bool:
        """A duplicate within REDELIVERY_S of the session's resumption at start: what its
        publishers' caches hand the new subscriber (services/runtime/zenoh_bus.py), taken
        before the restart. Counted, one line per session, not reported as an error."""
        resumed = self._resumed_s.get(session) if code == ErrorCode.DUPLICATE else None
        if resumed is None or self.clock() - resumed > REDELIVERY_S:
            return False
        if session not in self._redelivered_to:
            self._redelivered_to.add(session)
            log.info("learner: session %s: what its publishers cached, taken before the"
                     " restart, is taken as such (not reported)", session)
        self.redelivered += 1
        return True

    def tick(self, now_s: float) -> None:
        """Expire questions pending longer than question_timeout_s; archive idle sessions."""
        with self._lock:
            try:
                self.start()
                timeout = self.config.question_timeout_s
                if timeout > 0:
                    for s in list(self._sessions.values()):
                        if out := s.expire_if_due(now_s, timeout):
                            self._send(s, out)
                self._cluster.tick(now_s)
                if now_s >= self._next_archive_check_s:
                    self._next_archive_check_s = now_s + 1.0
                    self._archive_idle(now_s)
                    self._archive_finished(now_s)
            except Exception:
                log.exception("learner: internal error in tick")

    # -- queries (queries.py) -----------------------------------------------------------

    def query_model(self, key: str, parameters: str, payload: bytes | None = None
                    ) -> bytes | None:
        return self._answer(queries.model_reply, parameters)

    def query_explain(self, key: str, parameters: str, payload: bytes | None = None
                      ) -> bytes | None:
        return self._answer(queries.explain_reply, parameters)

    def query_session(self, key: str, parameters: str, payload: bytes | None = None
                      ) -> bytes | None:
        return self._answer(queries.session_reply, parameters)

    def query_status(self, key: str, parameters: str, payload: bytes | None = None) -> bytes:
        with self._lock:
            now = self.clock()
            return queries.status_reply(
                self.config, self.task.name, list(self._sessions.values()), now_s=now,
                uptime_s=now - self._started_s, rejected=self.rejected,
                admission=self.admission.describe(), malformed_queries=self.malformed_queries,
                redelivered=self.redelivered,
                replicas=self._cluster.replica_count(),
                snapshot_failures=self.snapshot_failures)

    def receive_replica(self, key: str, parameters: str, payload: bytes | None = None) -> None:
        """rpc/replica: another learner's session as it last wrote it (cluster.py)."""
        return self._cluster.receive_replica(key, parameters, payload)

    def _answer(self, answer: Callable[[LearnerSession, LearnerConfig], bytes],
                parameters: str) -> bytes | None:
        """A query about one session: its reply, an error reply, or None if the session is
        another learner's (that one answers)."""
        with self._lock:
            try:
                s = self._query_session(parameters)
                return None if s is None else answer(s, self.config)
            except QueryError as error:
                if error.session is None:  # malformed (an unknown session is no fault)
                    self.malformed_queries += 1
                    self.refusals.refused(f"rpc?{parameters[:200]}", error.reason)
                return queries.error_reply(error, self.config, list(self._sessions))

    def _query_session(self, parameters: str) -> LearnerSession | None:
        name = queries.parameters(parameters).get("session")
        if not name:
            raise QueryError("give the session as a parameter: session=<name>")
        try:
            keys.check_name("session", name)
        except ValueError as exc:
            raise QueryError(str(exc)) from None
        if not self._cluster.mine(name, adopt=False):
            return None  # another learner's session: it answers
        s = self._sessions.get(name)
        if s is None:  # finished or idle: read from the archive, left there
            snap = self._store.archived(name, revive=False)
            s = None if snap is None else self._from_snapshot(snap)
        if s is None:
            raise QueryError(f"unknown session {name!r}", name)
        return s

    # -- read access (tests, tools) -----------------------------------------------------

    @property
    def sessions(self) -> list[str]:
        with self._lock:
            return list(self._sessions)

    def session(self, name: str) -> LearnerSession:
        """A live session (KeyError if it is not in memory); read it, do not change it."""
        with self._lock:
            return self._sessions[name]

    def model(self, session: str) -> TaskModel:
        """A copy of a session's model; KeyError for an unknown session."""
        with self._lock:
            return self._sessions[session].learner.model.copy()

    def pending_question(self, session: str) -> str | None:
        with self._lock:
            pending = self._sessions[session].pending
            return None if pending is None else pending.question_id

    # -- handling -------------------------------------------------------------------------

    def _decode(self, key: str, payload: bytes) -> tuple[str, Message]:
        try:
            robot, session, channel = keys.parse_channel_key(key)
        except ValueError as exc:
            raise Refused(ErrorCode.BAD_KEY, str(exc)) from None
        if robot != self.config.robot:
            raise Refused(ErrorCode.BAD_KEY,
                          f"robot {robot!r} is not this learner's ({self.config.robot!r})")
        if channel not in INPUT_CHANNELS:
            raise _RefusedInSession(session, f"the learner takes demo, action and answer messages,"
                                        f" not {channel!r}")
        expected = " | ".join(t.__name__ for t in keys.MESSAGES_BY_CHANNEL[channel])
        try:
            message = decode(channel, payload)
        except Malformed as exc:
            raise _RefusedInSession(session, f"not a valid {expected} message: {exc}",
                                    ErrorCode.MALFORMED) from None
        if message.session != session:
            raise _RefusedInSession(session, f"the message is for session {message.session!r} but"
                                        f" its key is session {session!r}",
                               ErrorCode.SESSION_MISMATCH)
        return channel, message

    def _take(self, channel: str, message: Message, source: str | None = None) -> None:
        identity = None
        if self._verifier is not None:  # the secure profile: the stream is a certificate's
            try:
                identity = self._verifier.identity(message)
            except ValueError as exc:
                raise Refused(ErrorCode.NOT_OWNER, str(exc)) from None
        new = message.session not in self._sessions and not self._store.has_archived(
            message.session)
        if new and (why := self.admission.admit(source, self.clock(), identity)) is not None:
            raise Refused(ErrorCode.TOO_MANY_SESSIONS, why)
        s = self._session(message.session)
        asked_s = None if s.pending is None else s.pending.asked_s
        try:
            out = s.take(channel, message, self.clock(), tau=self._tau,
                         criterion=self.config.criterion, source=source,
                         alive=lambda owner, publisher, claimant: self._owners.alive(
                             s, owner, publisher, claimant, self.clock()), identity=identity)
        except Refused:
            if new:  # a session its first message did not open is not kept
                self._sessions.pop(s.name, None)
            raise  # raised before anything changed
        except Exception:
            self._rollback(s, asked_s)
            raise
        self._send(s, out)

    # -- outgoing messages --------------------------------------------------------------

    def _configured_fields(self) -> dict[str, Any]:
        """What SessionConfigured says: how this learner learns (task_toml may be set late)."""
        return dict(service=self.config.service, config=self.config.describe(),
                    config_fingerprint=self._config_fingerprint, task=self.task.name,
                    task_fingerprint=self._task_fingerprint, task_toml=self.task_toml,
                    versions=self._versions, machine=machine())

    def _send(self, s: LearnerSession, out: list[Out]) -> None:
        """Number and stamp the outputs, write the snapshot with them as its outbox (and tell
        it to the other learners), then publish them (outbox.py: crash safety). No outputs:
        the session changed all the same (a demonstration ended, ...)."""
        numbered = self._outbox.number(s, out)
        self._save(s, numbered)
        self._outbox.publish(numbered)
        self._note_finished(s)

    def _note_finished(self, s: LearnerSession) -> None:
        if s.finished and s.name not in self._finishing:
            log.info("learner: session %s finished (%d demonstrations)", s.name, s.demos_ended)
            self._finishing[s.name] = self.clock() + self.config.finished_archive_s

    def _reject(self, key: str, session: str | None, code: ErrorCode, reason: str) -> None:
        """Bad input: exactly one warning line and one ErrorReported."""
        self.refusals.refused(key, reason)
        self._report(key, session, code, reason)

    def refuse(self, key: str, reason: str, code: ErrorCode = ErrorCode.MALFORMED) -> None:
        """An input refused before it reached on_message (run_service: too large, ...)."""
        try:
            session = keys.parse_channel_key(key)[1]
        except ValueError:
            session = None
        with self._lock:
            if self._cluster.mine(session, adopt=False):
                self._reject(key, session, code, reason)

    def _report(self, key: str, session: str | None, code: ErrorCode, reason: str) -> None:
        """ErrorReported on the session's error key if the session exists here, else on the
        `unknown` session's: a flood of made-up session names must not make a publisher (a
        cache and a heartbeat) per name."""
        self.rejected += 1
        try:
            known = session is not None and (session in self._sessions
                                              or self._store.has_archived(session))
            target = session if known else UNKNOWN_SESSION
            self._outbox.error(target, key, reason, code)
        except Exception:
            log.exception("learner: could not report the error on %s", key)

    # -- what the cluster asks of the sessions held here (cluster.Host) -------------------

    def holds(self, name: str) -> bool:
        return name in self._sessions

    def held(self) -> list[str]:
        return list(self._sessions)

    def snapshot_data(self, name: str) -> bytes:
        return encode_snapshot(self._snapshot_of(self._sessions[name]))

    def next_seq(self, name: str, channel: str) -> int:
        return self._outbox.next_seq(name, channel)

    def go_on(self, snap: SessionSnapshot) -> None:
        """Resume a session taken over, and announce it at once if this learner has
        announced its own already (else start() does, with the others)."""
        self._resume(snap)
        if self._announced and snap.session in self._restored:
            self._restored.remove(snap.session)
            self._announce(snap.session)

    def keep(self, snap: SessionSnapshot) -> None:
        if (s := self._from_snapshot(snap)) is not None:
            self._sessions[s.name] = s

    def let_go(self, name: str) -> None:
        """Another learner goes on with a session held here: out of memory, its snapshot
        set aside (<session>.json.superseded), its publishers closed."""
        self._sessions.pop(name, None)
        self._finishing.pop(name, None)
        self._outboxes.pop(name, None)
        if name in self._restored:
            self._restored.remove(name)
        self._store.set_aside(name)
        self._outbox.close(name)

    # -- sessions and snapshots ---------------------------------------------------------

    def _session(self, name: str) -> LearnerSession:
        s = self._sessions.pop(name, None)
        if s is None:
            snap = self._store.archived(name, revive=True)
            s = self._from_snapshot(snap) if snap is not None else None
            if s is not None:
                log.info("learner: session %s resumed from the archive", name)
            else:
                k = self.task.k
                s = LearnerSession(name, self._new_learner(name),
                                   counts=TaskModel(np.zeros(k), np.zeros((k, k))))
                s.checkpoint = self._snapshot_of(s)
                log.info("learner: session %s started", name)
            self._make_room()
        self._sessions[name] = s  # the most recently active last
        return s

    def _make_room(self) -> None:
        while len(self._sessions) >= self.config.max_live_sessions:
            oldest = next(iter(self._sessions.values()))
            self._archive(oldest, "the learner holds its most live sessions")

    def _archive_idle(self, now_s: float) -> None:
        idle = self.config.idle_archive_s
        if idle <= 0 or not self._store.enabled:  # in memory only: kept while there is room
            return
        for s in list(self._sessions.values()):
            if s.pending is None and now_s - s.active_s >= idle:
                self._archive(s, f"idle for {idle:g} s")

    def _archive_finished(self, now_s: float) -> None:
        """Finished sessions to the archive once their grace is over (a peer may still ask
        for a message from the publishers' caches until then)."""
        if not self._store.enabled:  # in memory only: kept while there is room
            self._finishing.clear()
            return
        for name, due in list(self._finishing.items()):
            s = self._sessions.get(name)
            if s is None or not s.finished:
                del self._finishing[name]
            elif now_s >= due:
                self._archive(s, "finished")

    def _archive(self, s: LearnerSession, why: str) -> None:
        self._save(s)
        self._store.archive(s.name)
        if self._cluster.replicating():
            self._cluster.tell(s.name, None)
        del self._sessions[s.name]
        self._finishing.pop(s.name, None)
        self._outbox.close(s.name)  # its publishers, caches and heartbeats go with it
        where = "archived" if self._store.enabled else "forgotten (no snapshot directory)"
        log.info("learner: session %s %s: %s", s.name, where, why)

    def _new_learner(self, name: str) -> Learner:
        return new_learner(self.task, self.config, name, engine=self._exact)

    def _snapshot_of(self, s: LearnerSession,
                     outbox: list[tuple[str, bytes]] = ()) -> SessionSnapshot:
        return to_snapshot(s, task_fingerprint=self._task_fingerprint,
                           config_fingerprint=self._config_fingerprint,
                           config=self.config.describe(), sent=self._outbox.sent(s.name),
                           saved_ns=now_ns(),
                           outbox=outbox)

    def _from_snapshot(self, snap: SessionSnapshot, asked_s: float | None = None
                       ) -> LearnerSession | None:
        """The session a snapshot describes (None, and one error line, if it does not fit).
        After a restart a question's timeout starts again: the clock is monotonic."""
        try:
            s = from_snapshot(snap, self._new_learner(snap.session),
                              self.clock() if asked_s is None else asked_s)
        except (ValueError, TypeError, KeyError) as exc:
            log.error("learner: the snapshot of session %s does not fit this learner: %s;"
                      " the session starts fresh", snap.session, exc)
            return None
        s.active_s = self.clock()
        s.checkpoint = snap
        self._outbox.resume(s.name, snap.sent)
        return s

    def _rollback(self, s: LearnerSession, asked_s: float | None) -> None:
        """Put a session back as it was before a message whose handling failed: as its last
        change left it (its checkpoint). Its outputs' numbers stay: none was taken."""
        restored = self._from_snapshot(s.checkpoint, asked_s)
        restored.last_model, restored.last_question = s.last_model, s.last_question
        restored.last_turn_end, restored.configured = s.last_turn_end, s.configured
        self._sessions[s.name] = restored

    def _save(self, s: LearnerSession, outbox: list[tuple[str, bytes]] = ()) -> None:
        """After a change: the session's snapshot, made once. It is the session's checkpoint;
        with a snapshot directory or other learners live (replicas.py) it is encoded once,
        and the same bytes are written to its file and told to the other learners."""
        replicating = self._cluster.replicating()
        kept = self._store.enabled or replicating
        snap = s.checkpoint = self._snapshot_of(s, outbox if kept else ())
        if not kept:
            return
        data = encode_snapshot(snap)
        self._store.save(s.name, data)
        if replicating:
            self._cluster.tell(s.name, data)

    def _resume(self, snap: SessionSnapshot) -> None:
        s = self._from_snapshot(snap)
        if s is None:
            return
        if snap.config_fingerprint != self._config_fingerprint:
            log.warning("learner: session %s resumes from a snapshot made with another"
                        " configuration (%s); the model carries over", s.name,
                        _config_change(snap.config, self.config.describe()))
        self._sessions[s.name] = s
        self._restored.append(s.name)
        self._resumed_s[s.name] = self.clock()
        self._outboxes[s.name] = [(o.key, o.payload.encode()) for o in snap.outbox]
        log.info("learner: session %s resumed from its snapshot", s.name)


def _session_of(key: str) -> str | None:
    try:
        return keys.parse_channel_key(key)[1]
    except ValueError:
        return None


class _RefusedInSession(Refused):
    """Refused with a code, for a key that names a session (the report goes there)."""

    def __init__(self, session: str, reason: str, code: ErrorCode = ErrorCode.BAD_KEY):
        super().__init__(code, reason)
        self.session = session


def _config_change(old: dict[str, Any], new: dict[str, Any]) -> str:
    changed = [f"{k} {old.get(k)!r} -> {new[k]!r}" for k in new
               if k not in ("snapshot_dir",) and old.get(k) != new[k]]
    return ", ".join(changed) or "fingerprint differs"
