"""The learner service: one `LearnerSession` per session, driven by messages on a Bus.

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
(its "outbox") before they are published. A learner killed at any point restarts in a state
that includes whatever a peer may have seen, and publishes its last outbox again (the same
bytes: a duplicate at worst, which receivers drop by its sequence number): a publication
handed to the transport is not yet on the wire, and a process killed then loses it.
Rejections change nothing, so they write no snapshot (a flood of them costs no disk).

Sessions: at most `max_live_sessions` are held in memory; beyond that, and after
`idle_archive_s` without input, a session's snapshot moves to the archive (store.py) and
comes back when a message or a query names it, so a session may be resumed another day.

Queryables (`serve`): taskpref/<robot>/rpc/model, rpc/explain, rpc/session (all
`session=<name>`) and rpc/status, answering JSON; an unknown session is a JSON object with an
"error" field. rpc/session says where a session stands (its demonstration and step, whether
its turn is open, the pending QuestionAsked, the last TurnEnded, and the last sequence
number taken from each publisher), so a restarted capture or dialogue continues the session.

Several learners (ring.py): each session is held by one of them; the others drop its input
and do not answer its queries. Every change of a session is also told to the other live
learners (rpc/replica, replicas.py), so that when its learner dies the one its name now goes
to resumes it from that replica (or from the dead learner's folder of a shared snapshot
root, shared.py) and carries on numbering its outputs.

All state is owned by whoever calls `on_message` and `tick` (the worker thread of
`run_service`); the query handlers, called on transport threads, take the same lock. No
zenoh here: the service sees only the `Bus` protocol, so it is tested on `MemoryBus`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
from taskpref.schemas import keys
from taskpref.schemas.messages import (
    ErrorCode,
    ErrorReported,
    Message,
    ModelUpdated,
    QuestionAsked,
    SessionConfigured,
    TurnEnded,
    encode,
    now_ns,
)
from taskpref.services.core import (
    PAPER_TAU,
    Criterion,
    ExactEngine,
    Learner,
    LearnerOptions,
    MonteCarloEngine,
    Strategy,
    Task,
    TaskModel,
)
from taskpref.services.core.explain import explain_lines
from taskpref.services.kit.boundary import Malformed, RefusalLog, decode
from taskpref.services.kit.bus import Bus, MessageWriter, query_json_all
from taskpref.services.kit.defaults import DEFAULT_ROBOT
from taskpref.services.kit.versions import software_versions

from .replicas import Replicas, parse_replica, replica_selector
from .ring import DEFAULT_INSTANCE, Membership
from .ring import owner as ring_owner
from .session import LearnerSession, Out, Refused
from .shared import Located, SharedSnapshots
from .snapshot import (
    SessionSnapshot,
    SnapshotError,
    decode_snapshot,
    task_fingerprint,
)
from .store import SessionStore, from_snapshot, to_snapshot

__all__ = [
    "LearnerConfig",
    "LearnerService",
    "INPUT_CHANNELS",
    "OUTPUT_CHANNELS",
    "session_seed_sequence",
    "session_generators",
    "new_learner",
]

log = logging.getLogger("taskpref.learner")

INPUT_CHANNELS = ("demo", "action", "answer")
OUTPUT_CHANNELS = ("config", "question", "model", "error")
ENGINES = ("exact", "montecarlo")
UNKNOWN_SESSION = keys.UNKNOWN_SESSION


# -- configuration ------------------------------------------------------------------------

# The service asks at most one question per action and none after a demonstration (a turn
# begins with an action), so its default learner is the core's without the question phases
# (LearnerOptions.watching(), docs/learning.md); recordings made with "default" relearn as
# they were made.
LEARNER_OPTIONS = {"default": LearnerOptions.watching, "paper": LearnerOptions.paper}


@dataclass(frozen=True)
class LearnerConfig:
    """Everything that defines a learner service, validated once at construction.

    strategy:           P (passive), A (always ask q*), R (random question), T (threshold).
    criterion:          "entropy" (the paper's Delta H) or "mutual_information".
    tau:                T's threshold on the score (lower is better; paper -0.29).
    alternate_families: alternate FQ and DQ questions (the paper's user study).
    learner_options:    "default" (core LearnerOptions.watching(): the defaults without the
                        question phases, which the service does not run yet) or "paper"
                        (LearnerOptions.paper(), the learner of recordings made before the
                        options existed).
    engine:             "exact" (quadrature) or "montecarlo" (`samples` draws per row).
    question_timeout_s: a question unanswered this long expires; 0 (the default) means never.
    snapshot_dir:       one <session>.json per session, rewritten after every change; None: off.
    max_live_sessions:  sessions held in memory; the least recently active goes to the archive.
    idle_archive_s:     a session without input this long goes to the archive (with a snapshot
                        directory); 0 means never.
    finished_archive_s: a finished session goes to the archive (and its publishers, with
                        their caches, are closed) this long after its end; with a snapshot
                        directory only.
    seed:               root of every session's random streams (see session_seed_sequence).
    robot, service:     key chunks: taskpref/<robot>/..., taskpref/<robot>/alive/<service>.
    instance:           this learner among several (services/learner/ring.py), a key chunk.
    """

    robot: str = DEFAULT_ROBOT  # the process passes --robot
    strategy: str = "T"
    criterion: str = "entropy"
    tau: float = PAPER_TAU
    alternate_families: bool = False
    learner_options: str = "default"
    engine: str = "exact"
    samples: int = 100_000
    question_timeout_s: float = 0.0
    snapshot_dir: Path | None = None
    max_live_sessions: int = 1000
    idle_archive_s: float = 3600.0
    finished_archive_s: float = 10.0
    seed: int = 0
    service: str = "learner"
    instance: str = DEFAULT_INSTANCE

    def __post_init__(self):
        keys.check_name("robot", self.robot)
        keys.check_name("service", self.service)
        keys.check_name("instance", self.instance)
        try:
            strategy = Strategy(self.strategy).value
        except ValueError:
            raise ValueError(f"strategy must be P, A, R or T, got {self.strategy!r}") from None
        try:
            criterion = Criterion(self.criterion).value
        except ValueError:
            raise ValueError(
                f"criterion must be entropy or mutual_information, got {self.criterion!r}"
            ) from None
        if self.learner_options not in LEARNER_OPTIONS:
            raise ValueError(f"learner_options must be one of {', '.join(LEARNER_OPTIONS)},"
                             f" got {self.learner_options!r}")
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be exact or montecarlo, got {self.engine!r}")
        if not isinstance(self.tau, int | float) or not math.isfinite(self.tau):
            raise ValueError(f"tau must be a finite number, got {self.tau!r}")
        if isinstance(self.samples, bool) or not isinstance(self.samples, int) or self.samples < 2:
            raise ValueError(f"samples must be an integer >= 2, got {self.samples!r}")
        timeout = self.question_timeout_s
        if not isinstance(timeout, int | float) or not math.isfinite(timeout) or timeout < 0:
            raise ValueError(
                f"question_timeout_s must be a finite number of seconds >= 0 (0 = never),"
                f" got {timeout!r}"
            )
        limit = self.max_live_sessions
        if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
            raise ValueError(f"max_live_sessions must be an integer >= 1, got {limit!r}")
        idle = self.idle_archive_s
        if not isinstance(idle, int | float) or not math.isfinite(idle) or idle < 0:
            raise ValueError(f"idle_archive_s must be a finite number of seconds >= 0"
                             f" (0 = never), got {idle!r}")
        done = self.finished_archive_s
        if not isinstance(done, int | float) or not math.isfinite(done) or done < 0:
            raise ValueError(f"finished_archive_s must be a finite number of seconds >= 0,"
                             f" got {done!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")
        object.__setattr__(self, "strategy", strategy)
        object.__setattr__(self, "criterion", criterion)
        object.__setattr__(self, "tau", float(self.tau))
        object.__setattr__(self, "question_timeout_s", float(timeout))
        object.__setattr__(self, "alternate_families", bool(self.alternate_families))
        if self.snapshot_dir is not None:
            object.__setattr__(self, "snapshot_dir", Path(self.snapshot_dir))

    def describe(self) -> dict[str, Any]:
        """The configuration as JSON values (status replies, snapshots, the start-up log)."""
        return {
            "robot": self.robot,
            "service": self.service,
            "strategy": self.strategy,
            "criterion": self.criterion,
            "tau": self.tau,
            "alternate_families": self.alternate_families,
            "learner_options": self.learner_options,
            "engine": self.engine,
            "samples": self.samples,
            "question_timeout_s": self.question_timeout_s,
            "snapshot_dir": None if self.snapshot_dir is None else str(self.snapshot_dir),
            "max_live_sessions": self.max_live_sessions,
            "idle_archive_s": self.idle_archive_s,
            "finished_archive_s": self.finished_archive_s,
            "seed": self.seed,
            "instance": self.instance,
        }

    def fingerprint(self) -> str:
        """A short hash of what shapes the learner's behaviour (not where it runs)."""
        behaviour = {k: v for k, v in self.describe().items()
                     if k not in ("robot", "service", "snapshot_dir", "question_timeout_s",
                                  "max_live_sessions", "idle_archive_s", "finished_archive_s",
                                  "instance")}
        return hashlib.sha256(json.dumps(behaviour, sort_keys=True).encode()).hexdigest()[:16]


# -- per-session randomness and learners -----------------------------------------------------


def session_seed_sequence(seed: int, session: str) -> np.random.SeedSequence:
    """The root of a session's random streams: SeedSequence(seed, spawn_key=session's bytes).

    The same seed and session name always give the same streams, whatever other sessions
    exist or in which order they started. Names are made of key-chunk characters (byte
    values 45..122), and only children 0 and 1 are spawned, so no session's root is another
    session's child.
    """
    keys.check_name("session", session)
    return np.random.SeedSequence(seed, spawn_key=tuple(session.encode("ascii")))


def session_generators(seed: int, session: str) -> tuple[np.random.Generator, np.random.Generator]:
    """(learner rng, engine rng) of a session: the root's children 0 and 1."""
    learner_seq, engine_seq = session_seed_sequence(seed, session).spawn(2)
    return np.random.default_rng(learner_seq), np.random.default_rng(engine_seq)


def new_learner(
    task: Task, config: LearnerConfig, session: str, *, engine: ExactEngine | None = None
) -> Learner:
    """The core learner a service starts a session with (tests build the same one in-process).

    engine: an ExactEngine to share between sessions (it has no state); built if None.
    """
    learner_rng, engine_rng = session_generators(config.seed, session)
    if config.engine == "exact":
        posterior = engine or ExactEngine(task.memberships)
    else:
        posterior = MonteCarloEngine(task.memberships, n_samples=config.samples, rng=engine_rng)
    return Learner(
        task,
        posterior,
        strategy=config.strategy,
        criterion=config.criterion,
        tau=config.tau,
        alternate_families=config.alternate_families,
        options=LEARNER_OPTIONS[config.learner_options](),
        rng=learner_rng,
    )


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
        self._versions = software_versions()
        self.rejected = 0
        self.refusals = RefusalLog(log, "learner")
        self._writer = MessageWriter(bus, publisher=config.service)
        self._store = SessionStore(config.snapshot_dir, task)
        self._lock = threading.RLock()
        self._sessions: dict[str, LearnerSession] = {}  # least recently active first
        self._exact = ExactEngine(task.memberships) if config.engine == "exact" else None
        self._task_fingerprint = task_fingerprint(task)
        self._config_fingerprint = config.fingerprint()
        self._tau = config.tau if config.strategy == Strategy.THRESHOLD else None
        self._started_s = clock()
        self._next_archive_check_s = self._started_s
        self._restored: list[str] = []
        self._outboxes: dict[str, list[tuple[str, bytes]]] = {}  # restored, maybe unpublished
        self._announced = False
        # Several learners (ring.py, shared.py): None for a learner that owns every session.
        self._ring = ring
        self._shared = shared if config.snapshot_dir is not None else None
        self._elsewhere: dict[str, int] = {}  # session -> ring version it was found another's
        self._orphans_checked: tuple[int, float] | None = None  # (ring version, clock)
        self._finishing: dict[str, float] = {}  # finished session -> when it is archived
        # The other learners' sessions as they last wrote them (replicas.py), and who was
        # last told every session of this one.
        self._replicas = (None if ring is None else
                          Replicas(config.instance, limit=8 * config.max_live_sessions))
        self._told_version: int | None = None  # the ring's when every session was last told
        self._replicate_at: tuple[int | None, bool] = (None, False)  # ring version, replicate?
        self._conflicts: set[str] = set()  # held here, and told by another learner too
        self._conflicts_lock = threading.Lock()  # added to on transport threads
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
        if self._replicas is not None:
            handlers["replica"] = self.receive_replica
        served = []
        for name, handler in handlers.items():
            key = keys.rpc_key(self.config.robot, name)
            self.bus.serve(key, handler)
            served.append(key)
        return served

    def join(self) -> None:
        """Before serving: which sessions the other live learners hold now (their
        rpc/status). None of them is started here while its replica is on the way; and one
        resumed here from this learner's own snapshot that another learner went on with
        meanwhile (it took it over while this one was down) stays there, this snapshot set
        aside, before anything of it is published again."""
        if not self._replicating():
            return
        statuses = query_json_all(self.bus, keys.rpc_key(self.config.robot, "status"),
                                  service=self.config.service, timeout_s=5.0)
        with self._lock:
            for status in statuses:
                instance = status.get("instance")
                if not isinstance(instance, str) or instance == self._ring.me:
                    continue
                for entry in status.get("sessions", []):
                    name = entry.get("session") if isinstance(entry, dict) else None
                    if not _is_session_name(name):
                        continue
                    self._replicas.claimed(name, instance)
                    if name in self._sessions:
                        log.warning("learner: session %s, resumed from this learner's"
                                    " snapshot, went on at learner instance %s meanwhile; it"
                                    " stays there, and this snapshot is set aside", name,
                                    instance)
                        self._let_go(name)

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
        for key, payload in outbox:
            self.bus.publish(key, payload)
        self._send(s, [("model", ModelUpdated, s.model_fields("restore"))])

    # -- the two entry points of run_service ----------------------------------------------

    def on_message(self, key: str, payload: bytes) -> None:
        """Handle one message; bad input is reported on the error key and never raised."""
        with self._lock:
            self.start()
            if not self._mine(_session_of(key), adopt=True):
                return  # another learner's session: it answers
            session = None
            try:
                channel, message = self._decode(key, payload)
                session = message.session
                self._take(channel, message)
            except Refused as refused:
                session = getattr(refused, "session", session)
                self._reject(key, session, refused.code, refused.reason)
            except Exception as exc:  # a bug must not stop the service; state was rolled back
                log.exception("learner: internal error on %s", key)
                self._report(key, session, ErrorCode.INTERNAL,
                             f"internal error, message dropped: {exc!r}")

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
                self._adopt_orphans(now_s)
                self._tell_newcomers()
                self._settle_conflicts()
                if now_s >= self._next_archive_check_s:
                    self._next_archive_check_s = now_s + 1.0
                    self._archive_idle(now_s)
                    self._archive_finished(now_s)
            except Exception:
                log.exception("learner: internal error in tick")

    # -- queries ------------------------------------------------------------------------

    def query_model(self, key: str, parameters: str, payload: bytes | None = None
                    ) -> bytes | None:
        """The session's latest ModelUpdated, as published (JSON); for a session read from
        the archive, its model as a ModelUpdated(cause="restore") that was never published."""
        with self._lock:
            s = self._query_session(parameters)
            if s is None or isinstance(s, bytes):
                return s
            if s.last_model is not None:
                return encode(s.last_model)
            if s.actions == 0 and s.demos_ended == 0:
                return self._error_json(f"session {s.name!r} has no model update yet"
                                        " (no action observed)", s.name)
            return encode(ModelUpdated(session=s.name, seq=0, stamp_ns=now_ns(),
                                       publisher=self.config.service,
                                       **s.model_fields("restore")))

    def query_explain(self, key: str, parameters: str, payload: bytes | None = None
                    ) -> bytes | None:
        """{"session", "text", "lines"}: what the model says, in plain English."""
        with self._lock:
            s = self._query_session(parameters)
            if s is None or isinstance(s, bytes):
                return s
            lines = explain_lines(self.task, s.learner.model, s.counts)
            return _json({"session": s.name, "text": " ".join(lines), "lines": lines})

    def query_session(self, key: str, parameters: str, payload: bytes | None = None
                    ) -> bytes | None:
        """Where the session stands (LearnerSession.describe), with its pending QuestionAsked
        and its last TurnEnded as published (JSON objects, or null)."""
        with self._lock:
            s = self._query_session(parameters)
            if s is None or isinstance(s, bytes):
                return s
            question = s.last_question
            if s.pending is None or question is None or \
                    question.question_id != s.pending.question_id:
                question = None
            return _json({
                **s.describe(),
                "instance": self.config.instance,
                "question": None if question is None else json.loads(encode(question)),
                "turn_end": None if s.last_turn_end is None
                else json.loads(encode(s.last_turn_end)),
            })

    def query_status(self, key: str, parameters: str, payload: bytes | None = None) -> bytes:
        with self._lock:
            now = self.clock()
            live = list(self._sessions.values())
            return _json({
                "service": self.config.service,
                "instance": self.config.instance,
                "robot": self.config.robot,
                "task": self.task.name,
                "now_ns": now_ns(),  # this learner's clock, which stamps its messages
                "uptime_s": round(now - self._started_s, 3),
                "sessions": [
                    {"session": s.name, "demo": s.demo, "step": s.step,
                     "questions_asked": s.learner.questions_asked, "finished": s.finished,
                     "pending": None if s.pending is None else s.pending.question_id}
                    for s in live
                ],
                "questions_asked": sum(s.learner.questions_asked for s in live),
                "pending_questions": [
                    {"session": s.name, "question_id": s.pending.question_id,
                     "age_s": round(now - s.pending.asked_s, 3)}
                    for s in live if s.pending is not None
                ],
                "rejected_messages": self.rejected,
                "replicas": 0 if self._replicas is None else len(self._replicas),
                "snapshot_failures": self.snapshot_failures,
                "config": self.config.describe(),
            })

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

    def _take(self, channel: str, message: Message) -> None:
        s = self._session(message.session)
        now = self.clock()
        before = self._snapshot_of(s)
        asked_s = None if s.pending is None else s.pending.asked_s
        try:
            out = s.take(channel, message, now, tau=self._tau, criterion=self.config.criterion)
        except Refused:
            raise  # raised before anything changed
        except Exception:
            self._rollback(s, before, asked_s)
            raise
        self._send(s, out)

    # -- outgoing messages --------------------------------------------------------------

    def _configured_fields(self) -> dict[str, Any]:
        return dict(service=self.config.service, config=self.config.describe(),
                    config_fingerprint=self._config_fingerprint, task=self.task.name,
                    task_fingerprint=self._task_fingerprint, task_toml=self.task_toml,
                    versions=self._versions)

    def _send(self, s: LearnerSession, out: list[Out]) -> None:
        """Number and stamp the outputs, write the snapshot with them as its outbox (and tell
        it to the other learners), then publish them (see the module doc: crash safety)."""
        if not out:
            self._save(s)  # the session changed all the same (a demonstration ended, ...)
            self._note_finished(s)
            return
        if not s.configured:
            # A recording of the session then says how to learn it again (replay --relearn).
            out = [("config", SessionConfigured, self._configured_fields()), *out]
            s.configured = True
        outbox: list[tuple[str, bytes]] = []
        for channel, message_type, fields in out:
            key = keys.channel_key(self.config.robot, s.name, channel)
            is_error = message_type is ErrorReported
            if is_error:
                about = keys.channel_key(self.config.robot, s.name, fields.pop("about"))
                fields = dict(fields, service=self.config.service, key=about)
                log.warning("learner: %s: %s", about, fields["reason"])
            message = self._writer.stamp(key, message_type, s.name, ordered=not is_error,
                                         **fields)
            _remember(s, message)
            outbox.append((key, encode(message)))
        self._save(s, outbox)
        for key, payload in outbox:
            self.bus.publish(key, payload)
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
            if self._mine(session, adopt=False):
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
            self._writer.error(keys.channel_key(self.config.robot, target, "error"), target,
                               self.config.service, key, reason, code)
        except Exception:
            log.exception("learner: could not report the error on %s", key)

    # -- which learner a session belongs to (ring.py, shared.py) -----------------------------

    def _mine(self, name: str | None, *, adopt: bool) -> bool:
        """Whether this learner answers for the session: it holds it (in memory or in its
        folder), or no live learner holds it and it goes here (rendezvous hashing: over the
        live learners for a new session, over those sharing the snapshot root for a dead
        one's). With `adopt`, a dead learner's session that goes here is taken now (its
        snapshot moved here, resumed and announced); without, it is not this learner's yet.
        A name that is no session (an unparsable key) goes where "unknown" goes."""
        name = name or UNKNOWN_SESSION
        if self._ring is None or name in self._sessions:
            return True
        version = self._ring.version
        if self._elsewhere.get(name) == version:
            return False
        where = self._locate(name)
        holder = None if self._replicas is None else self._replicas.holder(name)
        if where is None and holder is not None:  # told by its learner (replicas.py)
            if holder in self._ring.live():
                mine = False  # sticky: it stays with the learner that has it
            elif self._ring.owner(name) == self._ring.me:
                return adopt and self._take_replica(name)  # not yet, without adopt
            else:
                mine = False
        elif where is None:
            mine = self._ring.owner(name) == self._ring.me
        elif where.instance == self._ring.me:
            mine = True
        elif self._shared.alive(where.instance):
            mine = False  # sticky: it stays with the learner that has it
        elif ring_owner(name, self._shared.sharers()) == self._ring.me:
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
        if self._shared is not None:
            return self._shared.locate(name)
        return Located(self._ring.me, True) if self._store.has_archived(name) else None

    def _adopt_orphans(self, now_s: float) -> None:
        """After a change of the live learners (and every few seconds), take the live
        sessions of dead learners that go here, so that they go on before a peer asks:
        from the shared snapshot root, else from the replicas they told."""
        if self._ring is None:
            return
        checked = self._orphans_checked
        if checked is not None and checked[0] == self._ring.version and now_s < checked[1] + 5:
            return
        self._orphans_checked = (self._ring.version, now_s)
        orphans = [] if self._shared is None else self._shared.orphans()
        if orphans:
            sharers = self._shared.sharers()
            for instance, name in orphans:
                if ring_owner(name, sharers) == self._ring.me:
                    self._take_over(Located(instance, False), name)
        if self._replicas is not None:
            live = self._ring.live()
            for replica in self._replicas.orphans(live):
                name = replica.session
                if name not in self._sessions and ring_owner(name, live) == self._ring.me \
                        and (self._shared is None or self._shared.locate(name) is None):
                    self._take_replica(name)

    def _take_over(self, where: Located, name: str) -> bool:
        """Move a dead learner's snapshot of the session here and go on with it."""
        if not self._shared.adopt(where, name):
            return False
        self._elsewhere.pop(name, None)
        log.warning("learner: session %s taken over from learner instance %s, which is gone",
                    name, where.instance)
        if where.archived:
            return True  # revived from this learner's archive when a message names it
        snap = self._store.read_live(name)
        if snap is None:
            return True  # unusable (logged): the session starts fresh here
        if snap.finished:
            self._store.archive(name)
            return True
        self._go_on(snap)
        return True

    def _take_replica(self, name: str) -> bool:
        """Go on with a dead learner's session from the replica it told (replicas.py): as
        after a restart, its outbox published again, then ModelUpdated(restore)."""
        replica = self._replicas.take(name)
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
        self._store.save(snap)  # this learner's now: a restart here goes on with it
        if snap.finished:
            if self._store.enabled:
                self._store.archive(name)
            elif (s := self._from_snapshot(snap)) is not None:
                self._sessions[name] = s  # in memory only: kept while there is room
            return True
        self._go_on(snap)
        return True

    def _go_on(self, snap: SessionSnapshot) -> None:
        """Resume a session taken over, and announce it at once if this learner has
        announced its own already (else start() does, with the others)."""
        self._resume(snap)
        if self._announced and snap.session in self._restored:
            self._restored.remove(snap.session)
            self._announce(snap.session)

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
        if self._replicas.told(session, instance, data) and data is not None \
                and session in self._sessions:
            with self._conflicts_lock:
                self._conflicts.add(session)
        return None

    def _tell(self, name: str, data: bytes | None) -> None:
        """The session's snapshot (None: let go) to the other learners."""
        selector = replica_selector(self.config.robot, name, self.config.instance,
                                    gone=data is None)
        try:
            self.bus.tell(selector, data or b"")
        except Exception as exc:  # a replica missed is a takeover from an older one
            log.warning("learner: could not tell the other learners session %s: %s", name, exc)

    def _replicating(self) -> bool:
        """Whether changes are told to the other learners: some live one does not share this
        one's snapshot root (those that do take a dead one's sessions from its folder).
        Asked of the locks once per change of the live learners (a learner takes its lock
        before its member token comes, and loses both as it dies)."""
        if self._replicas is None:
            return False
        version = self._ring.version
        if self._replicate_at[0] != version:
            others = self._ring.live() - {self._ring.me}
            sharing = set() if self._shared is None or not others else set(
                self._shared.sharers())
            self._replicate_at = (version, bool(others - sharing))
        return self._replicate_at[1]

    def _tell_newcomers(self) -> None:
        """When the live learners change, every one of them is told every session held here
        (a learner that came, or came back, knows none of them yet)."""
        if self._replicas is None or self._ring.version == self._told_version:
            return
        self._told_version = self._ring.version
        if not self._replicating():
            return
        for s in list(self._sessions.values()):
            self._tell(s.name, msgspec.json.encode(self._snapshot_of(s)))

    def _settle_conflicts(self) -> None:
        """A session held here of which another live learner told a replica (a learner back
        before its sessions were taken, a network split): the one further on in it keeps it
        (more question messages numbered), a tie goes where the ring gives it; the other
        sets its snapshot aside and lets the session go."""
        with self._conflicts_lock:
            names, self._conflicts = self._conflicts, set()
        for name in names:
            s, holder = self._sessions.get(name), self._replicas.holder(name)
            if s is None or holder is None or holder not in self._ring.live():
                continue
            try:
                theirs = msgspec.json.decode(self._replicas.peek(name), type=_Progress).sent
            except (msgspec.DecodeError, msgspec.ValidationError, TypeError):
                continue
            question = keys.channel_key(self.config.robot, name, "question")
            mine_at, theirs_at = self._writer.next_seq(question), theirs.get("question", 0)
            keeps = (self._ring.me if mine_at > theirs_at else holder if theirs_at > mine_at
                     else ring_owner(name, {self._ring.me, holder}))
            if keeps == self._ring.me:
                self._replicas.forget(name)
                self._tell(name, msgspec.json.encode(self._snapshot_of(s)))
                continue
            log.warning("learner: session %s is held by learner instance %s too, further on"
                        " or where the ring gives it; it goes on there, and this learner's"
                        " snapshot of it is set aside", name, holder)
            self._let_go(name)

    def _let_go(self, name: str) -> None:
        """Another learner goes on with a session held here: out of memory, its snapshot
        set aside (<session>.json.superseded), its publishers closed."""
        self._sessions.pop(name, None)
        self._finishing.pop(name, None)
        self._outboxes.pop(name, None)
        if name in self._restored:
            self._restored.remove(name)
        self._store.set_aside(name)
        self.bus.forget([keys.channel_key(self.config.robot, name, c) for c in OUTPUT_CHANNELS])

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
        if self._replicating():
            self._tell(s.name, None)
        del self._sessions[s.name]
        self._finishing.pop(s.name, None)
        # its publishers, caches and heartbeats go with it
        self.bus.forget([keys.channel_key(self.config.robot, s.name, c) for c in OUTPUT_CHANNELS])
        where = "archived" if self._store.enabled else "forgotten (no snapshot directory)"
        log.info("learner: session %s %s: %s", s.name, where, why)

    def _new_learner(self, name: str) -> Learner:
        return new_learner(self.task, self.config, name, engine=self._exact)

    def _snapshot_of(self, s: LearnerSession,
                     outbox: list[tuple[str, bytes]] = ()) -> SessionSnapshot:
        sent = {c: self._writer.next_seq(keys.channel_key(self.config.robot, s.name, c))
                for c in OUTPUT_CHANNELS}
        return to_snapshot(s, task_fingerprint=self._task_fingerprint,
                           config_fingerprint=self._config_fingerprint,
                           config=self.config.describe(), sent=sent, saved_ns=now_ns(),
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
        for channel, next_seq in snap.sent.items():
            if channel in OUTPUT_CHANNELS:
                self._writer.resume(keys.channel_key(self.config.robot, s.name, channel), next_seq)
        return s

    def _rollback(self, s: LearnerSession, before: SessionSnapshot, asked_s: float | None) -> None:
        """Put a session back as it was before a message whose handling failed."""
        restored = self._from_snapshot(before, asked_s)
        restored.last_model, restored.last_question = s.last_model, s.last_question
        restored.last_turn_end, restored.configured = s.last_turn_end, s.configured
        self._sessions[s.name] = restored

    def _save(self, s: LearnerSession, outbox: list[tuple[str, bytes]] = ()) -> None:
        """Write the session's snapshot (with a snapshot directory), and tell it to the
        other learners (with other learners live: replicas.py)."""
        replicating = self._replicating()
        if not self._store.enabled and not replicating:
            return
        snap = self._snapshot_of(s, outbox)
        self._store.save(snap)
        if replicating:
            self._tell(s.name, msgspec.json.encode(snap))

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
        self._outboxes[s.name] = [(o.key, o.payload.encode()) for o in snap.outbox]
        log.info("learner: session %s resumed from its snapshot", s.name)

    def _query_session(self, parameters: str) -> LearnerSession | bytes | None:
        name = _parameters(parameters).get("session")
        if not name:
            return self._error_json("give the session as a parameter: session=<name>", None)
        try:
            keys.check_name("session", name)
        except ValueError as exc:
            return self._error_json(str(exc), None)
        if not self._mine(name, adopt=False):
            return None  # another learner's session: it answers
        s = self._sessions.get(name)
        if s is None:  # finished or idle: read from the archive, left there
            snap = self._store.archived(name, revive=False)
            s = None if snap is None else self._from_snapshot(snap)
        if s is None:
            return self._error_json(f"unknown session {name!r}", name)
        return s

    def _error_json(self, reason: str, session: str | None) -> bytes:
        return _json({"error": reason, "service": self.config.service, "session": session,
                      "sessions": list(self._sessions)})


def _session_of(key: str) -> str | None:
    try:
        return keys.parse_channel_key(key)[1]
    except ValueError:
        return None


class _Progress(msgspec.Struct):
    """How far a replica's session is: the next sequence number of each output channel."""

    sent: dict[str, int] = {}


class _RefusedInSession(Refused):
    """Refused with a code, for a key that names a session (the report goes there)."""

    def __init__(self, session: str, reason: str, code: ErrorCode = ErrorCode.BAD_KEY):
        super().__init__(code, reason)
        self.session = session


def _remember(s: LearnerSession, message: Message) -> None:
    """Keep what queries answer with: the last model, question and turn end, as published."""
    if isinstance(message, ModelUpdated):
        s.last_model = message
    elif isinstance(message, QuestionAsked):
        s.last_question = message
    elif isinstance(message, TurnEnded):
        s.last_turn_end = message


# -- helpers ---------------------------------------------------------------------------------


def _is_session_name(name: Any) -> bool:
    try:
        keys.check_name("session", name)
    except (ValueError, TypeError):
        return False
    return True


def _parameters(parameters: str) -> dict[str, str]:
    """Selector parameters "a=1;b=2" (Zenoh) or "a=1&b=2"."""
    out = {}
    for part in parameters.replace("&", ";").split(";"):
        name, _, value = part.partition("=")
        if name.strip():
            out[name.strip()] = value.strip()
    return out


def _json(data: dict[str, Any]) -> bytes:
    return json.dumps(data, allow_nan=False).encode()


def _config_change(old: dict[str, Any], new: dict[str, Any]) -> str:
    changed = [f"{k} {old.get(k)!r} -> {new[k]!r}" for k in new
               if k not in ("snapshot_dir",) and old.get(k) != new[k]]
    return ", ".join(changed) or "fingerprint differs"
