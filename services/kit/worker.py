"""One worker thread owns a service's state; transport callbacks only enqueue.

Zenoh calls subscribers on its own threads. A service therefore never handles a message
in the callback: the callback puts (key, payload) on a queue, and `run_service` feeds the
queue to the service one message at a time, in arrival order (or, with `ordered`, in each
publisher's order across keys: services/kit/ordering.py), and calls its `tick` between messages
so that timeouts fire without a message arriving. Something else that feeds a service on
another thread (a program's action ids, a ROS 2 topic) calls `Inbox.wake`: the worker then
ticks at once instead of at its next tick.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable
from typing import Protocol

from taskpref.schemas.messages import ErrorCode

from .boundary import PayloadLimit, RefusalLog
from .bus import Bus
from .ordering import StreamOrder

__all__ = ["Service", "Inbox", "run_service", "refuse", "takes_sources"]

log = logging.getLogger("taskpref.worker")


class Service(Protocol):
    """What run_service drives."""

    def on_message(self, key: str, payload: bytes) -> None:
        """Handle one message; bad input is reported by the service, never raised."""
        ...

    def tick(self, now_s: float) -> None:
        """Called at least every tick_s seconds with time.monotonic()."""
        ...

    # Optional: `refuse(key, reason, code)` reports a refused input (one ErrorReported where the
    # service reports, one line in its log) and `refusals`, its RefusalLog. A service
    # without them has its refusals logged by run_service. `takes_sources = True`: its
    # subscriptions name who published each message, handed over as
    # on_message(key, payload, source) (services/kit/bus.py, SourcedHandler).


class _Oversized:
    """Queued in place of a payload over the limit: only its size is kept."""

    __slots__ = ("reason",)

    def __init__(self, reason: str):
        self.reason = reason


_WAKE = ("", b"", None)  # queued by Inbox.wake: no message, a tick now


class Inbox:
    """The queue between transport threads and the worker.

    order: put messages back in their publishers' order (held ones are released by `get`).
    limit: a payload over it is queued as its refusal, before anything decodes it.
    """

    def __init__(self, order: StreamOrder | None = None, *, limit: PayloadLimit | None = None):
        self.limit = limit or PayloadLimit()
        self._queue: queue.Queue[tuple[str, bytes | _Oversized, str | None]] = queue.Queue()
        self._order = order
        self._order_lock = threading.Lock()

    def put(self, key: str, payload: bytes, source: str | None = None) -> None:
        """A Handler, and a SourcedHandler (source: who published it)."""
        reason = self.limit.exceeded_by(len(payload))
        if reason is not None:  # not even its stream is decoded
            self._queue.put((key, _Oversized(reason), source))
            return
        if self._order is None:
            self._queue.put((key, payload, source))
            return
        with self._order_lock:
            for item in self._order.put(key, payload, time.monotonic(), source):
                self._queue.put(item)

    def get(self, timeout_s: float) -> tuple[str, bytes | _Oversized, str | None] | None:
        if self._order is not None:
            with self._order_lock:
                for item in self._order.due(time.monotonic()):
                    self._queue.put(item)
        try:
            return self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def wake(self) -> None:
        """Have the worker tick now (any thread): input it polls has come."""
        self._queue.put(_WAKE)

    def drain(self, service: Service) -> int:
        """Handle everything queued now (tests on the in-memory bus); returns the count."""
        n = 0
        while (item := self.get(0.0)) is not None:
            if item is not _WAKE:
                _handle(service, *item)
                n += 1
        return n


def refuse(service: Service, key: str, reason: str, code: ErrorCode) -> None:
    """Report a refused input through the service, or log it if it cannot report."""
    report = getattr(service, "refuse", None)
    try:
        if report is not None:
            report(key, reason, code)
            return
    except Exception:
        log.exception("could not report a refused input on %s", key)
    _refusals(service).refused(key, reason)


def takes_sources(service: Service) -> bool:
    """Whether its subscriptions name who published each message (on_message's source)."""
    return bool(getattr(service, "takes_sources", False))


def _handle(service: Service, key: str, payload: bytes | _Oversized,
            source: str | None = None) -> None:
    if isinstance(payload, _Oversized):
        refuse(service, key, payload.reason, ErrorCode.TOO_LARGE)
        return
    try:
        if takes_sources(service):
            service.on_message(key, payload, source)
        else:
            service.on_message(key, payload)
    except Exception as exc:  # RecursionError and MemoryError included: never fatal
        failure = (type(service).__name__, type(exc).__name__)
        if failure not in _TRACED:  # a bug's traceback once, not once per message of a flood
            _TRACED.add(failure)
            log.exception("%s: the handler failed on %s", failure[0], key)
        refuse(service, key, f"message dropped: {type(exc).__name__}: {exc}"[:500],
               ErrorCode.INTERNAL)


def _refusals(service: Service) -> RefusalLog:
    return getattr(service, "refusals", None) or _UNNAMED


_TRACED: set[tuple[str, str]] = set()
_UNNAMED = RefusalLog(log, "service")  # of services without a RefusalLog of their own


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
    ordered: hand messages over in each publisher's order across keys (services/kit/ordering.py).
    """
    inbox = inbox or Inbox(StreamOrder() if ordered else None, limit=bus.payload_limit)
    for key_expr in subscriptions:
        bus.subscribe(key_expr, inbox.put, **({"sources": True} if takes_sources(service)
                                              else {}))
    if on_ready is not None:
        on_ready()
    refusals = _refusals(service)
    next_tick = time.monotonic()
    try:
        while not stop.is_set() and not (until is not None and until()):
            item = inbox.get(timeout_s=tick_s)
            if item is _WAKE:
                next_tick = 0.0
            elif item is not None:
                _handle(service, *item)
            now = time.monotonic()
            if now >= next_tick:
                try:
                    service.tick(now)
                except Exception:
                    log.exception("%s: tick failed", type(service).__name__)
                refusals.tick(now)
                next_tick = now + tick_s
    finally:
        refusals.flush()
