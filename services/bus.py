"""The transport seen by a service: publish, subscribe, queries, liveliness.

A service's logic talks to a `Bus` and never to zenoh directly. `services.runtime` gives
the Zenoh implementation; `MemoryBus` here is the in-process one for logic tests (the fake
beside the real thing: the integration tests run the same services over Zenoh).

`MessageWriter` stamps outgoing messages with the session, a sequence number per key and
the time, and encodes them as JSON.
"""

from __future__ import annotations

import threading
from collections import defaultdict
from collections.abc import Callable
from typing import Protocol

from taskpref.schemas.messages import MAX_SEQ, ErrorReported, Message, encode, now_ns

from .boundary import PayloadLimit

__all__ = ["Bus", "Handler", "QueryHandler", "MemoryBus", "MessageWriter", "key_matches"]

# handler(key, payload): called on a transport thread; keep it to decode-and-enqueue.
Handler = Callable[[str, bytes], None]
# handler(key, parameters, payload) -> reply payload
QueryHandler = Callable[[str, str, bytes | None], bytes]


class Bus(Protocol):
    payload_limit: PayloadLimit  # the largest payload its subscribers take (--max-payload)

    def publish(self, key: str, payload: bytes) -> None: ...

    def subscribe(self, key_expr: str, handler: Handler) -> None: ...

    def serve(self, key_expr: str, handler: QueryHandler) -> None: ...

    def query(
        self, selector: str, payload: bytes | None = None, timeout_s: float = 2.0
    ) -> list[tuple[str, bytes]]: ...

    def alive(self, key: str) -> None:
        """Hold a liveliness token on `key` until the bus closes."""
        ...

    def close(self) -> None: ...


def key_matches(key_expr: str, key: str) -> bool:
    """Zenoh's wildcard rules: `*` is exactly one chunk, `**` any number of chunks."""
    return _match(key_expr.split("/"), key.split("/"))


def _match(pattern: list[str], chunks: list[str]) -> bool:
    if not pattern:
        return not chunks
    head, rest = pattern[0], pattern[1:]
    if head == "**":
        return any(_match(rest, chunks[i:]) for i in range(len(chunks) + 1))
    if not chunks:
        return False
    return (head == "*" or head == chunks[0]) and _match(rest, chunks[1:])


class MemoryBus:
    """An in-process bus: delivery is synchronous, in publication order, on the caller's thread.

    Several services may share one MemoryBus, as they share a router over Zenoh.
    """

    def __init__(self, payload_limit: PayloadLimit | None = None):
        self.payload_limit = payload_limit or PayloadLimit()
        self._lock = threading.RLock()
        self._subscribers: list[tuple[str, Handler]] = []
        self._queryables: list[tuple[str, QueryHandler]] = []
        self.tokens: set[str] = set()
        self.published: list[tuple[str, bytes]] = []
        self.closed = False

    def publish(self, key: str, payload: bytes) -> None:
        with self._lock:
            self.published.append((key, payload))
            targets = [h for expr, h in self._subscribers if key_matches(expr, key)]
        for handler in targets:
            handler(key, payload)

    def subscribe(self, key_expr: str, handler: Handler) -> None:
        with self._lock:
            self._subscribers.append((key_expr, handler))

    def serve(self, key_expr: str, handler: QueryHandler) -> None:
        with self._lock:
            self._queryables.append((key_expr, handler))

    def query(
        self, selector: str, payload: bytes | None = None, timeout_s: float = 2.0
    ) -> list[tuple[str, bytes]]:
        key, _, parameters = selector.partition("?")
        with self._lock:
            targets = [(expr, h) for expr, h in self._queryables if key_matches(expr, key)
                       or key_matches(key, expr)]
        return [(expr, h(key, parameters, payload)) for expr, h in targets]

    def alive(self, key: str) -> None:
        with self._lock:
            self.tokens.add(key)

    def close(self) -> None:
        self.closed = True

    def messages(self, key_expr: str) -> list[tuple[str, bytes]]:
        """Everything published on keys matching key_expr, in order (for tests)."""
        with self._lock:
            return [(k, p) for k, p in self.published if key_matches(key_expr, k)]


class MessageWriter:
    """Publishes messages of one service: stamps session, sequence number and time.

    Sequence numbers count 0, 1, 2, ... per key, so a reader of one key (a recorder, a
    replay) sees gaps and duplicates from this publisher directly. A restarted service
    carries its counters on with `resume`.
    """

    def __init__(self, bus: Bus, clock: Callable[[], int] = now_ns):
        self.bus = bus
        self.clock = clock
        self._seq: dict[str, int] = defaultdict(int)
        self._lock = threading.Lock()

    def send(self, key: str, message_type: type[Message], session: str, /, **fields) -> Message:
        """Publish message_type(**fields) on key (positional-only: a field may be `key`)."""
        with self._lock:
            seq = self._seq[key]
            if seq > MAX_SEQ:
                raise OverflowError(f"{key}: sequence number {seq} is past {MAX_SEQ}")
            self._seq[key] = seq + 1
        message = message_type(session=session, seq=seq, stamp_ns=self.clock(), **fields)
        self.bus.publish(key, encode(message))
        return message

    def error(self, key: str, session: str, service: str, about: str, reason: str) -> Message:
        """Publish ErrorReported on the error key `key` about the input key `about`."""
        return self.send(key, ErrorReported, session, service=service, key=about, reason=reason)

    def next_seq(self, key: str) -> int:
        with self._lock:
            return self._seq.get(key, 0)

    def resume(self, key: str, next_seq: int) -> None:
        """Continue numbering `key` from next_seq (never backwards)."""
        with self._lock:
            self._seq[key] = max(self._seq.get(key, 0), next_seq)
