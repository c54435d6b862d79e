"""What every service does with input it cannot take: refuse it, say so once, go on.

- `decode(channel, payload)`: a channel's typed decoding, where anything wrong with the
  bytes (not JSON, wrong types, out of range, nested too deeply for the decoder) is one
  `Malformed` naming it, never another exception.
- `PayloadLimit`: the largest payload a service takes, checked before the payload is queued
  or decoded (`--max-payload`; a message of this system is a few kB).
- `RefusalLog`: the log lines of refused inputs, rate-limited: the first few of each second
  in full, then "N more refused in 1 s" once the second is over, so a flood of bad messages
  costs a line a second, not a line a message.
- `text_item(payload)`: a bare id another program gives (an action seen, an answer heard:
  docs/robots.md) as text, or `Refused` (not UTF-8, too long); `InputError` is such a
  refusal as a source hands it to its service, which reports it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import msgspec
from taskpref.schemas.keys import decoder_for
from taskpref.schemas.messages import ErrorCode, Message

__all__ = ["DEFAULT_MAX_PAYLOAD", "MAX_ITEM_BYTES", "Malformed", "PayloadLimit", "RefusalLog",
           "decode", "Refused", "InputError", "text_item", "quoted"]

DEFAULT_MAX_PAYLOAD = 1_000_000  # bytes; a ModelUpdated of K = 9 is about 3 kB


class Malformed(ValueError):
    """Bytes that are not a message of the channel; the text says what is wrong with them."""


def decode(channel: str, payload: bytes) -> Message:
    """The message `payload` holds as one of `channel`'s types; Malformed otherwise."""
    try:
        return decoder_for(channel).decode(payload)
    except msgspec.DecodeError as exc:  # ValidationError included
        raise Malformed(str(exc)) from None
    except RecursionError:  # msgspec decodes nested objects recursively
        raise Malformed("JSON is nested too deeply") from None


MAX_ITEM_BYTES = 1000  # a bare id is at most 200 characters


class Refused(ValueError):
    """An input not taken: why (for people) and its ErrorCode (for programs)."""

    def __init__(self, reason: str, code: ErrorCode = ErrorCode.MALFORMED):
        super().__init__(reason)
        self.reason, self.code = reason, code


@dataclass(frozen=True)
class InputError:
    """An input refused: where it came from (a key, a topic, "stdin line 7"), why, its
    ErrorCode, and the session it was for (None: not known)."""

    where: str
    reason: str
    code: ErrorCode
    session: str | None = None


def text_item(payload: bytes | str) -> str:
    """A bare item as text without surrounding whitespace; Refused if it is not UTF-8 or
    over MAX_ITEM_BYTES."""
    if isinstance(payload, str):
        return payload.strip()
    if len(payload) > MAX_ITEM_BYTES:
        raise Refused(f"{len(payload)} bytes: an item is at most {MAX_ITEM_BYTES}",
                      ErrorCode.TOO_LARGE)
    try:
        return payload.decode("utf-8").strip()
    except UnicodeDecodeError as exc:
        raise Refused(f"not UTF-8 text (byte {payload[exc.start]:#04x} at {exc.start})",
                      ErrorCode.MALFORMED) from None


def quoted(text: str, limit: int = 60) -> str:
    """Text as an error quotes it: repr, cut to `limit` characters."""
    return repr(text if len(text) <= limit else text[:limit] + "...")


@dataclass(frozen=True)
class PayloadLimit:
    """The largest payload taken, in bytes (the `--max-payload` option)."""

    max_bytes: int = DEFAULT_MAX_PAYLOAD

    def __post_init__(self):
        if not isinstance(self.max_bytes, int) or self.max_bytes < 1:
            raise ValueError(f"--max-payload {self.max_bytes!r}: must be a number of bytes >= 1")

    def exceeded_by(self, size: int) -> str | None:
        """Why a payload of `size` bytes is refused, or None."""
        if size <= self.max_bytes:
            return None
        return (f"payload of {size} bytes is over the limit of {self.max_bytes} bytes"
                " (--max-payload)")


class RefusalLog:
    """One service's lines about refused inputs: at most `burst` in each `window_s`, then one
    summary line for the rest of that window.

    `refused` takes a refusal as it happens; `tick` (run_service calls it between messages)
    writes the summary of a window that is over, also when the flood has stopped.
    """

    def __init__(self, logger: logging.Logger, service: str, *, burst: int = 5,
                 window_s: float = 1.0, clock: Callable[[], float] = time.monotonic):
        if burst < 1 or window_s <= 0:
            raise ValueError(f"burst {burst}, window_s {window_s}: must be positive")
        self.logger = logger
        self.service = service
        self.burst = burst
        self.window_s = window_s
        self.clock = clock
        self.total = 0
        self._window_start = clock()
        self._in_window = 0
        self._held = 0  # refusals of this window not logged one by one
        self._last: tuple[str, str] | None = None

    def refused(self, key: str, reason: str) -> None:
        now = self.clock()
        self.tick(now)
        self.total += 1
        self._in_window += 1
        if self._in_window <= self.burst:
            self.logger.warning("%s: refused %s: %s", self.service, key, reason)
        else:
            self._held += 1
            self._last = (key, reason)

    def tick(self, now: float | None = None) -> None:
        now = self.clock() if now is None else now
        if now - self._window_start < self.window_s:
            return
        self.flush()
        self._window_start = now

    def flush(self) -> None:
        """Write the summary of what is held now (at the end of a window, or on stopping)."""
        if self._held:
            key, reason = self._last or ("", "")
            self.logger.warning("%s: %d more refused in %g s (the last on %s: %s)",
                                self.service, self._held, self.window_s, key, reason)
        self._held = 0
        self._in_window = 0
