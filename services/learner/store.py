"""Where a learner's sessions live between processes: snapshot files, live and archived.

    <snapshot_dir>/<session>.json           a live session: resumed (and announced) on restart
    <snapshot_dir>/archive/<session>.json   a finished or idle one: loaded back only when a
                                            message or a query names it

`to_snapshot` and `from_snapshot` turn a `LearnerSession` into the file's form and back, bit
for bit (the file format is services/learner/snapshot.py). A file that cannot be used is one
error line naming it; it is moved aside (`.unusable`) and the session starts fresh.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from taskpref.schemas import keys
from taskpref.schemas.questions import question_fields
from taskpref.services.core import (
    Learner,
    LearnerState,
    QueryEvaluation,
    Task,
    TaskModel,
    factors_from_plain,
    factors_to_plain,
)

from .session import LearnerSession, Pending
from .shared import ARCHIVE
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
    write_snapshot,
)
from .streams import Owner, Window

__all__ = ["SessionStore", "to_snapshot", "from_snapshot"]

log = logging.getLogger("taskpref.learner")


def to_snapshot(s: LearnerSession, *, task_fingerprint: str, config_fingerprint: str,
                config: dict, sent: dict[str, int], saved_ns: int,
                outbox: list[tuple[str, bytes]] = ()) -> SessionSnapshot:
    learner, ids = s.learner, s.task.ids
    state = learner.state()
    pending = None
    if s.pending is not None:
        p = s.pending
        pending = PendingState(
            question_id=p.question_id, **question_fields(s.task, p.question),
            answers=list(p.evaluation.answers),
            probability=[float(min(1.0, max(0.0, x))) for x in p.evaluation.probability],
            demo=p.demo, step=p.step, asked_ns=p.asked_ns, review=p.review,
        )
    engine_rng = getattr(learner.engine, "rng", None)
    return SessionSnapshot(
        session=s.name,
        task=s.task.name,
        task_fingerprint=task_fingerprint,
        config_fingerprint=config_fingerprint,
        config=config,
        saved_ns=saved_ns,
        demo=s.demo,
        step=s.step,
        start_alpha=state.start_alpha.tolist(),
        transition_alpha=state.transition_alpha.tolist(),
        previous=None if state.previous is None else ids[state.previous],
        questions_asked=state.questions_asked,
        last_family=state.last_family,
        factors=factors_to_plain(s.task, state),
        pending=pending,
        closed=dict(s.closed),
        windows={channel: {source: (w.epoch, w.last) for source, w in streams.items()}
                 for channel, streams in s.windows.items()},
        owners={publisher: (o.epoch, o.source) for publisher, o in s.owners.items()},
        identities={publisher: o.identity for publisher, o in s.owners.items()
                    if o.identity is not None},
        demo_open=s.demo_open,
        actions=s.actions,
        turn_open=s.turn_open,
        demos_ended=s.demos_ended,
        finished=s.finished,
        sent=dict(sent),
        rng=rng_state(learner.rng),
        engine_rng=None if engine_rng is None else rng_state(engine_rng),
        outbox=[Outgoing(key=k, payload=p.decode()) for k, p in outbox],
        last_question=s.last_question,
        last_turn_end=s.last_turn_end,
        start_counts=None if s.counts is None else s.counts.start.tolist(),
        transition_counts=None if s.counts is None else s.counts.transitions.tolist(),
    )


def from_snapshot(snap: SessionSnapshot, learner: Learner, asked_s: float) -> LearnerSession:
    """The session a snapshot describes, on `learner` (a new one for the session: its task,
    engine and configuration); the pending question's clock starts at asked_s."""
    task = learner.task
    pending = None
    if snap.pending is not None:
        ps = snap.pending
        q = question_of(task, ps)
        evaluation = QueryEvaluation(tuple(ps.answers), np.array(ps.probability, float), None,
                                     0.0)
        pending = Pending(ps.question_id, q, evaluation, ps.demo, ps.step, asked_s, ps.asked_ns,
                          ps.review)
    learner.restore(factors_from_plain(task, LearnerState(
        start_alpha=np.array(snap.start_alpha, float),
        transition_alpha=np.array(snap.transition_alpha, float),
        previous=None if snap.previous is None else task.index(snap.previous),
        questions_asked=snap.questions_asked,
        last_family=snap.last_family,
        pending=None if pending is None else (pending.question, pending.evaluation),
    ), snap.factors))
    learner.rng = restore_rng(snap.rng)
    if snap.engine_rng is not None and hasattr(learner.engine, "rng"):
        learner.engine.rng = restore_rng(snap.engine_rng)
    windows = {channel: {source: Window(epoch, last) for source, (epoch, last) in streams.items()}
               for channel, streams in snap.windows.items()}
    for channel, last in snap.seen.items():  # written before publishers had streams
        windows.setdefault(channel, {}).setdefault("", Window(0, last))
    started = snap.previous is not None or snap.step > 0
    return LearnerSession(
        snap.session, learner, snap.demo, snap.step,
        demo_open=snap.demo_open or (not snap.windows and started),
        actions=snap.actions, turn_open=snap.turn_open or pending is not None,
        demos_ended=snap.demos_ended, finished=snap.finished, pending=pending,
        closed=dict(snap.closed), windows=windows,
        owners={publisher: Owner(epoch, source, snap.identities.get(publisher))
                for publisher, (epoch, source) in snap.owners.items()},
        counted=snap.demo if started else None,
        last_question=snap.last_question, last_turn_end=snap.last_turn_end,
        counts=None if snap.start_counts is None else TaskModel(
            np.array(snap.start_counts, float), np.array(snap.transition_counts, float)),
    )


class SessionStore:
    """The snapshot directory of one learner (None: sessions live in memory only).

    task: snapshots of another task are refused (and moved aside).
    """

    def __init__(self, directory: Path | None, task: Task):
        self.directory = None if directory is None else Path(directory)
        self.task = task
        self.failures = 0  # writes that failed

    @property
    def enabled(self) -> bool:
        return self.directory is not None

    def save(self, session: str, data: bytes) -> None:
        """Write the live file of a session (its snapshot, encoded: encode_snapshot); a
        failure is logged and counted, not raised."""
        if self.directory is None:
            return
        path = snapshot_path(self.directory, session)
        try:
            write_snapshot(path, data)
        except OSError as exc:
            self.failures += 1
            log.error("learner: cannot write snapshot %s: %s", path, exc)

    def live(self) -> Iterator[SessionSnapshot]:
        """Every usable live snapshot; a finished session found there goes to the archive."""
        if self.directory is None or not self.directory.is_dir():
            return
        for path in sorted(self.directory.glob("*.json")):
            snap = self._read(path)
            if snap is None:
                continue
            if snap.finished:
                self.archive(snap.session)
                continue
            yield snap

    def read_live(self, session: str) -> SessionSnapshot | None:
        """The live snapshot of one session (taken over from another learner), if usable."""
        if self.directory is None:
            return None
        path = snapshot_path(self.directory, session)
        return self._read(path) if path.is_file() else None

    def archive(self, session: str) -> None:
        """Move a session's file into the archive (finished, or idle for long)."""
        if self.directory is None:
            return
        path = snapshot_path(self.directory, session)
        target = snapshot_path(self.directory / ARCHIVE, session)
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            path.replace(target)
        except OSError as exc:
            self.failures += 1
            log.error("learner: cannot archive %s into %s: %s", path, target.parent, exc)

    def set_aside(self, session: str) -> None:
        """Keep a session's live file as <session>.json.superseded: another learner goes on
        with the session (service.py, two learners holding one session)."""
        if self.directory is None:
            return
        path = snapshot_path(self.directory, session)
        try:
            path.replace(path.with_name(path.name + ".superseded"))
        except FileNotFoundError:
            pass
        except OSError as exc:
            self.failures += 1
            log.error("learner: cannot set %s aside: %s", path, exc)

    def has_archived(self, session: str) -> bool:
        if self.directory is None:
            return False
        try:
            keys.check_name("session", session)
        except ValueError:
            return False
        return snapshot_path(self.directory / ARCHIVE, session).is_file()

    def archived(self, session: str, *, revive: bool) -> SessionSnapshot | None:
        """An archived session's snapshot (None if there is none); with revive, its file
        moves back to the live ones (the session goes on)."""
        if self.directory is None:
            return None
        path = snapshot_path(self.directory / ARCHIVE, session)
        if not path.is_file():
            return None
        snap = self._read(path)
        if snap is not None and revive:
            try:
                path.replace(snapshot_path(self.directory, session))
            except OSError as exc:
                log.error("learner: cannot move %s back out of the archive: %s", path, exc)
        return snap

    def _read(self, path: Path) -> SessionSnapshot | None:
        session = path.stem
        try:
            keys.check_name("session", session)
            snap = read_snapshot(path, self.task)
            if snap.session != session:
                raise SnapshotError(path, f"holds session {snap.session!r}, not {session!r}")
            return snap
        except (SnapshotError, ValueError, TypeError, KeyError) as exc:
            self._unusable(path, session, exc)
            return None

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

