"""The wire contract: one msgspec Struct per message, JSON on the wire.

Every message carries the session it belongs to, the publisher's sequence number (0, 1, 2,
... per publishing service and key), its own timestamp in nanoseconds since the Unix epoch,
and its place in its publisher's stream: `publisher` (the publishing service), `epoch` (that
service's start, so a restarted publisher is told from the one before it) and `order` (0, 1,
2, ... over everything that publisher instance published for the session, across its keys).
Zenoh keeps each key's order only; `order` lets a consumer restore the publisher's order
across keys (services/kit/ordering.py). Each Struct is tagged (`"type": "action_observed"`,
...) so one key can carry a union of messages and a reader can tell them apart. Messages
evolve append-only: new fields get defaults, no field is removed or retyped (msgspec's
schema-evolution rules), so old readers keep decoding new messages and new readers old
recordings.

Which message travels on which key is in `taskpref.schemas.keys` (`MESSAGES_BY_CHANNEL`).
"""

from __future__ import annotations

import time
from enum import StrEnum
from typing import Annotated, Any, Literal

import msgspec

__all__ = [
    "Message",
    "Proof",
    "ErrorCode",
    "TurnOutcome",
    "DemoStarted",
    "DemoEnded",
    "ActionObserved",
    "ActionRetracted",
    "AnswerOption",
    "QuestionScore",
    "WORDED_POOL",
    "QuestionAsked",
    "NoQuestion",
    "QuestionExpired",
    "TurnEnded",
    "SessionEnded",
    "AnswerGiven",
    "Utterance",
    "ActionPrediction",
    "ModelUpdated",
    "ErrorReported",
    "SessionConfigured",
    "RecordingGap",
    "SessionMeta",
    "ALL_MESSAGES",
    "MAX_SEQ",
    "MAX_TEXT",
    "clip",
    "now_ns",
    "encode",
]

Name = Annotated[str, msgspec.Meta(min_length=1, max_length=200)]
# What a message may carry is bounded here, field by field, not only by a service's payload
# limit: what a consumer keeps of a message (a session's state, a dashboard's panels) is
# then bounded whatever the messages' sizes (docs/architecture.md, "Bad input").
Label = Annotated[str, msgspec.Meta(max_length=200)]  # a name that may be empty
MAX_TEXT = 4000
Text = Annotated[str, msgspec.Meta(max_length=MAX_TEXT)]  # a reason, a line, a key
MAX_ACTIONS = 1000  # of a task: every per-action array
MAX_FILE = 200_000  # a task's or a user's file text
# 32 bits, as an MCAP message's sequence field: a recording holds every seq as it came.
MAX_SEQ = 2**32 - 1
Seq = Annotated[int, msgspec.Meta(ge=0, le=MAX_SEQ)]
# 63 bits: an MCAP publish time (64 bits unsigned) and a numpy int64 hold every stamp.
Stamp = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1,
                                    description="nanoseconds since the Unix epoch")]
Count = Annotated[int, msgspec.Meta(ge=0)]
Positive = Annotated[float, msgspec.Meta(gt=0.0)]
Probability = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
# A turn's part of the session: after an action, or the question phase after a demonstration.
Phase = Literal["watching", "review"]
Epoch = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1, description="the publisher's start, ns")]
Order = Annotated[int, msgspec.Meta(ge=0, lt=2**32)]


def clip(text: str, limit: int = MAX_TEXT) -> str:
    """text cut to at most `limit` characters (a reason quoting a long input), said so."""
    return text if len(text) <= limit else text[:limit - 15] + " ... (clipped)"


def now_ns() -> int:
    return time.time_ns()


MAX_CERTIFICATE = 4096  # a DER certificate's bytes (ours are about 500)
MAX_SIGNATURE = 256  # an ECDSA P-256 signature's DER bytes are at most 72


class Proof(msgspec.Struct, frozen=True, kw_only=True):
    """Under the secure profile, whose stream a message is: the publisher's certificate
    (DER) and its signature of (session, publisher, epoch) made with that certificate's key
    (services/runtime/signed.py; docs/architecture.md, "Whose stream")."""

    certificate: Annotated[bytes, msgspec.Meta(max_length=MAX_CERTIFICATE)]
    signature: Annotated[bytes, msgspec.Meta(max_length=MAX_SIGNATURE)]


class Message(msgspec.Struct, frozen=True, kw_only=True, tag_field="type"):
    """Fields every message has; unknown fields (from newer writers) are ignored.

    publisher, epoch, order: the publisher's stream (see the module doc). Messages written
    before streams existed have publisher "", epoch 0 and order None: their consumers take
    them in arrival order. proof: the stream's signed epoch under the secure profile, left
    out of the encoding when there is none (so messages without one are as before).
    """

    session: Name
    seq: Seq
    stamp_ns: Stamp
    publisher: Label = ""
    epoch: Epoch = 0
    order: Order | None = None
    proof: Proof | msgspec.UnsetType = msgspec.UNSET


# -- capture ------------------------------------------------------------------------------


class DemoStarted(Message, tag="demo_started"):
    """A demonstration begins; `demo` counts demonstrations within the session from 0."""

    demo: Count


class DemoEnded(Message, tag="demo_ended"):
    demo: Count
    actions: Count = 0


class SessionEnded(Message, tag="session_ended"):
    """The capture has published every demonstration of the session (`demos` of them): the
    learner archives it and does not announce it again when it restarts."""

    demos: Count


class ActionObserved(Message, tag="action_observed"):
    """The person performed `action` (an action id of the task) as step `step` of `demo`."""

    demo: Count
    step: Count
    action: Name


class ActionRetracted(Message, tag="action_retracted"):
    """The last action, `action` as step `step` of `demo`, was a mistake: the learner takes
    it and its turn back as if it had never been observed (docs/architecture.md, "Taking an
    action back"). `by`: who said so, the person (the page's "That was a mistake") or the
    experimenter (`taskpref undo`). The capture's next action has that step again."""

    demo: Count
    step: Count
    action: Name
    by: Literal["person", "experimenter"] = "person"


# -- learner ------------------------------------------------------------------------------


class AnswerOption(msgspec.Struct, frozen=True, kw_only=True):
    """One answer a question accepts: its id on the wire and its button text."""

    answer: Name
    text: Name


# The best-scored questions of a pool that the learner words (QuestionScore.text).
WORDED_POOL = 5


class QuestionScore(msgspec.Struct, frozen=True, kw_only=True, omit_defaults=True):
    """A pool question's score (Delta H or -I; lower is better), for dashboards.

    question_id: the question's key (taskpref.schemas.questions: "FFQ:ham>cheese:always").
    text: the question as the robot would ask it, on the WORDED_POOL best (lowest) scores of
    a pool in the order of `sorted` (left out on the others, and in recordings made before it
    was published).
    """

    question_id: Name
    kind: Name
    score: float
    text: Name | None = None


class QuestionAsked(Message, tag="question_asked"):
    """The learner's question after an action.

    question_id: unique within the session; an answer names it.
    kind: PFQ | FFQ | PDQ | FDQ | SFQ | SDQ | FHQ | SHQ. pre/post/adverb/choices: method §2 and
    docs/learning.md ("The vocabulary"), in action
    ids (taskpref.schemas.questions is their one codec).
    expected: the answer the learner finds most likely (for "I knew it!" lines).
    score: the question's score under `criterion`; tau: learner T's threshold (None otherwise).
    pool: every pool question's score (empty when the learner did not score the pool).
    phase: "watching" (after the action `step`) or "review" (the question phase after
    demonstration `demo`: its turns are numbered on from the demonstration's actions,
    docs/architecture.md, "The question phase").
    """

    question_id: Name
    demo: Count
    step: Count
    kind: Literal["PFQ", "FFQ", "PDQ", "FDQ", "SFQ", "SDQ", "FHQ", "SHQ"]
    text: Name
    options: Annotated[list[AnswerOption], msgspec.Meta(max_length=64)]
    pre: Name | None = None
    post: Name | None = None
    adverb: Name | None = None
    choices: Annotated[list[Name], msgspec.Meta(max_length=64)] = []
    expected: Name | None = None
    probabilities: Annotated[dict[Name, Probability], msgspec.Meta(max_length=64)] = {}
    score: float | None = None
    tau: float | None = None
    criterion: Name = "entropy"
    pool: Annotated[list[QuestionScore], msgspec.Meta(max_length=20_000)] = []
    phase: Phase = "watching"


class NoQuestion(Message, tag="no_question"):
    """No question in this turn: `reason` is passive, threshold, end, empty_pool or (in the
    question phase) enough: the phase has asked what the learner's options allow (none when
    they allow none). In the question phase it ends the phase."""

    demo: Count
    step: Count
    reason: Literal["passive", "threshold", "end", "empty_pool", "enough"]
    line: Text | None = None
    best_score: float | None = None
    tau: float | None = None
    pool: Annotated[list[QuestionScore], msgspec.Meta(max_length=20_000)] = []
    phase: Phase = "watching"


class QuestionExpired(Message, tag="question_expired"):
    """A pending question is withdrawn: a new action came, nobody answered in time, or its
    action was taken back (retracted)."""

    question_id: Name
    reason: Literal["new_action", "timeout", "demo_ended", "retracted"]


class TurnOutcome(StrEnum):
    ANSWERED = "answered"  # asked, answered and folded into the model
    DONT_KNOW = "dont_know"  # asked, answered "I don't know": nothing changed
    NO_QUESTION = "no_question"  # nothing asked (passive, threshold, end action, empty pool)
    EXPIRED = "expired"  # asked, then withdrawn (`reason`: new_action, timeout, demo_ended)
    REFUSED = "refused"  # asked and answered, but the answer could not be folded in
    RETRACTED = "retracted"  # its action was taken back (ActionRetracted): the turn undone


# How a turn of the question phase ends when the phase goes on with its next turn (any
# other outcome ends the phase).
PHASE_GOES_ON = ("answered", "dont_know", "refused")


class TurnEnded(Message, tag="turn_ended"):
    """The learner's turn after the action `step` of `demo` is over; the last message of
    every turn. The capture waits for it before the next action; the dialogue says its
    feedback line on it.

    question_id, answer: the question of the turn and the answer taken (None if none).
    expected: whether the answer was the one the learner found most likely.
    reason: why the question expired or the answer was refused, or who took the action back.
    outcome "retracted": the turn of the action `step` of `demo` is undone (its question
    withdrawn, its answer taken back); it ends the retraction, as the capture waits for.
    phase "review": a turn of the question phase after demonstration `demo`; one that is
    "no_question" or "expired" ends the phase (docs/architecture.md, "The question phase").
    """

    demo: Count
    step: Count
    outcome: Literal["answered", "dont_know", "no_question", "expired", "refused", "retracted"]
    question_id: Name | None = None
    answer: Name | None = None
    expected: bool | None = None
    reason: Text | None = None
    phase: Phase = "watching"


class ActionPrediction(msgspec.Struct, frozen=True, kw_only=True):
    """How the model before an action foresaw it (the learning core's prediction module).

    previous: the action before (None at a demonstration's start: pi); observed: the action.
    predicted: the action it found most likely, with predicted_probability; observed_probability:
    what it gave the observed action; hit: predicted is the observed action and no other
    was as likely; log_loss: -ln(observed_probability) in nats.
    """

    previous: Name | None
    observed: Name
    predicted: Name
    predicted_probability: Probability
    observed_probability: Probability
    hit: bool
    log_loss: Annotated[float, msgspec.Meta(ge=0.0)]


class ModelUpdated(Message, tag="model_updated"):
    """The model after a change, in full: Dirichlet alphas, means and entropies.

    actions: the K action ids, the order of every array.
    start_alpha (K), transition_alpha (K x K): hyperparameters of pi and of the rows of T.
    cause: "action" (a counted observation), "answer" (an answer folded in), "retracted"
    (the last action and its turn taken back: the model from before it), "restore" (a
    restarted learner's announcement).
    prediction: for cause "action", how the model before the action foresaw it.
    explanation: "What have you learned?" of this model, in the learner's words (its
    rpc/explain lines; empty in recordings made before it was published).
    """

    cause: Literal["action", "answer", "restore", "retracted"]
    demo: Count
    step: Count
    actions: Annotated[list[Name], msgspec.Meta(max_length=MAX_ACTIONS)]
    start_alpha: Annotated[list[Positive], msgspec.Meta(max_length=MAX_ACTIONS)]
    transition_alpha: Annotated[list[Annotated[list[Positive], msgspec.Meta(
        max_length=MAX_ACTIONS)]], msgspec.Meta(max_length=MAX_ACTIONS)]
    start_mean: Annotated[list[Probability], msgspec.Meta(max_length=MAX_ACTIONS)]
    transition_mean: Annotated[list[Annotated[list[Probability], msgspec.Meta(
        max_length=MAX_ACTIONS)]], msgspec.Meta(max_length=MAX_ACTIONS)]
    start_entropy: float
    row_entropy: Annotated[list[float], msgspec.Meta(max_length=MAX_ACTIONS)]
    total_entropy: float
    questions_asked: Count
    question_id: Name | None = None
    answer: Name | None = None
    predicted_next: Name | None = None
    predicted_probability: Probability | None = None
    prediction: ActionPrediction | None = None
    explanation: Annotated[list[Text], msgspec.Meta(max_length=100)] = []


# -- dialogue -----------------------------------------------------------------------------


class AnswerGiven(Message, tag="answer_given"):
    """The person's answer to `question_id`: one of its options' ids, or "dont_know"."""

    question_id: Name
    answer: Name
    source: Name = "person"


class Utterance(Message, tag="utterance"):
    """What the robot says: a question, a feedback line, or a remark."""

    text: Name
    role: Literal["question", "feedback", "no_question", "summary", "info"]
    question_id: Name | None = None
    spoken: bool = False  # a player played it to an audio device (services/dialogue/speech.py)


# -- any service ---------------------------------------------------------------------------


class ErrorCode(StrEnum):
    """Why an input was rejected, for programs (ErrorReported.code); `reason` is for people."""

    MALFORMED = "malformed"  # not JSON, not a message of the channel, a field out of range
    TOO_LARGE = "too_large"  # the payload is over the service's size limit
    BAD_KEY = "bad_key"  # not a taskpref channel key, another robot, a channel not taken here
    SESSION_MISMATCH = "session_mismatch"  # the message's session is not its key's
    DUPLICATE = "duplicate"  # a sequence number already taken from that publisher
    OUT_OF_WINDOW = "out_of_window"  # a sequence number or epoch far from the stream's
    SUPERSEDED = "superseded"  # from a publisher instance that a newer one replaced
    NOT_OWNER = "not_owner"  # under a publisher's name, from another component than its own
    TOO_MANY_SESSIONS = "too_many_sessions"  # a new session over the rate new ones open at
    UNKNOWN_ACTION = "unknown_action"
    UNKNOWN_QUESTION = "unknown_question"  # an answer to a question never asked (yet)
    QUESTION_CLOSED = "question_closed"  # an answer to a question answered or expired
    INVALID_ANSWER = "invalid_answer"  # not one of the question's answers
    NOT_FOLDED_IN = "not_folded_in"  # a valid answer the model could not take in
    INVALID_QUESTION = "invalid_question"  # a question that does not fit the task
    UNANSWERABLE = "unanswerable"  # the answerer gave an answer the question does not offer
    FINISHED = "finished"  # input for a session that has ended
    NOT_RETRACTABLE = "not_retractable"  # a retraction of what is not the last action
    INTERNAL = "internal"  # a fault of the service itself; the message was dropped


class ErrorReported(Message, tag="error_reported"):
    """A service rejected an input: what it was (the key), why in English (`reason`) and as
    a code (`code`, an ErrorCode value). Nothing was changed."""

    service: Name
    key: Text
    reason: Text
    code: Label = ErrorCode.MALFORMED.value


# -- self-description of a recording --------------------------------------------------------


class SessionConfigured(Message, tag="session_configured"):
    """How a learner service learns this session, published before the session's first model.

    config: the LearnerConfig as JSON values (strategy, criterion, tau, engine, seed, ...).
    task_toml: the task file's text (None when the task was built in code); with `config`
    and the session name it is everything needed to learn the session again offline.
    versions: the learner's software versions (python, taskpref, numpy, ...).
    machine: what of the learner's machine chose its numeric kernels (cpu, blas, ...; see
    services/kit/versions.py); empty in recordings made before it was recorded.
    """

    service: Name
    config: Annotated[dict[Name, Any], msgspec.Meta(max_length=100)]
    config_fingerprint: Name
    task: Name
    task_fingerprint: Name
    task_toml: Annotated[str, msgspec.Meta(max_length=MAX_FILE)] | None = None
    versions: Annotated[dict[Name, Text], msgspec.Meta(max_length=100)] = {}
    machine: Annotated[dict[Name, Text], msgspec.Meta(max_length=100)] = {}


class RecordingGap(Message, tag="recording_gap"):
    """Written by a recorder into its file (never published): `missed` messages of `key`
    were lost in transport and could not be recovered from the publisher's cache.

    key: the key whose messages are missing, or the subscription's key expression when the
    publisher's key is not known. source: the publisher's Zenoh entity id.
    """

    key: Text
    missed: Count
    source: Label = ""


class SessionMeta(Message, tag="session_meta"):
    """Who and what a session of a study is, published by the study tool (`taskpref study`)
    as the session starts, so a recording joins the session to its participant and
    condition (`taskpref export`).

    position: the condition's place in the participant's order (from 0); condition_order:
    condition ids. strategy, tau, alternate, task: the condition as the study file says it
    (the learner's own SessionConfigured says how it was learned). consent: "given" (the
    experimenter confirmed it) or "virtual" (a virtual person stood in). user, user_toml,
    seed: the virtual person (its file's text and the seed of its draws and answers), so
    the ground truth and the KL divergence to it can be computed from the recording.
    """

    study: Name
    participant: Name
    condition: Name
    position: Count
    condition_order: Annotated[list[Name], msgspec.Meta(max_length=100)]
    strategy: Literal["P", "A", "R", "T"]
    task: Name
    demos: Count
    consent: Literal["given", "virtual"]
    tau: float | None = None
    alternate: bool = False
    notes: Text = ""
    virtual: bool = False
    user: Name | None = None
    user_toml: Annotated[str, msgspec.Meta(max_length=MAX_FILE)] | None = None
    seed: int | None = None


ALL_MESSAGES: tuple[type[Message], ...] = (
    DemoStarted,
    DemoEnded,
    ActionObserved,
    ActionRetracted,
    QuestionAsked,
    NoQuestion,
    QuestionExpired,
    TurnEnded,
    SessionEnded,
    AnswerGiven,
    Utterance,
    ModelUpdated,
    ErrorReported,
    SessionConfigured,
    RecordingGap,
    SessionMeta,
)

_ENCODER = msgspec.json.Encoder()


def encode(message: Message) -> bytes:
    """The JSON bytes of a message, as published."""
    return _ENCODER.encode(message)
