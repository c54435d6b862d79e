"""Learn a recorded session again, offline, and compare with what the live learner published.

Each session of a recording starts with the learner's SessionConfigured (its configuration
and task file). The learner's session machine (services/learner/session.py) with that
configuration is fed the session's recorded demo, action and answer messages as the live
learner took them: in the order the recorder received them, put back in each publisher's
order as the live learner's inbox does (services/kit/ordering.py), with the clock following
their log times (so question timeouts fall as they did live). Its model updates are compared
with the recorded ones: the same number, causes, steps, questions and answers, and the same
Dirichlet alphas. With the same CPU and library versions the alphas are the same bits (with
the exact engine the learner is deterministic for a seed and a session name; the
Monte-Carlo engine is too, given its per-session stream). On another machine BLAS and SIMD
kernels round differently: alphas within TOLERANCE (relative) are the same model, and the
comparison names what differs between the recording's learner and this one
(docs/numerics.md).
Where the recording's learner chose among questions that score alike (symmetric ones, apart
by the fits' residuals only), the relearning learner asks the recorded question, the answer
is folded into the question it answered; a recorded question that scores worse than that,
or a relearned question that is another, is a difference (docs/numerics.md, "Near ties").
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
from taskpref.schemas.messages import ModelUpdated, QuestionAsked, SessionConfigured
from taskpref.schemas.questions import from_fields, key_of, read_question
from taskpref.services.core import Strategy
from taskpref.services.kit.ordering import StreamOrder
from taskpref.services.kit.versions import NUMERIC_VERSIONS, machine, software_versions
from taskpref.services.learner.service import INPUT_CHANNELS, LearnerConfig, new_learner
from taskpref.services.learner.session import LearnerSession, Out, Refused
from taskpref.tools.recordings.recording import RecordedMessage, RecordingError

__all__ = ["SessionComparison", "relearn_session", "group_sessions", "TOLERANCE",
           "cause_of_difference"]

_MODEL = keys.decoder_for("model")
_CONFIGURED = keys.decoder_for("config")
_QUESTION = keys.decoder_for("question")

# Alphas that agree with the recorded ones to this relative difference are the same model:
# far above what rounding on another CPU leaves (about 1e-15 after a session), far below
# the quadrature's own error (1e-8) and anything a count or an answer moves (docs/numerics.md).
TOLERANCE = 1e-9
# A relative difference beyond this is no rounding: another learner (code or options).
ROUNDING = 1e-6


@dataclass
class SessionComparison:
    """How the relearned session compares with the recording."""

    session: str
    recorded: int  # recorded model updates (restore announcements left out)
    relearned: int
    inputs: int  # demo, action and answer messages fed in
    rejected: int  # of those, how many the offline learner refused (duplicates, ...)
    config: dict = field(default_factory=dict)
    # The first update that is another update (cause, step, question, answer, count) or
    # whose alphas differ beyond the tolerance; None: the same models.
    first_difference: str | None = None
    first_inexact: str | None = None  # the first update whose alphas differ at all
    max_abs_diff: float = 0.0  # the largest |recorded - relearned| of any alpha compared
    max_rel_diff: float = 0.0  # the same relative to the larger of the two
    final_max_abs_diff: float = 0.0  # of the last models' alphas
    tolerance: float = TOLERANCE
    cause: str | None = None  # when not identical: how the recording's learner differs

    @property
    def identical(self) -> bool:
        """Every update the same, bit for bit."""
        return self.first_difference is None and self.first_inexact is None

    @property
    def same(self) -> bool:
        """Every update the same, the alphas within the tolerance."""
        return self.first_difference is None

    @property
    def verdict(self) -> str:
        if self.identical:
            return "identical"
        if self.same:
            return (f"within tolerance (largest difference {self.max_abs_diff:.3g}, relative"
                    f" {self.max_rel_diff:.3g}; tolerance {self.tolerance:g} relative): "
                    f"{self.cause}")
        return f"DIFFERENT: {self.first_difference}; {self.cause}"

    def report(self) -> dict:
        return vars(self) | {"identical": self.identical, "same": self.same,
                             "verdict": self.verdict}


def group_sessions(messages: Iterable[RecordedMessage]) -> dict[str, list[RecordedMessage]]:
    """Messages by session, each list in the order given (log-time order)."""
    out: dict[str, list[RecordedMessage]] = {}
    for m in messages:
        out.setdefault(m.session, []).append(m)
    return out


def relearn_session(session: str, messages: list[RecordedMessage],
                    recording_versions: dict[str, str] | None = None) -> SessionComparison:
    """Learn `session` again from its recorded inputs; compare the model updates.

    recording_versions: the recorder's software versions, taken for the learner's when its
    SessionConfigured carries none (recordings made before learners recorded them).
    """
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

    asked = _recorded_questions(messages)
    other_question: list[str] = []

    def take(key: str, payload: bytes, source: str | None, now: float) -> None:
        nonlocal rejected
        start = len(out)
        machine.learner.follow = read_question(task, asked[0]) if asked else None
        out.extend(machine.expire_if_due(now, config.question_timeout_s))
        try:
            channel = keys.parse_channel_key(key)[2]
            message = keys.decoder_for(channel).decode(payload)
            out.extend(machine.take(channel, message, now, tau=tau, criterion=config.criterion,
                                    source=source))
        except (Refused, ValueError, msgspec.DecodeError, msgspec.ValidationError):
            rejected += 1  # as live: refused, the session unchanged
        for _, kind, fields in out[start:]:
            if kind is QuestionAsked:
                _check_question(fields, asked.pop(0) if asked else None, other_question)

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
    _compare(recorded, relearned, comparison)
    if other_question and comparison.first_difference is None:
        comparison.first_difference = other_question[0]
    if recorded and relearned:
        comparison.final_max_abs_diff = _differences(recorded[-1], relearned[-1])[0]
    if not comparison.identical:
        comparison.cause = cause_of_difference(conf.versions or recording_versions or {},
                                               conf.machine)
        if other_question or comparison.max_rel_diff > ROUNDING:
            comparison.cause = ("too far apart for rounding (which moves alphas by less than"
                                f" {ROUNDING:g}, relative): the learner's code or options are"
                                " not the recording's; " + comparison.cause)
    return comparison


def _recorded_questions(messages: list[RecordedMessage]) -> list[QuestionAsked]:
    """The session's recorded questions in the order asked, each once (a restarted learner
    publishes its last question again)."""
    out: dict[str, QuestionAsked] = {}
    for m in messages:
        if m.channel == "question":
            q = _QUESTION.decode(m.payload)
            if isinstance(q, QuestionAsked):
                out.setdefault(q.question_id, q)
    return list(out.values())


def _check_question(fields: dict, recorded: QuestionAsked | None, found: list[str]) -> None:
    """Note in `found` a relearned question that is not the recorded one in its place."""
    relearned, expected = (None if q is None else key_of(from_fields(
        q["kind"], q.get("pre"), q.get("post"), q.get("adverb"), q.get("choices") or []))
        for q in (fields, None if recorded is None else msgspec.structs.asdict(recorded)))
    if relearned != expected and not found:
        where = f"question {fields['question_id']} (demo {fields['demo']} step {fields['step']})"
        found.append(f"{where}: relearned {fields['text']!r} instead of "
                     + ("no question" if recorded is None else repr(recorded.text)))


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


def _compare(recorded: list[ModelUpdated], relearned: list[ModelUpdated],
             c: SessionComparison) -> None:
    """Fill c's differences: update by update up to the first that is another update."""
    for i, (a, b) in enumerate(zip(recorded, relearned, strict=False)):
        where = f"model update {i + 1} (recorded seq {a.seq}, {a.cause} at demo {a.demo}" \
                f" step {a.step})"
        if (a.cause, a.demo, a.step, a.question_id, a.answer) != \
                (b.cause, b.demo, b.step, b.question_id, b.answer):
            c.first_difference = (
                f"{where}: relearned {b.cause} at demo {b.demo} step {b.step}"
                f" (question {b.question_id}, answer {b.answer}) instead of question"
                f" {a.question_id}, answer {a.answer}")
            return
        if a.start_alpha == b.start_alpha and a.transition_alpha == b.transition_alpha:
            continue
        abs_diff, rel_diff = _differences(a, b)
        c.max_abs_diff, c.max_rel_diff = max(c.max_abs_diff, abs_diff), max(c.max_rel_diff,
                                                                            rel_diff)
        c.first_inexact = c.first_inexact or where
        if not rel_diff <= c.tolerance and c.first_difference is None:
            c.first_difference = (f"{where}: alphas differ by up to {abs_diff:.3g} (relative"
                                  f" {rel_diff:.3g}, beyond the tolerance {c.tolerance:g})")
    if len(recorded) != len(relearned) and c.first_difference is None:
        c.first_difference = (f"{len(recorded)} model updates recorded but {len(relearned)}"
                              f" relearned (the first {min(len(recorded), len(relearned))}"
                              " the same)")


def _differences(a: ModelUpdated, b: ModelUpdated) -> tuple[float, float]:
    """The largest absolute and relative (to the larger) difference of two updates' alphas;
    alphas of different shapes differ infinitely."""
    x = np.concatenate([np.ravel(a.start_alpha), np.ravel(a.transition_alpha)])
    y = np.concatenate([np.ravel(b.start_alpha), np.ravel(b.transition_alpha)])
    if np.shape(a.transition_alpha) != np.shape(b.transition_alpha) or x.shape != y.shape:
        return np.inf, np.inf
    diff = np.abs(x - y)
    scale = np.maximum(np.abs(x), np.abs(y))
    rel = np.divide(diff, scale, out=np.zeros_like(diff), where=scale > 0)
    return float(diff.max(initial=0.0)), float(rel.max(initial=0.0))


def cause_of_difference(versions: dict[str, str], recorded_machine: dict[str, str]) -> str:
    """What differs between the learner that made a recording (its software versions and
    machine) and this one, in words; the versions that may change numbers only."""
    here_versions, here = software_versions(), machine()
    changed = [f"{k} {versions[k]} (here {here_versions.get(k, 'unknown')})"
               for k in NUMERIC_VERSIONS if k in versions and versions[k] != here_versions.get(k)]
    unrecorded = [k for k in NUMERIC_VERSIONS if k not in versions]
    parts = []
    if changed:
        parts.append("recorded with other library versions: " + ", ".join(changed))
    if not recorded_machine:
        parts.append("the recording does not name its machine (made before learners recorded"
                     " it): most likely another CPU, whose BLAS and SIMD kernels round"
                     " differently")
    else:
        other = [f"{k} {recorded_machine[k]} (here {here[k]})" for k in here
                 if k in recorded_machine and recorded_machine[k] != here[k]]
        if other:
            parts.append("recorded on another machine: " + ", ".join(other))
    if not parts:
        parts.append("recorded with the same library versions on the same kind of machine:"
                     " the learner's code or the recording changed")
    if unrecorded:
        parts.append("versions not recorded: " + ", ".join(unrecorded))
    return "; ".join(parts)
