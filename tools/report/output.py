"""Result files written atomically: a reader never sees a half-written file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from taskpref.services.kit.atomic import write_atomically

__all__ = ["write_atomically", "write_json"]


def write_json(path: Path, data: dict[str, Any]) -> Path:
    """Indented JSON; NaN and infinity are refused, since JSON has neither."""
    text = json.dumps(data, indent=2, allow_nan=False) + "\n"
    return write_atomically(path, lambda f: f.write(text.encode()))
