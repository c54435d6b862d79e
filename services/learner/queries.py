"""What the learner answers on its queryables, as JSON: pure functions of a session or of the
service's state (the service finds the session, under its lock, and serves the reply).

    taskpref/<robot>/rpc/model?session=<name>     the session's latest ModelUpdated, as published
    taskpref/<robot>/rpc/explain?session=<name>   {"session", "text", "lines"}: the model in English
    taskpref/<robot>/rpc/session?session=<name>   where the session stands (a restarted capture or
                                                  dialogue continues from there)
    taskpref/<robot>/rpc/status                   the learner, its live sessions, its counters

A query that cannot be answered (no session named, a bad name, an unknown session, no model
yet) raises `QueryError`; its reply is a JSON object with an "error" field (`error_reply`).
rpc/replica, the other learners' snapshots, is the cluster's (cluster.py).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from taskpref.schemas.messages import ModelUpdated, encode, now_ns
from taskpref.services.core.explain import explain_lines

from .config import LearnerConfig
from .session import LearnerSession

__all__ = ["SESSION_QUERIES", "QueryError", "parameters", "reply", "error_reply", "model_reply",
           "explain_reply", "session_reply", "status_reply"]


class QueryError(Exception):
    """A query that cannot be answered: why, and the session it named (or None)."""

    def __init__(self, reason: str, session: str | None = None):
        super().__init__(reason)
        self.reason = reason
        self.session = session


def parameters(text: str) -> dict[str, str]:
    """Selector parameters "a=1;b=2" (Zenoh) or "a=1&b=2"."""
    out = {}
    for part in text.replace("&", ";").split(";"):
        name, _, value = part.partition("=")
        if name.strip():
            out[name.strip()] = value.strip()
    return out


def reply(data: dict[str, Any]) -> bytes:
    return json.dumps(data, allow_nan=False).encode()


def error_reply(error: QueryError, config: LearnerConfig, sessions: list[str]) -> bytes:
    """{"error", "service", "session", "sessions"}: sessions, the live ones."""
    return reply({"error": error.reason, "service": config.service, "session": error.session,
                  "sessions": sessions})


def model_reply(s: LearnerSession, config: LearnerConfig) -> bytes:
    """The session's latest ModelUpdated, as published; for a session read from the archive,
    its model as a ModelUpdated(cause="restore") that was never published."""
    if s.last_model is not None:
        return encode(s.last_model)
    if s.actions == 0 and s.demos_ended == 0:
        raise QueryError(f"session {s.name!r} has no model update yet (no action observed)",
                         s.name)
    return encode(ModelUpdated(session=s.name, seq=0, stamp_ns=now_ns(),
                               publisher=config.service, **s.model_fields("restore")))


def explain_reply(s: LearnerSession, config: LearnerConfig) -> bytes:
    """{"session", "text", "lines"}: what the model says, in plain English."""
    lines = explain_lines(s.task, s.learner.model, s.counts)
    return reply({"session": s.name, "text": " ".join(lines), "lines": lines})


def session_reply(s: LearnerSession, config: LearnerConfig) -> bytes:
    """Where the session stands (LearnerSession.describe), with its pending QuestionAsked
    and its last TurnEnded as published (JSON objects, or null)."""
    question = s.last_question
    if s.pending is None or question is None or question.question_id != s.pending.question_id:
        question = None
    return reply({
        **s.describe(),
        "instance": config.instance,
        "question": None if question is None else json.loads(encode(question)),
        "turn_end": None if s.last_turn_end is None else json.loads(encode(s.last_turn_end)),
    })


# rpc/<name> -> its reply, for the queries that name a session
SESSION_QUERIES: dict[str, Callable[[LearnerSession, LearnerConfig], bytes]] = {
    "model": model_reply, "explain": explain_reply, "session": session_reply,
}


def status_reply(config: LearnerConfig, task_name: str, live: list[LearnerSession], *,
                 now_s: float, uptime_s: float, rejected: int, replicas: int,
                 snapshot_failures: int, admission: dict[str, Any] | None = None,
                 malformed_queries: int = 0, redelivered: int = 0) -> bytes:
    """The learner and its live sessions; now_s: the service clock (question ages)."""
    return reply({
        "service": config.service,
        "instance": config.instance,
        "robot": config.robot,
        "task": task_name,
        "now_ns": now_ns(),  # this learner's clock, which stamps its messages
        "uptime_s": round(uptime_s, 3),
        "sessions": [
            {"session": s.name, "demo": s.demo, "step": s.step,
             "questions_asked": s.learner.questions_asked, "finished": s.finished,
             "pending": None if s.pending is None else s.pending.question_id}
            for s in live
        ],
        "questions_asked": sum(s.learner.questions_asked for s in live),
        "pending_questions": [
            {"session": s.name, "question_id": s.pending.question_id,
             "age_s": round(now_s - s.pending.asked_s, 3)}
            for s in live if s.pending is not None
        ],
        "rejected_messages": rejected,
        "new_sessions": admission or {},
        "malformed_queries": malformed_queries,
        "redelivered_after_restart": redelivered,
        "replicas": replicas,
        "snapshot_failures": snapshot_failures,
        "config": config.describe(),
    })
