"""What a router's zenoh refuses, as the router's own log lines.

Zenoh decides about links and messages in Rust and says so only in its own log: a TLS link
it would not accept (no certificate, a certificate of another CA) at WARN or DEBUG, a
transport whose certificate names no role of the ACL at INFO, and each message the ACL
denies at TRACE, among a line for every message it allows. `refusals_logged` turns zenoh's
log on with just those targets (zenoh's own at WARN, its default), reads it from a pipe in
place of the process's stdout, and logs each refusal once, rate-limited
(services/kit/boundary.py's RefusalLog), e.g.

    router: refused Put (ingress) on taskpref/nemo/s1/action: not allowed for role dialogue
        (zid 8a6a...)
    router: refused a TLS link: invalid peer certificate: UnknownIssuer

Zenoh's own warnings and errors go through as they are. A `RUST_LOG` the operator sets
comes after those targets (`RUST_LOG=info`: zenoh's lines at INFO and up, the refusals still
read and counted; a directive of its own for one of the targets, e.g.
`zenoh::net::routing::interceptor::access_control=off`, turns that one down, and its
refusals are then neither logged nor counted), and every line it asks for goes through
(the targets' own DEBUG and TRACE lines only if it names them).

What is counted is what zenoh logs: a link refused, and a kind of message on a key refused
to a transport; zenoh decides that once per transport and key and then drops the same kind
of message there without a word, so the count is of refusals, not of messages dropped
(docs/operations.md, "The secure profile").
"""

from __future__ import annotations

import logging
import os
import re
import threading
from collections.abc import Iterator
from contextlib import contextmanager

from taskpref.services.kit.boundary import RefusalLog

__all__ = ["DIRECTIVES", "TARGETS", "directives", "refusals_logged", "RefusalParser"]

TARGETS = {  # what refusals are read from, and at which level
    "zenoh::net::routing::interceptor::access_control": "trace",
    "zenoh_link_tls": "debug",
    "zenoh_link_quic": "debug",
}
DIRECTIVES = ",".join(("warn", *(f"{t}={level}" for t, level in TARGETS.items())))

BURST = 20  # refusals logged in full per second (a refused publisher's heartbeat is one)
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_LINE = re.compile(r"^\S+\s+(?P<level>[A-Z]+)\s+(?:\S+\s+)?(?:ThreadId\((?P<thread>\d+)\)\s+)?"
                   r"(?P<target>[\w:]+):\s(?P<text>.*)$")
_CACHING = re.compile(r"caching permissions for `(?P<key>[^`]*)`")
_SUBJECT = re.compile(r"^(?P<zid>[0-9a-f]+) on (?P<subject>\S+) is (?P<verdict>un)?authorized"
                      r" to (?P<what>.+?) on (?P<key>\S+)$")
_CACHED = re.compile(r"^Using cached result: (?P<zid>[0-9a-f]+) is unauthorized to"
                     r" (?P<what>.+?) on (?P<key>\S+)$")
_CN = re.compile(r"CertCommonName\((?P<cn>[^)]*)\)")
_NO_SUBJECT = re.compile(r"^(?P<zid>[0-9a-f]+) did not match any configured ACL subject")
_TLS = re.compile(r"^Can not accept (?P<proto>TLS|QUIC) connection: (?P<reason>.*)$")
_LINK_TARGET = re.compile(r"^zenoh_link_(?P<proto>tls|quic)\b")
# zenoh 1.10 words a failed TLS handshake as any failure to accept a connection
_HINT = re.compile(r"\.? Hint: increase the system open file limit\.?$")


class RefusalParser:
    """zenoh's log lines in, refusals out: `feed(line)` gives (what, reason) or None.

    Before checking a key's messages zenoh works out, once per key, every kind of message
    on it ("caching permissions for `key`", then one verdict per kind, logged like a real
    decision); those verdicts are not refusals, and they tell which role a zid has."""

    def __init__(self):
        self.roles: dict[str, str] = {}  # zid -> the role (certificate common name)
        self._caching: dict[str, str] = {}  # thread -> the key being cached there

    def feed(self, raw: str) -> tuple[str, str] | None:
        m = _LINE.match(_ANSI.sub("", raw).strip())
        if m is None:
            return None
        text, thread = m["text"], m["thread"] or ""
        if (c := _CACHING.search(text)) is not None:
            self._caching[thread] = c["key"]
            return None
        if (s := _SUBJECT.match(text)) is not None:
            if (cn := _CN.search(s["subject"])) is not None:
                self.roles[s["zid"]] = cn["cn"]
            if self._caching.get(thread) == s["key"] or not s["verdict"]:
                return None
            return self._refusal(s["zid"], s["what"], s["key"])
        self._caching.pop(thread, None)
        if (c := _CACHED.match(text)) is not None:
            return self._refusal(c["zid"], c["what"], c["key"])
        if (n := _NO_SUBJECT.match(text)) is not None:
            return (f"every message of {n['zid']}",
                    "its certificate names no role of the access control")
        if (t := _TLS.match(text)) is not None:
            return f"a {t['proto']} link", t["reason"]
        if m["level"] == "WARN" and (link := _LINK_TARGET.match(m["target"])) is not None:
            return f"a {link['proto'].upper()} link", _HINT.sub("", text)
        return None

    def _refusal(self, zid: str, what: str, key: str) -> tuple[str, str] | None:
        if "(ingress)" not in what:
            return None  # what the router would not send on: no one asked it to
        role = self.roles.get(zid, "an unknown role")
        return f"{what} on {key}", f"not allowed for role {role} (zid {zid})"


def directives(rust_log: str | None) -> str:
    """zenoh's log directives: DIRECTIVES, then the operator's RUST_LOG (the later wins)."""
    if not rust_log or not rust_log.strip():
        return DIRECTIVES
    return ",".join((*(f"{t}={level}" for t, level in TARGETS.items()), rust_log.strip()))


def _passes(rust_log: str | None):
    """Whether a zenoh line that is no refusal goes to the log: WARN and ERROR, or, under
    the operator's RUST_LOG, every line except the targets' own below WARN it did not ask
    for."""
    asked = {t for t in TARGETS if rust_log and t in rust_log}

    def passes(level: str, target: str) -> bool:
        if level in ("WARN", "ERROR"):
            return True
        if not rust_log or not rust_log.strip():
            return False
        return not any(target.startswith(t) for t in TARGETS if t not in asked)

    return passes


@contextmanager
def refusals_logged(logger: logging.Logger, service: str = "router") -> Iterator[RefusalLog]:
    """Zenoh's log on (DIRECTIVES) into a pipe in place of stdout, its refusals logged by
    `logger` while the block runs; stdout is restored on leaving it."""
    import zenoh

    refusals = RefusalLog(logger, service, burst=BURST)
    read_fd, write_fd = os.pipe()
    saved = os.dup(1)
    os.dup2(write_fd, 1)
    os.close(write_fd)
    rust_log = os.environ.get("RUST_LOG")
    relay = threading.Thread(target=_relay, args=(read_fd, refusals, logger, _passes(rust_log)),
                             name="zenoh log", daemon=True)
    relay.start()
    try:
        os.environ["RUST_LOG"] = directives(rust_log)  # zenoh reads it (theirs after ours)
        try:
            zenoh.init_log_from_env_or(DIRECTIVES)
        finally:
            if rust_log is None:
                del os.environ["RUST_LOG"]
            else:
                os.environ["RUST_LOG"] = rust_log
        yield refusals
    finally:
        os.dup2(saved, 1)  # the pipe's last writer gone: the relay reads to its end
        os.close(saved)
        relay.join(5.0)
        refusals.flush()


_LEVELS = {"ERROR": logging.ERROR, "WARN": logging.WARNING}


def _relay(read_fd: int, refusals: RefusalLog, logger: logging.Logger, passes) -> None:
    parser = RefusalParser()
    with open(read_fd, encoding="utf-8", errors="replace") as lines:
        for line in lines:
            try:
                refusal = parser.feed(line)
                plain = _ANSI.sub("", line).strip()
                m = _LINE.match(plain)
                if refusal is not None:
                    refusals.refused(*refusal)
                elif m is not None and passes(m["level"], m["target"]):
                    logger.log(_LEVELS.get(m["level"], logging.INFO), "zenoh: %s", plain)
                elif m is None and re.search(r"\b(WARN|ERROR)\b", plain[:60]):
                    logger.warning("zenoh: %s", plain)
                elif m is None and plain and passes("INFO", ""):
                    logger.info("zenoh: %s", plain)  # a line zenoh broke over two
                refusals.tick()
            except Exception:  # a line we cannot read must not stop the relay
                logger.exception("zenoh log: could not read %r", line[:200])
