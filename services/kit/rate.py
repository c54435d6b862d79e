"""Rates: how much of something is taken per second, with a burst (a token bucket).

    limit = RateLimit(per_s=2.0, burst=4)
    if not limit.take(now_s):
        refuse("too many: at most 2 a second")

`RateLimits` keeps one bucket per name (a publisher, a connection, a certificate) and forgets
the least recently used beyond `max_names`, so a flood of names costs bounded memory (a name
forgotten starts again with a full burst, which `max_names` bounds too). Pure logic: the
caller gives the time.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

__all__ = ["RateLimit", "RateLimits"]


@dataclass
class RateLimit:
    """At most `burst` at once, then `per_s` a second."""

    per_s: float
    burst: float
    _tokens: float | None = None
    _at: float = 0.0

    def __post_init__(self):
        if not self.per_s > 0 or not self.burst >= 1:
            raise ValueError(f"rate {self.per_s}/s, burst {self.burst}: the rate must be"
                             " positive and the burst at least 1")

    def take(self, now_s: float, n: float = 1.0) -> bool:
        """Whether `n` may be taken now (and takes it if so)."""
        if self._tokens is None:
            self._tokens, self._at = self.burst, now_s
        self._tokens = min(self.burst, self._tokens + max(0.0, now_s - self._at) * self.per_s)
        self._at = now_s
        if self._tokens < n:
            return False
        self._tokens -= n
        return True

    def describe(self) -> str:
        return f"at most {self.per_s:g} a second (bursts of {self.burst:g})"


class RateLimits:
    """A RateLimit per name, the `max_names` most recently used kept."""

    def __init__(self, per_s: float, burst: float, *, max_names: int = 10_000):
        RateLimit(per_s, burst)  # checked once, here
        if max_names < 1:
            raise ValueError(f"max_names {max_names}: must be at least 1")
        self.per_s, self.burst, self.max_names = per_s, burst, max_names
        self._limits: OrderedDict[str, RateLimit] = OrderedDict()

    def take(self, name: str, now_s: float, n: float = 1.0) -> bool:
        limit = self._limits.get(name)
        if limit is None:
            limit = self._limits[name] = RateLimit(self.per_s, self.burst)
            while len(self._limits) > self.max_names:
                self._limits.popitem(last=False)
        else:
            self._limits.move_to_end(name)
        return limit.take(now_s, n)

    def describe(self) -> str:
        return RateLimit(self.per_s, self.burst).describe()

    def __len__(self) -> int:
        return len(self._limits)
