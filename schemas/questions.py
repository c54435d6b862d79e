"""A question on the wire: the one codec between the core's `Question` and the messages.

The core's Question names actions by index; on the wire a question names them by the task's
action ids, in two forms:

    fields   kind, pre, post, adverb, choices: QuestionAsked's (and the learner's snapshot
             of its pending question); a field the kind does not take is None (choices [])
    key      "FFQ:ham>cheese:always", "SDQ:>bread|butter", "FHQ:ham>cheese": a pool
             question's name (QuestionScore.question_id), "" for the pre of a start question

`WireQuestion` is the tagged union of the kinds in action ids: the paper's six (method §2)
and the "how often?" questions FHQ and SHQ (docs/learning.md, "The vocabulary"), added
later: recordings made before them hold none. Every reader and writer goes through it:

    w = to_wire(task, q)                  # core Question -> WireQuestion
    fields_of(w), key_of(w)               # -> the message's fields, the pool's key
    w = from_fields(m.kind, m.pre, m.post, m.adverb, m.choices)
    w = from_key("FFQ:ham>cheese:always")
    q = from_wire(task, w)                # -> core Question; ValueError if it does not fit

and, in one call, `question_fields(task, q)`, `question_key(task, q)` and
`read_question(task, m)` (anything with the five fields: a QuestionAsked, a pending state).
Each ValueError says what is wrong: the field, the action, the adverb.
"""

from __future__ import annotations

from typing import Annotated, Any, Protocol

import msgspec
from taskpref.services.core.questions import Kind, Question
from taskpref.services.core.task import Task

__all__ = [
    "WireQuestion",
    "PFQ",
    "FFQ",
    "SFQ",
    "PDQ",
    "FDQ",
    "SDQ",
    "FHQ",
    "SHQ",
    "KINDS",
    "to_wire",
    "from_wire",
    "fields_of",
    "from_fields",
    "key_of",
    "from_key",
    "question_fields",
    "question_key",
    "read_question",
]

Name = Annotated[str, msgspec.Meta(min_length=1, max_length=200)]


class _Question(msgspec.Struct, frozen=True, kw_only=True, tag_field="kind"):
    """One question in action ids; `kind` is its tag."""

    @property
    def kind(self) -> str:
        return self.__struct_config__.tag


class _Frequency(_Question, frozen=True, kw_only=True):
    """'Do you <adverb> <post>?': after pre (FFQ, PFQ) or at the start (SFQ)."""

    post: Name
    adverb: Name


class _Choice(_Question, frozen=True, kw_only=True):
    """'Do you prefer <c1> or <c2>?' after pre (FDQ, PDQ) or at the start (SDQ)."""

    choices: tuple[Name, Name]


class _Level(_Question, frozen=True, kw_only=True):
    """'How often do you <post>?': after pre (FHQ) or at the start (SHQ)."""

    post: Name


class PFQ(_Frequency, tag="PFQ"):
    pre: Name


class FFQ(_Frequency, tag="FFQ"):
    pre: Name


class SFQ(_Frequency, tag="SFQ"):
    pass


class PDQ(_Choice, tag="PDQ"):
    pre: Name


class FDQ(_Choice, tag="FDQ"):
    pre: Name


class SDQ(_Choice, tag="SDQ"):
    pass


class FHQ(_Level, tag="FHQ"):
    pre: Name


class SHQ(_Level, tag="SHQ"):
    pass


WireQuestion = PFQ | FFQ | SFQ | PDQ | FDQ | SDQ | FHQ | SHQ
KINDS: dict[str, type[_Question]] = {c.__struct_config__.tag: c
                                     for c in (PFQ, FFQ, SFQ, PDQ, FDQ, SDQ, FHQ, SHQ)}
_FIELDS = ("pre", "post", "adverb", "choices")


# -- the core's Question and back ------------------------------------------------------------


def to_wire(task: Task, q: Question) -> WireQuestion:
    """The question in the task's action ids."""
    ids = task.ids
    cls = KINDS[str(q.kind)]
    given: dict[str, Any] = {} if q.pre is None else {"pre": ids[q.pre]}
    if q.is_frequency:
        return cls(**given, post=ids[q.post], adverb=q.adverb)
    if q.is_level:
        return cls(**given, post=ids[q.post])
    return cls(**given, choices=(ids[q.choices[0]], ids[q.choices[1]]))


def from_wire(task: Task, w: WireQuestion) -> Question:
    """The core Question of `w`; ValueError names an action or adverb the task lacks."""

    def index(name: str, action: str) -> int:
        try:
            return task.index(action)
        except KeyError as exc:
            raise ValueError(f"{name}: {exc.args[0]}") from None

    kind = Kind(w.kind)
    pre = None if isinstance(w, SFQ | SDQ | SHQ) else index("pre", w.pre)
    if isinstance(w, _Level):
        return Question(kind, pre=pre, post=index("post", w.post))
    if isinstance(w, _Frequency):
        if w.adverb not in task.adverbs:
            raise ValueError(f"adverb {w.adverb!r} is not one of {', '.join(task.adverbs)}")
        return Question(kind, pre=pre, post=index("post", w.post), adverb=w.adverb)
    c1, c2 = (index(f"choices[{n}]", c) for n, c in enumerate(w.choices))
    return Question(kind, pre=pre, choices=(c1, c2))


# -- the message's fields ----------------------------------------------------------------------


def fields_of(w: WireQuestion) -> dict[str, Any]:
    """kind, pre, post, adverb, choices as QuestionAsked carries them."""
    return {"kind": w.kind, "pre": getattr(w, "pre", None), "post": getattr(w, "post", None),
            "adverb": getattr(w, "adverb", None), "choices": list(getattr(w, "choices", ()))}


def from_fields(kind: str, pre: str | None, post: str | None, adverb: str | None,
                choices: list[str] | tuple[str, ...] = ()) -> WireQuestion:
    """The question a message's fields describe; ValueError names the field that does not
    fit the kind (one it needs and lacks, one it does not take)."""
    cls = KINDS.get(kind)
    if cls is None:
        raise ValueError(f"unknown question kind {kind!r}; one of {', '.join(KINDS)}")
    given = {"pre": pre, "post": post, "adverb": adverb, "choices": list(choices) or None}
    takes = cls.__struct_fields__
    for name in _FIELDS:
        value = given[name]
        if name in takes and value is None:
            raise ValueError(f"{kind} needs {name}")
        if name not in takes and value is not None:
            raise ValueError(f"{kind} takes no {name}, got {value!r}")
    if "choices" in takes:
        if len(given["choices"]) != 2:
            raise ValueError(f"{kind} needs 2 choices, got {len(given['choices'])}")
        c1, c2 = given["choices"]
        if c1 == c2:
            raise ValueError(f"{kind} needs 2 different choices, got {c1!r} twice")
        given["choices"] = (c1, c2)
    return cls(**{name: given[name] for name in takes})


# -- a pool question's key --------------------------------------------------------------------


def key_of(w: WireQuestion) -> str:
    """The pool's name of a question: "FFQ:ham>cheese:always", "SDQ:>bread|butter",
    "FHQ:ham>cheese"."""
    pre = getattr(w, "pre", "")
    if isinstance(w, _Level):
        return f"{w.kind}:{pre}>{w.post}"
    if isinstance(w, _Frequency):
        return f"{w.kind}:{pre}>{w.post}:{w.adverb}"
    return f"{w.kind}:{pre}>{w.choices[0]}|{w.choices[1]}"


def from_key(key: str) -> WireQuestion:
    """The question a pool key names; ValueError says what is wrong with it."""
    kind, _, rest = key.partition(":")
    pre, arrow, rest = rest.partition(">")
    cls = KINDS.get(kind)
    try:
        if cls is None or not arrow:
            raise ValueError("not KIND:pre>post:adverb, KIND:pre>choice|choice or KIND:pre>post")
        if issubclass(cls, _Level):
            if ":" in rest:
                raise ValueError(f"{kind} takes no adverb, got {rest!r} after '>'")
            return from_fields(kind, pre or None, rest or None, None)
        if issubclass(cls, _Frequency):
            post, colon, adverb = rest.partition(":")
            if not colon:
                raise ValueError(f"{kind} needs post:adverb after '>'")
            return from_fields(kind, pre or None, post or None, adverb or None)
        c1, bar, c2 = rest.partition("|")
        if not bar:
            raise ValueError(f"{kind} needs choice|choice after '>'")
        return from_fields(kind, pre or None, None, None, [c1, c2])
    except ValueError as exc:
        raise ValueError(f"question key {key!r}: {exc}") from None


# -- in one call -------------------------------------------------------------------------------


class HasQuestionFields(Protocol):
    kind: str
    pre: str | None
    post: str | None
    adverb: str | None
    choices: list[str]


def question_fields(task: Task, q: Question) -> dict[str, Any]:
    """A core Question as QuestionAsked's fields (kind, pre, post, adverb, choices)."""
    return fields_of(to_wire(task, q))


def question_key(task: Task, q: Question) -> str:
    """A core Question's pool key."""
    return key_of(to_wire(task, q))


def read_question(task: Task, m: HasQuestionFields) -> Question:
    """The core Question of a message's fields; ValueError says what does not fit."""
    return from_wire(task, from_fields(m.kind, m.pre, m.post, m.adverb, m.choices))
