"""One worker thread owns a service's state; transport callbacks only enqueue.

Zenoh calls subscribers on its own threads. A service therefore never handles a message
in the callback: the callback puts (key, payload) on a queue, and `run_service` feeds the
queue to the service one message at a time, in arrival order, and calls its `tick` between
messages so that timeouts fire without a message arriving.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterable
from typing import Protocol

from .bus import Bus

__all__ = ["Service", "Inbox", "run_service"]


class Service(Protocol):
    """What run_service drives."""

    def on_message(self, key: str, payload: bytes) -> None:
        """Handle one message; bad input is reported by the service, never raised."""
        ...

    def tick(self, now_s: float) -> None:
        """Called at least every tick_s seconds with time.monotonic()."""
        ...


class Inbox:
    """The queue between transport threads and the worker."""

    def __init__(self):
        self._queue: queue.Queue[tuple[str, bytes]] = queue.Queue()

    def put(self, key: str, payload: bytes) -> None:
        self._queue.put((key, payload))

    def get(self, timeout_s: float) -> tuple[str, bytes] | None:
        try:
            return self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def drain(self, service: Service) -> int:
        """Handle everything queued now (tests on the in-memory bus); returns the count."""
        n = 0
        while (item := self.get(0.0)) is not None:
            service.on_message(*item)
            n += 1
        return n


def run_service(
    bus: Bus,
    service: Service,
    subscriptions: Iterable[str],
    stop: threading.Event,
    *,
    tick_s: float = 0.05,
    on_ready: Callable[[], None] | None = None,
    until: Callable[[], bool] | None = None,
    inbox: Inbox | None = None,
) -> None:
    """Subscribe, call on_ready, then handle messages on this thread until `stop` is set
    (or `until()` is true).

    on_ready runs once every subscription is in place: the moment for queryables and the
    liveliness token, so whoever waits for the token may publish at once.
    """
    inbox = inbox or Inbox()
    for key_expr in subscriptions:
        bus.subscribe(key_expr, inbox.put)
    if on_ready is not None:
        on_ready()
    next_tick = time.monotonic()
    while not stop.is_set() and not (until is not None and until()):
        item = inbox.get(timeout_s=tick_s)
        if item is not None:
            service.on_message(*item)
        now = time.monotonic()
        if now >= next_tick:
            service.tick(now)
            next_tick = now + tick_s
