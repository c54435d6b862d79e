"""Which new sessions a learner opens (at a bounded rate per publisher and in all), and
whether the component holding a publisher's stream is still there (OwnersAlive).

A message naming a session the learner has neither live nor archived would open it. A
flood of made-up names (20 000 of them, each a session of its own) must not cost a session,
a snapshot file and a publisher each, nor the turns of the sessions that run, so new sessions
are admitted at most `per_s` a second from one publisher (its `source`, the Zenoh session
that published it: services/kit/bus.py's SourcedHandler; those naming no source share one
allowance; under the secure profile its certificate, the identity that signed its epoch:
services/runtime/signed.py, so a certificate's many processes share one allowance), with
bursts of `burst`, and at most `ALL` times that from all publishers together (a flood from
many Zenoh sessions or certificates is bounded as well). What is not admitted is refused
(too_many_sessions, counted in `refused`, and per certificate in `refused_by_certificate`,
the MAX_NAMED most refused); a session whose first message is refused is not kept either
(service.py). docs/operations.md, "Floods".
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING

from taskpref.schemas import keys
from taskpref.services.kit.bus import Bus
from taskpref.services.kit.rate import RateLimit, RateLimits

if TYPE_CHECKING:
    from .session import LearnerSession

__all__ = ["Admission", "OwnersAlive", "ALL"]

ALIVE_CHECK_S = 1.0  # how long whether a stream's owner is still there is taken as known
MAX_ALIVE_KNOWN = 1000

ALL = 4  # all publishers together: this many times one publisher's allowance
NO_SOURCE = "\0"  # the allowance of the messages that name no source
MAX_NAMED = 20  # certificates whose refusals rpc/status names


class Admission:
    def __init__(self, per_s: float, burst: float):
        self.per_s, self.burst = per_s, burst
        self._each = RateLimits(per_s, burst, max_names=10_000)
        self._all = RateLimit(ALL * per_s, ALL * burst)
        self.admitted = 0
        self.refused = 0
        self.by_certificate: dict[str, int] = {}  # certificate identity -> refused

    def admit(self, source: str | None, now_s: float, identity: str | None = None) -> str | None:
        """None if a new session from `source` (signed by certificate `identity`, under the
        secure profile) may open now; else why not."""
        if identity is not None:
            if not self._each.take("cert:" + identity, now_s):
                return self._refuse(identity, f"at most {self.per_s:g} new sessions a second"
                                              f" from one certificate (bursts of"
                                              f" {self.burst:g}; this one names {identity})")
        elif not self._each.take(NO_SOURCE if source is None else source, now_s):
            return self._refuse(None, f"at most {self.per_s:g} new sessions a second"
                                      f" from one publisher (bursts of {self.burst:g})")
        if not self._all.take(now_s):
            return self._refuse(identity, f"at most {ALL * self.per_s:g} new sessions a"
                                          f" second in all (bursts of {ALL * self.burst:g})")
        self.admitted += 1
        return None

    def _refuse(self, identity: str | None, why: str) -> str:
        self.refused += 1
        if identity is not None:
            self.by_certificate[identity] = self.by_certificate.get(identity, 0) + 1
            if len(self.by_certificate) > 10 * MAX_NAMED:  # keep the most refused
                most = sorted(self.by_certificate.items(), key=lambda kv: -kv[1])
                self.by_certificate = dict(most[:MAX_NAMED])
        return f"a new session refused: {why}"

    def describe(self) -> dict[str, object]:
        most = sorted(self.by_certificate.items(), key=lambda kv: -kv[1])[:MAX_NAMED]
        return {"per_publisher_per_s": self.per_s, "burst": self.burst,
                "all_per_s": ALL * self.per_s, "admitted": self.admitted,
                "refused": self.refused, "refused_by_certificate": dict(most)}


class OwnersAlive:
    """Whether the source holding a publisher's stream of a session is still there, asked of
    the bus (session.py, "Owners"; docs/architecture.md, "Whose stream")."""

    def __init__(self, bus: Bus, robot: str, channels: Iterable[str]):
        self.bus, self.robot, self.channels = bus, robot, tuple(channels)
        # (session, owner, claimant) -> (the owner still there, when asked)
        self._known: dict[tuple[str, str, str | None], tuple[bool, float]] = {}

    def alive(self, s: LearnerSession, owner: str, publisher: str, claimant: str | None,
              now_s: float) -> bool:
        """Whether `owner`, holding `publisher`'s stream of s, still publishes on one of the
        session's keys it published on, asked because `claimant` claims a newer epoch: at
        most once a second for the same claimant (a flood of newer epochs is not a flood of
        liveliness queries; a restarted publisher is a new claimant)."""
        asked = (s.name, owner, claimant)
        known = self._known.get(asked)
        if known is not None and now_s - known[1] < ALIVE_CHECK_S:
            return known[0]
        channels = [c for c, streams in s.windows.items() if publisher in streams]
        alive = self.bus.source_alive(
            owner, [keys.channel_key(self.robot, s.name, c)
                    for c in channels or self.channels], timeout_s=ALIVE_CHECK_S)
        self._known[asked] = (alive, now_s)
        while len(self._known) > MAX_ALIVE_KNOWN:
            self._known.pop(next(iter(self._known)))
        return alive
