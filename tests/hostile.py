"""Payloads no service may take, by kind, for tests/test_boundary.py and tests/test_fuzz.py.

Every payload here is invalid by construction, whatever the channel: bytes that are not
JSON, strict prefixes of a JSON object, arrays or objects nested 100,000 deep, payloads over
the default size limit, valid messages with one field of the wrong type, sequence numbers
and stamps outside their bounds, a message of another channel's type. So each must be
refused, and reported once by every service that reports on that key.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator

import numpy as np
from taskpref.schemas.messages import (
    MAX_SEQ,
    ActionObserved,
    ActionRetracted,
    AnswerGiven,
    AnswerOption,
    DemoEnded,
    DemoStarted,
    ErrorReported,
    Message,
    ModelUpdated,
    NoQuestion,
    QuestionAsked,
    QuestionExpired,
    SessionConfigured,
    SessionEnded,
    SessionMeta,
    TurnEnded,
    Utterance,
    encode,
)
from taskpref.services.kit.boundary import DEFAULT_MAX_PAYLOAD

DEPTH = 100_000
NESTED = (
    b"[" * DEPTH + b"]" * DEPTH,
    b'{"a":' * DEPTH + b"1" + b"}" * DEPTH,
    b'{"type":"action_observed","session":"x","seq":0,"stamp_ns":0,"demo":0,"step":0,'
    b'"action":' + b"[" * DEPTH + b"]" * DEPTH + b"}",
)
# Sequence numbers and stamps a schema must refuse (JSON numbers, as text).
BAD_SEQS = (b"-1", str(MAX_SEQ + 1).encode(), str(2**63).encode(), str(2**64).encode(),
            str(10**18).encode(), str(10**40).encode(), b"1e400", b"-1e400", b"NaN",
            b"Infinity", b"1.5", b'"0"', b"null", b"true", b"[]", b"{}")
BAD_STAMPS = (b"-1", str(2**63).encode(), str(2**64).encode(), b"1e30", b"NaN")


def valid_examples(session: str) -> dict[str, list[Message]]:
    """Valid messages of each channel a service takes (what the hostile ones start from;
    the recorder's own gap records are not published)."""
    common = dict(session=session, seq=0, stamp_ns=1)
    options = [AnswerOption(answer="yes", text="Yes"), AnswerOption(answer="no", text="No")]
    k = 2
    return {
        "demo": [DemoStarted(**common, demo=0), DemoEnded(**common, demo=0, actions=3),
                 SessionEnded(**common, demos=1)],
        "action": [ActionObserved(**common, demo=0, step=0, action="bread"),
                   ActionRetracted(**common, demo=0, step=0, action="bread")],
        "answer": [AnswerGiven(**common, question_id="q1", answer="yes")],
        "question": [QuestionAsked(**common, question_id="q1", demo=0, step=0, kind="PFQ",
                                   text="After bread, do you always add butter?",
                                   options=options, pre="bread", post="butter"),
                     NoQuestion(**common, demo=0, step=1, reason="threshold", best_score=0.1,
                                tau=-0.02),
                     QuestionExpired(**common, question_id="q1", reason="timeout"),
                     TurnEnded(**common, demo=0, step=0, outcome="answered", question_id="q1",
                               answer="yes", expected=True)],
        "model": [ModelUpdated(**common, cause="action", demo=0, step=0,
                               actions=["bread", "butter"], start_alpha=[1.0] * k,
                               transition_alpha=[[1.0] * k] * k, start_mean=[0.5] * k,
                               transition_mean=[[0.5] * k] * k, start_entropy=0.7,
                               row_entropy=[0.7] * k, total_entropy=2.1,
                               questions_asked=0)],
        "speech": [Utterance(**common, text="Hello", role="info")],
        "error": [ErrorReported(**common, service="x", key="k", reason="r")],
        "config": [SessionConfigured(**common, service="learner", config={},
                                     config_fingerprint="f", task="t",
                                     task_fingerprint="g")],
        "meta": [SessionMeta(**common, study="st", participant="p01", condition="c1",
                             position=0, condition_order=["c1", "c2"], strategy="T",
                             task="sandwich", demos=3, consent="virtual", tau=-0.29, virtual=True,
                             user="classic", seed=1)],
    }


def _with_number(payload: bytes, field: str, value: bytes) -> bytes:
    """`payload` with the integer value of `field` replaced by the raw JSON `value`."""
    out, n = re.subn(rb'"' + field.encode() + rb'":\d+', b'"' + field.encode() + b'":' + value,
                     payload, count=1)
    assert n == 1, (field, payload)
    return out


def hostile(channel: str, session: str, n: int, rng: np.random.Generator, *,
            oversized: int = 2, nested: int = 3) -> Iterator[tuple[str, bytes]]:
    """`n` invalid payloads for `channel` of `session`, as (kind, payload), kinds mixed.

    `oversized` of them are just over the default size limit (10 MB and one byte over),
    `nested` of each deep nesting; the rest cycle through random bytes, truncations, wrong
    types, bad sequence numbers and stamps, and messages of another channel.
    """
    examples = valid_examples(session)
    own = [encode(m) for m in examples[channel]]
    others = [encode(m) for c, ms in examples.items() if not _fits(c, channel) for m in ms]
    sent = 0
    for size in (10_000_000, DEFAULT_MAX_PAYLOAD + 1)[:oversized]:
        sent += 1
        yield "oversized", b'{"pad":"' + b"x" * (size - 10) + b'"}'
    for payload in NESTED[:nested]:
        sent += 1
        yield "nested", payload
    makers = (_random_bytes, _truncated, _wrong_type, _bad_seq, _bad_stamp, _other_type)
    i = 0
    while sent < n:
        kind, payload = makers[i % len(makers)](rng, own, others)
        i += 1
        sent += 1
        yield kind, payload


def _fits(other: str, channel: str) -> bool:
    """Whether messages of channel `other` decode on `channel` (only the same channel)."""
    return other == channel


def _random_bytes(rng, own, others) -> tuple[str, bytes]:
    size = int(rng.integers(0, 200))
    data = rng.integers(0, 256, size=size, dtype=np.uint8).tobytes()
    if data.lstrip()[:1] in (b"{",):  # keep it from being a JSON object by chance
        data = b"\x00" + data
    return "random", data


def _truncated(rng, own, others) -> tuple[str, bytes]:
    payload = own[int(rng.integers(len(own)))]
    return "truncated", payload[: int(rng.integers(0, len(payload)))]


# JSON values of another type than a field's value, by the type of that value (a float
# field takes an integer, so integers are not among the wrong values for floats).
_WRONG = {
    str: ("true", "1", "1.5", "[]", "{}", "[1,2]"),
    int: ('"x"', "true", "1.5", "[]", "{}"),
    float: ('"x"', "true", "[]", "{}"),
    bool: ('"x"', "1", "[]", "{}"),
    list: ('"x"', "1", "true", "{}"),
    dict: ('"x"', "1", "true", "[]"),
}


def _wrong_type(rng, own, others) -> tuple[str, bytes]:
    """A valid message with one field's value of another JSON type (fields that are null,
    whose type the value does not tell, are left alone)."""
    payload = own[int(rng.integers(len(own)))]
    fields = {f: v for f, v in json.loads(payload).items() if f != "type" and v is not None}
    field = list(fields)[int(rng.integers(len(fields)))]
    choices = _WRONG[type(fields[field])]
    value = choices[int(rng.integers(len(choices)))]
    changed = {f: (json.loads(value) if f == field else v)
               for f, v in json.loads(payload).items()}
    return "wrong_type", json.dumps(changed, separators=(",", ":")).encode()


def _bad_seq(rng, own, others) -> tuple[str, bytes]:
    payload = own[int(rng.integers(len(own)))]
    return "seq", _with_number(payload, "seq", BAD_SEQS[int(rng.integers(len(BAD_SEQS)))])


def _bad_stamp(rng, own, others) -> tuple[str, bytes]:
    payload = own[int(rng.integers(len(own)))]
    return "stamp", _with_number(payload, "stamp_ns",
                                 BAD_STAMPS[int(rng.integers(len(BAD_STAMPS)))])


def _other_type(rng, own, others) -> tuple[str, bytes]:
    return "other_type", others[int(rng.integers(len(others)))]
