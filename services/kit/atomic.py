"""Files replaced atomically: a reader (or a restarted service) never sees half a file."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

__all__ = ["write_atomically"]


def write_atomically(path: Path, write: Callable[[BinaryIO], None], *, durable: bool = True,
                     exclusive: bool = False) -> Path:
    """write(f) into a temporary file beside `path`, fsync it, move it over `path`, and
    fsync the directory so that the rename itself survives a crash.

    durable=False: no fsync. Still atomic for every reader and for a killed process (the
    kernel has the file); after a power loss the earlier version may be what is found, for a
    write whose earlier version is as good (the learner's snapshot once its outbox is out).

    exclusive=True: never replace a file: FileExistsError if `path` exists when the new file
    is moved there (a hard link, which fails rather than replaces; the temporary is removed)."""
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
        if exclusive:
            _move_exclusively(tmp, path)
        else:
            os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if durable:
        _fsync_directory(path.parent)
    return path


def _move_exclusively(tmp: Path, path: Path) -> None:
    """tmp to path, FileExistsError if path exists: a hard link where the file system has
    them, else the name claimed (O_EXCL) and tmp moved over the claim."""
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise
    except OSError:  # no hard links here
        os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
        os.replace(tmp, path)
    else:
        tmp.unlink()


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
