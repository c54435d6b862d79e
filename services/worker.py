"""One worker thread owns a service's state; transport callbacks only enqueue.

Zenoh calls subscribers on its own threads. A service therefore never handles a message
in the callback: the callback puts (key, payload) on a queue, and `run_service` feeds the
queue to the service one message at a time, in arrival order (or, with `ordered`, in each
publisher's order across keys: services/ordering.py), and calls its `tick` between messages
so that timeouts fire without a message arriving.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterable
from typing import Protocol

from .bus import Bus
from .ordering import StreamOrder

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
    """The queue between transport threads and the worker.

    order: put messages back in their publishers' order (held ones are released by `get`).
    """

    def __init__(self, order: StreamOrder | None = None):
        self._queue: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self._order = order
        self._order_lock = threading.Lock()

    def put(self, key: str, payload: bytes) -> None:
        if self._order is None:
            self._queue.put((key, payload))
            return
        with self._order_lock:
            for item in self._order.put(key, payload, time.monotonic()):
                self._queue.put(item)

    def get(self, timeout_s: float) -> tuple[str, bytes] | None:
        if self._order is not None:
            with self._order_lock:
                for item in self._order.due(time.monotonic()):
                    self._queue.put(item)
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
    ordered: bool = False,
) -> None:
    """Subscribe, call on_ready, then handle messages on this thread until `stop` is set
    (or `until()` is true).

    on_ready runs once every subscription is in place: the moment for queryables and the
    liveliness token, so whoever waits for the token may publish at once.
    ordered: hand messages over in each publisher's order across keys (services/ordering.py).
    """
    inbox = inbox or Inbox(StreamOrder() if ordered else None)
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
