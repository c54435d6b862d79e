"""The JSON Schemas of every message and channel, as shipped in schemas/json/.

One file per message (`<type>.schema.json`) and one per channel
(`channel.<name>.schema.json`: the union of the messages that key carries). Every root
is an object schema, with shared definitions under `$defs`, so that MCAP viewers such as
Foxglove and non-Python clients can use them as they are. `taskpref schemas` writes them
(`--check` compares instead; the test suite runs it).
"""

from __future__ import annotations

import json
from importlib.resources import files
from pathlib import Path

import msgspec

from .keys import MESSAGES_BY_CHANNEL
from .messages import ALL_MESSAGES, Message

__all__ = ["SCHEMA_DIR", "channel_schema", "expected_files", "message_schema", "stale_files"]

SCHEMA_DIR = Path(str(files("taskpref.schemas") / "json"))
DRAFT = "https://json-schema.org/draft/2020-12/schema"


def message_schema(message_type: type[Message]) -> dict:
    """The message's schema with its own definition as the root object."""
    return _rooted(msgspec.json.schema(message_type), title=message_type.__name__)


def channel_schema(channel: str) -> dict:
    """The union of a channel's messages, told apart by their "type" tag."""
    types = MESSAGES_BY_CHANNEL[channel]
    if len(types) == 1:
        return message_schema(types[0]) | {"title": f"taskpref {channel} channel"}
    _, components = msgspec.json.schema_components(types, ref_template="#/$defs/{name}")
    return {
        "$schema": DRAFT,
        "title": f"taskpref {channel} channel",
        "type": "object",
        "oneOf": [{"$ref": f"#/$defs/{t.__name__}"} for t in types],
        "$defs": components,
    }


def _rooted(schema: dict, title: str) -> dict:
    ref = schema["$ref"].rsplit("/", 1)[-1]
    defs = dict(schema.get("$defs", {}))
    root = defs.pop(ref)
    out = {"$schema": DRAFT, **root, "title": title}
    if defs:
        out["$defs"] = defs
    return out


def expected_files() -> dict[str, str]:
    """File name -> content of every schema file."""
    files = {}
    for t in ALL_MESSAGES:
        tag = t.__struct_config__.tag
        files[f"{tag}.schema.json"] = _dump(message_schema(t))
    for channel in MESSAGES_BY_CHANNEL:
        files[f"channel.{channel}.schema.json"] = _dump(channel_schema(channel))
    return files


def _dump(schema: dict) -> str:
    return json.dumps(schema, indent=2, sort_keys=True) + "\n"


def stale_files(directory: Path = SCHEMA_DIR) -> list[str]:
    """Names of schema files that are missing, different or no longer produced."""
    want = expected_files()
    have = {p.name for p in directory.glob("*.schema.json")} if directory.exists() else set()
    stale = [n for n, text in want.items() if n not in have or (directory / n).read_text() != text]
    return sorted(stale + [n for n in have if n not in want])
