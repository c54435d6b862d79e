"""Result files written atomically: a reader never sees a half-written file."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

__all__ = ["write_atomically", "write_json"]


def write_atomically(path: Path, write: Callable[[BinaryIO], None]) -> Path:
    """write(f) into a temporary file beside `path`, synced, then moved over it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    # Same directory, so os.replace is atomic; open() (unlike mkstemp) honours the umask.
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_json(path: Path, data: dict[str, Any]) -> Path:
    """Indented JSON; NaN and infinity are refused, since JSON has neither."""
    text = json.dumps(data, indent=2, allow_nan=False) + "\n"
    return write_atomically(path, lambda f: f.write(text.encode()))
