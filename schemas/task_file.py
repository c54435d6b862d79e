"""The task file: TOML, decoded into the msgspec Structs below (`TaskFile`), checked for
what msgspec cannot express (ids that must refer to actions, duplicates), then converted into
the core's plain `Task`, which knows nothing of msgspec. Every problem is a FileFormatError
(schemas/file_errors.py).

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
    again = "take another slice"     # optional: doing it once more ("After taking the bread,
                                     # do you take another slice?"); default
                                     # "<imperative> again"

    [priors]                         # optional; Dirichlet hyperparameters from 1e-4 to 1000,
                                     # each row's summing to at most 10000
    default = 1.0                    # every hyperparameter not given below
    start = { bread = 5.0 }          # alpha of pi, by action id
    [priors.transitions.bread]       # alpha of row T[bread], by action id
    butter = 2.0

    [population]                     # optional: a prior fitted to earlier people by
                                     # `taskpref prior fit` (docs/learning.md); the alpha
                                     # of a row is its [priors] plus strength x frequencies
    fitted_from = ["deploy/datasets/breakfast/tea.toml"]   # datasets or recordings
    fitted_at = 2026-12-22T12:00:00Z # a TOML date-time with its offset
    people = 40                      # at least 2
    demonstrations = 40              # at least `people`
    held_out_log_likelihood = -180.5 # of every person's demonstrations given the others'
    plain_log_likelihood = -260.1    # the same under [priors] alone
    strengths = [0.0, 0.5, 1.0]      # the grid each row's strength was chosen from
    [population.start]               # pi's row; any row may be absent (adds nothing)
    strength = 8.0                   # >= 0 (0: the row keeps its [priors])
    frequencies = { take_cup = 0.75, add_teabag = 0.25 }   # in [0, 1], summing to 1
    [population.transitions.take_cup]   # T[take_cup]'s row, likewise
    strength = 4.0
    frequencies = { add_teabag = 1.0 }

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
    [memberships.how_often.5in10]    # the "how often?" answers never, 1in10 ... 9in10
    shape = "window"                 # (about k times in 10), always: any shape but
    low = 0.45                       # "remainder"; each absent one takes its default
    high = 0.55
    width_low = 0.02
    width_high = 0.02

`adverbs` defaults to ["never", "sometimes", "always"]. "never", "sometimes" and "always" take
the default shapes above (method §3) when `[memberships.frequency.<adverb>]` is absent; any
other adverb needs its table. A "remainder" adverb is 1 minus all non-remainder adverbs.
The "how often?" answers default to never below 0.05 (falling), "about k in 10" between
(k - 0.5) / 10 and (k + 0.5) / 10 (windows) and always above 0.95 (rising), every edge 0.02
wide.
Without `[memberships]` the memberships are exactly `Memberships.default()`.
"""

import math
from collections.abc import Sequence
from datetime import datetime
from typing import Annotated, Any

import msgspec
import numpy as np
from msgspec import Meta
from taskpref.services.core.dirichlet import PRIOR_RANGE, PRIOR_ROW_TOTAL
from taskpref.services.core.memberships import (
    DEFAULT_ADVERBS,
    LEVEL_ANSWERS,
    Falling,
    FrequencyFn,
    Memberships,
    PiecewiseLinear,
    Remainder,
    Rising,
    Window,
    default_levels,
)
from taskpref.services.core.task import Action, Task

from .file_errors import (
    FileFormatError,
    Spec,
    StrPath,
    choices,
    convert,
    decode,
    key_segment,
    line_of,
    read,
    toml_key,
)

__all__ = ["TaskFile", "load_task", "parse_task", "unknown_action", "ActionId", "Text",
           "Probability", "Weight"]

ActionId = Annotated[str, Meta(pattern=r"^[A-Za-z0-9_-]+$")]
Text = Annotated[str, Meta(min_length=1)]
Probability = Annotated[float, Meta(ge=0.0, le=1.0)]
Width = Annotated[float, Meta(gt=0.0, le=1.0)]
Hyper = Annotated[float, Meta(gt=0.0)]  # finiteness is checked after decoding
Weight = Annotated[float, Meta(ge=0.0)]  # finiteness is checked after decoding


class ActionSpec(Spec):
    id: ActionId
    label: Text
    imperative: Text
    after: Text
    repeatable: bool = False
    again: Text | None = None


class PriorsSpec(Spec):
    default: Hyper = 1.0
    # action id -> Hyper; entries are converted one by one so errors name the key.
    start: dict[str, Any] = {}
    # action id -> {action id -> Hyper}; likewise.
    transitions: dict[str, Any] = {}


class PopulationRowSpec(Spec):
    strength: Weight
    # action id -> Probability; converted one by one so errors name the key.
    frequencies: dict[str, Any] = {}


class PopulationSpec(Spec):
    fitted_from: Annotated[list[Text], Meta(min_length=1)]
    fitted_at: datetime
    people: Annotated[int, Meta(ge=2)]
    demonstrations: Annotated[int, Meta(ge=2)]
    held_out_log_likelihood: Annotated[float, Meta(le=0.0)]
    plain_log_likelihood: Annotated[float, Meta(le=0.0)]
    strengths: Annotated[list[Weight], Meta(min_length=1)]
    start: PopulationRowSpec | None = None
    # action id -> PopulationRowSpec; likewise.
    transitions: dict[str, Any] = {}


class PresentSpec(Spec):
    center: Probability = 0.15
    width: Width = 0.02


class RisingSpec(Spec, tag_field="shape", tag="rising"):
    center: Probability
    width: Width


class FallingSpec(Spec, tag_field="shape", tag="falling"):
    center: Probability
    width: Width


class WindowSpec(Spec, tag_field="shape", tag="window"):
    low: Probability
    high: Probability
    width_low: Width
    width_high: Width


class PointsSpec(Spec, tag_field="shape", tag="points"):
    points: Annotated[list[tuple[Probability, Probability]], Meta(min_length=2)]


class RemainderSpec(Spec, tag_field="shape", tag="remainder"):
    pass


ShapeSpec = RisingSpec | FallingSpec | WindowSpec | PointsSpec | RemainderSpec


class MembershipsSpec(Spec):
    adverbs: Annotated[list[Text], Meta(min_length=1)] = msgspec.field(
        default_factory=lambda: list(DEFAULT_ADVERBS)
    )
    present: PresentSpec = msgspec.field(default_factory=PresentSpec)
    # adverb -> ShapeSpec; entries are converted one by one so errors name the adverb.
    frequency: dict[str, Any] = {}
    # "how often?" answer -> ShapeSpec (not "remainder"); likewise.
    how_often: dict[str, Any] = {}


class TaskFile(Spec):
    name: Text
    actions: Annotated[list[ActionSpec], Meta(min_length=2)]
    description: str = ""
    end_action: ActionId | None = None
    priors: PriorsSpec = msgspec.field(default_factory=PriorsSpec)
    population: PopulationSpec | None = None
    memberships: MembershipsSpec = msgspec.field(default_factory=MembershipsSpec)




def load_task(path: StrPath, *, population: bool = True) -> Task:
    """Read, validate and convert a task file; FileFormatError on any problem in it (a file
    that cannot be read included). `population`: as parse_task's."""
    return parse_task(read(path), path=path, population=population)


def parse_task(data: bytes | str, *, path: StrPath = "<string>",
               population: bool = True) -> Task:
    """A task from TOML text; `path` is only used in error messages. Its priors include a
    [population] section unless `population` is False (the task's plain prior, as a fit
    starts from); the section is checked either way."""
    try:
        spec = decode(data, TaskFile, path)
    except FileFormatError as exc:
        raise _located(exc, data) from None
    ids = _check_actions(spec, path)
    index = {a: i for i, a in enumerate(ids)}
    if spec.end_action is not None and spec.end_action not in index:
        raise FileFormatError(path, "$.end_action", unknown_action(spec.end_action, ids))
    start, trans = _priors(spec.priors, index, path)
    if spec.population is not None:
        try:
            fitted = _population(spec.population, index, start, trans, path)
        except FileFormatError as exc:
            raise _located(exc, data) from None
        if population:
            start, trans = fitted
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


def _located(exc: FileFormatError, data: bytes | str) -> FileFormatError:
    """A [population] error with the line its field is written on (a fitted section is
    long, written by a program, and read by people when something is wrong with it)."""
    if exc.line is not None or not exc.field.startswith("$.population"):
        return exc
    text = data.decode("utf-8", "replace") if isinstance(data, bytes) else data
    return FileFormatError(exc.path, exc.field, exc.reason, line=line_of(text, exc.field))


def _action(a: ActionSpec) -> Action:
    return Action(id=a.id, label=a.label, imperative=a.imperative, after=a.after,
                  repeatable=a.repeatable, again=a.again)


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


def unknown_action(action: str, ids: Sequence[str]) -> str:
    return f"unknown action {action!r}; expected one of: {', '.join(ids)}"


def _hyper(value: Any, where: str, path: StrPath) -> float:
    x = convert(value, Hyper, where, path)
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
        where = f"$.priors.start{key_segment(key)}"
        if key not in index:
            raise FileFormatError(path, where, unknown_action(key, ids))
        start[index[key]] = _hyper(value, where, path)
    for row, entries in spec.transitions.items():
        where = f"$.priors.transitions{key_segment(row)}"
        if row not in index:
            raise FileFormatError(path, where, unknown_action(row, ids))
        entries = convert(entries, dict[str, Any], where, path)
        for key, value in entries.items():
            at = f"{where}{key_segment(key)}"
            if key not in index:
                raise FileFormatError(path, at, unknown_action(key, ids))
            trans[index[row], index[key]] = _hyper(value, at, path)
    rows = [("$.priors.start", spec.start, start)] + [
        (f"$.priors.transitions{key_segment(i)}", spec.transitions.get(i), trans[n])
        for n, i in enumerate(ids)]
    for where, given, row in rows:
        if row.sum() > PRIOR_ROW_TOTAL:
            raise FileFormatError(
                path, where if given else "$.priors.default",
                f"expected a row's priors to sum to at most {PRIOR_ROW_TOTAL:g} (where the"
                f" learner's Dirichlet fit is exact), {where} sums to {row.sum():g}")
    return start, trans


# Frequencies written by `taskpref prior fit` sum to 1 within rounding (1e-16 per entry).
_FREQUENCY_SUM = 1e-6


def _population(
    spec: PopulationSpec, index: dict[str, int], start: np.ndarray, trans: np.ndarray,
    path: StrPath,
) -> tuple[np.ndarray, np.ndarray]:
    """[priors] plus each row's strength times its frequencies (docs/learning.md)."""
    ids = list(index)
    where = "$.population"
    if spec.demonstrations < spec.people:
        raise FileFormatError(path, f"{where}.demonstrations", f"expected at least people"
                              f" ({spec.people}) demonstrations, got {spec.demonstrations}")
    for name in ("held_out_log_likelihood", "plain_log_likelihood"):
        if not math.isfinite(getattr(spec, name)):
            raise FileFormatError(path, f"{where}.{name}", "expected a finite number <= 0,"
                                  f" got {getattr(spec, name)}")
    for n, s in enumerate(spec.strengths):
        if not math.isfinite(s):
            raise FileFormatError(path, f"{where}.strengths[{n}]",
                                  f"expected a finite number >= 0, got {s}")
    start, trans = start.copy(), trans.copy()
    rows: list[tuple[str, Any, np.ndarray]] = []
    if spec.start is not None:
        rows.append((f"{where}.start", spec.start, start))
    for row, value in spec.transitions.items():
        at = f"{where}.transitions{key_segment(row)}"
        if row not in index:
            raise FileFormatError(path, at, unknown_action(row, ids))
        rows.append((at, convert(value, PopulationRowSpec, at, path), trans[index[row]]))
    low, high = PRIOR_RANGE
    for at, row_spec, alpha in rows:
        s = row_spec.strength
        if not math.isfinite(s) or s > high:
            raise FileFormatError(path, f"{at}.strength",
                                  f"expected a strength from 0 to {high:g}, got {s:g}")
        freq = np.zeros(len(ids))
        for key, value in row_spec.frequencies.items():
            f_at = f"{at}.frequencies{key_segment(key)}"
            if key not in index:
                raise FileFormatError(path, f_at, unknown_action(key, ids))
            freq[index[key]] = convert(value, Probability, f_at, path)
        if row_spec.frequencies and abs(freq.sum() - 1.0) > _FREQUENCY_SUM:
            raise FileFormatError(path, f"{at}.frequencies",
                                  f"expected frequencies summing to 1, got {freq.sum():.9g}")
        alpha += s * freq
        if alpha.max() > high or alpha.sum() > PRIOR_ROW_TOTAL:
            raise FileFormatError(
                path, f"{at}.strength", f"expected a row's priors (with [priors]) to be at"
                f" most {high:g} and to sum to at most {PRIOR_ROW_TOTAL:g} (where the"
                f" learner's Dirichlet fit is exact), got {alpha.max():g} and {alpha.sum():g}")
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
        where = f"$.memberships.frequency{key_segment(adverb)}"
        if adverb not in first:
            raise FileFormatError(
                path, where,
                f"adverb {adverb!r} is not in $.memberships.adverbs; expected one of:"
                f" {', '.join(adverbs)}",
            )
        shapes[adverb] = _check_shape(convert(value, ShapeSpec, where, path), where, path)
    for n, adverb in enumerate(adverbs):
        if adverb not in shapes:
            if adverb not in _DEFAULT_SHAPES:
                raise FileFormatError(
                    path, f"$.memberships.frequency{key_segment(adverb)}",
                    f"adverb {adverb!r} ($.memberships.adverbs[{n}]) has no default shape;"
                    f" expected a [memberships.frequency.{toml_key(adverb)}] table with"
                    f" shape = {choices(ShapeSpec)}",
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
    return Memberships.from_shapes(frequency=frequency, present=present,
                                   levels=_levels(spec.how_often, path))


def _levels(given: dict[str, Any], path: StrPath) -> dict[str, FrequencyFn]:
    """The "how often?" answers' memberships: each given shape, else the default."""
    levels = default_levels()
    for level, value in given.items():
        where = f"$.memberships.how_often{key_segment(level)}"
        if level not in levels:
            raise FileFormatError(path, where, f"unknown \"how often?\" answer {level!r};"
                                  f" expected one of: {', '.join(LEVEL_ANSWERS)}")
        shape = _check_shape(convert(value, ShapeSpec, where, path), where, path)
        if isinstance(shape, RemainderSpec):
            raise FileFormatError(path, f"{where}.shape", "expected rising, falling, window or"
                                  " points (a \"how often?\" answer has no remainder)")
        levels[level] = _shape_fn(shape)
    return levels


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
