"""The virtual-user files (a recipe of steps, or a recorded population of people): TOML,
decoded into the msgspec Structs below (`UserFile`, `RecordedUserFile`), checked against
the task they are of, then converted into the simulation's `VirtualUser` or `RecordedUser`.
Every problem is a FileFormatError (schemas/file_errors.py).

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
from collections.abc import Iterable
from typing import Annotated

from msgspec import Meta
from taskpref.services.core.task import Task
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

from .file_errors import FileFormatError, Spec, StrPath, decode, read
from .task_file import ActionId, Probability, Text, Weight, unknown_action

__all__ = ["UserFile", "RecordedUserFile", "load_user", "load_users", "parse_user"]


class DoSpec(Spec, tag_field="kind", tag="do"):
    action: ActionId


class MaybeSpec(Spec, tag_field="kind", tag="maybe"):
    action: ActionId
    p: Probability


class OneOfSpec(Spec, tag_field="kind", tag="one_of"):
    actions: Annotated[list[ActionId], Meta(min_length=1)]
    weights: list[Weight] | None = None
    p: Probability = 1.0


class AnyOrderSpec(Spec, tag_field="kind", tag="any_order"):
    actions: Annotated[list[ActionId], Meta(min_length=1)]
    p: list[Probability] | None = None


StepSpec = DoSpec | MaybeSpec | OneOfSpec | AnyOrderSpec


class UserFile(Spec):
    name: Text
    steps: Annotated[list[StepSpec], Meta(min_length=1)]
    description: str = ""
    task: Text | None = None


class PersonSpec(Spec):
    person: Text
    order: Annotated[list[ActionId], Meta(min_length=1)]
    sources: list[str] = []


class RecordedUserFile(Spec):
    name: Text
    people: Annotated[list[PersonSpec], Meta(min_length=1)]
    description: str = ""
    task: Text | None = None
    # key -> string or list of strings; kept as provenance, not interpreted.
    provenance: dict[str, str | list[str]] = {}




def load_user(path: StrPath, task: Task) -> User:
    """Read, validate and convert a virtual-user file for `task`."""
    return parse_user(read(path), task, path=path)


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


def parse_user(data: bytes | str, task: Task, *, path: StrPath = "<string>") -> User:
    """A virtual or recorded user of `task` from TOML text; `path` only for error messages."""
    raw = decode(data, dict, path)
    if "people" in raw:
        return _recorded_user(decode(data, RecordedUserFile, path), task, path)
    spec = decode(data, UserFile, path)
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
                raise FileFormatError(path, where, unknown_action(a, task.ids))
            if a == task.end_action:
                raise FileFormatError(path, where, f"the end action {a!r} is appended to every"
                                      " order; expected it not to be recorded")
    provenance = tuple((k, v if isinstance(v, str) else ", ".join(v))
                       for k, v in spec.provenance.items())
    return RecordedUser(name=spec.name, people=tuple(p.person for p in spec.people),
                        orders=tuple(tuple(p.order) for p in spec.people),
                        description=spec.description, provenance=provenance)


def _step(spec: StepSpec, n: int, task: Task, n_steps: int, path: StrPath) -> Step:
    where = f"$.steps[{n}]"
    ids = task.ids
    if isinstance(spec, DoSpec | MaybeSpec):
        located = [(f"{where}.action", spec.action)]
    else:
        located = [(f"{where}.actions[{i}]", a) for i, a in enumerate(spec.actions)]
    for at, action in located:
        if action not in ids:
            raise FileFormatError(path, at, unknown_action(action, ids))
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
