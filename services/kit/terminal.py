"""A person typing at the terminal: lines read off a stream without blocking the service.

Shared by the capture (actions) and the dialogue (answers).
"""

from __future__ import annotations

import queue
import sys
import threading
from typing import TextIO

__all__ = ["LineReader"]


class LineReader:
    """Reads lines of a stream on a daemon thread; `get` takes one without blocking.

    A blocked read cannot be interrupted, so the thread is a daemon: it ends with the process.
    """

    def __init__(self, stream: TextIO | None = None):
        self.stream = stream if stream is not None else sys.stdin
        self._lines: queue.Queue[str] = queue.Queue()
        self._eof = threading.Event()
        self._thread = threading.Thread(target=self._run, name="line-reader", daemon=True)

    def start(self) -> LineReader:
        self._thread.start()
        return self

    def get(self) -> str | None:
        """The next line read (without its newline), or None if none is waiting."""
        try:
            return self._lines.get_nowait()
        except queue.Empty:
            return None

    @property
    def eof(self) -> bool:
        """The stream ended and every line read was taken."""
        return self._eof.is_set() and self._lines.empty()

    def close(self) -> None:
        """Nothing to release: the reading thread is a daemon."""

    def __enter__(self) -> LineReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait_eof(self, timeout_s: float) -> bool:
        """Wait until the stream ended (tests with a StringIO)."""
        return self._eof.wait(timeout_s)

    def _run(self) -> None:
        try:
            for line in iter(self.stream.readline, ""):
                self._lines.put(line.rstrip("\r\n"))
        except (OSError, ValueError):  # closed stream
            pass
        finally:
            self._eof.set()
