"""The dashboard's logic: decode each message of a robot's sessions and log it to Rerun.

Consumes, for every session of one robot (nothing is published):
    taskpref/<robot>/*/model      ModelUpdated                                  (learner)
    taskpref/<robot>/*/question   QuestionAsked | NoQuestion | QuestionExpired   (learner)
    taskpref/<robot>/*/config     SessionConfigured                             (learner)
    taskpref/<robot>/*/action     ActionObserved                                (capture)
    taskpref/<robot>/*/demo       DemoStarted | DemoEnded                       (capture)
    taskpref/<robot>/*/answer     AnswerGiven                                   (dialogue)
    taskpref/<robot>/*/speech     Utterance                                     (dialogue)
    taskpref/<robot>/*/error      ErrorReported                                 (any service)

Each session gets its own Rerun recording (recording id = the session name), made by a
`Viewer` on its first message: at most `NEW_PER_S` new sessions a second (bursts of
`NEW_BURST`, by the messages' log time) and `MAX_SESSIONS` in all, so that a flood of new
session names costs bounded memory and files; a message of a session not shown for that is
counted (`dropped`) and said in one line a second (docs/operations.md, "Floods").
`Dashboard.handle` is shared by the live service and the offline writer. A message the
dashboard cannot decode is logged once per key and skipped: the dashboard only watches, so
it reports nothing on the bus.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import rerun as rr
from taskpref.schemas.files import default_task_path, load_task, load_user, parse_task
from taskpref.schemas.keys import check_name, parse_channel_key
from taskpref.schemas.messages import Message, ModelUpdated, SessionConfigured, now_ns
from taskpref.schemas.topology import DASHBOARD, ROLES
from taskpref.services.core import Task
from taskpref.services.core.model import TaskModel
from taskpref.services.kit.boundary import Malformed, RefusalLog, decode
from taskpref.services.kit.rate import RateLimit

from .layout import blueprint
from .panels import SessionPanels
from .readings import ChainRule

__all__ = ["SERVICE", "CHANNELS", "TruthSource", "Dashboard", "DashboardService"]

log = logging.getLogger("taskpref.dashboard")

SERVICE = DASHBOARD
CHANNELS = ROLES[SERVICE].subscribes  # what it shows (schemas/topology.py)


@dataclass(frozen=True)
class TruthSource:
    """A virtual user's ground truth, as the dialogue's virtual teacher builds it: a passive
    learner on `demonstrations` of `user` drawn from `seed` (give the dashboard the same
    --user and --seed as the dialogue). task: the task file, unless the session's
    SessionConfigured carries the task's text."""

    user: Path
    seed: int = 0
    demonstrations: int = 200
    task: Path | None = None

    def truth(self, task_toml: str | None) -> tuple[TaskModel, list[str]]:
        from taskpref.services.sim.experiment import virtual_truth

        if task_toml is not None:
            task = parse_task(task_toml, path="<the session's task>")
        else:
            task = load_task(self.task or default_task_path())
        user = load_user(self.user, task)
        return virtual_truth(task, user, self.seed, self.demonstrations), list(task.ids)


RecordingFactory = Callable[..., "rr.RecordingStream | None"]

NEW_PER_S = 20.0  # new sessions shown a second, in bursts of NEW_BURST
NEW_BURST = 200
MAX_SESSIONS = 1000  # sessions shown by one dashboard
MAX_TASKS = 16  # task texts kept parsed (sessions of one task share them)
MAX_BAD_KEYS = 10_000  # keys whose skipped messages were said (each once)


class Dashboard:
    """Sessions by name, each with its panels on its own recording.

    recordings(session, partial=..., layout=...): a new RecordingStream for a session (None:
    the session is counted but not shown); partial: its first message was not the first of
    its publisher (the dashboard joined it midway, or its learner restarted), or was stamped
    before `since_ns`, so it must not replace a whole one; layout: the blueprint. truth:
    where KL's ground truth comes from, or None. task: the task file of sessions that do not
    publish theirs. chain: the Markov-chain panel's rule.
    since_ns, kept: the live dashboard's start, and whether a whole recording of a session
    is kept already (its saved file). What the publishers' caches hand a subscriber that
    comes late (services/runtime/zenoh_bus.py) is stamped before the start: a session first
    seen that way whose whole recording is kept (an old one, of which a long-lived dialogue
    may still cache only the answers and lines) is joined midway beside it. A replay keeps
    the recorded stamps too, so without a kept recording the stamps say nothing. None:
    offline, every message counts.
    """

    def __init__(self, recordings: RecordingFactory, truth: TruthSource | None = None, *,
                 task: Path | None = None, chain: ChainRule | None = None,
                 since_ns: int | None = None, kept: Callable[[str], bool] | None = None):
        self._new_recording = recordings
        self.since_ns = since_ns
        self._kept = kept
        self.truth = truth
        self.chain = chain or ChainRule()
        self._default_task = task
        self.sessions: dict[str, SessionPanels | None] = {}
        self._task_toml: dict[str, str | None] = {}
        self._truth_built: set[str] = set()
        self._truths: dict[str | None, tuple[TaskModel, list[str]]] = {}  # by task file text
        self._tasks: dict[str | None, Task | None] = {}  # by task file text
        self._bad_keys: set[str] = set()
        self._new = RateLimit(NEW_PER_S, NEW_BURST)
        self._drops = RefusalLog(log, SERVICE, burst=1)
        self.dropped = 0  # messages of sessions not shown (the flood's)
        self.received = 0
        framed = self._default_k()
        self.layout = blueprint(kl=truth is not None, chain=self.chain.describe(), k=framed)

    def handle(self, key: str, payload: bytes, log_time_ns: int) -> bool:
        """Log one message of a channel key at `log_time_ns`; False if it is not shown
        (another key, a channel the dashboard does not draw, or undecodable)."""
        try:
            _, session, channel = parse_channel_key(key)
        except ValueError:
            return False
        if channel not in CHANNELS:
            return False
        try:
            message = decode(channel, payload)
        except Malformed as exc:
            self._skip(key, str(exc))
            return False
        self.received += 1
        if session not in self.sessions and not self._admit(key, log_time_ns):
            return False
        panels = self._panels(session, partial=message.seq != 0 or self._cached(session,
                                                                                   message))
        if panels is None:
            return False
        if isinstance(message, SessionConfigured):
            self._task_toml.setdefault(session, message.task_toml)
        if isinstance(message, ModelUpdated) and session not in self._truth_built:
            # at the first model: the learner's SessionConfigured (with the task) came first
            self._truth_built.add(session)
            panels.truth, panels.truth_actions = self._truth(session)
            panels.task = self._task(session)
        try:
            return panels.log(message, log_time_ns)
        except (ValueError, TypeError, IndexError) as exc:  # e.g. arrays of unequal lengths
            self._skip(key, f"{type(message).__name__} does not fit its panels: {exc}")
            return False

    def _admit(self, key: str, log_time_ns: int) -> bool:
        """Whether a new session is shown (its first message here, at log_time_ns)."""
        if len(self.sessions) < MAX_SESSIONS and self._new.take(log_time_ns / 1e9):
            return True
        self.dropped += 1
        self._drops.refused(key, f"not shown: a new session over the dashboard's"
                            f" {NEW_PER_S:g} a second (bursts of {NEW_BURST}) or its"
                            f" {MAX_SESSIONS} sessions ({self.dropped} messages so far)")
        return False

    def tick(self) -> None:
        self._drops.tick()

    def _skip(self, key: str, reason: str) -> None:
        """One warning per key: the dashboard only watches, it reports nothing on the bus."""
        if key not in self._bad_keys and len(self._bad_keys) < MAX_BAD_KEYS:
            self._bad_keys.add(key)
            log.warning("%s: skipped a message on %s: %s", SERVICE, key, reason)

    def _cached(self, session: str, message: Message) -> bool:
        """An old session's message from a cache, its whole recording kept already."""
        return (self.since_ns is not None and message.stamp_ns < self.since_ns
                and session not in self.sessions and self._kept is not None
                and self._kept(session))

    def _panels(self, session: str, partial: bool) -> SessionPanels | None:
        if session not in self.sessions:
            if partial:
                log.warning("%s: session %s joined midway (its first message here is not a"
                            " first one): its panels start from here", SERVICE, session)
            rec = self._new_recording(session, partial=partial, layout=self.layout)
            self.sessions[session] = (None if rec is None else
                                      SessionPanels(rec, session, chain=self.chain))
        return self.sessions[session]

    def _default_k(self) -> int | None:
        """K of the dashboard's task file (the heatmap's frame); None if it cannot be read."""
        try:
            return load_task(self._default_task or default_task_path()).k
        except (OSError, ValueError):
            return None

    def _task(self, session: str) -> Task | None:
        """The session's task: its SessionConfigured's text, else the dashboard's task file."""
        task_toml = self._task_toml.get(session)
        if task_toml not in self._tasks:
            _make_room(self._tasks)
            try:
                self._tasks[task_toml] = (
                    load_task(self._default_task or default_task_path()) if task_toml is None
                    else parse_task(task_toml, path="<the session's task>"))
            except ValueError as exc:  # FileFormatError included
                log.warning("%s: session %s: its task is not known here (rows with evidence"
                            " and the end action are not told apart): %s", SERVICE, session, exc)
                self._tasks[task_toml] = None
        return self._tasks[task_toml]

    def _truth(self, session: str) -> tuple[TaskModel | None, list[str]]:
        if self.truth is None:
            return None, []
        task_toml = self._task_toml.get(session)
        if task_toml not in self._truths:  # sessions of one task share it: built once
            _make_room(self._truths)
            try:
                self._truths[task_toml] = self.truth.truth(task_toml)
            except ValueError as exc:  # FileFormatError included: a user of another task
                log.warning("%s: session %s: no KL divergence: %s", SERVICE, session, exc)
                return None, []
        return self._truths[task_toml]


def _make_room(kept: dict) -> None:
    while len(kept) >= MAX_TASKS:
        del kept[next(iter(kept))]


class DashboardService:
    """The live service: messages from the bus, received now, into the Dashboard."""

    def __init__(self, robot: str, dashboard: Dashboard, clock: Callable[[], int] = now_ns):
        self.robot = check_name("robot", robot)
        self.dashboard = dashboard
        self.clock = clock

    def subscriptions(self) -> list[str]:
        return ROLES[SERVICE].subscription_keys(self.robot)

    def on_message(self, key: str, payload: bytes) -> None:
        self.dashboard.handle(key, payload, self.clock())

    def tick(self, now_s: float) -> None:
        self.dashboard.tick()

    def refuse(self, key: str, reason: str, code: str = "") -> None:
        """An input refused before it was handled (run_service: too large, a failure)."""
        self.dashboard._skip(key, reason)
