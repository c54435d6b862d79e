"""The learner service: one core `Learner` per session, driven by messages on a Bus.

Inputs (`subscriptions`): taskpref/<robot>/*/demo, .../action, .../answer. Outputs, per session,
in this order:

    action observed  ->  [QuestionExpired(new_action)]  ModelUpdated(action)
                         then exactly one of QuestionAsked | NoQuestion
    answer given     ->  ModelUpdated(answer)            (only when the model changed)
    demo started     ->  [QuestionExpired(demo_ended)]   (the chain of actions restarts)
    demo ended       ->  [QuestionExpired(demo_ended)]   (the chain of actions is cut)
    tick             ->  QuestionExpired(timeout)        after question_timeout_s unanswered
    bad input        ->  ErrorReported on taskpref/<robot>/<session>/error, one warning log line,
                         nothing changed
    restart          ->  ModelUpdated(restore) once per session resumed from its snapshot,
                         after its outbox (below) if that was not known to be published

Order across keys: Zenoh keeps each publisher's order, not the order between two keys, so an
action may overtake the demo message published just before it. An action of another
demonstration than the session's therefore restarts the chain itself (as DemoStarted would),
and a demo message of an earlier demonstration, or a DemoStarted of one whose actions have
been counted, changes nothing: it arrived late.

Crash safety: every message's outputs are numbered and written into the session's snapshot
(its "outbox") before they are published, and the snapshot is written again without them
once they are out. A learner killed at any point restarts in a state that includes whatever
a peer may have seen; an outbox it finds was perhaps never published, and it publishes it
again (the same bytes: a duplicate at worst). rpc/status tells what it has accepted
("seen": the last sequence number per session and input channel), so a peer can re-send what
a restarted learner lacks (the capture does: services/capture/service.py).

Queryables (`serve`): taskpref/<robot>/rpc/model, rpc/explain (both `session=<name>`) and
rpc/status, answering JSON; an unknown session is a JSON object with an "error" field.

The robot's feedback line after an answer ("I knew it!" / "Oh really?") is not published here:
QuestionAsked.expected is the answer the learner found most likely (the core's own test), so
the dialogue, which says everything the robot says, picks the line from the answer it
collected. The core's `Reply.line` is unused.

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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
from taskpref.schemas import keys
from taskpref.schemas.messages import (
    ActionObserved,
    AnswerGiven,
    AnswerOption,
    DemoEnded,
    DemoStarted,
    ErrorReported,
    ModelUpdated,
    NoQuestion,
    QuestionAsked,
    QuestionExpired,
    QuestionScore,
    SessionConfigured,
    encode,
    now_ns,
)
from taskpref.services.bus import Bus, MessageWriter
from taskpref.services.learner.core import (
    PAPER_TAU,
    Criterion,
    ExactEngine,
    Learner,
    MonteCarloEngine,
    PoolScores,
    QueryEvaluation,
    Question,
    Strategy,
    Task,
    TaskModel,
    Turn,
    answer_options,
    factors_from_plain,
    factors_to_plain,
    word_question,
)
from taskpref.services.versions import software_versions

from .explain import explain_lines
from .snapshot import (
    Outgoing,
    PendingState,
    SessionSnapshot,
    SnapshotError,
    question_of,
    read_snapshot,
    restore_rng,
    rng_state,
    snapshot_path,
    task_fingerprint,
    write_snapshot,
)

__all__ = [
    "LearnerConfig",
    "LearnerService",
    "INPUT_CHANNELS",
    "OUTPUT_CHANNELS",
    "session_seed_sequence",
    "session_generators",
    "new_learner",
    "question_from_message",
    "question_key",
]

log = logging.getLogger("taskpref.learner")

INPUT_CHANNELS = ("demo", "action", "answer")
OUTPUT_CHANNELS = ("config", "question", "model", "error")
ENGINES = ("exact", "montecarlo")
UNKNOWN_SESSION = keys.UNKNOWN_SESSION


# -- configuration ------------------------------------------------------------------------


@dataclass(frozen=True)
class LearnerConfig:
    """Everything that defines a learner service, validated once at construction.

    strategy:           P (passive), A (always ask q*), R (random question), T (threshold).
    criterion:          "entropy" (the paper's Delta H) or "mutual_information".
    tau:                T's threshold on the score (lower is better; paper -0.29).
    alternate_families: alternate FQ and DQ questions (the paper's user study).
    engine:             "exact" (quadrature) or "montecarlo" (`samples` draws per row).
    question_timeout_s: a question unanswered this long expires; 0 means never.
    snapshot_dir:       one <session>.json per session, rewritten after every change; None: off.
    seed:               root of every session's random streams (see session_seed_sequence).
    robot, service:     key chunks: taskpref/<robot>/..., taskpref/<robot>/alive/<service>.
    """

    robot: str = "nemo"  # the runtime's DEFAULT_ROBOT; the process passes --robot
    strategy: str = "T"
    criterion: str = "entropy"
    tau: float = PAPER_TAU
    alternate_families: bool = False
    engine: str = "exact"
    samples: int = 100_000
    question_timeout_s: float = 60.0
    snapshot_dir: Path | None = None
    seed: int = 0
    service: str = "learner"

    def __post_init__(self):
        keys.check_name("robot", self.robot)
        keys.check_name("service", self.service)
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
            "engine": self.engine,
            "samples": self.samples,
            "question_timeout_s": self.question_timeout_s,
            "snapshot_dir": None if self.snapshot_dir is None else str(self.snapshot_dir),
            "seed": self.seed,
        }

    def fingerprint(self) -> str:
        """A short hash of what shapes the learner's behaviour (not where it runs)."""
        behaviour = {k: v for k, v in self.describe().items()
                     if k not in ("robot", "service", "snapshot_dir", "question_timeout_s")}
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
        rng=learner_rng,
    )


def question_from_message(task: Task, asked: QuestionAsked) -> Question:
    """The core Question a QuestionAsked describes (for virtual teachers on the bus)."""
    return question_of(
        task,
        PendingState(
            question_id=asked.question_id, kind=asked.kind, pre=asked.pre, post=asked.post,
            adverb=asked.adverb, choices=list(asked.choices),
            answers=[o.answer for o in asked.options if o.answer != "dont_know"],
            probability=[asked.probabilities.get(o.answer, 0.0) for o in asked.options
                         if o.answer != "dont_know"],
            demo=asked.demo, step=asked.step, asked_ns=asked.stamp_ns,
        ),
    )


def question_key(task: Task, q: Question) -> str:
    """A pool question's stable name: "FFQ:ham>cheese:always", "SDQ:>bread|butter"."""
    ids = task.ids
    pre = "" if q.pre is None else ids[q.pre]
    if q.is_frequency:
        return f"{q.kind}:{pre}>{ids[q.post]}:{q.adverb}"
    c1, c2 = q.choices
    return f"{q.kind}:{pre}>{ids[c1]}|{ids[c2]}"


# -- session state --------------------------------------------------------------------------


@dataclass
class _Pending:
    question_id: str
    question: Question
    evaluation: QueryEvaluation
    demo: int
    step: int
    asked_s: float  # the service clock
    asked_ns: int  # wall clock, for the snapshot


@dataclass
class _Session:
    name: str
    learner: Learner
    demo: int = 0
    step: int = 0
    pending: _Pending | None = None
    closed: dict[str, str] = field(default_factory=dict)  # question id -> how it ended
    seen: dict[str, int] = field(default_factory=dict)  # input channel -> last accepted seq
    counted: int | None = None  # the demonstration of the last action counted
    last_model: ModelUpdated | None = None
    configured: bool = False  # SessionConfigured published by this process


class _Rejected(Exception):
    def __init__(self, session: str | None, reason: str):
        super().__init__(reason)
        self.session = session
        self.reason = reason


# (message type, fields) on a session's channel, sent once everything is computed.
_Out = tuple[str, type, dict[str, Any]]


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
    ):
        self.bus = bus
        self.task = task
        self.config = config
        self.clock = clock
        self.task_toml = task_toml
        self._versions = software_versions()
        self.rejected = 0
        self.snapshot_failures = 0
        self._writer = MessageWriter(bus)
        self._lock = threading.RLock()
        self._sessions: dict[str, _Session] = {}
        self._exact = ExactEngine(task.memberships) if config.engine == "exact" else None
        self._task_fingerprint = task_fingerprint(task)
        self._config_fingerprint = config.fingerprint()
        self._started_s = clock()
        self._restored: list[str] = []
        self._outboxes: dict[str, list[tuple[str, bytes]]] = {}  # restored, maybe unpublished
        self._announced = False
        self._load_snapshots()

    # -- wiring -------------------------------------------------------------------------

    @property
    def subscriptions(self) -> list[str]:
        """The key expressions to feed into on_message."""
        return [keys.channel_key(self.config.robot, "*", c) for c in INPUT_CHANNELS]

    def serve(self) -> list[str]:
        """Declare the three queryables on the bus; returns their keys."""
        handlers = {"model": self.query_model, "explain": self.query_explain,
                    "status": self.query_status}
        served = []
        for name, handler in handlers.items():
            key = keys.rpc_key(self.config.robot, name)
            self.bus.serve(key, handler)
            served.append(key)
        return served

    def start(self) -> None:
        """Announce every session resumed from a snapshot, once (ModelUpdated cause=restore).

        Called by the process once its subscriptions are in place; the first message or tick
        calls it too, so a restored session is always announced before anything else of it.
        """
        with self._lock:
            if self._announced:
                return
            self._announced = True
            for name in self._restored:
                s = self._sessions[name]
                outbox = self._outboxes.pop(name, [])
                if outbox:
                    log.info("learner: session %s: publishing again the %d message(s) that may"
                             " not have gone out before the restart", name, len(outbox))
                for key, payload in outbox:
                    self.bus.publish(key, payload)
                self._send(s, [("model", ModelUpdated, self._model_fields(s, "restore"))])
            self._restored = []

    # -- the two entry points of run_service ----------------------------------------------

    def on_message(self, key: str, payload: bytes) -> None:
        """Handle one message; bad input is reported on the error key and never raised."""
        with self._lock:
            try:
                self.start()
                self._handle(key, payload)
            except _Rejected as rejected:
                self._reject(key, rejected.session, rejected.reason)
            except Exception as exc:  # a bug must not stop the service; state was rolled back
                log.exception("learner: internal error on %s", key)
                self._report(key, _session_of(key), f"internal error, message dropped: {exc!r}")

    def tick(self, now_s: float) -> None:
        """Expire questions pending longer than question_timeout_s (0: never)."""
        with self._lock:
            try:
                self.start()
                timeout = self.config.question_timeout_s
                if timeout <= 0:
                    return
                for s in list(self._sessions.values()):
                    if s.pending is not None and now_s - s.pending.asked_s >= timeout:
                        self._send(s, [self._expire(s, "timeout")])
            except Exception:
                log.exception("learner: internal error in tick")

    # -- queries ------------------------------------------------------------------------

    def query_model(self, key: str, parameters: str, payload: bytes | None = None) -> bytes:
        """The session's latest ModelUpdated, as published (JSON)."""
        with self._lock:
            s = self._query_session(parameters)
            if isinstance(s, bytes):
                return s
            if s.last_model is None:
                return self._error_json(f"session {s.name!r} has no model update yet"
                                        " (no action observed)", s.name)
            return encode(s.last_model)

    def query_explain(self, key: str, parameters: str, payload: bytes | None = None) -> bytes:
        """{"session", "text", "lines"}: what the model says, in plain English."""
        with self._lock:
            s = self._query_session(parameters)
            if isinstance(s, bytes):
                return s
            lines = explain_lines(self.task, s.learner.model)
            return _json({"session": s.name, "text": " ".join(lines), "lines": lines})

    def query_status(self, key: str, parameters: str, payload: bytes | None = None) -> bytes:
        with self._lock:
            now = self.clock()
            sessions = [
                {
                    "session": s.name,
                    "demo": s.demo,
                    "step": s.step,
                    "questions_asked": s.learner.questions_asked,
                    "pending": None if s.pending is None else s.pending.question_id,
                }
                for s in self._sessions.values()
            ]
            pending = [
                {"session": s.name, "question_id": s.pending.question_id,
                 "age_s": round(now - s.pending.asked_s, 3)}
                for s in self._sessions.values() if s.pending is not None
            ]
            return _json({
                "service": self.config.service,
                "robot": self.config.robot,
                "task": self.task.name,
                "uptime_s": round(now - self._started_s, 3),
                "sessions": sessions,
                "questions_asked": sum(s.learner.questions_asked for s in self._sessions.values()),
                "seen": {s.name: dict(s.seen) for s in self._sessions.values()},
                "pending_questions": pending,
                "rejected_messages": self.rejected,
                "snapshot_failures": self.snapshot_failures,
                "config": self.config.describe(),
            })

    # -- read access (tests, tools) -----------------------------------------------------

    @property
    def sessions(self) -> list[str]:
        with self._lock:
            return list(self._sessions)

    def model(self, session: str) -> TaskModel:
        """A copy of a session's model; KeyError for an unknown session."""
        with self._lock:
            return self._sessions[session].learner.model.copy()

    def pending_question(self, session: str) -> str | None:
        with self._lock:
            pending = self._sessions[session].pending
            return None if pending is None else pending.question_id

    # -- handling -------------------------------------------------------------------------

    def _handle(self, key: str, payload: bytes) -> None:
        try:
            robot, session, channel = keys.parse_channel_key(key)
        except ValueError as exc:
            raise _Rejected(None, str(exc)) from None
        if robot != self.config.robot:
            raise _Rejected(None, f"robot {robot!r} is not this learner's ({self.config.robot!r})")
        if channel not in INPUT_CHANNELS:
            raise _Rejected(session, f"the learner takes demo, action and answer messages,"
                                     f" not {channel!r}")
        expected = " | ".join(t.__name__ for t in keys.MESSAGES_BY_CHANNEL[channel])
        try:
            message = keys.decoder_for(channel).decode(payload)
        except (msgspec.DecodeError, msgspec.ValidationError) as exc:
            raise _Rejected(session, f"not a valid {expected} message: {exc}") from None
        if message.session != session:
            raise _Rejected(session, f"the message is for session {message.session!r} but its"
                                     f" key is session {session!r}")
        s = self._session(session)
        last = s.seen.get(channel)
        if last is not None and message.seq <= last:
            raise _Rejected(session, f"duplicate or replayed message: seq {message.seq} on this"
                                     f" key was already seen (last accepted seq {last})")
        before = self._snapshot_of(s)
        before_asked_s = None if s.pending is None else s.pending.asked_s
        try:
            match message:
                case ActionObserved():
                    out = self._on_action(s, message)
                case AnswerGiven():
                    out = self._on_answer(s, message)
                case DemoStarted():
                    out = self._on_demo(s, message, begins=True)
                case DemoEnded():
                    out = self._on_demo(s, message, begins=False)
                case _:  # pragma: no cover - the decoders give only the types above
                    raise _Rejected(session, f"unexpected message {type(message).__name__}")
            s.seen[channel] = message.seq
        except _Rejected:
            raise  # raised before anything changed
        except Exception:
            self._rollback(s, before, before_asked_s)
            raise
        self._send(s, out)

    def _on_action(self, s: _Session, msg: ActionObserved) -> list[_Out]:
        try:
            action = self.task.index(msg.action)
        except KeyError as exc:
            raise _Rejected(s.name, str(exc.args[0])) from None
        out: list[_Out] = []
        if msg.demo != s.demo:
            # Another demonstration than the session's: its DemoStarted is late or lost.
            out += self._on_demo(s, DemoStarted(session=s.name, seq=0, stamp_ns=msg.stamp_ns,
                                                demo=msg.demo), begins=True)
        if s.pending is not None:
            out.append(self._expire(s, "new_action"))
        turn = s.learner.observe(action)  # counts the action; drops the core's pending question
        s.demo, s.step, s.counted = msg.demo, msg.step, msg.demo
        out.append(("model", ModelUpdated, self._model_fields(s, "action")))
        out.append(self._question(s, msg, action, turn))
        return out

    def _on_answer(self, s: _Session, msg: AnswerGiven) -> list[_Out]:
        pending = s.pending
        qid = msg.question_id
        if pending is None or pending.question_id != qid:
            now = ("no question is pending" if pending is None
                   else f"the pending question is {pending.question_id!r}")
            how = s.closed.get(qid)
            if how is None:
                raise _Rejected(s.name, f"unknown question {qid!r}; {now}")
            raise _Rejected(s.name, f"question {qid!r} {how}; {now}")
        q = pending.question
        if msg.answer not in q.answers:
            raise _Rejected(s.name, f"question {qid!r} ({q.kind}) accepts"
                                    f" {', '.join(q.answers)}; got {msg.answer!r}")
        reply = s.learner.answer(q, msg.answer)
        s.pending = None
        s.closed[qid] = "was already answered"
        out: list[_Out] = []
        if reply.updated:
            out.append(("model", ModelUpdated,
                        self._model_fields(s, "answer", question_id=qid, answer=msg.answer)))
        if reply.error is not None:
            # A valid answer the engine could not fold in: the model is unchanged, and
            # losing the answer is an error worth one report.
            reason = f"answer {msg.answer!r} to {qid!r} was not folded in: {reply.error}"
            log.warning("learner: %s: %s", keys.channel_key(self.config.robot, s.name, "answer"),
                        reason)
            out.append(("error", ErrorReported, self._error_fields(
                keys.channel_key(self.config.robot, s.name, "answer"), reason)))
        return out

    def _on_demo(self, s: _Session, msg: DemoStarted | DemoEnded, *, begins: bool) -> list[_Out]:
        if msg.demo < s.demo or (begins and s.counted == msg.demo):
            # Overtaken by an action of a later demonstration (or of this one): the chain was
            # restarted by that action, and cutting it now would cut it in the middle.
            log.info("learner: session %s: %s of demonstration %d came after the actions of"
                     " demonstration %d; nothing to do", s.name, type(msg).__name__, msg.demo,
                     s.counted if s.counted is not None else s.demo)
            return []
        out = [self._expire(s, "demo_ended")] if s.pending is not None else []
        # Both ends restart the chain: an interrupted demonstration must not be continued
        # by the next one's first action (which is a start, counted in pi).
        s.learner.begin_demonstration()
        s.demo = msg.demo
        if begins:
            s.step = 0
        return out

    # -- outgoing messages --------------------------------------------------------------

    def _question(self, s: _Session, msg: ActionObserved, action: int, turn: Turn) -> _Out:
        cfg, task = self.config, self.task
        tau = cfg.tau if cfg.strategy == Strategy.THRESHOLD else None
        pool = self._pool(turn.scores)
        if turn.question is None:
            if task.is_end(action):
                reason = "end"
            elif cfg.strategy == Strategy.PASSIVE:
                reason = "passive"
            elif turn.best_score is not None:
                reason = "threshold"
            else:
                reason = "empty_pool"
            return ("question", NoQuestion, dict(
                demo=msg.demo, step=msg.step, reason=reason,
                line=turn.line if reason == "threshold" else None,
                best_score=_finite(turn.best_score), tau=tau, pool=pool,
            ))
        q = turn.question
        evaluation = _pending_evaluation(s.learner, q)
        qid = f"q{s.learner.questions_asked}"
        s.pending = _Pending(qid, q, evaluation, msg.demo, msg.step, self.clock(), now_ns())
        ids = task.ids
        probabilities = {a: _probability(p) for a, p in
                         zip(evaluation.answers, evaluation.probability, strict=True)}
        return ("question", QuestionAsked, dict(
            question_id=qid,
            demo=msg.demo,
            step=msg.step,
            kind=str(q.kind),
            text=word_question(task, q),
            options=[AnswerOption(answer=a, text=t) for a, t in answer_options(task, q)],
            pre=None if q.pre is None else ids[q.pre],
            post=None if q.post is None else ids[q.post],
            adverb=q.adverb,
            choices=[] if q.choices is None else [ids[c] for c in q.choices],
            expected=evaluation.answers[int(np.argmax(evaluation.probability))],
            probabilities=probabilities,
            score=_finite(turn.score),
            tau=tau,
            criterion=cfg.criterion,
            pool=pool,
        ))

    def _pool(self, scores: PoolScores | None) -> list[QuestionScore]:
        if scores is None:
            return []
        return [
            QuestionScore(question_id=question_key(self.task, q), kind=str(q.kind),
                          score=float(x))
            for q, x in zip(scores.questions, scores.scores, strict=True) if math.isfinite(x)
        ]

    def _model_fields(self, s: _Session, cause: str, **extra) -> dict[str, Any]:
        m = s.learner.model
        h_start, h_rows = m.entropies()
        nxt, p = s.learner.predict_next()
        return dict(
            cause=cause,
            demo=s.demo,
            step=s.step,
            actions=list(self.task.ids),
            start_alpha=m.start.tolist(),
            transition_alpha=m.transitions.tolist(),
            start_mean=np.clip(m.start_mean, 0.0, 1.0).tolist(),
            transition_mean=np.clip(m.transition_mean, 0.0, 1.0).tolist(),
            start_entropy=float(h_start),
            row_entropy=h_rows.tolist(),
            total_entropy=float(h_start + h_rows.sum()),
            questions_asked=s.learner.questions_asked,
            predicted_next=self.task.ids[nxt],
            predicted_probability=_probability(p),
            **extra,
        )

    def _expire(self, s: _Session, reason: str) -> _Out:
        """Withdraw the pending question (the caller sends the message)."""
        qid = s.pending.question_id
        s.pending = None
        s.closed[qid] = f"has expired ({reason})"
        return ("question", QuestionExpired, dict(question_id=qid, reason=reason))

    def _configured_fields(self) -> dict[str, Any]:
        return dict(service=self.config.service, config=self.config.describe(),
                    config_fingerprint=self._config_fingerprint, task=self.task.name,
                    task_fingerprint=self._task_fingerprint, task_toml=self.task_toml,
                    versions=self._versions)

    def _error_fields(self, key: str, reason: str) -> dict[str, Any]:
        return dict(service=self.config.service, key=key, reason=reason)

    def _send(self, s: _Session, out: list[_Out]) -> None:
        """Number and stamp the outputs, write the snapshot with them as its outbox, publish
        them, then write the snapshot without them (see the module doc: crash safety)."""
        outbox: list[tuple[str, bytes]] = []
        if out and not s.configured:
            # A recording of the session then says how to learn it again (replay --relearn).
            out = [("config", SessionConfigured, self._configured_fields()), *out]
            s.configured = True
        for channel, message_type, fields in out:
            key = keys.channel_key(self.config.robot, s.name, channel)
            seq = self._writer.next_seq(key)
            self._writer.resume(key, seq + 1)
            message = message_type(session=s.name, seq=seq, stamp_ns=self._writer.clock(),
                                   **fields)
            if isinstance(message, ModelUpdated):
                s.last_model = message
            outbox.append((key, encode(message)))
        self._save(s, outbox)
        for key, payload in outbox:
            self.bus.publish(key, payload)
        if outbox:
            self._save(s)

    def _reject(self, key: str, session: str | None, reason: str) -> None:
        """Bad input: exactly one warning line and one ErrorReported."""
        log.warning("learner: rejected %s: %s", key, reason)
        self._report(key, session, reason)

    def _report(self, key: str, session: str | None, reason: str) -> None:
        self.rejected += 1
        try:
            target = session if session is not None else UNKNOWN_SESSION
            self._writer.error(keys.channel_key(self.config.robot, target, "error"), target,
                               self.config.service, key, reason)
            if session in self._sessions:
                self._save(self._sessions[session])  # the error key's sequence number moved
        except Exception:
            log.exception("learner: could not report the error on %s", key)

    # -- sessions and snapshots ---------------------------------------------------------

    def _session(self, name: str) -> _Session:
        s = self._sessions.get(name)
        if s is None:
            s = _Session(name, new_learner(self.task, self.config, name, engine=self._exact))
            self._sessions[name] = s
            log.info("learner: session %s started", name)
        return s

    def _snapshot_of(self, s: _Session, outbox: list[tuple[str, bytes]] = ()) -> SessionSnapshot:
        learner, ids = s.learner, self.task.ids
        pending = None
        if s.pending is not None:
            p, q = s.pending, s.pending.question
            pending = PendingState(
                question_id=p.question_id, kind=str(q.kind),
                pre=None if q.pre is None else ids[q.pre],
                post=None if q.post is None else ids[q.post],
                adverb=q.adverb,
                choices=[] if q.choices is None else [ids[c] for c in q.choices],
                answers=list(p.evaluation.answers),
                probability=[_probability(x) for x in p.evaluation.probability],
                demo=p.demo, step=p.step, asked_ns=p.asked_ns,
            )
        engine_rng = getattr(learner.engine, "rng", None)
        return SessionSnapshot(
            session=s.name,
            task=self.task.name,
            task_fingerprint=self._task_fingerprint,
            config_fingerprint=self._config_fingerprint,
            config=self.config.describe(),
            saved_ns=now_ns(),
            demo=s.demo,
            step=s.step,
            start_alpha=learner.model.start.tolist(),
            transition_alpha=learner.model.transitions.tolist(),
            previous=None if learner.previous is None else ids[learner.previous],
            questions_asked=learner.questions_asked,
            last_family=learner._last_family,  # no public accessor in the core
            pending=pending,
            factors=factors_to_plain(self.task, learner.state()),
            closed=dict(s.closed),
            seen=dict(s.seen),
            sent={c: self._writer.next_seq(keys.channel_key(self.config.robot, s.name, c))
                  for c in OUTPUT_CHANNELS},
            rng=rng_state(learner.rng),
            engine_rng=None if engine_rng is None else rng_state(engine_rng),
            outbox=[Outgoing(key=k, payload=p.decode()) for k, p in outbox],
        )

    def _from_snapshot(self, snap: SessionSnapshot, asked_s: float | None = None) -> _Session:
        """A session exactly as the snapshot describes it (the learner's private state too)."""
        task = self.task
        learner = new_learner(task, self.config, snap.session, engine=self._exact)
        learner.model = TaskModel(np.array(snap.start_alpha, float),
                                  np.array(snap.transition_alpha, float))
        learner.previous = None if snap.previous is None else task.index(snap.previous)
        learner.questions_asked = snap.questions_asked
        learner._last_family = snap.last_family
        learner.restore(factors_from_plain(task, learner.state(), snap.factors))
        learner.rng = restore_rng(snap.rng)
        if snap.engine_rng is not None and hasattr(learner.engine, "rng"):
            learner.engine.rng = restore_rng(snap.engine_rng)
        s = _Session(snap.session, learner, snap.demo, snap.step,
                     closed=dict(snap.closed), seen=dict(snap.seen),
                     counted=snap.demo if snap.previous is not None or snap.step > 0 else None)
        if snap.pending is not None:
            ps = snap.pending
            q = question_of(task, ps)
            evaluation = QueryEvaluation(tuple(ps.answers), np.array(ps.probability, float),
                                         None, 0.0)
            learner._pending = (q, evaluation)  # so that learner.answer() accepts it
            # After a restart the question's timeout starts again: the service clock is
            # monotonic and does not survive the process.
            s.pending = _Pending(ps.question_id, q, evaluation, ps.demo, ps.step,
                                 self.clock() if asked_s is None else asked_s, ps.asked_ns)
        for channel, next_seq in snap.sent.items():
            if channel in OUTPUT_CHANNELS:
                self._writer.resume(keys.channel_key(self.config.robot, s.name, channel), next_seq)
        return s

    def _rollback(self, s: _Session, before: SessionSnapshot, asked_s: float | None) -> None:
        """Put a session back as it was before a message whose handling failed."""
        restored = self._from_snapshot(before, asked_s)
        restored.last_model = s.last_model
        restored.configured = s.configured
        self._sessions[s.name] = restored

    def _save(self, s: _Session, outbox: list[tuple[str, bytes]] = ()) -> None:
        if self.config.snapshot_dir is None:
            return
        path = snapshot_path(self.config.snapshot_dir, s.name)
        try:
            write_snapshot(path, self._snapshot_of(s, outbox))
        except OSError as exc:
            self.snapshot_failures += 1
            log.error("learner: cannot write snapshot %s: %s", path, exc)

    def _load_snapshots(self) -> None:
        directory = self.config.snapshot_dir
        if directory is None or not directory.is_dir():
            return
        for path in sorted(directory.glob("*.json")):
            session = path.stem
            try:
                keys.check_name("session", session)
                snap = read_snapshot(path, self.task)
                if snap.session != session:
                    raise SnapshotError(path, f"holds session {snap.session!r}, not {session!r}")
                s = self._from_snapshot(snap)
            except (SnapshotError, ValueError, TypeError, KeyError) as exc:
                self._unusable(path, session, exc)
                continue
            if snap.config_fingerprint != self._config_fingerprint:
                log.warning("learner: session %s resumes from %s, which was made with another"
                            " configuration (%s); the model carries over", session, path,
                            _config_change(snap.config, self.config.describe()))
            self._sessions[session] = s
            self._restored.append(session)
            self._outboxes[session] = [(o.key, o.payload.encode()) for o in snap.outbox]
            log.info("learner: session %s resumed from %s", session, path)

    def _unusable(self, path: Path, session: str, exc: Exception) -> None:
        """One error line naming the file; the file is kept aside, the session starts fresh."""
        reason = exc.reason if isinstance(exc, SnapshotError) else str(exc)
        aside = path.with_name(path.name + ".unusable")
        try:
            path.replace(aside)
            kept = f"moved to {aside}"
        except OSError as move_error:
            kept = f"could not be moved aside ({move_error})"
        log.error("learner: snapshot %s is unusable: %s; session %s starts fresh (the file %s)",
                  path, reason, session, kept)

    def _query_session(self, parameters: str) -> _Session | bytes:
        name = _parameters(parameters).get("session")
        if not name:
            return self._error_json("give the session as a parameter: session=<name>", None)
        s = self._sessions.get(name)
        if s is None:
            return self._error_json(f"unknown session {name!r}", name)
        return s

    def _error_json(self, reason: str, session: str | None) -> bytes:
        return _json({"error": reason, "service": self.config.service, "session": session,
                      "sessions": list(self._sessions)})


# -- helpers ---------------------------------------------------------------------------------


def _pending_evaluation(learner: Learner, q: Question) -> QueryEvaluation:
    """p(r|q) of the question the core just asked. The core's Turn does not carry it (learner
    R asks without scoring the pool), so it is read from the core's pending question."""
    pending = learner._pending
    if pending is None or pending[0] != q:
        raise RuntimeError("the core learner holds no evaluation of the question it asked")
    return pending[1]


def _session_of(key: str) -> str | None:
    try:
        return keys.parse_channel_key(key)[1]
    except ValueError:
        return None


def _probability(p: float) -> float:
    return float(min(1.0, max(0.0, p)))


def _finite(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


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
