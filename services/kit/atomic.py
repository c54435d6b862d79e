"""Files replaced atomically: a reader (or a restarted service) never sees half a file."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

__all__ = ["write_atomically"]


def write_atomically(path: Path, write: Callable[[BinaryIO], None], *, durable: bool = True
                     ) -> Path:
    """write(f) into a temporary file beside `path`, fsync it, move it over `path`, and
    fsync the directory so that the rename itself survives a crash.

    durable=False: no fsync. Still atomic for every reader and for a killed process (the
    kernel has the file); after a power loss the earlier version may be what is found, for a
    write whose earlier version is as good (the learner's snapshot once its outbox is out)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Same directory, so os.replace is atomic; open() (unlike mkstemp) honours the umask.
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            if durable:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if durable:
        _fsync_directory(path.parent)
    return path


def _fsync_directory(directory: Path) -> None:
    """Not every platform lets a directory be opened; there the rename is as durable as it gets."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
