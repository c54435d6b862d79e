"""`ZenohBus`: the `Bus` of services/kit/bus.py on one Zenoh session.

    with StopSignal() as stop, open_bus(options) as bus:
        bus.alive(alive_key(options.robot, "learner"))
        bus.wait_for_liveliness(alive_key(options.robot, "router"), timeout_s=10.0)
        run_service(bus, service, subscriptions, stop.event)

What goes over the wire:
- publish: one `zenoh.ext` AdvancedPublisher per key, declared on first use and kept: a cache
  of the last `cache_samples` samples, sample-miss detection (a sequence number on every
  sample, and a heartbeat every `heartbeat_s` saying the last one), publisher detection,
  congestion control BLOCK (a full queue slows the publisher down rather than drop).
  The heartbeat is periodic, not sporadic: a sporadic one goes out only after a new sample,
  so the last samples published while a link or the router was down were never recovered
  (the heartbeat saying so was lost with them); a periodic one brings them within a period
  of the link coming back.
- subscribe: an AdvancedSubscriber with heartbeat recovery: a gap in a publisher's sequence
  numbers is filled from that publisher's cache, in order; what cannot be recovered is
  reported (logged as an error, counted in `bus.missed`, passed to the bus's and the
  subscription's `on_miss` with the publisher's id and, once one of its samples has arrived,
  its key: each AdvancedPublisher publishes one key and stamps its id on every sample).
  Plain zenoh publishers (other programs) are received as well. `history=True` also fetches
  what the publishers there at subscription time still cache, at once (a recorder wants
  that); a publisher that appears later is received from the first of its samples that
  reaches the subscriber (what it cached before is not fetched). Without it, what those
  publishers cache comes all the same, within a heartbeat: the heartbeat's sequence number
  is a gap to the subscriber, and recovery fills it from the cache (measured with zenoh-ext
  1.10.2: a subscriber declared after five puts was given all five). A subscriber that
  comes late therefore takes old messages for what they are (the dialogue by the learner's
  clock, services/dialogue/service.py; the learner by its streams' sequence numbers).
- serve / query: a queryable whose handler's exception becomes an error reply (and whose
  None is no reply: the query is not its to answer); query
  targets every matching queryable with no consolidation, so each replier is heard.
- tell: a query (to every matching queryable of other sessions) whose replies are dropped
  as they come; it returns at once.
- alive: a liveliness token, held until close; watch_liveliness: a liveliness subscriber;
  liveliness_tokens: a liveliness get; wait_for_liveliness: liveliness subscribers with
  history until every key has a token (the module function of that name).

Callbacks (subscribe, serve, watch_liveliness) run on zenoh's threads: the handlers get raw
bytes and should only decode and enqueue (services/kit/worker.py). A handler's exception is
logged there and never reaches zenoh.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager, suppress
from typing import Any

import zenoh
from taskpref.services.kit.boundary import PayloadLimit
from taskpref.services.kit.bus import (
    Handler,
    LivelinessHandler,
    MissHandler,
    QueryHandler,
    SourcedHandler,
)
from zenoh.ext import (
    CacheConfig,
    HistoryConfig,
    MissDetectionConfig,
    RecoveryConfig,
    declare_advanced_publisher,
    declare_advanced_subscriber,
)

from .config import ZenohOptions, build_config
from .secure import SecureDir
from .signed import Signer, Verifier

__all__ = [
    "ZenohBus",
    "QueryError",
    "SessionOpenError",
    "MissHandler",
    "LivelinessHandler",
    "open_session",
    "open_bus",
    "wait_for_liveliness",
]

log = logging.getLogger("taskpref.runtime")


class SessionOpenError(ValueError):
    """No session: no router at the endpoints, or endpoints zenoh refuses (a user can fix it,
    so it is a ValueError, reported by the command line as one line)."""


class QueryError(RuntimeError):
    """A queryable answered with an error (its handler raised); `.replies` has the good ones."""

    def __init__(self, selector: str, errors: list[str], replies: list[tuple[str, bytes]]):
        super().__init__(f"query {selector!r} failed: {'; '.join(errors)}")
        self.selector = selector
        self.errors = errors
        self.replies = replies


class ZenohBus:
    """The Bus protocol on one zenoh.Session, which it owns and closes.

    Thread-safe: publish, subscribe, serve, query and alive may be called from any thread.
    """

    publisher_caches = True
    # Under the secure profile (open_bus with --secure): what signs this process's epochs
    # and what checks the others' (signed.py); None without it.
    signer: Signer | None = None
    verifier: Verifier | None = None

    def __init__(
        self,
        session: zenoh.Session,
        *,
        cache_samples: int = 1000,
        heartbeat_s: float = 1.0,
        on_miss: MissHandler | None = None,
        payload_limit: PayloadLimit | None = None,
        max_publishers: int = 1000,
    ):
        if cache_samples < 1:
            raise ValueError(f"cache_samples {cache_samples}: must be at least 1")
        if heartbeat_s <= 0:
            raise ValueError(f"heartbeat_s {heartbeat_s}: must be positive")
        if max_publishers < 1:
            raise ValueError(f"max_publishers {max_publishers}: must be at least 1")
        self.session = session
        self.cache_samples = cache_samples
        self.heartbeat_s = heartbeat_s
        self.on_miss = on_miss
        self.payload_limit = payload_limit or PayloadLimit()
        self.max_publishers = max_publishers
        self.missed = 0
        self.closed_publishers = 0  # least recently used ones, closed for want of room
        self._lock = threading.RLock()
        # By last use: every key published on has a publisher (with its cache and heartbeat),
        # and keys come from input too (an error about a session names it), so at most
        # max_publishers are kept and the least recently used is closed first.
        self._publishers: OrderedDict[str, Any] = OrderedDict()
        self._tokens: dict[str, zenoh.LivelinessToken] = {}
        self._declared: list[Any] = []  # subscribers, miss listeners, queryables
        self._closed = False

    # -- Bus ---------------------------------------------------------------------------

    def publish(self, key: str, payload: bytes) -> None:
        publisher = self._publishers.get(key)
        if publisher is None:
            publisher = self._publisher(key)
        else:  # no lock: a publisher declaring under it (a router down) must not hold this up
            with suppress(KeyError):  # closed meanwhile: it publishes this one still
                self._publishers.move_to_end(key)
        publisher.put(payload)

    def subscribe(self, key_expr: str, handler: Handler | SourcedHandler, *,
                  history: bool = False, on_miss: MissHandler | None = None,
                  sources: bool = False) -> None:
        """handler(key, payload) for every sample on key_expr, on a zenoh thread; on_miss
        (besides the bus's) for every loss that recovery could not fill; sources:
        handler(key, payload, source), the publishing session's zenoh id (the sample's
        source info: every AdvancedPublisher's sample has it; None for a plain put)."""
        keys_of_sources: dict[str, str] = {}  # publisher id -> its key, to name a miss's key

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            key = str(sample.key_expr)
            info = sample.source_info
            if info is not None:
                keys_of_sources[_source_id(info.source_id)] = key
            try:
                if sources:
                    handler(key, sample.payload.to_bytes(),
                            None if info is None else str(info.source_id.zid))
                else:
                    handler(key, sample.payload.to_bytes())
            except Exception:
                log.exception("subscriber %s: the handler failed on a sample of %s", key_expr, key)

        def on_sample_miss(miss) -> None:
            source = _source_id(miss.source)
            self._missed(key_expr, miss.nb, source, keys_of_sources.get(source), on_miss)

        with self._lock:
            self._check_open()
            subscriber = _declare(
                f"subscriber {key_expr!r}",
                declare_advanced_subscriber,
                self.session,
                key_expr,
                on_sample,
                # No late-publisher detection: in zenoh-ext 1.10.2 it queries each publisher's
                # cache again, and a live sample arriving before that reply is delivered first,
                # after which the older cached samples are dropped without a miss (seen as a
                # restarted recorder losing a key's first 8-85 messages in 2 of 12 runs). The
                # one history query at declaration holds live samples back until it is done.
                history=(
                    HistoryConfig(detect_late_publishers=False, max_samples=self.cache_samples)
                    if history else None
                ),
                recovery=RecoveryConfig(heartbeat=True),
            )
            self._declared.append(subscriber)
            self._declared.append(subscriber.sample_miss_listener(on_sample_miss))

    def source_alive(self, source: str, keys: Iterable[str], timeout_s: float = 2.0) -> bool:
        """Whether the session `source` still has a publisher on one of `keys`: every
        AdvancedPublisher holds a liveliness token <key>/@adv/pub/<zid>/<eid>/... (publisher
        detection), which goes when its process or its link does."""
        return any(self.liveliness_tokens(f"{key}/@adv/pub/{source}/**", timeout_s)
                   for key in keys)

    def serve(self, key_expr: str, handler: QueryHandler) -> None:
        """A queryable: replies handler(key, parameters, payload); an exception, an error reply.

        `key` is the query's key expression, `parameters` its selector parameters as a
        string ("session=s1"). The reply goes out on key_expr, or, if key_expr has
        wildcards, on the query's key (which must then be concrete).
        """
        concrete = _is_concrete(key_expr)

        def on_query(query: zenoh.Query) -> None:
            try:
                key = str(query.key_expr)
                payload = query.payload.to_bytes() if query.payload is not None else None
                try:
                    reply = handler(key, str(query.parameters), payload)
                except Exception as exc:
                    log.exception("queryable %s: the handler failed on %s",
                                  key_expr, query.selector)
                    query.reply_err(f"{type(exc).__name__}: {exc}".encode())
                    return
                if reply is None:  # not this one's to answer
                    return
                try:
                    query.reply(key_expr if concrete else key, reply)
                except Exception as exc:  # e.g. a reply that is not bytes, a wildcard key
                    log.exception("queryable %s: could not reply to %s", key_expr, query.selector)
                    query.reply_err(f"could not reply: {type(exc).__name__}: {exc}".encode())
            except Exception:
                log.exception("queryable %s: could not answer %s", key_expr, query.selector)
            finally:
                query.drop()  # the querier learns now, not at garbage collection, that we are done

        with self._lock:
            self._check_open()
            self._declared.append(
                _declare(f"queryable {key_expr!r}", self.session.declare_queryable,
                         key_expr, on_query)
            )

    def query(
        self, selector: str, payload: bytes | None = None, timeout_s: float = 2.0
    ) -> list[tuple[str, bytes]]:
        """Every reply of every matching queryable within timeout_s, as (key, payload).

        Raises QueryError if any queryable replied with an error.
        """
        self._check_open()
        replies = _declare(
            f"query {selector!r}",
            self.session.get,
            selector,
            payload=payload,
            timeout=timeout_s,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
        ok: list[tuple[str, bytes]] = []
        errors: list[str] = []
        for reply in replies:
            if reply.ok is not None:
                ok.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
            else:
                errors.append(reply.err.payload.to_bytes().decode("utf-8", "replace"))
        if errors:
            raise QueryError(selector, errors, ok)
        return ok

    def tell(self, selector: str, payload: bytes, timeout_s: float = 10.0) -> None:
        """`payload` to every queryable matching the selector in other zenoh sessions (this
        one's own would only be told what it said); nobody waits for the replies (a
        callback drops them), so this returns at once."""
        self._check_open()
        # A plain callable would get a Python thread of its own for each query (zenoh's
        # `indirect` callbacks): a thread started per replica told. The replies are only
        # looked at for an error, on zenoh's own thread.
        _declare(f"query {selector!r}", self.session.get, selector,
                 zenoh.handlers.Callback(_drop_reply, indirect=False), payload=payload,
                 timeout=timeout_s, target=zenoh.QueryTarget.ALL,
                 consolidation=zenoh.ConsolidationMode.NONE,
                 allowed_destination=zenoh.Locality.REMOTE)

    def forget(self, keys: Iterable[str]) -> None:
        """Close the publishers of keys no longer published on (with their caches and
        heartbeats); publishing there again declares a new one."""
        with self._lock:
            closing = [p for p in (self._publishers.pop(k, None) for k in keys) if p is not None]
        for publisher in closing:
            try:
                publisher.undeclare()
            except Exception:
                log.exception("bus: could not close a publisher")

    def alive(self, key: str) -> None:
        """Hold a liveliness token on `key` until the bus closes."""
        with self._lock:
            self._check_open()
            if key not in self._tokens:
                self._tokens[key] = _declare(
                    f"liveliness token {key!r}", self.session.liveliness().declare_token, key
                )

    def close(self) -> None:
        """Undeclare tokens, subscribers, queryables and publishers, then close the session."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities = [*self._tokens.values(), *reversed(self._declared),
                        *self._publishers.values()]
            self._tokens.clear()
            self._declared.clear()
            self._publishers.clear()
        for entity in entities:
            try:
                entity.undeclare()
            except Exception:
                log.exception("closing the bus: could not undeclare %r", entity)
        self.session.close()

    def watch_liveliness(
        self, key_expr: str, on_change: LivelinessHandler, *, history: bool = True
    ) -> None:
        """on_change(key, alive) as tokens on key_expr appear and go (with history: also
        once for each token present now), on a zenoh thread."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness watcher %s: the handler failed", key_expr)

        with self._lock:
            self._check_open()
            self._declared.append(
                _declare(f"liveliness subscriber {key_expr!r}",
                         self.session.liveliness().declare_subscriber,
                         key_expr, on_sample, history=history)
            )

    def liveliness_tokens(self, key_expr: str, timeout_s: float = 2.0) -> list[str]:
        """The keys of the tokens on key_expr now (a liveliness get). Ask before declaring a
        liveliness subscriber with history on an overlapping key in this session: zenoh
        1.10.2 then answers the get with nothing (see wait_for_liveliness)."""
        self._check_open()
        replies = _declare(f"liveliness get {key_expr!r}", self.session.liveliness().get,
                           key_expr, timeout=timeout_s)
        return sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)

    def wait_for_liveliness(self, keys: str | Iterable[str], timeout_s: float = 10.0) -> None:
        """See the module function `wait_for_liveliness`."""
        self._check_open()
        wait_for_liveliness(self.session, keys, timeout_s)

    # -- beyond the Bus protocol ---------------------------------------------------------

    @property
    def zid(self) -> str:
        return str(self.session.zid())

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> ZenohBus:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals -----------------------------------------------------------------------

    def _publisher(self, key: str):
        with self._lock:
            self._check_open()
            publisher = self._publishers.get(key)
            if publisher is None:
                publisher = _declare(
                    f"publisher {key!r}",
                    declare_advanced_publisher,
                    self.session,
                    key,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    cache=CacheConfig(max_samples=self.cache_samples),
                    sample_miss_detection=MissDetectionConfig(heartbeat=self.heartbeat_s),
                    publisher_detection=True,
                )
                self._publishers[key] = publisher
                if len(self._publishers) > self.max_publishers:
                    self._close_least_used()
            return publisher

    def _close_least_used(self) -> None:
        _, oldest = self._publishers.popitem(last=False)
        if not self.closed_publishers:
            log.warning("bus: more than %d keys published on; the least recently used"
                        " publishers are closed (with their caches)", self.max_publishers)
        self.closed_publishers += 1
        try:
            oldest.undeclare()
        except Exception:
            log.exception("bus: could not close a publisher")

    def _missed(self, key_expr: str, n: int, source: str, key: str | None,
                on_miss: MissHandler | None) -> None:
        with self._lock:
            self.missed += n
        log.error("subscriber %s: %d sample(s) of %s from publisher %s were lost", key_expr, n,
                  key or "an unknown key", source)
        for handler in (self.on_miss, on_miss):
            if handler is None:
                continue
            try:
                handler(key_expr, n, source, key)
            except Exception:
                log.exception("subscriber %s: the on_miss handler failed", key_expr)

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("the bus is closed")


def _declare(what: str, declare: Callable[..., Any], *args, **kwargs) -> Any:
    """Call a zenoh declaration; its ZError becomes a ValueError naming what was declared."""
    try:
        return declare(*args, **kwargs)
    except zenoh.ZError as exc:
        message = str(exc).split(" at /", 1)[0].strip()
        raise ValueError(f"{what}: {message}") from None


def _drop_reply(reply: zenoh.Reply) -> None:
    if reply.err is not None:
        log.warning("a told queryable answered with an error: %s",
                    reply.err.payload.to_bytes().decode("utf-8", "replace"))


def _source_id(entity: zenoh.EntityGlobalId) -> str:
    """A publisher's id as "<zenoh id of its session>:<entity id>"."""
    return f"{entity.zid}:{entity.eid}"


def _is_concrete(key_expr: str) -> bool:
    return not any("*" in chunk for chunk in key_expr.split("/"))


@contextmanager
def open_session(options: ZenohOptions | zenoh.Config) -> Iterator[zenoh.Session]:
    """A zenoh session, closed on exit; a failure to connect names the endpoints tried."""
    config = build_config(options) if isinstance(options, ZenohOptions) else options
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        message = str(exc).split(" at /", 1)[0].strip()
        hint = ""
        if isinstance(options, ZenohOptions) and (options.mode or "client") == "client":
            hint = " (is a router running there? start one with `taskpref router`)"
        raise SessionOpenError(f"could not open a zenoh session: {message}{hint}") from None
    try:
        yield session
    finally:
        session.close()


@contextmanager
def open_bus(options: ZenohOptions | zenoh.Config, **bus_options) -> Iterator[ZenohBus]:
    """`with open_bus(options) as bus:` a ZenohBus on a new session, all of it closed on exit.

    bus_options go to ZenohBus (cache_samples, heartbeat_s, on_miss, payload_limit; the
    last from the options' --max-payload if not given).
    """
    if isinstance(options, ZenohOptions):
        bus_options.setdefault("payload_limit", options.payload_limit)
    with open_session(options) as session:
        bus = ZenohBus(session, **bus_options)
        if isinstance(options, ZenohOptions) and options.secure is not None:
            d = SecureDir(options.secure)
            bus.signer = Signer(d.cert(options.role, options.certificate),
                                d.key(options.role, options.certificate))
            bus.verifier = Verifier(d.ca)
        try:
            yield bus
        finally:
            bus.close()


def wait_for_liveliness(
    bus_or_session: ZenohBus | zenoh.Session,
    keys: str | Iterable[str],
    timeout_s: float = 10.0,
) -> None:
    """Block until every key expression in `keys` matches a live liveliness token.

    One liveliness subscriber per key expression, declared with history: zenoh reports the
    tokens already there, then every change, so a token declared in between is not missed;
    no sleeping, no polling. TimeoutError names the keys still missing after timeout_s.

    Why not a subscriber plus a liveliness get: in zenoh 1.10.2 a client session that holds
    a liveliness subscriber with history on an overlapping key (watch_liveliness) gets no
    reply to a liveliness get, always while that subscriber's history is in flight and
    sometimes afterwards (measured: 200/200 and 4/50 gets empty); subscribers with history
    were never wrong (0/200).
    """
    session = bus_or_session.session if isinstance(bus_or_session, ZenohBus) else bus_or_session
    wanted = [keys] if isinstance(keys, str) else list(keys)
    if not wanted:
        return
    changed = threading.Condition()
    present: dict[str, set[str]] = {k: set() for k in wanted}

    def callback(expr: str):
        def on_sample(sample: zenoh.Sample) -> None:
            with changed:
                if sample.kind == zenoh.SampleKind.PUT:
                    present[expr].add(str(sample.key_expr))
                else:
                    present[expr].discard(str(sample.key_expr))
                changed.notify_all()
        return on_sample

    liveliness = session.liveliness()
    subscribers = []
    deadline = time.monotonic() + timeout_s
    try:
        for expr in wanted:
            subscribers.append(_declare(f"liveliness subscriber {expr!r}",
                                        liveliness.declare_subscriber, expr, callback(expr),
                                        history=True))
        with changed:
            while missing := [k for k in wanted if not present[k]]:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(
                        f"no liveliness token after {timeout_s:g} s on: {', '.join(missing)}"
                    )
                changed.wait(remaining)
    finally:
        for subscriber in subscribers:
            subscriber.undeclare()
