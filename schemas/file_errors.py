"""Where a task or user file is wrong: every problem is one `FileFormatError` naming the
file, the field as a JSON-path-like location and what was expected (the line and column of
a TOML syntax error), e.g.

    deploy/users/deli.toml: $.steps[1].p: Expected `float` <= 1.0, got 1.5

The formats (schemas/task_file.py, schemas/user_file.py) are msgspec Structs on `Spec`, which
makes an unknown field an error; `decode` and `convert` turn msgspec's errors into that one
located message, and the raw document is walked along the path to say what was found and,
for unknown or missing fields and bad tags, which fields or tags were expected.
"""

import re
import types
import typing
from collections.abc import Sequence
from os import PathLike
from pathlib import Path
from typing import Annotated, Any

import msgspec
import msgspec.toml
from msgspec import Struct

__all__ = ["FileFormatError", "Spec", "StrPath", "read", "decode", "convert", "key_segment",
           "toml_key", "choices", "line_of"]

StrPath = str | PathLike[str]


class FileFormatError(ValueError):
    """A task or user file that cannot be used: `path: field: reason`.

    path:   the file as it was given.
    field:  JSON-path-like location ("$.actions[2].imperative"); "$" for the whole file.
    reason: what was expected (and what was found).
    line, column: for TOML syntax errors, as tomllib reports them; a line alone is the line
                  the field is written on (`path:line: field: reason`); otherwise None.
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
        where = self.path if line is None or column is not None else f"{self.path}:{line}"
        super().__init__(f"{where}: {field}: {reason}")

    def __reduce__(self):  # keep pickling (multiprocessing) working with keyword attributes
        return (_rebuild_error, (self.path, self.field, self.reason, self.line, self.column))


def _rebuild_error(path, field, reason, line, column) -> FileFormatError:
    return FileFormatError(path, field, reason, line=line, column=column)


class Spec(Struct, forbid_unknown_fields=True, frozen=True):
    """Base of every table in the files: typos are errors, not silently ignored."""


def read(path: StrPath) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise FileFormatError(path, "$", f"cannot read: {exc.strerror or exc}") from None


_MISSING = object()
_TOML_POSITION = re.compile(r"\(at line (\d+), column (\d+)\)")
_MSGSPEC_PATH = re.compile(r"(?s)(.*?)(?: - at `\$(.*)`)?")
_PATH_SEGMENT = re.compile(r"\.([^.\[]+)|\[(\d+|\.\.\.)\]")
_PLAIN_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_-]*")


def decode(data: bytes | str, typ: type, path: StrPath):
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


def convert(value: Any, typ: Any, where: str, path: StrPath):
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
        field += key_segment(name)
        known = _field_names(here)
        reason = f"unknown field {name!r}" + (
            f"; expected one of: {', '.join(known)}" if known else ""
        )
    elif u := re.fullmatch(r"Object missing required field `(.*)`", reason):
        name = u.group(1)
        field += key_segment(name)
        reason = f"missing required field {name!r}"
        if _tag_field(here) == name:
            reason += f"; expected {name} = {choices(here)}"
    elif (
        reason.startswith("Invalid value")
        and segments
        and _tag_field(parent := _resolve_type(typ, raw, segments[:-1])) == segments[-1]
    ):
        found = _walk(raw, segments)
        reason = f"expected {segments[-1]} = {choices(parent)}, got {_describe(found)}"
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


def choices(typ: Any) -> str:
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


_HEADER = re.compile(r"\s*\[\s*([^\[\]]+?)\s*\]\s*(#.*)?")
_ASSIGNMENT = re.compile(r"\s*([A-Za-z0-9_\-.\" ]+?)\s*=")


def line_of(text: str, field: str) -> int | None:
    """The line (from 1) where a TOML document writes `field` ("$.a.b.c"): the `key = ...`
    line of its deepest key found, within its `[table]` (a key of an inline table, on its
    line, counts); None when not found. Array tables (`[[x]]`) are not looked into."""
    want = [s for s in _segments(field[1:]) if isinstance(s, str)]
    best, best_depth = None, 0
    table: list[str] = []
    for n, line in enumerate(text.splitlines(), 1):
        if line.lstrip().startswith("[["):
            table = ["[["]  # matches no field
            continue
        if m := _HEADER.fullmatch(line):
            table = _dotted(m.group(1))
            path = table
        elif m := _ASSIGNMENT.match(line):
            path = table + _dotted(m.group(1))
            rest = line[m.end():]
            while len(path) < len(want) and path == want[:len(path)] and re.search(
                    rf"[{{,]\s*{re.escape(toml_key(want[len(path)]))}\s*=", rest):
                path = [*path, want[len(path)]]
        else:
            continue
        depth = len(path) if path == want[:len(path)] else 0
        if depth > best_depth:
            best, best_depth = n, depth
    return best


def _dotted(key: str) -> list[str]:
    return [part.strip().strip('"') for part in key.split(".")]


def key_segment(key: str) -> str:
    """A table key as a path segment: .bread, or ["two words"]."""
    return f".{key}" if _PLAIN_KEY.fullmatch(key) else f"[{msgspec.json.encode(key).decode()}]"


def toml_key(key: str) -> str:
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
