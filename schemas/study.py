"""Study files (TOML): participants, conditions and how their orders are counterbalanced.

Read and checked once, at start; every problem is a `StudyFileError` naming the file, the
line (when the field is written in the file) and the field, e.g.

    study.toml:10: $.conditions[1].tau: expected no tau: it is learner T's
    threshold, and this condition's strategy is "A"

Study file
----------
Paths in the file are relative to the file; a task or a user may also be a shipped one's
name, as on the command line (`task = "sandwich"`, `user = "deli"`, schemas/shipped.py)::

    name = "paper"                   # letters, digits, "_" and "-": the sessions are named
                                     # <name>-<participant>-<condition>
    description = "..."              # optional
    title = "Teach the robot"        # optional: the page's title (`--ui`); the page shows no
                                     # session, condition or participant id
    task = "../tasks/sandwich.toml"  # optional: the conditions' task (default the shipped
                                     # sandwich task)
    demos = 3                        # optional: demonstrations per session (default 3)
    counterbalance = "latin_square"  # or "permutations": participant i takes order i modulo
                                     # the number of orders (tools/study/counterbalance.py)

    [[conditions]]                   # at least one; ids unique
    id = "threshold"                 # letters, digits, "_" and "-"
    strategy = "T"                   # P | A | R | T (the learner's --strategy)
    tau = -0.29                      # optional, strategy T only (default the learner's): a
                                     # finite number the criterion's scores can reach (at
                                     # most 0, services/core/selection.py: tau_range)
    alternate = true                 # optional: alternate FQ and DQ questions (default false)
    learner_options = "review"       # optional: default | paper | vocabulary | review (the
                                     # learner's --learner-options; default "default")
    task = "../tasks/sandwich.toml"  # optional: this condition's task (default the study's)
    explain = true                   # optional: the page offers "What have you learned?"
                                     # (default true)
    opening = "Show me how you do it."  # optional: the robot's first line on the page
                                     # (default: it promises questions unless strategy P)

    [[participants]]                 # at least one; ids unique
    id = "p01"
    user = "../users/classic.toml"   # optional: the virtual person who stands in for them
                                     # (`--virtual`); default the shipped users in turn
    seed = 1                         # optional: the seed of the virtual person's draws and
                                     # answers, and of the learner (default its index)

A participant's virtual person must be a user (or recorded-user) file of every task of the
conditions.
"""

from __future__ import annotations

import re
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from msgspec import Meta
from taskpref.services.core import DEFAULT_CRITERION, check_tau

from .file_errors import FileFormatError, Spec, decode
from .files import default_task_path, default_user_paths, load_task, load_user
from .keys import check_name
from .shipped import TASKS, USERS, Shipped

__all__ = ["StudyFileError", "Condition", "Participant", "Study", "load_study", "parse_study"]

Id = Annotated[str, Meta(pattern=r"^[A-Za-z0-9_-]+$", max_length=40)]
Words = Annotated[str, Meta(pattern=r"\S", max_length=200)]  # shown to the participant
DEFAULT_TITLE = "Teach the robot"


class StudyFileError(FileFormatError):
    """A study file that cannot be used: `path:line: field: reason` (the line when known)."""

    def __init__(self, path, field: str, reason: str, *, line: int | None = None,
                 column: int | None = None):
        super().__init__(path, field, reason, line=line, column=column)
        where = self.path if line is None else f"{self.path}:{line}"
        self.args = (f"{where}: {field}: {reason}",)

    def __str__(self) -> str:
        return self.args[0]

    def __reduce__(self):
        return (_rebuild, (self.path, self.field, self.reason, self.line, self.column))


def _rebuild(path, field, reason, line, column) -> StudyFileError:
    return StudyFileError(path, field, reason, line=line, column=column)


class ConditionSpec(Spec):
    id: Id
    strategy: Literal["P", "A", "R", "T"]
    tau: float | None = None
    alternate: bool = False
    task: str | None = None
    explain: bool = True
    opening: Words | None = None
    learner_options: Literal["default", "paper", "vocabulary", "review"] = "default"


class ParticipantSpec(Spec):
    id: Id
    user: str | None = None
    seed: Annotated[int, Meta(ge=0, le=2**32 - 1)] | None = None


class StudyFile(Spec):
    name: Id
    conditions: Annotated[list[ConditionSpec], Meta(min_length=1)]
    participants: Annotated[list[ParticipantSpec], Meta(min_length=1)]
    counterbalance: Literal["latin_square", "permutations"] = "latin_square"
    description: str = ""
    title: Words = DEFAULT_TITLE
    task: str | None = None
    demos: Annotated[int, Meta(ge=1, le=1000)] = 3


@dataclass(frozen=True)
class Condition:
    id: str
    strategy: str
    tau: float | None
    alternate: bool
    task_path: Path
    task_name: str
    explain: bool = True  # the page offers "What have you learned?"
    opening: str | None = None  # the robot's first line on the page (None: the strategy's)
    learner_options: str = "default"  # the learner's --learner-options


@dataclass(frozen=True)
class Participant:
    id: str
    user_path: Path
    user_name: str
    seed: int


@dataclass(frozen=True)
class Study:
    """A checked study file. conditions and participants in the file's order."""

    path: Path
    name: str
    description: str
    demos: int
    counterbalance: str
    conditions: tuple[Condition, ...]
    participants: tuple[Participant, ...]
    title: str = DEFAULT_TITLE

    def condition(self, condition_id: str) -> Condition:
        return next(c for c in self.conditions if c.id == condition_id)

    def participant(self, participant_id: str) -> Participant:
        return next(p for p in self.participants if p.id == participant_id)

    def session_name(self, participant: str, condition: str) -> str:
        return f"{self.name}-{participant}-{condition}"


def load_study(path: str | Path) -> Study:
    """Read and check a study file, its tasks and its participants' virtual people."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise StudyFileError(path, "$", f"cannot read the study file: {exc.strerror or exc}"
                             ) from None
    return parse_study(data, path=path)


def parse_study(data: bytes | str, *, path: str | Path = "<string>") -> Study:
    """A study from TOML text; relative paths in it are taken from `path`'s folder."""
    text = data.decode(errors="replace") if isinstance(data, bytes) else data
    located = _Locator(path, text)
    try:
        spec = decode(data, StudyFile, path)
    except FileFormatError as exc:
        raise located.error(exc.field, _with_choices(exc.field, exc.reason), line=exc.line,
                            column=exc.column) from None
    base = Path(path).parent
    _unique(located, "conditions", [c.id for c in spec.conditions])
    _unique(located, "participants", [p.id for p in spec.participants])
    default_task = (_file(located, "$.task", spec.task, base, TASKS) if spec.task
                    else default_task_path())
    conditions = []
    for n, c in enumerate(spec.conditions):
        where = f"$.conditions[{n}]"
        if c.tau is not None and c.strategy != "T":
            raise located.error(f"{where}.tau", "expected no tau: it is learner T's threshold,"
                                f" and this condition's strategy is \"{c.strategy}\"")
        if c.tau is not None:
            try:
                check_tau(c.tau, DEFAULT_CRITERION)
            except ValueError as exc:
                raise located.error(f"{where}.tau", str(exc)) from None
        task_path = (_file(located, f"{where}.task", c.task, base, TASKS) if c.task
                     else default_task)
        conditions.append(Condition(c.id, c.strategy, c.tau, c.alternate, task_path,
                                    load_task(task_path).name, c.explain, c.opening,
                                    c.learner_options))
        for p in spec.participants:
            located.check_session(f"{where}.id", spec.name, p.id, c.id)
    tasks = {c.task_path: load_task(c.task_path) for c in conditions}
    shipped = default_user_paths()
    participants = []
    for n, p in enumerate(spec.participants):
        where = f"$.participants[{n}]"
        if p.user is not None:
            user_path = _file(located, f"{where}.user", p.user, base, USERS)
        elif shipped:
            user_path = shipped[n % len(shipped)]
        else:  # pragma: no cover (the shipped users are part of the package)
            raise located.error(f"{where}.user", "expected a virtual person's file")
        user_name = ""
        for task_path, task in tasks.items():
            try:
                user_name = load_user(user_path, task).name
            except FileFormatError as exc:
                given = "its user" if p.user is not None else f"the default user {user_path}"
                raise located.error(f"{where}.user", f"{given} does not fit the task"
                                    f" {task_path}: {exc}") from None
        participants.append(Participant(p.id, user_path, user_name,
                                        n if p.seed is None else p.seed))
    return Study(Path(path), spec.name, spec.description, spec.demos, spec.counterbalance,
                 tuple(conditions), tuple(participants), spec.title)


def _with_choices(field: str, reason: str) -> str:
    """msgspec's "Invalid enum value 'X'" with the values the field takes."""
    m = re.fullmatch(r"Invalid enum value (.*?)(?:, got .*)?", reason)
    name = field.rsplit(".", 1)[-1]
    for spec in (StudyFile, ConditionSpec, ParticipantSpec):
        hints = typing.get_type_hints(spec)
        if m and typing.get_origin(hints.get(name)) is Literal:
            choices = " | ".join(f'"{c}"' for c in typing.get_args(hints[name]))
            return f"expected {name} = {choices}, got {m.group(1)}"
    return reason


def _unique(located: _Locator, table: str, ids: list[str]) -> None:
    first: dict[str, int] = {}
    for n, i in enumerate(ids):
        if i in first:
            raise located.error(f"$.{table}[{n}].id", f"expected unique ids, {i!r} is also"
                                f" $.{table}[{first[i]}].id")
        first[i] = n


def _file(located: _Locator, field: str, value: str, base: Path, kind: Shipped) -> Path:
    """A file the study names: relative to the study file, else a shipped one's name."""
    path = (Path(value) if Path(value).is_absolute() else base / value).resolve()
    if path.is_file():
        return path
    shipped = kind.path(value)
    if shipped is not None:
        return shipped.resolve()
    raise located.error(field, f"no such file: {value!r} (looked for {path}), nor a shipped"
                        f" {kind.what} (shipped: {', '.join(kind.names())})")


class _Locator:
    """Errors of one study file, with the line of the field when it is written there."""

    def __init__(self, path: str | Path, text: str):
        self.path = path
        self.lines = text.splitlines()

    def error(self, field: str, reason: str, *, line: int | None = None,
              column: int | None = None) -> StudyFileError:
        return StudyFileError(self.path, field, reason, line=line or self.line_of(field),
                              column=column)

    def check_session(self, field: str, study: str, participant: str, condition: str) -> None:
        name = f"{study}-{participant}-{condition}"
        try:
            check_name("session", name)
        except ValueError as exc:
            raise self.error(field, f"the session name {name!r} would not do: {exc}") from None

    def line_of(self, field: str) -> int | None:
        """The line (from 1) of `$.key`, `$.table[i]` or `$.table[i].key` when the file
        writes it as `key = ...` (at the top, or in the i-th `[[table]]`)."""
        m = re.fullmatch(r"\$\.([A-Za-z_][\w-]*)(?:\[(\d+)\])?(?:\.([A-Za-z_][\w-]*))?.*", field)
        if m is None:
            return None
        name, index, key = m.group(1), m.group(2), m.group(3)
        if index is None:
            return self._key_line(0, name)
        headers = [n for n, line in enumerate(self.lines)
                   if re.fullmatch(rf"\s*\[\[\s*{re.escape(name)}\s*\]\]\s*(#.*)?", line)]
        if int(index) >= len(headers):
            return self._key_line(0, name)
        start = headers[int(index)]
        if key is None:
            return start + 1
        return self._key_line(start + 1, key) or start + 1

    def _key_line(self, start: int, key: str) -> int | None:
        pattern = re.compile(rf"\s*{re.escape(key)}\s*=")
        for n in range(start, len(self.lines)):
            if self.lines[n].lstrip().startswith("["):
                return None
            if pattern.match(self.lines[n]):
                return n + 1
        return None

