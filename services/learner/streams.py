"""A session's input streams: which messages of a publisher the learner takes, and from whom.

Streams: each input channel keeps, per publisher (`publisher`), the epoch of the instance it
takes messages from and the last sequence number taken. A message of a newer epoch is a
restarted publisher and starts its window again; one of an older epoch is refused
(superseded); within an epoch a sequence number at or below the last is a duplicate, and one
more than `WINDOW` ahead is refused without moving the window (a stranger's 10^18 cannot
lock the real publisher out).

Owners: a publisher's stream of the session belongs to the component that opened it, the
`source` of its first message (the Zenoh session that published it: services/kit/bus.py's
SourcedHandler). A message under that publisher's name from another source is refused
(not_owner) before any window moves: with the stream's epoch (it would make the real
publisher's next message a duplicate), or with a newer one while the owner is still there
(`alive`: it would supersede it). A newer epoch from another source once the owner is gone is
the publisher restarted (a new process is a new Zenoh session): it owns the stream from then
on. A stream opened by a message that names no source (a plain put, a recording) has no
owner to check, and a nameless publisher (`publisher` "") no owner at all. Under the secure
profile a stream also belongs to the certificate that signed its epoch (`identity`,
services/runtime/signed.py): a message signed by another is refused (not_owner) whatever its
epoch, and a newer epoch signed by the same one is that component restarted, there or not.
docs/architecture.md, "Whose stream".
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from taskpref.schemas.messages import ErrorCode, Message, now_ns

__all__ = ["WINDOW", "FUTURE_EPOCH_NS", "Refused", "Window", "Owner", "SourceAlive",
           "check_stream"]

# How far ahead of a stream's last sequence number a message may be (a publisher's cache
# holds 1000 messages per key, so nothing further ahead can be a real gap being filled).
WINDOW = 1000
# A publisher's epoch (its start, in ns) this far in the future is not believed.
FUTURE_EPOCH_NS = 24 * 3600 * 10**9


class Refused(Exception):
    """An input the session does not take: `code` (an ErrorCode) and `reason` (English)."""

    def __init__(self, code: ErrorCode, reason: str):
        super().__init__(reason)
        self.code = code
        self.reason = reason


@dataclass
class Window:
    """What one publisher's stream on one input channel has given: its epoch, last seq."""

    epoch: int
    last: int


@dataclass(frozen=True)
class Owner:
    """Whose a publisher's stream of the session is: the epoch of the instance that holds it,
    the source it came from (None: its messages name none) and the certificate identity
    that signed that epoch (None: not under the secure profile)."""

    epoch: int
    source: str | None
    identity: str | None = None


# alive(owner, publisher, source): whether `owner`, the source holding that publisher's
# stream, is still there (asked because `source` claims a newer epoch of it)
SourceAlive = Callable[[str, str, str | None], bool]


def _who(source: str | None) -> str:
    return "a publisher that names no source" if source is None else f"Zenoh session {source}"


def check_stream(windows: dict[str, dict[str, Window]], owners: dict[str, Owner], channel: str,
                 m: Message, source: str | None, alive: SourceAlive | None,
                 identity: str | None = None) -> Callable[[], None]:
    """Refused if m is not the next of its publisher's stream, or not from the component
    whose stream it is; else how to accept it."""
    owner = owners.get(m.publisher) if m.publisher else None  # a nameless one: none
    if owner is not None:
        if m.epoch < owner.epoch:
            raise Refused(ErrorCode.SUPERSEDED,
                          f"from an earlier instance of {m.publisher or 'its publisher'}"
                          f" (epoch {m.epoch}), which epoch {owner.epoch} replaced")
        name = m.publisher or "its publisher"
        if owner.identity is not None and identity != owner.identity:
            raise Refused(ErrorCode.NOT_OWNER,
                          f"under {name}'s name (epoch {m.epoch}) signed by certificate"
                          f" {identity or '(none)'}, not by {owner.identity}, whose"
                          " stream it is")
        restarted = identity is not None and m.epoch > owner.epoch  # signed by the owner
        if owner.source is not None and source != owner.source and not restarted:
            if m.epoch == owner.epoch:
                raise Refused(ErrorCode.NOT_OWNER,
                              f"under {name}'s name and epoch {m.epoch} from another"
                              f" component ({_who(source)}) than the one whose stream it"
                              f" is ({_who(owner.source)})")
            if alive is None or alive(owner.source, m.publisher, source):
                raise Refused(ErrorCode.NOT_OWNER,
                              f"a newer instance of {name} (epoch {m.epoch}) from another"
                              f" component ({_who(source)}) while the one whose stream it"
                              f" is ({_who(owner.source)}) is still there")
    streams = windows.setdefault(channel, {})
    w = streams.get(m.publisher)
    if w is not None and m.epoch < w.epoch:
        raise Refused(ErrorCode.SUPERSEDED,
                      f"from an earlier instance of {m.publisher or 'its publisher'} (epoch"
                      f" {m.epoch}), which epoch {w.epoch} replaced")
    if w is not None and m.epoch == w.epoch:
        if m.seq <= w.last:
            raise Refused(ErrorCode.DUPLICATE,
                          f"duplicate or replayed message: seq {m.seq} on this key was"
                          f" already seen (last accepted seq {w.last})")
        if m.seq > w.last + WINDOW:
            raise Refused(ErrorCode.OUT_OF_WINDOW,
                          f"seq {m.seq} is more than {WINDOW} ahead of the last accepted"
                          f" ({w.last})")
    else:  # a publisher (or an instance of it) not seen before on this channel
        if m.seq >= WINDOW:
            raise Refused(ErrorCode.OUT_OF_WINDOW,
                          f"seq {m.seq} cannot open a stream (a new publisher starts"
                          f" below {WINDOW})")
        if m.epoch > now_ns() + FUTURE_EPOCH_NS:
            raise Refused(ErrorCode.OUT_OF_WINDOW,
                          f"epoch {m.epoch} lies more than a day in the future")

    def accept() -> None:
        streams[m.publisher] = Window(m.epoch, m.seq)
        if m.publisher and (owner is None or m.epoch > owner.epoch):
            owners[m.publisher] = Owner(m.epoch, source, identity)

    return accept
