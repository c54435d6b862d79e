"""TOML files for tasks and virtual users, decoded and validated with msgspec.

Every problem in a file is a `FileFormatError` naming the file, the field as a JSON-path-like
location and what was expected, e.g.

    deploy/users/deli.toml: $.steps[1].p: Expected `float` <= 1.0, got 1.5

The files are decoded into the msgspec Structs below (`TaskFile`, `UserFile`), checked for what
msgspec cannot express (ids that must refer to actions, duplicates, lengths that must agree),
then converted into the plain core classes `Task` and `VirtualUser`, which know nothing of
msgspec.

Task file
---------
::

    name = "sandwich"                # non-empty
    description = "..."              # optional
    end_action = "serve"             # optional; must be one of the action ids

    [[actions]]                      # at least 2; ids unique, made of A-Z a-z 0-9 _ -
    id = "bread"
    label = "Bread"                  # button label / noun
    imperative = "take the bread"    # "do you always take the bread?"
    after = "taking the bread"       # "After taking the bread, ..."
    repeatable = true                # optional, default false: a person may do it more than
                                     # once in a demonstration (the learner asks nothing about
                                     # an action already done unless it is repeatable)

    [priors]                         # optional; Dirichlet hyperparameters from 1e-4 to 1000,
                                     # each row's summing to at most 10000
    default = 1.0                    # every hyperparameter not given below
    start = { bread = 5.0 }          # alpha of pi, by action id
    [priors.transitions.bread]       # alpha of row T[bread], by action id
    butter = 2.0

    [memberships]                    # optional; defaults are method §3
    adverbs = ["never", "sometimes", "always"]   # the set F, in the order offered
    [memberships.present]            # H(p) of the disambiguation questions
    center = 0.15                    # in [0, 1]
    width = 0.02                     # in (0, 1]
    [memberships.frequency.never]
    shape = "falling"                # 1 - sigmoid((p - center) / width)
    center = 0.07
    width = 0.015
    [memberships.frequency.sometimes]
    shape = "remainder"              # 1 - sum of the other adverbs, clipped to [0, 1]
    [memberships.frequency.always]
    shape = "rising"                 # sigmoid((p - center) / width)
    center = 0.85
    width = 0.025
    # also: shape = "window"  (low < high in [0, 1], width_low, width_high in (0, 1]):
    #                          rising at low times falling at high;
    #       shape = "points"  (points = [[p, m], ...], at least 2, p strictly increasing
    #                          in [0, 1], m in [0, 1]): linear interpolation.

`adverbs` defaults to ["never", "sometimes", "always"]. "never", "sometimes" and "always" take
the default shapes above (method §3) when `[memberships.frequency.<adverb>]` is absent; any
other adverb needs its table. A "remainder" adverb is 1 minus all non-remainder adverbs.
Without `[memberships]` the memberships are exactly `Memberships.default()`.

Virtual-user file
-----------------
::

    name = "classic"                 # non-empty; unique among the users loaded together
    description = "..."              # optional
    task = "sandwich"                # optional; when given must equal the task's name

    [[steps]]                        # at least one step
    kind = "do"                      # always performed
    action = "bread"

    [[steps]]
    kind = "maybe"                   # performed with probability p
    action = "tomato"
    p = 0.3

    [[steps]]
    kind = "one_of"                  # one of the alternatives
    actions = ["ham", "salami"]
    weights = [0.7, 0.3]             # optional, >= 0 with a positive sum, default uniform
    p = 1.0                          # optional: probability the step happens at all

    [[steps]]
    kind = "any_order"               # each included with its probability, in random order
    actions = ["cheese", "lettuce"]
    p = [1.0, 0.5]                   # optional inclusion probabilities, default all 1

The task's end action may appear only in the last step and never in an `any_order` step (a
demonstration ends at the end action, which is appended when the recipe does not end with it).

Recorded-user file
------------------
A population of real people instead of a recipe: a demonstration is one person's recorded
order, drawn at random (deploy/datasets/, written by tools/dev/derive_breakfast.py)::

    name = "breakfast-tea"           # non-empty
    task = "breakfast-tea"           # optional; when given must equal the task's name
    description = "..."              # optional

    [provenance]                     # optional; string values (lists are joined), kept as is
    repository = "https://github.com/..."
    commit = "0f24b90..."

    [[people]]                       # at least one
    person = "P03"                   # unique
    order = ["take_cup", "add_teabag", "pour_water"]   # action ids, at least one; the end
                                                       # action is appended, never recorded
    sources = ["..."]                # optional: the files the order was read from

A user file is a recorded-user file when it has `people`, else a recipe.
"""

import math
import re
import types
import typing
from collections.abc import Iterable, Sequence
from os import PathLike
from pathlib import Path
from typing import Annotated, Any

import msgspec
import msgspec.toml
import numpy as np
from msgspec import Meta, Struct
from taskpref.schemas.shipped import DEPLOY_DIR, default_task_path, default_user_paths
from taskpref.services.core.dirichlet import PRIOR_RANGE, PRIOR_ROW_TOTAL
from taskpref.services.core.memberships import (
    DEFAULT_ADVERBS,
    Falling,
    FrequencyFn,
    Memberships,
    PiecewiseLinear,
    Remainder,
    Rising,
    Window,
)
from taskpref.services.core.task import Action, Task
from taskpref.services.sim.virtual_users import (
    AnyOrder,
    Do,
    Maybe,
    OneOf,
    RecordedUser,
    Step,
    User,
    VirtualUser,
)

__all__ = [
    "FileFormatError",
    "load_task",
    "load_user",
    "load_users",
    "parse_task",
    "parse_user",
    "DEPLOY_DIR",
    "default_task_path",
    "default_user_paths",
    "TaskFile",
    "UserFile",
    "RecordedUserFile",
]

StrPath = str | PathLike[str]


class FileFormatError(ValueError):
    """A task or user file that cannot be used: `path: field: reason`.

    path:   the file as it was given.
    field:  JSON-path-like location ("$.actions[2].imperative"); "$" for the whole file.
    reason: what was expected (and what was found).
    line, column: for TOML syntax errors, as tomllib reports them; otherwise None.
    """

    def __init__(
        self,
        path: StrPath,
        field: str,
        reason: str,
        *,
        line: int | None = None,
        column: int | None = None,
    ):
        self.path = str(path)
        self.field = field
        self.reason = reason
        self.line = line
        self.column = column
        super().__init__(f"{self.path}: {field}: {reason}")

    def __reduce__(self):  # keep pickling (multiprocessing) working with keyword attributes
        return (_rebuild_error, (self.path, self.field, self.reason, self.line, self.column))


def _rebuild_error(path, field, reason, line, column) -> FileFormatError:
    return FileFormatError(path, field, reason, line=line, column=column)


# ---------------------------------------------------------------------------------------------
# Field types

ActionId = Annotated[str, Meta(pattern=r"^[A-Za-z0-9_-]+$")]
Text = Annotated[str, Meta(min_length=1)]
Probability = Annotated[float, Meta(ge=0.0, le=1.0)]
Width = Annotated[float, Meta(gt=0.0, le=1.0)]
Hyper = Annotated[float, Meta(gt=0.0)]  # finiteness is checked after decoding
Weight = Annotated[float, Meta(ge=0.0)]  # finiteness is checked after decoding


class _Spec(Struct, forbid_unknown_fields=True, frozen=True):
    """Base of every table in the files: typos are errors, not silently ignored."""


# ---------------------------------------------------------------------------------------------
# Task file


class ActionSpec(_Spec):
    id: ActionId
    label: Text
    imperative: Text
    after: Text
    repeatable: bool = False


class PriorsSpec(_Spec):
    default: Hyper = 1.0
    # action id -> Hyper; entries are converted one by one so errors name the key.
    start: dict[str, Any] = {}
    # action id -> {action id -> Hyper}; likewise.
    transitions: dict[str, Any] = {}


class PresentSpec(_Spec):
    center: Probability = 0.15
    width: Width = 0.02


class RisingSpec(_Spec, tag_field="shape", tag="rising"):
    center: Probability
    width: Width


class FallingSpec(_Spec, tag_field="shape", tag="falling"):
    center: Probability
    width: Width


class WindowSpec(_Spec, tag_field="shape", tag="window"):
    low: Probability
    high: Probability
    width_low: Width
    width_high: Width


class PointsSpec(_Spec, tag_field="shape", tag="points"):
    points: Annotated[list[tuple[Probability, Probability]], Meta(min_length=2)]


class RemainderSpec(_Spec, tag_field="shape", tag="remainder"):
    pass


ShapeSpec = RisingSpec | FallingSpec | WindowSpec | PointsSpec | RemainderSpec


class MembershipsSpec(_Spec):
    adverbs: Annotated[list[Text], Meta(min_length=1)] = msgspec.field(
        default_factory=lambda: list(DEFAULT_ADVERBS)
    )
    present: PresentSpec = msgspec.field(default_factory=PresentSpec)
    # adverb -> ShapeSpec; entries are converted one by one so errors name the adverb.
    frequency: dict[str, Any] = {}


class TaskFile(_Spec):
    name: Text
    actions: Annotated[list[ActionSpec], Meta(min_length=2)]
    description: str = ""
    end_action: ActionId | None = None
    priors: PriorsSpec = msgspec.field(default_factory=PriorsSpec)
    memberships: MembershipsSpec = msgspec.field(default_factory=MembershipsSpec)


# ---------------------------------------------------------------------------------------------
# Virtual-user file


class DoSpec(_Spec, tag_field="kind", tag="do"):
    action: ActionId


class MaybeSpec(_Spec, tag_field="kind", tag="maybe"):
    action: ActionId
    p: Probability


class OneOfSpec(_Spec, tag_field="kind", tag="one_of"):
    actions: Annotated[list[ActionId], Meta(min_length=1)]
    weights: list[Weight] | None = None
    p: Probability = 1.0


class AnyOrderSpec(_Spec, tag_field="kind", tag="any_order"):
    actions: Annotated[list[ActionId], Meta(min_length=1)]
    p: list[Probability] | None = None


StepSpec = DoSpec | MaybeSpec | OneOfSpec | AnyOrderSpec


class UserFile(_Spec):
    name: Text
    steps: Annotated[list[StepSpec], Meta(min_length=1)]
    description: str = ""
    task: Text | None = None


class PersonSpec(_Spec):
    person: Text
    order: Annotated[list[ActionId], Meta(min_length=1)]
    sources: list[str] = []


class RecordedUserFile(_Spec):
    name: Text
    people: Annotated[list[PersonSpec], Meta(min_length=1)]
    description: str = ""
    task: Text | None = None
    # key -> string or list of strings; kept as provenance, not interpreted.
    provenance: dict[str, str | list[str]] = {}


# ---------------------------------------------------------------------------------------------
# Public loaders


def load_task(path: StrPath) -> Task:
    """Read, validate and convert a task file; FileFormatError on any problem in it (a file
    that cannot be read included)."""
    return parse_task(_read(path), path=path)


def load_user(path: StrPath, task: Task) -> User:
    """Read, validate and convert a virtual-user file for `task`."""
    return parse_user(_read(path), task, path=path)


def _read(path: StrPath) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise FileFormatError(path, "$", f"cannot read: {exc.strerror or exc}") from None


def load_users(paths: Iterable[StrPath], task: Task) -> list[User]:
    """Load several users; their names must be distinct."""
    users: list[User] = []
    seen: dict[str, str] = {}
    for path in paths:
        user = load_user(path, task)
        if user.name in seen:
            raise FileFormatError(
                path, "$.name", f"expected a unique user name, {user.name!r} is also the name"
                f" of the user in {seen[user.name]}"
            )
        seen[user.name] = str(path)
        users.append(user)
    return users


def parse_task(data: bytes | str, *, path: StrPath = "<string>") -> Task:
    """A task from TOML text; `path` is only used in error messages."""
    spec = _decode(data, TaskFile, path)
    ids = _check_actions(spec, path)
    index = {a: i for i, a in enumerate(ids)}
    if spec.end_action is not None and spec.end_action not in index:
        raise FileFormatError(path, "$.end_action", _unknown_action(spec.end_action, ids))
    start, trans = _priors(spec.priors, index, path)
    memberships = _memberships(spec.memberships, path)
    try:
        return Task(
            name=spec.name,
            actions=tuple(_action(a) for a in spec.actions),
            end_action=spec.end_action,
            memberships=memberships,
            start_prior=start,
            transition_prior=trans,
            description=spec.description,
        )
    except ValueError as exc:  # last line of defence: the checks above should catch it all
        raise FileFormatError(path, "$", str(exc)) from exc


def parse_user(data: bytes | str, task: Task, *, path: StrPath = "<string>") -> User:
    """A virtual or recorded user of `task` from TOML text; `path` only for error messages."""
    raw = _decode(data, dict, path)
    if "people" in raw:
        return _recorded_user(_decode(data, RecordedUserFile, path), task, path)
    spec = _decode(data, UserFile, path)
    if spec.task is not None and spec.task != task.name:
        raise FileFormatError(
            path, "$.task", f"expected {task.name!r} (the name of the task), got {spec.task!r}"
        )
    steps = tuple(_step(s, n, task, len(spec.steps), path) for n, s in enumerate(spec.steps))
    user = VirtualUser(name=spec.name, steps=steps, description=spec.description)
    try:
        user.check(task)
    except ValueError as exc:  # last line of defence
        raise FileFormatError(path, "$.steps", str(exc)) from exc
    return user


def _recorded_user(spec: RecordedUserFile, task: Task, path: StrPath) -> RecordedUser:
    if spec.task is not None and spec.task != task.name:
        raise FileFormatError(
            path, "$.task", f"expected {task.name!r} (the name of the task), got {spec.task!r}"
        )
    seen: dict[str, int] = {}
    for n, p in enumerate(spec.people):
        if p.person in seen:
            raise FileFormatError(path, f"$.people[{n}].person",
                                  f"expected a unique person, {p.person!r} is also"
                                  f" $.people[{seen[p.person]}]")
        seen[p.person] = n
        for i, a in enumerate(p.order):
            where = f"$.people[{n}].order[{i}]"
            if a not in task.ids:
                raise FileFormatError(path, where, _unknown_action(a, task.ids))
            if a == task.end_action:
                raise FileFormatError(path, where, f"the end action {a!r} is appended to every"
                                      " order; expected it not to be recorded")
    provenance = tuple((k, v if isinstance(v, str) else ", ".join(v))
                       for k, v in spec.provenance.items())
    return RecordedUser(name=spec.name, people=tuple(p.person for p in spec.people),
                        orders=tuple(tuple(p.order) for p in spec.people),
                        description=spec.description, provenance=provenance)


# ---------------------------------------------------------------------------------------------
# Task: semantic checks and conversion


def _action(a: ActionSpec) -> Action:
    return Action(id=a.id, label=a.label, imperative=a.imperative, after=a.after,
                  repeatable=a.repeatable)


def _check_actions(spec: TaskFile, path: StrPath) -> list[str]:
    ids: list[str] = []
    first: dict[str, int] = {}
    for n, a in enumerate(spec.actions):
        if a.id in first:
            raise FileFormatError(
                path, f"$.actions[{n}].id",
                f"expected unique action ids, {a.id!r} is also $.actions[{first[a.id]}].id",
            )
        first[a.id] = n
        ids.append(a.id)
    return ids


def _unknown_action(action: str, ids: Sequence[str]) -> str:
    return f"unknown action {action!r}; expected one of: {', '.join(ids)}"


def _hyper(value: Any, where: str, path: StrPath) -> float:
    x = _convert(value, Hyper, where, path)
    if not math.isfinite(x):
        raise FileFormatError(path, where, f"expected a finite number > 0, got {x}")
    low, high = PRIOR_RANGE
    if not low <= x <= high:
        raise FileFormatError(path, where, f"expected a prior from {low:g} to {high:g} (where"
                              f" the learner's Dirichlet fit is exact), got {x:g}")
    return x


def _priors(
    spec: PriorsSpec, index: dict[str, int], path: StrPath
) -> tuple[np.ndarray, np.ndarray]:
    ids = list(index)
    k = len(ids)
    default = _hyper(spec.default, "$.priors.default", path)
    start = np.full(k, default)
    trans = np.full((k, k), default)
    for key, value in spec.start.items():
        where = f"$.priors.start{_key(key)}"
        if key not in index:
            raise FileFormatError(path, where, _unknown_action(key, ids))
        start[index[key]] = _hyper(value, where, path)
    for row, entries in spec.transitions.items():
        where = f"$.priors.transitions{_key(row)}"
        if row not in index:
            raise FileFormatError(path, where, _unknown_action(row, ids))
        entries = _convert(entries, dict[str, Any], where, path)
        for key, value in entries.items():
            at = f"{where}{_key(key)}"
            if key not in index:
                raise FileFormatError(path, at, _unknown_action(key, ids))
            trans[index[row], index[key]] = _hyper(value, at, path)
    rows = [("$.priors.start", spec.start, start)] + [
        (f"$.priors.transitions{_key(i)}", spec.transitions.get(i), trans[n])
        for n, i in enumerate(ids)]
    for where, given, row in rows:
        if row.sum() > PRIOR_ROW_TOTAL:
            raise FileFormatError(
                path, where if given else "$.priors.default",
                f"expected a row's priors to sum to at most {PRIOR_ROW_TOTAL:g} (where the"
                f" learner's Dirichlet fit is exact), {where} sums to {row.sum():g}")
    return start, trans


_DEFAULT_SHAPES: dict[str, ShapeSpec] = {
    "never": FallingSpec(center=0.07, width=0.015),
    "sometimes": RemainderSpec(),
    "always": RisingSpec(center=0.85, width=0.025),
}


def _memberships(spec: MembershipsSpec, path: StrPath) -> Memberships:
    adverbs = spec.adverbs
    first: dict[str, int] = {}
    for n, adverb in enumerate(adverbs):
        if adverb in first:
            raise FileFormatError(
                path, f"$.memberships.adverbs[{n}]",
                f"expected unique adverbs, {adverb!r} is also"
                f" $.memberships.adverbs[{first[adverb]}]",
            )
        first[adverb] = n

    shapes: dict[str, ShapeSpec] = {}
    for adverb, value in spec.frequency.items():
        where = f"$.memberships.frequency{_key(adverb)}"
        if adverb not in first:
            raise FileFormatError(
                path, where,
                f"adverb {adverb!r} is not in $.memberships.adverbs; expected one of:"
                f" {', '.join(adverbs)}",
            )
        shapes[adverb] = _check_shape(_convert(value, ShapeSpec, where, path), where, path)
    for n, adverb in enumerate(adverbs):
        if adverb not in shapes:
            if adverb not in _DEFAULT_SHAPES:
                raise FileFormatError(
                    path, f"$.memberships.frequency{_key(adverb)}",
                    f"adverb {adverb!r} ($.memberships.adverbs[{n}]) has no default shape;"
                    f" expected a [memberships.frequency.{_toml_key(adverb)}] table with"
                    f" shape = {_choices(ShapeSpec)}",
                )
            shapes[adverb] = _DEFAULT_SHAPES[adverb]

    fixed = {a: _shape_fn(s) for a, s in shapes.items() if not isinstance(s, RemainderSpec)}
    if not fixed:
        raise FileFormatError(
            path, "$.memberships.frequency",
            "expected at least one adverb whose shape is not \"remainder\"",
        )
    others = tuple(fixed[a] for a in adverbs if a in fixed)
    frequency: dict[str, FrequencyFn] = {
        a: fixed[a] if a in fixed else Remainder(others) for a in adverbs
    }
    present = Rising(spec.present.center, spec.present.width)
    return Memberships.from_shapes(frequency=frequency, present=present)


def _check_shape(shape: ShapeSpec, where: str, path: StrPath) -> ShapeSpec:
    if isinstance(shape, WindowSpec) and not shape.low < shape.high:
        raise FileFormatError(
            path, f"{where}.high", f"expected high > low ({shape.low}), got {shape.high}"
        )
    if isinstance(shape, PointsSpec):
        for n in range(1, len(shape.points)):
            if not shape.points[n][0] > shape.points[n - 1][0]:
                raise FileFormatError(
                    path, f"{where}.points[{n}][0]",
                    f"expected p strictly increasing, greater than {shape.points[n - 1][0]},"
                    f" got {shape.points[n][0]}",
                )
    return shape


def _shape_fn(shape: ShapeSpec) -> FrequencyFn:
    match shape:
        case RisingSpec(center=c, width=w):
            return Rising(c, w)
        case FallingSpec(center=c, width=w):
            return Falling(c, w)
        case WindowSpec(low=lo, high=hi, width_low=wl, width_high=wh):
            return Window(lo, hi, wl, wh)
        case PointsSpec(points=pts):
            return PiecewiseLinear(tuple((float(p), float(m)) for p, m in pts))
    raise TypeError(f"no function for shape {shape!r}")  # pragma: no cover


# ---------------------------------------------------------------------------------------------
# User: semantic checks and conversion


def _step(spec: StepSpec, n: int, task: Task, n_steps: int, path: StrPath) -> Step:
    where = f"$.steps[{n}]"
    ids = task.ids
    if isinstance(spec, DoSpec | MaybeSpec):
        located = [(f"{where}.action", spec.action)]
    else:
        located = [(f"{where}.actions[{i}]", a) for i, a in enumerate(spec.actions)]
    for at, action in located:
        if action not in ids:
            raise FileFormatError(path, at, _unknown_action(action, ids))
        if action == task.end_action and (n != n_steps - 1 or isinstance(spec, AnyOrderSpec)):
            raise FileFormatError(
                path, at,
                f"the end action {action!r} ends a demonstration; expected it only in the last"
                " step, and not in an any_order step",
            )
    match spec:
        case DoSpec(action=a):
            return Do(a)
        case MaybeSpec(action=a, p=p):
            return Maybe(a, p)
        case OneOfSpec(actions=acts, weights=w, p=p):
            if w is not None:
                if len(w) != len(acts):
                    raise FileFormatError(
                        path, f"{where}.weights",
                        f"expected {len(acts)} weights (one per action), got {len(w)}",
                    )
                if not all(math.isfinite(x) for x in w) or sum(w) <= 0:
                    raise FileFormatError(
                        path, f"{where}.weights",
                        f"expected finite weights with a positive sum, got {w}",
                    )
            return OneOf(tuple(acts), None if w is None else tuple(w), p)
        case AnyOrderSpec(actions=acts, p=ps):
            if ps is not None and len(ps) != len(acts):
                raise FileFormatError(
                    path, f"{where}.p",
                    f"expected {len(acts)} probabilities (one per action), got {len(ps)}",
                )
            return AnyOrder(tuple(acts), None if ps is None else tuple(ps))
    raise TypeError(f"no step for {spec!r}")  # pragma: no cover


# ---------------------------------------------------------------------------------------------
# Decoding and error messages

_MISSING = object()
_TOML_POSITION = re.compile(r"\(at line (\d+), column (\d+)\)")
_MSGSPEC_PATH = re.compile(r"(?s)(.*?)(?: - at `\$(.*)`)?")
_PATH_SEGMENT = re.compile(r"\.([^.\[]+)|\[(\d+|\.\.\.)\]")
_PLAIN_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_-]*")


def _decode(data: bytes | str, typ: type, path: StrPath):
    try:
        return msgspec.toml.decode(data, type=typ)
    except msgspec.ValidationError as exc:
        raw = msgspec.toml.decode(data)  # parsed fine a moment ago; only to describe the error
        raise _from_validation(exc, typ, raw, "$", path) from None
    except msgspec.DecodeError as exc:
        reason = str(exc)
        m = _TOML_POSITION.search(reason)
        line, column = (int(m.group(1)), int(m.group(2))) if m else (None, None)
        raise FileFormatError(
            path, "$", f"expected valid TOML (UTF-8): {reason}", line=line, column=column
        ) from None


def _convert(value: Any, typ: Any, where: str, path: StrPath):
    """msgspec.convert for one entry of a table keyed by ids; errors are located at `where`."""
    try:
        return msgspec.convert(value, type=typ, strict=True, str_keys=True)
    except msgspec.ValidationError as exc:
        raise _from_validation(exc, typ, value, where, path) from None


def _from_validation(
    exc: msgspec.ValidationError, typ: Any, raw: Any, prefix: str, path: StrPath
) -> FileFormatError:
    """Turn msgspec's "Expected ... - at `$.x[1].y`" into a FileFormatError on prefix + .x[1].y.

    The raw decoded document is walked along the path to say what was found and, for unknown
    or missing fields and bad tags, which fields or tags were expected.
    """
    message = str(exc)
    m = _MSGSPEC_PATH.fullmatch(message)
    reason, sub = (m.group(1), m.group(2) or "") if m else (message, "")
    segments = _segments(sub)
    field = prefix + sub
    here = _resolve_type(typ, raw, segments)
    if u := re.fullmatch(r"Object contains unknown field `(.*)`", reason):
        name = u.group(1)
        field += _key(name)
        known = _field_names(here)
        reason = f"unknown field {name!r}" + (
            f"; expected one of: {', '.join(known)}" if known else ""
        )
    elif u := re.fullmatch(r"Object missing required field `(.*)`", reason):
        name = u.group(1)
        field += _key(name)
        reason = f"missing required field {name!r}"
        if _tag_field(here) == name:
            reason += f"; expected {name} = {_choices(here)}"
    elif (
        reason.startswith("Invalid value")
        and segments
        and _tag_field(parent := _resolve_type(typ, raw, segments[:-1])) == segments[-1]
    ):
        found = _walk(raw, segments)
        reason = f"expected {segments[-1]} = {_choices(parent)}, got {_describe(found)}"
    elif ", got" not in reason and (found := _walk(raw, segments)) is not _MISSING:
        reason += f", got {_describe(found)}"
    return FileFormatError(path, field, reason)


def _segments(sub: str) -> list[str | int]:
    out: list[str | int] = []
    for m in _PATH_SEGMENT.finditer(sub):
        if m.group(1) is not None:
            out.append(m.group(1))
        else:
            out.append("..." if m.group(2) == "..." else int(m.group(2)))
    return out


def _walk(raw: Any, segments: Sequence[str | int]) -> Any:
    node = raw
    for seg in segments:
        in_list = isinstance(seg, int) and isinstance(node, list) and 0 <= seg < len(node)
        in_table = isinstance(seg, str) and isinstance(node, dict) and seg in node
        if not (in_list or in_table):
            return _MISSING
        node = node[seg]
    return node


def _strip(typ: Any) -> Any:
    """Drop Annotated and a None alternative: list[T] | None -> list[T]."""
    while True:
        if typing.get_origin(typ) is Annotated:
            typ = typing.get_args(typ)[0]
            continue
        args = typing.get_args(typ)
        if _is_union(typ) and type(None) in args:
            rest = tuple(a for a in args if a is not type(None))
            typ = rest[0] if len(rest) == 1 else typing.Union[rest]  # noqa: UP007
            continue
        return typ


def _is_union(typ: Any) -> bool:
    return typing.get_origin(typ) in (typing.Union, types.UnionType)


def _resolve_type(typ: Any, raw: Any, segments: Sequence[str | int]) -> Any:
    """The declared type at a path, choosing union members by their tag in the raw data."""
    node = raw
    for seg in [*segments, None]:
        typ = _strip(typ)
        tag_field = _tag_field(typ)
        if _is_union(typ) and tag_field is not None and isinstance(node, dict):
            for member in typing.get_args(typ):
                if member.__struct_config__.tag == node.get(tag_field):
                    typ = member
                    break
        if seg is None:
            return typ
        node = _walk(node, [seg])
        if isinstance(typ, type) and issubclass(typ, Struct):
            fields = {f.encode_name: f.type for f in msgspec.structs.fields(typ)}
            if seg not in fields:
                return Any
            typ = fields[seg]
        elif typing.get_origin(typ) in (list, tuple, dict):
            args = typing.get_args(typ)
            if typing.get_origin(typ) is tuple and isinstance(seg, int) and seg < len(args):
                typ = args[seg]
            else:
                typ = args[-1] if args else Any
        else:
            return Any
    return typ  # pragma: no cover


def _tag_field(typ: Any) -> str | None:
    typ = _strip(typ)
    members = typing.get_args(typ) if _is_union(typ) else (typ,)
    for member in members:
        if isinstance(member, type) and issubclass(member, Struct):
            tag_field = member.__struct_config__.tag_field
            if tag_field is not None:
                return tag_field
    return None


def _choices(typ: Any) -> str:
    typ = _strip(typ)
    members = typing.get_args(typ) if _is_union(typ) else (typ,)
    tags = [m.__struct_config__.tag for m in members if isinstance(m, type)]
    return " | ".join(f'"{t}"' for t in tags)


def _field_names(typ: Any) -> list[str]:
    if not (isinstance(typ, type) and issubclass(typ, Struct)):
        return []
    names = [f.encode_name for f in msgspec.structs.fields(typ)]
    tag_field = typ.__struct_config__.tag_field
    return ([tag_field] if tag_field else []) + names


def _key(key: str) -> str:
    """A table key as a path segment: .bread, or ["two words"]."""
    return f".{key}" if _PLAIN_KEY.fullmatch(key) else f"[{msgspec.json.encode(key).decode()}]"


def _toml_key(key: str) -> str:
    return key if _PLAIN_KEY.fullmatch(key) else msgspec.json.encode(key).decode()


def _describe(value: Any) -> str:
    if value is _MISSING:
        return "nothing"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict):
        return "a table"
    text = repr(value)
    if isinstance(value, list) and len(text) > 40:
        return f"an array of {len(value)}"
    return text if len(text) <= 60 else text[:57] + "..."
