"""SIGINT and SIGTERM to a stop event; a second signal forces the exit.

    with StopSignal() as stop, open_bus(options) as bus:
        ...
        stop.wait()              # or run_service(bus, service, keys, stop.event)

The first SIGINT or SIGTERM only sets `stop.event`, so the process leaves its `with`
blocks and closes its Zenoh session cleanly. A second one (a user pressing Ctrl-C again
while the shutdown hangs) ends the process at once with os._exit(130): no cleanup, which
is what a user asking twice wants.

Python delivers signals to the main thread only and `signal.signal` may only be called
there: StopSignal must be entered on the main thread (RuntimeError otherwise). The
previous handlers are restored on exit.
"""

from __future__ import annotations

import os
import signal
import threading
from types import FrameType

__all__ = ["StopSignal", "FORCED_EXIT_CODE"]

FORCED_EXIT_CODE = 130
_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopSignal:
    """A context manager: SIGINT/SIGTERM set `.event`; the second one exits with code 130."""

    def __init__(self):
        self.event = threading.Event()
        self.received: signal.Signals | None = None
        self._previous: dict[int, object] = {}

    def __enter__(self) -> StopSignal:
        if threading.current_thread() is not threading.main_thread():
            raise RuntimeError("StopSignal can only be used from the main thread")
        for sig in _SIGNALS:
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous.clear()

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.received is not None:
            # Second signal: the clean shutdown is stuck or too slow for the user.
            os.write(2, f"{signal.Signals(signum).name} again: exiting now\n".encode())
            os._exit(FORCED_EXIT_CODE)
        self.received = signal.Signals(signum)
        # Not self.event.set() here: the handler runs on the main thread between two
        # bytecodes, possibly while that thread holds the event's lock inside
        # Event.wait(), and set() would then deadlock. A helper thread waits its turn.
        threading.Thread(target=self.event.set, name="stop-signal", daemon=True).start()

    def is_set(self) -> bool:
        return self.event.is_set()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until a signal arrives (or `timeout_s` passes); True if one did."""
        return self.event.wait(timeout_s)

    def set(self) -> None:
        """Stop as if a signal had arrived (for a service stopping itself, or a test)."""
        self.event.set()
