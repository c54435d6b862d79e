"""The recording's file as the MCAP writer's stream: bytes in order, and no exception.

A write the disk refuses (full, over quota, remounted read-only, failing) is cut back, so
the file ends where the last whole write ended (after a complete chunk, a metadata record
or the header: what `taskpref recover` reads), and the refused write waits in memory with
every write after it. Every `retry_s` the spool tries again, as many of them as the disk
takes; when it has taken them all the file goes on as if nothing had happened, and its
summary (offsets counted as if every byte had gone straight to disk) is right. More than
`limit` bytes waiting is `overflowing`: the recorder then stops (docs/recordings.md, "A
full disk").
"""

from __future__ import annotations

import logging
import os
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

__all__ = ["Spool", "DEFAULT_LIMIT"]

log = logging.getLogger("taskpref.recorder")

DEFAULT_LIMIT = 64 * 1024 * 1024  # bytes held in memory while the disk refuses them


class Spool:
    """A file created (or emptied) at `path`, written with os.write, for mcap's Writer."""

    def __init__(self, path: Path, *, limit: int = DEFAULT_LIMIT, retry_s: float = 1.0,
                 monotonic: Callable[[], float] = time.monotonic):
        self.path = path
        self.limit = limit
        self.retry_s = retry_s
        self.monotonic = monotonic
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._on_disk = 0  # bytes in the file
        self._held: deque[bytes] = deque()  # the write the disk refused, and every one after
        self._held_bytes = 0
        self._last_try = 0.0
        self.refusal: OSError | None = None  # why the disk refuses, while it does
        self.refusals = 0  # how often the disk refused (each time until room again)

    # -- what mcap's Writer calls -----------------------------------------------------

    def write(self, data: bytes | bytearray | memoryview) -> int:
        data = bytes(data)
        if self._held or not self._write_whole(data):
            self._held.append(data)
            self._held_bytes += len(data)
        return len(data)

    def tell(self) -> int:
        return self._on_disk + self._held_bytes

    def flush(self) -> None:
        """Nothing is buffered but what the disk refused: try that again if it is time."""
        self.retry()

    def close(self) -> None:
        """A last try at what is held, then the file closed (what it holds stays)."""
        if self._fd < 0:
            return
        self.retry(force=True)
        os.close(self._fd)
        self._fd = -1

    # -- state ------------------------------------------------------------------------

    @property
    def held(self) -> int:
        """Bytes waiting for room."""
        return self._held_bytes

    @property
    def on_disk(self) -> int:
        return self._on_disk

    @property
    def overflowing(self) -> bool:
        return self._held_bytes > self.limit

    def retry(self, force: bool = False) -> None:
        """Write what is held, write by write, as far as the disk takes it (at most every
        retry_s unless forced)."""
        if not self._held or self._fd < 0:
            return
        now = self.monotonic()
        if not force and now - self._last_try < self.retry_s:
            return
        self._last_try = now
        written = 0
        while self._held and self._write_whole(self._held[0]):
            data = self._held.popleft()
            self._held_bytes -= len(data)
            written += len(data)
        if not self._held:
            log.warning("recorder: %s: room again: the %d bytes held in memory are written;"
                        " the recording goes on", self.path, written)
            self.refusal = None

    def _write_whole(self, data: bytes) -> bool:
        """Write all of data, or cut the file back to where it was (False)."""
        start, done = self._on_disk, 0
        try:
            while done < len(data):
                done += os.write(self._fd, data[done:])
        except OSError as exc:
            self._cut_back(start)
            self._last_try = self.monotonic()
            if self.refusal is None:
                self.refusals += 1
                log.error("recorder: %s: %s: the file keeps its first %d bytes (each chunk"
                          " before now); what arrives waits in memory (up to %d MB) until"
                          " there is room", self.path, exc.strerror or exc, start,
                          self.limit // 2**20)
            self.refusal = exc
            return False
        self._on_disk += done
        return True

    def _cut_back(self, size: int) -> None:
        """The file back to `size` bytes: part of a record at its end would be read as a
        damaged record."""
        try:
            os.ftruncate(self._fd, size)
            os.lseek(self._fd, size, os.SEEK_SET)
        except OSError:
            pass  # then the file ends with part of a record, which `recover` leaves out
