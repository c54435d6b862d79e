"""Learn a recorded session again, offline, and compare with what the live learner published.

Each session of a recording starts with the learner's SessionConfigured (its configuration
and task file). The learner's session machine (services/learner/session.py) with that
configuration is fed the session's recorded demo, action and answer messages as the live
learner took them: in the order the recorder received them, put back in each publisher's
order as the live learner's inbox does (services/kit/ordering.py), with the clock following
their log times (so question timeouts fall as they did live). Its model updates are compared
with the recorded ones: the same number, causes, steps and Dirichlet alphas, exactly (with
the exact engine the learner is deterministic for a seed and a session name; the
Monte-Carlo engine is too, given its per-session stream).
Updates announcing a restarted learner (cause "restore") are not compared: they change
nothing; an update the restarted learner published again (the same seq) counts once.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import msgspec
import numpy as np
from taskpref.schemas import keys
from taskpref.schemas.files import parse_task
from taskpref.schemas.messages import ModelUpdated, SessionConfigured
from taskpref.services.core import Strategy
from taskpref.services.kit.ordering import StreamOrder
from taskpref.services.learner.service import INPUT_CHANNELS, LearnerConfig, new_learner
from taskpref.services.learner.session import LearnerSession, Out, Refused
from taskpref.tools.recordings.recording import RecordedMessage, RecordingError

__all__ = ["SessionComparison", "relearn_session", "group_sessions"]

_MODEL = keys.decoder_for("model")
_CONFIGURED = keys.decoder_for("config")


@dataclass
class SessionComparison:
    """How the relearned session compares with the recording."""

    session: str
    recorded: int  # recorded model updates (restore announcements left out)
    relearned: int
    inputs: int  # demo, action and answer messages fed in
    rejected: int  # of those, how many the offline learner refused (duplicates, ...)
    config: dict = field(default_factory=dict)
    first_difference: str | None = None  # None: every update identical
    final_max_abs_diff: float = 0.0  # of the last models' alphas

    @property
    def identical(self) -> bool:
        return self.first_difference is None


def group_sessions(messages: Iterable[RecordedMessage]) -> dict[str, list[RecordedMessage]]:
    """Messages by session, each list in the order given (log-time order)."""
    out: dict[str, list[RecordedMessage]] = {}
    for m in messages:
        out.setdefault(m.session, []).append(m)
    return out


def relearn_session(session: str, messages: list[RecordedMessage]) -> SessionComparison:
    """Learn `session` again from its recorded inputs; compare the model updates."""
    configured = [m for m in messages if m.channel == "config"]
    if not configured:
        raise RecordingError(
            f"session {session}: no SessionConfigured message on"
            f" {keys.ROOT}/<robot>/{session}/config, so the learner's configuration and task"
            " are unknown (recorded before learners published them, or without a learner)")
    conf = _CONFIGURED.decode(configured[0].payload)
    if conf.task_toml is None:
        raise RecordingError(f"session {session}: its SessionConfigured carries no task file"
                             " (the learner was built in code), so it cannot be learned again")
    task = parse_task(conf.task_toml, path=f"<task of session {session}>")
    config = _config(conf)
    machine = LearnerSession(session, new_learner(task, config, session))
    tau = config.tau if config.strategy == Strategy.THRESHOLD else None
    inputs = [m for m in messages if m.channel in INPUT_CHANNELS]
    t0 = inputs[0].log_time_ns if inputs else 0
    order = StreamOrder()
    out: list[Out] = []
    rejected = 0

    def take(key: str, payload: bytes, now: float) -> None:
        nonlocal rejected
        out.extend(machine.expire_if_due(now, config.question_timeout_s))
        try:
            channel = keys.parse_channel_key(key)[2]
            message = keys.decoder_for(channel).decode(payload)
            out.extend(machine.take(channel, message, now, tau=tau, criterion=config.criterion))
        except (Refused, ValueError, msgspec.DecodeError, msgspec.ValidationError):
            rejected += 1  # as live: refused, the session unchanged

    now = 0.0
    for m in inputs:
        now = (m.log_time_ns - t0) / 1e9
        for item in [*order.due(now), *order.put(m.key, m.payload, now)]:
            take(*item, now)
    for item in order.due(float("inf")):
        take(*item, now)
    recorded = _unique_updates(m for m in messages if m.channel == "model")
    relearned = [ModelUpdated(session=session, seq=n, stamp_ns=0, **fields)
                 for n, (_, kind, fields) in enumerate(out) if kind is ModelUpdated]
    comparison = SessionComparison(session, len(recorded), len(relearned), len(inputs),
                                   rejected, config=config.describe())
    comparison.first_difference = _first_difference(recorded, relearned)
    if recorded and relearned:
        comparison.final_max_abs_diff = _max_abs_diff(recorded[-1], relearned[-1])
    return comparison


def _unique_updates(models: Iterable[RecordedMessage]) -> list[ModelUpdated]:
    """The recorded model updates, each once: a restarted learner publishes again what it
    may not have sent before it stopped (same seq), and its "restore" announcements change
    nothing."""
    seen: set[int] = set()
    out = []
    for m in models:
        update = _MODEL.decode(m.payload)
        if update.seq in seen or update.cause == "restore":
            continue
        seen.add(update.seq)
        out.append(update)
    return out


def _config(conf: SessionConfigured) -> LearnerConfig:
    """The recorded configuration, with no snapshots (offline, nothing to resume)."""
    fields = {k: v for k, v in conf.config.items() if k in LearnerConfig.__dataclass_fields__}
    fields["snapshot_dir"] = None
    # Recordings made before the learner had options were made by the paper's learner.
    fields.setdefault("learner_options", "paper")
    try:
        return LearnerConfig(**fields)
    except (TypeError, ValueError) as exc:
        raise RecordingError(f"session {conf.session}: its recorded learner configuration is"
                             f" not usable here: {exc}") from None


def _first_difference(recorded: list[ModelUpdated], relearned: list[ModelUpdated]) -> str | None:
    for i, (a, b) in enumerate(zip(recorded, relearned, strict=False)):
        where = f"model update {i + 1} (recorded seq {a.seq}, {a.cause} at demo {a.demo}" \
                f" step {a.step})"
        if (a.cause, a.demo, a.step, a.question_id, a.answer) != \
                (b.cause, b.demo, b.step, b.question_id, b.answer):
            return (f"{where}: relearned {b.cause} at demo {b.demo} step {b.step}"
                    f" (question {b.question_id}, answer {b.answer}) instead of question"
                    f" {a.question_id}, answer {a.answer}")
        if a.start_alpha != b.start_alpha or a.transition_alpha != b.transition_alpha:
            return f"{where}: alphas differ by up to {_max_abs_diff(a, b):.3g}"
    if len(recorded) != len(relearned):
        return (f"{len(recorded)} model updates recorded but {len(relearned)} relearned"
                f" (the first {min(len(recorded), len(relearned))} identical)")
    return None


def _max_abs_diff(a: ModelUpdated, b: ModelUpdated) -> float:
    start = np.abs(np.subtract(a.start_alpha, b.start_alpha)).max()
    trans = np.abs(np.subtract(a.transition_alpha, b.transition_alpha)).max()
    return float(max(start, trans))
