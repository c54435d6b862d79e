"""Who may drive the page: its own origin and host, and its token beyond loopback.

A browser lets any site open a WebSocket to any address, the page's included, and names the
site in the handshake's `Origin` header; a site whose name its owner points at this machine
(DNS rebinding) names itself in `Host`. So the page's server takes a request only when

- `Host` is one of this server's own names at its port: loopback names when it is bound to
  loopback; otherwise also any IP address literal and this machine's host names (a name
  rebinding could use is never an IP literal);
- `Origin`, when the request has one, is the page's own: `http://` (or `https://`) and that
  same host; `Origin: null` (a sandboxed frame, a file) is refused; a request without one is
  not a browser's page of another site (a program: the tests, curl) and is taken;
- the token, when the page is served beyond loopback (`--ui-bind` 0.0.0.0, a LAN address):
  another device on that network is not the experimenter's. The experimenter opens the
  address the terminal prints, `http://HOST:PORT/?token=T`; the server then gives the
  browser the token as a cookie (HttpOnly, SameSite=Lax), which its WebSocket carries.

`refusal(...)` says why a request is not taken (None: it is). docs/page.md, "Who can open the
page".
"""

from __future__ import annotations

import hmac
import ipaddress
import os
import secrets
import socket
from dataclasses import dataclass, field
from urllib.parse import urlsplit

__all__ = ["PageAccess", "is_loopback", "page_token", "hold_page_token", "TOKEN_ENV", "COOKIE",
           "page_url"]

TOKEN_ENV = "TASKPREF_UI_TOKEN"  # a token given to the page's process (kept across restarts)
COOKIE = "taskpref-page"
LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})


def is_loopback(bind: str) -> bool:
    if bind.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(bind).is_loopback
    except ValueError:
        return False


def page_token(bind: str, environ: dict[str, str] | None = None) -> str | None:
    """The page's token: None on loopback; else the one in TASKPREF_UI_TOKEN, or a new one."""
    if is_loopback(bind):
        return None
    given = (os.environ if environ is None else environ).get(TOKEN_ENV, "").strip()
    return given or secrets.token_urlsafe(18)


def hold_page_token(bind: str) -> str | None:
    """The page's token, put in this process's environment for the page's processes it
    starts (the same token after a restart, and for a study's next condition)."""
    token = page_token(bind)
    if token is not None:
        os.environ[TOKEN_ENV] = token
    return token


def page_url(bind: str, port: int, token: str | None) -> str:
    """The address the experimenter opens (this machine's name when bound to every address)."""
    host = socket.gethostname() if bind in ("0.0.0.0", "::", "") else bind
    host = f"[{host}]" if ":" in host else host
    return f"http://{host}:{port}/" + ("" if token is None else f"?token={token}")


def _own_names() -> frozenset[str]:
    names = {socket.gethostname(), socket.getfqdn()}
    names |= {f"{n.split('.')[0]}.local" for n in list(names)}  # mDNS
    return frozenset(n.lower() for n in names if n)


def _split_host(host: str) -> tuple[str, int | None] | None:
    """(name, port) of a Host header value, or None if it is not one."""
    try:
        parts = urlsplit(f"//{host}")
        return (parts.hostname or "").lower(), parts.port
    except ValueError:
        return None


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


@dataclass(frozen=True)
class PageAccess:
    """The page's server's rules: bound to `bind`, served at `port`, `token` beyond loopback."""

    bind: str
    token: str | None = None
    names: frozenset[str] = field(default_factory=_own_names)

    def __post_init__(self):
        if self.token is None and not is_loopback(self.bind):
            raise ValueError(f"--ui-bind {self.bind}: beyond loopback the page needs a token"
                             f" ({TOKEN_ENV}, or one made at start)")
        if self.token is not None and len(self.token) < 16:
            raise ValueError(f"{TOKEN_ENV}: a token of at least 16 characters, got"
                             f" {len(self.token)}")

    def host_refusal(self, host: str | None, port: int) -> str | None:
        """Why a request with this Host header is not taken, or None."""
        if not host:
            return "no Host header"
        split = _split_host(host)
        if split is None:
            return f"Host {host!r} is not a host name"
        name, given_port = split
        if (given_port or 80) != port:
            return f"Host {host!r} is not this page's port ({port})"
        if name in LOOPBACK_NAMES or name == self.bind.lower():
            return None
        if not is_loopback(self.bind) and (_is_ip(name) or name in self.names):
            return None
        return f"Host {host!r} is not this page's host"

    def origin_refusal(self, origin: str | None, host: str) -> str | None:
        """Why a request with this Origin (from a page at `host`) is not taken, or None."""
        if origin is None:
            return None
        if origin.strip().lower() in ("null", ""):
            return "Origin null: only the page's own origin may drive it"
        own = {f"http://{host}".lower(), f"https://{host}".lower()}
        if origin.strip().lower().rstrip("/") not in own:
            return f"Origin {origin!r} is not the page's own (http://{host})"
        return None

    def token_refusal(self, given: str | None) -> str | None:
        if self.token is None:
            return None
        if given is None:
            return ("the page needs its token: open the address `taskpref ui` printed"
                    " (…/?token=…)")
        if not hmac.compare_digest(given.encode(), self.token.encode()):
            return "a wrong token: open the address `taskpref ui` printed (…/?token=…)"
        return None

    def refusal(self, *, host: str | None, origin: str | None, port: int,
                token: str | None) -> str | None:
        """Why a request is not taken (Host, then Origin, then the token), or None."""
        return (self.host_refusal(host, port) or self.origin_refusal(origin, host or "")
                or self.token_refusal(token))
