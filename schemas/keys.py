"""Key expressions: the public contract between taskpref's services and everything else.

    taskpref/<robot>/<session>/demo       DemoStarted | DemoEnded | SessionEnded
    taskpref/<robot>/<session>/action     ActionObserved
    taskpref/<robot>/<session>/question   QuestionAsked | NoQuestion | QuestionExpired
                                          | TurnEnded
    taskpref/<robot>/<session>/answer     AnswerGiven
    taskpref/<robot>/<session>/speech     Utterance
    taskpref/<robot>/<session>/model      ModelUpdated
    taskpref/<robot>/<session>/error      ErrorReported
    taskpref/<robot>/<session>/config     SessionConfigured
    taskpref/<robot>/<session>/gap        RecordingGap          (in recordings only)
    taskpref/<robot>/<session>/meta       SessionMeta
    taskpref/<robot>/<session>/observed   an action id, bare UTF-8 text (`capture --source
                                          zenoh` takes it)
    taskpref/<robot>/<session>/replied    an answer id, bare UTF-8 text (`dialogue
                                          --answerer zenoh` takes it)
    taskpref/<robot>/rpc/model            query: the current model of a session (JSON)
    taskpref/<robot>/rpc/explain          query: "what have you learned?" in English
    taskpref/<robot>/rpc/status           query: a service's status
    taskpref/<robot>/rpc/session          query: where a session is (its turn, what was taken)
    taskpref/<robot>/rpc/recorded         query: what a recorder holds of a session
    taskpref/<robot>/rpc/replica          query: a learner's session state, told to the
                                          other learners (services/learner/replicas.py)
    taskpref/<robot>/alive/<service>      liveliness tokens

Who publishes, subscribes to, serves and asks which: schemas/topology.py.
The two input keys (`INPUTS`) carry no message: another program puts the bare id there, and
the capture or the dialogue turns it into the session's messages (docs/robots.md).
Robot and session names are single key chunks: letters, digits, "_", "-" and ".".
Queries take the session as the selector parameter `session=<name>`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import msgspec

from .messages import (
    ActionObserved,
    ActionRetracted,
    AnswerGiven,
    DemoEnded,
    DemoStarted,
    ErrorReported,
    Message,
    ModelUpdated,
    NoQuestion,
    QuestionAsked,
    QuestionExpired,
    RecordingGap,
    SessionConfigured,
    SessionEnded,
    SessionMeta,
    TurnEnded,
    Utterance,
)

__all__ = [
    "ROOT",
    "CHANNELS",
    "MESSAGES_BY_CHANNEL",
    "UNKNOWN_SESSION",
    "INPUTS",
    "SessionKeys",
    "channel_key",
    "parse_channel_key",
    "input_key",
    "parse_input_key",
    "rpc_key",
    "alive_key",
    "decoder_for",
    "check_name",
]

ROOT = "taskpref"

MESSAGES_BY_CHANNEL: dict[str, tuple[type[Message], ...]] = {
    "demo": (DemoStarted, DemoEnded, SessionEnded),
    "action": (ActionObserved, ActionRetracted),
    "question": (QuestionAsked, NoQuestion, QuestionExpired, TurnEnded),
    "answer": (AnswerGiven,),
    "speech": (Utterance,),
    "model": (ModelUpdated,),
    "error": (ErrorReported,),
    "config": (SessionConfigured,),
    "gap": (RecordingGap,),
    "meta": (SessionMeta,),
}
CHANNELS = tuple(MESSAGES_BY_CHANNEL)
# The session chunk of what belongs to no known session (errors about unparsable keys, ...).
UNKNOWN_SESSION = "unknown"
RPCS = ("model", "explain", "status", "session", "recorded", "replica", "undo")
# Keys where another program puts a bare id (UTF-8 text, no message): an action observed,
# an answer heard (docs/robots.md).
INPUTS = ("observed", "replied")

_NAME = re.compile(r"^[A-Za-z0-9_.\-]{1,100}$")


def check_name(kind: str, name: str) -> str:
    """A robot, session or service name fit for one key chunk; ValueError otherwise."""
    if not _NAME.match(name) or name in (".", ".."):
        raise ValueError(
            f"{kind} name {name!r} must be 1-100 letters, digits, '_', '-' or '.'"
            " (it becomes one chunk of a key expression)"
        )
    return name


def channel_key(robot: str, session: str, channel: str) -> str:
    """taskpref/<robot>/<session>/<channel>; `session` may be "*" to subscribe to all."""
    if channel not in MESSAGES_BY_CHANNEL:
        raise ValueError(f"unknown channel {channel!r}; known: {', '.join(CHANNELS)}")
    check_name("robot", robot)
    if session != "*":
        check_name("session", session)
    return f"{ROOT}/{robot}/{session}/{channel}"


def parse_channel_key(key: str) -> tuple[str, str, str]:
    """(robot, session, channel) of a concrete channel key; ValueError names what is wrong."""
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != ROOT or parts[3] not in MESSAGES_BY_CHANNEL:
        raise ValueError(
            f"{key!r} is not a taskpref channel key ({ROOT}/<robot>/<session>/<channel>)"
        )
    return check_name("robot", parts[1]), check_name("session", parts[2]), parts[3]


def input_key(robot: str, session: str, name: str) -> str:
    """taskpref/<robot>/<session>/<input> (INPUTS); `session` may be "*" to subscribe to all."""
    if name not in INPUTS:
        raise ValueError(f"unknown input {name!r}; known: {', '.join(INPUTS)}")
    check_name("robot", robot)
    if session != "*":
        check_name("session", session)
    return f"{ROOT}/{robot}/{session}/{name}"


def parse_input_key(key: str) -> tuple[str, str, str]:
    """(robot, session, input) of a concrete input key; ValueError names what is wrong."""
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != ROOT or parts[3] not in INPUTS:
        raise ValueError(f"{key!r} is not a taskpref input key ({ROOT}/<robot>/<session>/"
                         f"{'|'.join(INPUTS)})")
    return check_name("robot", parts[1]), check_name("session", parts[2]), parts[3]


def rpc_key(robot: str, name: str) -> str:
    if name not in RPCS:
        raise ValueError(f"unknown query {name!r}; known: {', '.join(RPCS)}")
    return f"{ROOT}/{check_name('robot', robot)}/rpc/{name}"


def alive_key(robot: str, service: str) -> str:
    """taskpref/<robot>/alive/<service>; `service` may be "*" to watch all."""
    if service != "*":
        check_name("service", service)
    return f"{ROOT}/{check_name('robot', robot)}/alive/{service}"


@dataclass(frozen=True)
class SessionKeys:
    """Every channel key (and input key) of one robot's session."""

    robot: str
    session: str

    def __post_init__(self):
        check_name("robot", self.robot)
        check_name("session", self.session)

    def __getattr__(self, channel: str) -> str:
        if channel in MESSAGES_BY_CHANNEL:
            return channel_key(self.robot, self.session, channel)
        if channel in INPUTS:
            return input_key(self.robot, self.session, channel)
        raise AttributeError(channel)


_DECODERS: dict[str, msgspec.json.Decoder] = {}


def decoder_for(channel: str) -> msgspec.json.Decoder:
    """The one typed decoder of a channel: the union of its messages, built once."""
    if channel not in _DECODERS:
        types = MESSAGES_BY_CHANNEL[channel]
        union = types[0] if len(types) == 1 else _union(types)
        _DECODERS[channel] = msgspec.json.Decoder(union)
    return _DECODERS[channel]


def _union(types: tuple[type, ...]):
    out = types[0]
    for t in types[1:]:
        out = out | t
    return out
