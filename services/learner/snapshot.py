"""Per-session snapshots of the learner's state: written atomically, read back distrustfully.

One JSON file per session, `<snapshot_dir>/<session>.json`, rewritten after every change of
the session (model, pending question, sequence numbers). It holds what a restarted learner
needs to carry on exactly where it stopped:

    start_alpha, transition_alpha   the model (K,), (K, K), in the task's action order
    demo, step                      where the session was
    previous, questions_asked, last_family   the core learner's own state
    factors                         the rest of it: answer factors, actions done in this
                                    demonstration, rows to refine (core.factors_to_plain)
    pending                         the question waiting for an answer (it stays answerable)
    closed                          how earlier questions ended ("answered", "expired (timeout)")
    windows                         per input channel and publisher: the epoch taken from
                                    and the last sequence number accepted, so a message
                                    re-delivered after the restart is a duplicate (files
                                    written before publishers had streams hold `seen`
                                    instead: the last sequence number per channel)
    owners                          per publisher: the epoch and the source (Zenoh session)
                                    whose stream it is (session.py, "Owners"); none in
                                    files written before streams had owners
    identities                      per publisher: the certificate identity that signed
                                    its owner's epoch, under the secure profile (none before)
    demo_open, actions, turn_open, demos_ended, finished
                                    where the demonstrations and the turn stand
    sent                            the next sequence number per output channel, so the
                                    restarted learner does not repeat its own numbers
    rng, engine_rng                 the random streams, state and spawn counter included
    outbox                          the messages of the last change, numbered before they
                                    were published (key, JSON): published again after a
                                    restart, since a process killed just after handing them
                                    to the transport may have lost them unsent
    last_question, last_turn_end    the last QuestionAsked and TurnEnded as published, which
                                    rpc/session reports (a capture waiting for a turn that
                                    ended learns it from there)
    task_fingerprint, config_fingerprint, config   what the snapshot was made with

A write goes to a temporary file in the same directory, is fsynced, then moved over the
old file with os.replace (atomic on POSIX), and the directory is fsynced: a reader (or a
crash) never sees half a snapshot. A file that cannot be used is a `SnapshotError` naming the
file and the reason; the caller decides what to do (the learner logs it and starts fresh).
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec
import numpy as np
from taskpref.schemas.messages import QuestionAsked, TurnEnded
from taskpref.schemas.questions import read_question
from taskpref.services.core import LearnerState, Question, Task, factors_from_plain
from taskpref.services.kit.atomic import write_atomically

__all__ = [
    "FORMAT",
    "SnapshotError",
    "RngState",
    "PendingState",
    "Outgoing",
    "SessionSnapshot",
    "snapshot_path",
    "encode_snapshot",
    "write_snapshot",
    "read_snapshot",
    "decode_snapshot",
    "question_of",
    "task_fingerprint",
    "rng_state",
    "restore_rng",
]

FORMAT = "taskpref-learner-snapshot/1"

Positive = Annotated[float, msgspec.Meta(gt=0.0)]
Count = Annotated[int, msgspec.Meta(ge=0)]
Probability = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
# numpy.random.default_rng gives PCG64; these two keep their state in plain integers.
_BIT_GENERATORS = ("PCG64", "PCG64DXSM")


class SnapshotError(ValueError):
    """A snapshot file that cannot be used: `path` and `reason`."""

    def __init__(self, path: Path | str, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path = path
        self.reason = reason


class RngState(msgspec.Struct, frozen=True, kw_only=True):
    """A numpy Generator: its SeedSequence (with its spawn counter) and its bit state."""

    entropy: int | list[int]
    spawn_key: list[int] = []
    pool_size: int = 4
    n_children_spawned: Count = 0
    bit_generator: dict[str, Any]


class PendingState(msgspec.Struct, frozen=True, kw_only=True):
    """The question waiting for an answer, by action ids, with p(r|q) for "expected"."""

    question_id: str
    kind: Literal["PFQ", "FFQ", "PDQ", "FDQ", "SFQ", "SDQ", "FHQ", "SHQ"]
    pre: str | None = None
    post: str | None = None
    adverb: str | None = None
    choices: list[str] = []
    answers: list[str]
    probability: list[Probability]
    demo: Count
    step: Count
    asked_ns: Count
    review: bool = False  # asked in the question phase after demonstration `demo`


class Outgoing(msgspec.Struct, frozen=True, kw_only=True):
    """A message of the outbox: its key and its JSON, as it is (or was) published."""

    key: str
    payload: str


class SessionSnapshot(msgspec.Struct, frozen=True, kw_only=True):
    format: str = FORMAT
    session: str
    task: str
    task_fingerprint: str
    config_fingerprint: str
    config: dict[str, Any] = {}
    saved_ns: Count
    demo: Count = 0
    step: Count = 0
    start_alpha: list[Positive]
    transition_alpha: list[list[Positive]]
    previous: str | None = None
    questions_asked: Count = 0
    last_family: Literal["FQ", "DQ"] | None = None
    pending: PendingState | None = None
    factors: dict[str, Any] = {}
    closed: dict[str, str] = {}
    seen: dict[str, int] = {}
    windows: dict[str, dict[str, tuple[Count, int]]] = {}
    owners: dict[str, tuple[Count, str | None]] = {}
    identities: dict[str, str] = {}
    demo_open: bool = False
    actions: Count = 0
    turn_open: bool = False
    demos_ended: Count = 0
    finished: bool = False
    sent: dict[str, Count] = {}
    rng: RngState
    engine_rng: RngState | None = None
    outbox: list[Outgoing] = []
    last_question: QuestionAsked | None = None
    last_turn_end: TurnEnded | None = None
    # observed starts (K) and transitions (K x K), for "what have you learned?"
    start_counts: list[float] | None = None
    transition_counts: list[list[float]] | None = None


def snapshot_path(directory: Path, session: str) -> Path:
    return Path(directory) / f"{session}.json"


def encode_snapshot(snapshot: SessionSnapshot) -> bytes:
    """A snapshot's JSON, as told to the other learners (replicas.py) and written to its file:
    a change's snapshot is encoded once, and these bytes go to both."""
    return msgspec.json.encode(snapshot)


def write_snapshot(path: Path, data: bytes, *, durable: bool = True) -> Path:
    """Write an encoded snapshot (encode_snapshot) atomically (services/kit/atomic.py): a
    restarted learner never reads half a snapshot. The file holds one field a line, for a
    person reading it. durable=False: without fsync (see write_atomically)."""
    laid_out = msgspec.json.format(data, indent=1) + b"\n"
    return write_atomically(path, lambda f: f.write(laid_out), durable=durable)


def read_snapshot(path: Path, task: Task) -> SessionSnapshot:
    """Decode and check a snapshot against `task`; SnapshotError says what is wrong."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise SnapshotError(path, f"cannot be read ({exc.strerror or exc})") from None
    return decode_snapshot(data, task, path)


def decode_snapshot(data: bytes, task: Task, path: Path | str) -> SessionSnapshot:
    """A snapshot's JSON (a file's, or a replica another learner told: services/learner/
    replicas.py) decoded and checked against `task`; SnapshotError names `path`, what the
    data is, and what is wrong."""
    try:
        snap = msgspec.json.decode(data, type=SessionSnapshot)
    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
        raise SnapshotError(path, f"is not a learner snapshot: {exc}") from None
    if snap.format != FORMAT:
        raise SnapshotError(path, f"has format {snap.format!r}; this learner reads {FORMAT!r}")
    fingerprint = task_fingerprint(task)
    if snap.task != task.name or snap.task_fingerprint != fingerprint:
        raise SnapshotError(
            path,
            f"was made for task {snap.task!r} (fingerprint {snap.task_fingerprint[:12]}), not"
            f" for this task {task.name!r} (fingerprint {fingerprint[:12]})",
        )
    k = task.k
    if len(snap.start_alpha) != k or len(snap.transition_alpha) != k or any(
        len(row) != k for row in snap.transition_alpha
    ):
        raise SnapshotError(path, f"alphas must have shapes ({k},) and ({k}, {k})")
    values = [*snap.start_alpha, *(a for row in snap.transition_alpha for a in row)]
    if not all(math.isfinite(a) for a in values):
        raise SnapshotError(path, "alphas must be finite")
    if snap.previous is not None and snap.previous not in task.ids:
        raise SnapshotError(path, f"$.previous: unknown action {snap.previous!r}")
    if snap.pending is not None:
        try:
            question_of(task, snap.pending)
        except ValueError as exc:
            raise SnapshotError(path, f"$.pending: {exc}") from None
    if snap.factors:
        empty = LearnerState(np.ones(k), np.ones((k, k)), None, 0, None, None)
        try:
            factors_from_plain(task, empty, snap.factors)
        except ValueError as exc:
            raise SnapshotError(path, f"$.factors: {exc}") from None
    for name, state in (("rng", snap.rng), ("engine_rng", snap.engine_rng)):
        if state is not None:
            try:
                restore_rng(state)
            except (TypeError, ValueError, KeyError) as exc:
                reason = f"$.{name}: not a usable generator state ({exc})"
                raise SnapshotError(path, reason) from None
    return snap


def question_of(task: Task, pending: PendingState) -> Question:
    """The core Question a pending state describes (taskpref.schemas.questions), with its
    answers and their probabilities; ValueError if it does not fit the task."""
    q = read_question(task, pending)
    if tuple(pending.answers) != q.answers[:-1] or len(pending.probability) != len(pending.answers):
        raise ValueError(f"answers must be {list(q.answers[:-1])} with one probability each")
    return q


def task_fingerprint(task: Task) -> str:
    """sha256 of everything in a task that gives the alphas their meaning."""
    description = {
        "name": task.name,
        "actions": [[a.id, a.label, a.imperative, a.after] for a in task.actions],
        "end_action": task.end_action,
        "start_prior": [float(x) for x in task.start_prior],
        "transition_prior": [[float(x) for x in row] for row in task.transition_prior],
        "adverbs": list(task.adverbs),
        "memberships": repr(task.memberships),
    }
    return hashlib.sha256(json.dumps(description, sort_keys=True).encode()).hexdigest()


def rng_state(rng: np.random.Generator) -> RngState:
    """Everything needed to rebuild `rng` bit for bit, spawn counter included."""
    bit_generator = rng.bit_generator
    seq = bit_generator.seed_seq
    if type(bit_generator).__name__ not in _BIT_GENERATORS:
        raise TypeError(f"cannot snapshot a {type(bit_generator).__name__} generator")
    if not isinstance(seq, np.random.SeedSequence):
        raise TypeError(f"cannot snapshot a generator seeded by {type(seq).__name__}")
    entropy = seq.entropy
    return RngState(
        entropy=list(map(int, entropy)) if isinstance(entropy, list | tuple) else int(entropy),
        spawn_key=[int(x) for x in seq.spawn_key],
        pool_size=int(seq.pool_size),
        n_children_spawned=int(seq.n_children_spawned),
        bit_generator=dict(bit_generator.state),
    )


def restore_rng(state: RngState) -> np.random.Generator:
    name = state.bit_generator.get("bit_generator")
    if name not in _BIT_GENERATORS:
        raise ValueError(f"unknown bit generator {name!r}")
    seq = np.random.SeedSequence(
        state.entropy,
        spawn_key=tuple(state.spawn_key),
        pool_size=state.pool_size,
        n_children_spawned=state.n_children_spawned,
    )
    bit_generator = getattr(np.random, name)(seq)
    bit_generator.state = state.bit_generator
    return np.random.Generator(bit_generator)
