"""The learner's outputs: numbered per key, written into the session's snapshot, then published.

Crash safety: every message's outputs are numbered and written into the session's snapshot
(its "outbox") before they are published. A learner killed at any point restarts in a state
that includes whatever a peer may have seen, and publishes its last outbox again (the same
bytes: a duplicate at worst, which receivers drop by its sequence number): a publication
handed to the transport is not yet on the wire, and a process killed then loses it.

    taskpref/<robot>/<session>/config     SessionConfigured, before the session's first output
    taskpref/<robot>/<session>/question   QuestionAsked, NoQuestion, QuestionExpired, TurnEnded
    taskpref/<robot>/<session>/model      ModelUpdated
    taskpref/<robot>/<session>/error      ErrorReported (outside the session's stream order)

`Outbox` numbers the outputs of every session of one learner (one MessageWriter), carries the
numbering on from a snapshot (`resume`), and closes a session's publishers when it goes.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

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
)
from taskpref.services.kit.bus import Bus, MessageWriter

from .session import LearnerSession, Out

__all__ = ["OUTPUT_CHANNELS", "Outbox"]

log = logging.getLogger("taskpref.learner")

OUTPUT_CHANNELS = ("config", "question", "model", "error")

class Outbox:
    """The output keys of a learner's sessions.

    robot, service: the keys' robot and the publisher's name.
    configured:     gives the fields of the SessionConfigured sent before a session's first
                    output (a recording of the session then says how to learn it again).
    """

    def __init__(self, bus: Bus, robot: str, service: str,
                 configured: Callable[[], dict[str, Any]]):
        self.bus = bus
        self.robot = robot
        self.service = service
        self.configured = configured
        self.writer = MessageWriter(bus, publisher=service)

    def key(self, session: str, channel: str) -> str:
        return keys.channel_key(self.robot, session, channel)

    def number(self, s: LearnerSession, out: list[Out]) -> list[tuple[str, bytes]]:
        """The outputs numbered, stamped and encoded, not published yet; SessionConfigured
        first if this process has not sent it for the session. The session keeps its last
        model, question and turn end as they will be published (for its queries)."""
        if not out:
            return []
        if not s.configured:
            out = [("config", SessionConfigured, self.configured()), *out]
            s.configured = True
        numbered: list[tuple[str, bytes]] = []
        for channel, message_type, fields in out:
            key = self.key(s.name, channel)
            is_error = message_type is ErrorReported
            if is_error:
                about = self.key(s.name, fields.pop("about"))
                fields = dict(fields, service=self.service, key=about)
                log.warning("learner: %s: %s", about, fields["reason"])
            message = self.writer.stamp(key, message_type, s.name, ordered=not is_error,
                                        **fields)
            _remember(s, message)
            numbered.append((key, encode(message)))
        return numbered

    def publish(self, numbered: list[tuple[str, bytes]]) -> None:
        """Numbered outputs (or a restored snapshot's outbox) onto the bus, in order."""
        for key, payload in numbered:
            self.bus.publish(key, payload)

    def error(self, session: str, about: str, reason: str, code: ErrorCode) -> None:
        """ErrorReported about the input key `about` on the session's error key, at once
        (a rejection changes no session: nothing to persist)."""
        self.writer.error(self.key(session, "error"), session, self.service, about, reason,
                          code)

    def sent(self, session: str) -> dict[str, int]:
        """The next sequence number of each of the session's output keys."""
        return {c: self.writer.next_seq(self.key(session, c)) for c in OUTPUT_CHANNELS}

    def next_seq(self, session: str, channel: str) -> int:
        return self.writer.next_seq(self.key(session, channel))

    def resume(self, session: str, sent: dict[str, int]) -> None:
        """Carry on a session's numbering from a snapshot's `sent` (never backwards)."""
        for channel, next_seq in sent.items():
            if channel in OUTPUT_CHANNELS:
                self.writer.resume(self.key(session, channel), next_seq)

    def close(self, session: str) -> None:
        """The session's publishers, caches and heartbeats go (it left this learner)."""
        self.bus.forget([self.key(session, c) for c in OUTPUT_CHANNELS])


def _remember(s: LearnerSession, message: Message) -> None:
    """Keep what queries answer with: the last model, question and turn end, as published."""
    if isinstance(message, ModelUpdated):
        s.last_model = message
    elif isinstance(message, QuestionAsked):
        s.last_question = message
    elif isinstance(message, TurnEnded):
        s.last_turn_end = message
