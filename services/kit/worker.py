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
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Protocol

from taskpref.schemas.messages import ErrorCode

from .boundary import PayloadLimit, RefusalLog
from .bus import Bus
from .ordering import StreamOrder

__all__ = ["Service", "Inbox", "Lanes", "run_service", "refuse", "takes_sources",
           "lanes_of"]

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
    # on_message(key, payload, source) (services/kit/bus.py, SourcedHandler). `lanes`, a
    # Lanes: what it has now (a live session) is handed over before the rest.


class _Oversized:
    """Queued in place of a payload over the limit: only its size is kept."""

    __slots__ = ("reason",)

    def __init__(self, reason: str):
        self.reason = reason


_WAKE = ("", b"", None)  # queued by Inbox.wake: no message, a tick now


@dataclass(frozen=True)
class Lanes:
    """How an Inbox ranks what comes: `group(key)` (a session's name, None: no group) and
    `known(group)` (whether the service has it now: a live session). A known group's
    messages are handed over before the others', so a flood of new names (sessions that do
    not exist) waits behind the sessions that run; a group keeps its messages' order (one
    that becomes known while some of its messages wait with the others stays there until
    they are handed over)."""

    group: Callable[[str], str | None]
    known: Callable[[str | None], bool]


class _Lane:
    """A queue with its bytes counted, in all and per source."""

    def __init__(self):
        self.items: deque[tuple[str, bytes | _Oversized, str | None]] = deque()
        self.bytes = 0
        self.of_source: dict[str | None, int] = {}
        self.groups: dict[str | None, int] = {}  # group -> its messages here

    def push(self, item, size: int, group: str | None) -> None:
        self.items.append(item)
        self.bytes += size
        self.of_source[item[2]] = self.of_source.get(item[2], 0) + size
        self.groups[group] = self.groups.get(group, 0) + 1

    def pop(self, lanes: Lanes | None):
        item = self.items.popleft()
        size = _size(item)
        self.bytes -= size
        left = self.of_source.get(item[2], 0) - size
        if left > 0:
            self.of_source[item[2]] = left
        else:  # a wake weighs nothing: two queued at once are one entry of 0 bytes
            self.of_source.pop(item[2], None)
        group = lanes.group(item[0]) if lanes is not None and item[0] else None
        if self.groups.get(group, 0) > 1:
            self.groups[group] -= 1
        else:
            self.groups.pop(group, None)
        return item


def _size(item) -> int:
    payload = item[1]
    return len(item[0]) + (len(payload) if isinstance(payload, bytes) else 64)


# What an inbox holds at most (docs/operations.md, "Floods"): in all, and of one source (a
# Zenoh session), so that messages coming faster than the service takes them cost bounded
# memory whatever their sizes; what does not fit is dropped and counted.
MAX_QUEUED_BYTES = 64_000_000
MAX_SOURCE_BYTES = 16_000_000


class Inbox:
    """The queue between transport threads and the worker.

    order: put messages back in their publishers' order (held ones are released by `get`).
    limit: a payload over it is queued as its refusal, before anything decodes it.
    lanes: a known group's messages first (Lanes); max_bytes, max_source_bytes: what it
    holds at most, in all and of one source; beyond, a message is dropped (`dropped`,
    one log line a second).
    """

    def __init__(self, order: StreamOrder | None = None, *, limit: PayloadLimit | None = None,
                 lanes: Lanes | None = None, max_bytes: int = MAX_QUEUED_BYTES,
                 max_source_bytes: int = MAX_SOURCE_BYTES):
        self.limit = limit or PayloadLimit()
        self.lanes = lanes
        self.max_bytes, self.max_source_bytes = max_bytes, max_source_bytes
        self.dropped = 0  # messages that did not fit
        self._drops = RefusalLog(log, "inbox", burst=1)
        self._ready = threading.Condition(threading.Lock())
        self._known, self._others = _Lane(), _Lane()
        self._order = order
        self._order_lock = threading.Lock()

    def put(self, key: str, payload: bytes, source: str | None = None) -> None:
        """A Handler, and a SourcedHandler (source: who published it)."""
        reason = self.limit.exceeded_by(len(payload))
        if reason is not None:  # not even its stream is decoded
            self._enqueue((key, _Oversized(reason), source))
            return
        if self._order is None:
            self._enqueue((key, payload, source))
            return
        with self._order_lock:
            for item in self._order.put(key, payload, time.monotonic(), source):
                self._enqueue(item)

    def _enqueue(self, item) -> None:
        size = _size(item)
        group = None
        if self.lanes is not None and item[0]:
            group = self.lanes.group(item[0])
        with self._ready:
            lane = self._others
            if self.lanes is None or (self.lanes.known(group)
                                      and group not in self._others.groups):
                lane = self._known
            queued = self._known.bytes + self._others.bytes
            of_source = (self._known.of_source.get(item[2], 0)
                         + self._others.of_source.get(item[2], 0))
            if item is not _WAKE and (queued + size > self.max_bytes
                                      or of_source + size > self.max_source_bytes):
                self.dropped += 1
                self._drops.refused(item[0], f"dropped: the queue holds {queued} bytes"
                                    f" ({of_source} of its source), at most {self.max_bytes}"
                                    f" ({self.max_source_bytes} of one source)")
                return
            lane.push(item, size, group)
            self._ready.notify()

    def get(self, timeout_s: float) -> tuple[str, bytes | _Oversized, str | None] | None:
        if self._order is not None:
            with self._order_lock:
                for item in self._order.due(time.monotonic()):
                    self._enqueue(item)
        with self._ready:
            if not (self._known.items or self._others.items):
                self._ready.wait(timeout_s)
            self._drops.tick()
            for lane in (self._known, self._others):
                if lane.items:
                    return lane.pop(self.lanes)
        return None

    @property
    def queued(self) -> int:
        with self._ready:
            return len(self._known.items) + len(self._others.items)

    def wake(self) -> None:
        """Have the worker tick now (any thread): input it polls has come."""
        self._enqueue(_WAKE)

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


def lanes_of(service: Service) -> Lanes | None:
    """The service's Lanes (its `lanes` attribute), None if it has none."""
    return getattr(service, "lanes", None)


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
    inbox = inbox or Inbox(StreamOrder() if ordered else None, limit=bus.payload_limit,
                           lanes=lanes_of(service))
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
