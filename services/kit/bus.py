"""The transport seen by a service: publish, subscribe, queries, liveliness.

A service's logic talks to a `Bus` and never to zenoh directly. `services.runtime` gives
the Zenoh implementation; `MemoryBus` here is the in-process one for logic tests (the fake
beside the real thing: the integration tests run the same services over Zenoh).

`MessageWriter` stamps outgoing messages with the session, a sequence number per key and
the time, and encodes them as JSON.
"""

from __future__ import annotations

import json
import logging
import threading
from collections import defaultdict
from collections.abc import Callable, Iterable
from typing import Protocol

from taskpref.schemas.messages import (
    MAX_SEQ,
    ErrorCode,
    ErrorReported,
    Message,
    clip,
    encode,
    now_ns,
)

from .boundary import PayloadLimit

__all__ = [
    "Bus", "Handler", "SourcedHandler", "QueryHandler", "MissHandler", "LivelinessHandler",
    "MemoryBus",
    "MessageWriter", "key_matches", "query_json", "query_json_all", "GONE",
]

log = logging.getLogger("taskpref.bus")

# The payload a liveliness event is queued with when its token went (b"" when it came).
GONE = b"gone"

# handler(key, payload): called on a transport thread; keep it to decode-and-enqueue.
Handler = Callable[[str, bytes], None]
# handler(key, payload, source) of a subscription with sources=True: `source` is who
# published it, the publishing Zenoh session's id (the sample's source info), None when the
# sample names none (a plain put of another program)
SourcedHandler = Callable[[str, bytes, str | None], None]
# handler(key, parameters, payload) -> reply payload, or None for no reply (not this
# service's to answer: another learner's session)
QueryHandler = Callable[[str, str, bytes | None], bytes | None]
# on_miss(key_expr of the subscription, number of samples lost, the publisher's id
# "<zid>:<eid>", the publisher's key or None if none of its samples has arrived yet)
MissHandler = Callable[[str, int, str, str | None], None]
# on_change(token key, alive)
LivelinessHandler = Callable[[str, bool], None]


class Bus(Protocol):
    payload_limit: PayloadLimit  # the largest payload its subscribers take (--max-payload)
    # Whether its publishers keep caches that a subscription with history fetches (Zenoh's
    # do; in memory there are none: a subscriber gets what is published after it subscribed)
    publisher_caches: bool

    def publish(self, key: str, payload: bytes) -> None: ...

    def subscribe(self, key_expr: str, handler: Handler | SourcedHandler, *,
                  history: bool = False, on_miss: MissHandler | None = None,
                  sources: bool = False) -> None:
        """handler(key, payload) for every message on key_expr. history: also what the
        publishers there now still cache; on_miss: what was lost for good (a bus that
        loses nothing never calls it); sources: handler(key, payload, source), who
        published it (SourcedHandler)."""
        ...

    def source_alive(self, source: str, keys: Iterable[str], timeout_s: float = 2.0) -> bool:
        """Whether the publisher `source` (a SourcedHandler's) still publishes on any of
        `keys`: its process and its link are there."""
        ...

    def serve(self, key_expr: str, handler: QueryHandler) -> None: ...

    def query(
        self, selector: str, payload: bytes | None = None, timeout_s: float = 2.0
    ) -> list[tuple[str, bytes]]: ...

    def tell(self, selector: str, payload: bytes) -> None:
        """A query whose replies nobody waits for: `payload` to every matching queryable,
        returning at once (a learner's replica of a session to the other learners)."""
        ...

    def alive(self, key: str) -> None:
        """Hold a liveliness token on `key` until the bus closes."""
        ...

    def watch_liveliness(self, key_expr: str, on_change: LivelinessHandler, *,
                         history: bool = True) -> None:
        """on_change(key, alive) as tokens on key_expr come and go (with history: also once
        for each token there now), on a transport thread."""
        ...

    def liveliness_tokens(self, key_expr: str, timeout_s: float = 2.0) -> list[str]:
        """The keys of the tokens on key_expr now, sorted."""
        ...

    def wait_for_liveliness(self, keys: str | Iterable[str], timeout_s: float = 10.0) -> None:
        """Block until every key expression in `keys` matches a token; TimeoutError
        "no liveliness token after T s on: <the keys missing>" otherwise."""
        ...

    def forget(self, keys: Iterable[str]) -> None:
        """Close the publishers of these keys (their caches and heartbeats): nothing more
        goes out on them from this process (a finished session's keys)."""
        ...

    def close(self) -> None: ...


def query_json(bus: Bus, selector: str, *, service: str, timeout_s: float = 2.0
               ) -> dict | None:
    """The JSON object one `service` replied to a query with, a reply without an "error"
    field first; None if none replied (or the query failed, which is logged). A reply that
    names another service is not its: other services answer rpc/status too. Of several
    learners only the session's own answers; should two answer (one that has the session and
    one that does not know it), the one that has it is taken."""
    replies = query_json_all(bus, selector, service=service, timeout_s=timeout_s)
    return next((r for r in replies if "error" not in r), replies[0] if replies else None)


def query_json_all(bus: Bus, selector: str, *, service: str, timeout_s: float = 2.0
                   ) -> list[dict]:
    """Every JSON object `service` replied with (each learner answers rpc/status)."""
    try:
        replies = bus.query(selector, timeout_s=timeout_s)
    except Exception as exc:  # a failed query is a missing reply to the caller
        log.warning("%s: %s", selector, exc)
        return []
    out = []
    for _, payload in replies:
        try:
            reply = json.loads(payload)
        except ValueError:
            continue
        if isinstance(reply, dict) and reply.get("service", service) == service:
            out.append(reply)
    return out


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

    Several services may share one MemoryBus, as they share a router over Zenoh. Nothing
    is cached (a subscription's history brings nothing) and nothing is lost. What the bus
    publishes names no source; `client(source)` is a view of it whose messages name
    `source`, as another process's would, until the view is closed.
    """

    publisher_caches = False
    # What signs the epochs of the messages written on it and what checks them (the secure
    # profile's, services/runtime/signed.py): none unless a test sets them.
    signer = None
    verifier = None

    def __init__(self, payload_limit: PayloadLimit | None = None):
        self.payload_limit = payload_limit or PayloadLimit()
        self._lock = threading.RLock()
        self._tokens_changed = threading.Condition(self._lock)
        self._subscribers: list[tuple[str, Handler | SourcedHandler, bool]] = []
        self._sources: dict[str, set[str]] = {}  # an open client's source -> its keys
        self._queryables: list[tuple[str, QueryHandler]] = []
        self._watchers: list[tuple[str, LivelinessHandler]] = []
        self.tokens: set[str] = set()
        self.published: list[tuple[str, bytes]] = []
        self.closed = False

    def publish(self, key: str, payload: bytes, *, source: str | None = None) -> None:
        with self._lock:
            self.published.append((key, payload))
            if source is not None:
                self._sources.setdefault(source, set()).add(key)
            targets = [(h, sourced) for expr, h, sourced in self._subscribers
                       if key_matches(expr, key)]
        for handler, sourced in targets:
            if sourced:
                handler(key, payload, source)
            else:
                handler(key, payload)

    def subscribe(self, key_expr: str, handler: Handler | SourcedHandler, *,
                  history: bool = False, on_miss: MissHandler | None = None,
                  sources: bool = False) -> None:
        with self._lock:
            self._subscribers.append((key_expr, handler, sources))

    def client(self, source: str) -> _Client:
        """This bus as another process on it sees it: what it publishes names `source`."""
        with self._lock:
            self._sources.setdefault(source, set())
        return _Client(self, source)

    def source_alive(self, source: str, keys: Iterable[str], timeout_s: float = 2.0) -> bool:
        with self._lock:
            published = self._sources.get(source)
            return published is not None and any(key_matches(k, p) for k in keys
                                                  for p in published)

    def _source_gone(self, source: str) -> None:
        with self._lock:
            self._sources.pop(source, None)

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
        replies = [(expr, h(key, parameters, payload)) for expr, h in targets]
        return [(expr, reply) for expr, reply in replies if reply is not None]

    def tell(self, selector: str, payload: bytes) -> None:
        self.query(selector, payload)

    def alive(self, key: str) -> None:
        self._token(key, True)

    def withdraw(self, key: str) -> None:
        """The token on `key` goes (its process ended): for tests of what follows."""
        self._token(key, False)

    def watch_liveliness(self, key_expr: str, on_change: LivelinessHandler, *,
                         history: bool = True) -> None:
        with self._lock:
            self._watchers.append((key_expr, on_change))
            present = sorted(k for k in self.tokens if key_matches(key_expr, k))
        if history:
            for key in present:
                on_change(key, True)

    def liveliness_tokens(self, key_expr: str, timeout_s: float = 2.0) -> list[str]:
        with self._lock:
            return sorted(k for k in self.tokens if key_matches(key_expr, k))

    def wait_for_liveliness(self, keys: str | Iterable[str], timeout_s: float = 10.0) -> None:
        wanted = [keys] if isinstance(keys, str) else list(keys)

        def missing() -> list[str]:
            return [w for w in wanted if not any(key_matches(w, k) for k in self.tokens)]

        with self._tokens_changed:
            if not self._tokens_changed.wait_for(lambda: not missing(), timeout_s):
                raise TimeoutError(f"no liveliness token after {timeout_s:g} s on:"
                                   f" {', '.join(missing())}")

    def _token(self, key: str, alive: bool) -> None:
        with self._tokens_changed:
            if (key in self.tokens) == alive:
                return
            if alive:
                self.tokens.add(key)
            else:
                self.tokens.discard(key)
            self._tokens_changed.notify_all()
            targets = [h for expr, h in self._watchers if key_matches(expr, key)]
        for handler in targets:
            handler(key, alive)

    def forget(self, keys: Iterable[str]) -> None:
        pass  # no publishers, caches or heartbeats to release in memory

    def close(self) -> None:
        self.closed = True

    def messages(self, key_expr: str) -> list[tuple[str, bytes]]:
        """Everything published on keys matching key_expr, in order (for tests)."""
        with self._lock:
            return [(k, p) for k, p in self.published if key_matches(key_expr, k)]


class _Client:
    """A MemoryBus as one process of its own uses it (MemoryBus.client): its publications
    name its source; closed, the source is gone (source_alive)."""

    def __init__(self, bus: MemoryBus, source: str):
        self._bus, self.source = bus, source

    def publish(self, key: str, payload: bytes) -> None:
        self._bus.publish(key, payload, source=self.source)

    def close(self) -> None:
        self._bus._source_gone(self.source)

    def __getattr__(self, name: str):
        return getattr(self._bus, name)


class MessageWriter:
    """Publishes messages of one service: stamps session, sequence number, time and stream.

    Sequence numbers count 0, 1, 2, ... per key, so a reader of one key (a recorder, a
    replay) sees gaps and duplicates from this publisher directly. A restarted service
    carries its counters on with `resume`.

    The stream: `publisher` names the publishing service, `epoch` this instance of it (the
    wall clock at its start, so a restarted publisher is a newer stream), and `order` counts
    0, 1, 2, ... per session over every key, so that consumers can put a publisher's
    messages of a session back in publish order across keys (services/kit/ordering.py).
    """

    def __init__(self, bus: Bus, clock: Callable[[], int] = now_ns, *, publisher: str = "",
                 epoch: int | None = None):
        self.bus = bus
        self.clock = clock
        self.publisher = publisher
        self.epoch = now_ns() if epoch is None else epoch
        # under the secure profile, each message carries its session's signed epoch
        self.signer = getattr(bus, "signer", None)
        self._seq: dict[str, int] = defaultdict(int)
        self._order: dict[str, int] = defaultdict(int)
        self._lock = threading.Lock()

    def stamp(self, key: str, message_type: type[Message], session: str, /, *,
              ordered: bool = True, **fields) -> Message:
        """message_type(**fields) numbered for `key` and `session`, not published (a caller
        that must persist a message before it goes out publishes `encode(message)` itself).

        ordered=False: outside the stream (order None), for side reports such as errors and
        utterances that no consumer needs in order with the rest.
        """
        with self._lock:
            seq = self._seq[key]
            if seq > MAX_SEQ:
                raise OverflowError(f"{key}: sequence number {seq} is past {MAX_SEQ}")
            self._seq[key] = seq + 1
            order = None
            if ordered:
                order = self._order[session]
                self._order[session] = order + 1
        if self.signer is not None:
            fields["proof"] = self.signer.proof(session, self.publisher, self.epoch)
        return message_type(session=session, seq=seq, stamp_ns=self.clock(),
                            publisher=self.publisher, epoch=self.epoch, order=order, **fields)

    def send(self, key: str, message_type: type[Message], session: str, /, *,
             ordered: bool = True, **fields) -> Message:
        """Publish message_type(**fields) on key (positional-only: a field may be `key`)."""
        message = self.stamp(key, message_type, session, ordered=ordered, **fields)
        self.bus.publish(key, encode(message))
        return message

    def error(self, key: str, session: str, service: str, about: str, reason: str,
              code: str = ErrorCode.MALFORMED) -> Message:
        """Publish ErrorReported on the error key `key` about the input key `about`."""
        return self.send(key, ErrorReported, session, ordered=False, service=service,
                         key=clip(about), reason=clip(reason), code=str(code))

    def next_seq(self, key: str) -> int:
        with self._lock:
            return self._seq.get(key, 0)

    def resume(self, key: str, next_seq: int) -> None:
        """Continue numbering `key` from next_seq (never backwards)."""
        with self._lock:
            self._seq[key] = max(self._seq.get(key, 0), next_seq)
