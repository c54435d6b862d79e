"""Each publisher's messages of a session, back in publish order across its keys.

Zenoh delivers a publisher's samples of one key in order, and nothing more: a sample that
was lost and recovered from the publisher's cache arrives after later samples of its other
keys (a DemoStarted after the action that follows it). Every message states its stream
(`publisher`, `epoch`, and `order` = 0, 1, 2, ... per session over the publisher's keys;
schemas/messages.py), and `StreamOrder` releases a stream's messages in that order:

- the next message of a stream is released at once, with any held ones that follow it;
- a message ahead of the next one is held until the gap fills, at most `hold_s` seconds;
  then the stream goes on without what is missing (and says so once in the log);
- a message behind the stream (a late one, a duplicate) is released at once: the service
  judges it by its per-key sequence number, as it would without ordering;
- the first message of a stream sets where it starts (a consumer that joins late does not
  wait for what it will never get); messages without a stream (order None: recordings
  made before streams, other programs) and payloads that do not decode go straight through;
- a message far ahead of its stream (more than `max_gap`) goes through without moving it,
  so one stranger's number cannot stall a stream or make it skip its real messages;
- a stream is also its source's (who published it, when the transport says: the Zenoh
  session, services/kit/bus.py's SourcedHandler), so a stranger's messages under a real
  publisher's name and epoch are a stream of their own and never move the real one.

Pure logic (no transport, no threads): `kit.worker.Inbox` drives it.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass, field

import msgspec

__all__ = ["StreamOrder"]

log = logging.getLogger("taskpref.ordering")

Item = tuple[str, bytes, str | None]  # key, payload, source


class _Envelope(msgspec.Struct):
    """The fields of any message that place it in its stream (the rest is ignored)."""

    session: str = ""
    publisher: str = ""
    epoch: int = 0
    order: int | None = None


_DECODER = msgspec.json.Decoder(_Envelope)


_Name = tuple[str, str, int, str | None]  # session, publisher, epoch, source


@dataclass
class _Stream:
    next: int
    held: dict[int, tuple[Item, float]] = field(default_factory=dict)


class StreamOrder:
    """put() a message as it arrives, get back what may be handled now; due() releases what
    waited hold_s for a gap that did not fill.

    hold_s:      longest a message waits for the ones before it (recovery from a publisher's
                 cache takes a heartbeat period and a query).
    max_gap:     a message further ahead than this is passed through without moving the stream.
    max_streams: streams remembered (least recently used forgotten first).
    """

    def __init__(self, hold_s: float = 3.0, *, max_gap: int = 1000, max_streams: int = 10_000):
        if not hold_s > 0:
            raise ValueError(f"hold_s must be positive, got {hold_s}")
        self.hold_s = hold_s
        self.max_gap = max_gap
        self.max_streams = max_streams
        self.skipped = 0  # messages given up on
        self._streams: OrderedDict[_Name, _Stream] = OrderedDict()
        self._waiting: set[_Name] = set()  # streams holding messages
        self._evicted: list[Item] = []  # held by a stream forgotten for want of room

    def put(self, key: str, payload: bytes, now_s: float, source: str | None = None
            ) -> list[Item]:
        item = (key, payload, source)
        try:
            envelope = _DECODER.decode(payload)
        except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
            return [item]
        order = envelope.order
        if order is None or not isinstance(order, int) or order < 0:
            return [item]
        name = (envelope.session, envelope.publisher, envelope.epoch, source)
        stream = self._streams.get(name)
        if stream is None:
            self._remember(name, _Stream(next=order + 1))
            return [item, *self._take_evicted()]
        self._streams.move_to_end(name)
        if order < stream.next or order > stream.next + self.max_gap:
            return [item]
        if order > stream.next:
            if len(stream.held) >= self.max_gap:
                return [item]
            stream.held.setdefault(order, (item, now_s))
            self._waiting.add(name)
            return []
        stream.next = order + 1
        return [item, *self._release_following(name, stream)]

    def due(self, now_s: float) -> list[Item]:
        """What has waited hold_s or longer, with everything that follows it in order."""
        out: list[Item] = self._take_evicted()
        for name in list(self._waiting):
            stream = self._streams[name]
            while stream.held and min(t for _, t in stream.held.values()) <= now_s - self.hold_s:
                first = min(stream.held)
                missing = first - stream.next
                self.skipped += missing
                log.warning("session %s: %d message(s) of %s (orders %d..%d) did not arrive"
                            " within %g s; going on without them", name[0], missing,
                            name[1] or "a publisher", stream.next, first - 1, self.hold_s)
                stream.next = first
                out += self._release_following(name, stream)
        return out

    @property
    def held(self) -> int:
        return sum(len(s.held) for s in self._streams.values())

    def _release_following(self, name: _Name, stream: _Stream) -> list[Item]:
        out = []
        while stream.next in stream.held:
            item, _ = stream.held.pop(stream.next)
            out.append(item)
            stream.next += 1
        if not stream.held:
            self._waiting.discard(name)
        return out

    def _remember(self, name: _Name, stream: _Stream) -> None:
        self._streams[name] = stream
        while len(self._streams) > self.max_streams:
            old_name, old = self._streams.popitem(last=False)
            self._waiting.discard(old_name)
            self._evicted += [item for _, (item, _) in sorted(old.held.items())]

    def _take_evicted(self) -> list[Item]:
        out, self._evicted = self._evicted, []
        return out
