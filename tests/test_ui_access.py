"""Who may drive the page: the rules (services/ui/access.py), then the real aiohttp server
(services/ui/server.py) on a free loopback port, spoken to by an aiohttp client and raw
sockets as another site's page, a rebinding name, a program, a flood would. The real page in
Chromium against real processes: tests/test_ui_browser.py.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import socket
import time

import aiohttp
import pytest
from taskpref.services.kit.rate import RateLimit, RateLimits
from taskpref.services.ui.access import COOKIE, PageAccess, is_loopback, page_token
from taskpref.services.ui.commands import Explain, Perform
from taskpref.services.ui.server import (
    COMMANDS_BURST,
    COMMANDS_PER_S,
    EXPLAIN_BURST,
    MAX_PAGES,
    PageServer,
)

TOKEN = "t0ken-of-the-experimenter"

# -- the rules -----------------------------------------------------------------------------


def test_the_host_must_be_the_pages_own():
    loop = PageAccess("127.0.0.1", names=frozenset({"robot-pc"}))
    for host in ("127.0.0.1:8080", "localhost:8080", "[::1]:8080", "LOCALHOST:8080"):
        assert loop.host_refusal(host, 8080) is None, host
    assert "not this page's host" in loop.host_refusal("evil.example:8080", 8080)
    assert "not this page's host" in loop.host_refusal("robot-pc:8080", 8080)  # loopback only
    assert "not this page's host" in loop.host_refusal("10.0.0.5:8080", 8080)
    assert "port" in loop.host_refusal("127.0.0.1:9999", 8080)
    assert "port" in loop.host_refusal("127.0.0.1", 8080)  # port 80
    assert loop.host_refusal(None, 8080) == "no Host header"
    wide = PageAccess("0.0.0.0", TOKEN, names=frozenset({"robot-pc", "robot-pc.local"}))
    for host in ("10.0.0.5:8080", "[fe80::1]:8080", "robot-pc:8080", "robot-pc.local:8080",
                 "127.0.0.1:8080"):
        assert wide.host_refusal(host, 8080) is None, host
    assert "not this page's host" in wide.host_refusal("evil.example:8080", 8080)


def test_the_origin_must_be_the_pages_own():
    a = PageAccess("127.0.0.1")
    assert a.origin_refusal("http://127.0.0.1:8080", "127.0.0.1:8080") is None
    assert a.origin_refusal(None, "127.0.0.1:8080") is None  # a program, not a browser
    assert "not the page's own" in a.origin_refusal("http://evil.example", "127.0.0.1:8080")
    assert "not the page's own" in a.origin_refusal("http://127.0.0.1:8081", "127.0.0.1:8080")
    assert "not the page's own" in a.origin_refusal("http://localhost:8080", "127.0.0.1:8080")
    assert a.origin_refusal("null", "127.0.0.1:8080").startswith("Origin null")


def test_beyond_loopback_the_page_needs_a_token():
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.4")
    assert page_token("127.0.0.1", {}) is None
    made = page_token("0.0.0.0", {})
    assert made and len(made) >= 16 and made != page_token("0.0.0.0", {})
    assert page_token("0.0.0.0", {"TASKPREF_UI_TOKEN": TOKEN}) == TOKEN
    with pytest.raises(ValueError, match="beyond loopback the page needs a token"):
        PageAccess("0.0.0.0")
    with pytest.raises(ValueError, match="at least 16"):
        PageAccess("0.0.0.0", "short")
    a = PageAccess("0.0.0.0", TOKEN)
    assert "needs its token" in a.token_refusal(None)
    assert "wrong token" in a.token_refusal(TOKEN + "x")
    assert a.token_refusal(TOKEN) is None


def test_rates_take_a_burst_then_their_rate():
    r = RateLimit(per_s=2.0, burst=3)
    assert [r.take(0.0) for _ in range(4)] == [True, True, True, False]
    assert r.take(0.5) and not r.take(0.5)  # one more each half second
    many = RateLimits(1.0, 1, max_names=100)
    assert all(many.take(f"p{n}", 0.0) for n in range(1000))  # each name its own burst
    assert len(many) == 100  # the least recently used forgotten
    assert not many.take("p999", 0.0)


# -- the real server ------------------------------------------------------------------------


class Served:
    """A PageServer on a free loopback port whose commands are kept, its log captured."""

    def __init__(self, caplog, bind: str = "127.0.0.1", token: str | None = None):
        self.commands: list = []
        self.server = PageServer(bind, 0, self.commands.append, lambda: {"phase": "ready"},
                                 access=PageAccess(bind, token))
        self.caplog = caplog

    def __enter__(self) -> Served:
        self.caplog.set_level(logging.INFO)
        self.server.__enter__()
        self.host = f"127.0.0.1:{self.server.port}"
        return self

    def __exit__(self, *exc) -> None:
        self.server.__exit__(*exc)

    @property
    def ws(self) -> str:
        return f"http://{self.host}/ws"

    def lines(self) -> list[str]:
        return [r.getMessage() for r in self.caplog.records if r.name.startswith(
            ("taskpref.services.ui", "aiohttp"))]

    def tracebacks(self) -> list[str]:
        return [r.getMessage() for r in self.caplog.records if r.exc_info]


async def _opens(url: str, **headers) -> bool:
    """Whether a WebSocket handshake with these headers opens (and sends the state)."""
    async with aiohttp.ClientSession() as http:
        try:
            async with http.ws_connect(url, headers=headers) as ws:
                return (await ws.receive_json(timeout=5.0))["type"] == "state"
        except aiohttp.WSServerHandshakeError as exc:
            assert exc.status == 403, exc
            return False


def raw_request(port: int, request: bytes) -> bytes:
    """The server's reply to raw bytes: its head and body (or what came before it closed)."""
    with socket.create_connection(("127.0.0.1", port), timeout=5.0) as s:
        s.sendall(request)
        out = b""
        while chunk := s.recv(65536):
            out += chunk
            head, sep, body = out.partition(b"\r\n\r\n")
            length = [int(line.split(b":")[1]) for line in head.split(b"\r\n")
                      if line.lower().startswith(b"content-length:")]
            if sep and (head.startswith(b"HTTP/1.1 101 ")
                        or (length and len(body) >= length[0])):
                break
        return out


def handshake(port: int, host: str, origin: str | None) -> bytes:
    """A WebSocket handshake as a browser sends it, raw."""
    return raw_request(port, (
        f"GET /ws HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
        + ("" if origin is None else f"Origin: {origin}\r\n") + "\r\n").encode())


def test_another_sites_page_cannot_open_the_websocket(caplog):
    with Served(caplog) as s:
        port = s.server.port
        assert asyncio.run(_opens(s.ws, Origin=f"http://{s.host}"))  # the page itself
        assert asyncio.run(_opens(s.ws))  # a program: no Origin
        assert not asyncio.run(_opens(s.ws, Origin="http://evil.example"))
        refusals = {
            (s.host, "http://evil.example"): "Origin 'http://evil.example' is not the page's own",
            (s.host, "null"): "Origin null",
            (s.host, f"http://localhost:{port}"): "is not the page's own",
            (f"evil.example:{port}", f"http://evil.example:{port}"): "is not this page's host",
            (f"evil.example:{port}", None): "is not this page's host",
            (f"127.0.0.1:{port + 1}", None): "is not this page's port",
        }
        for (host, origin), words in refusals.items():
            reply = handshake(port, host, origin)
            assert reply.startswith(b"HTTP/1.1 403 ") and words.encode() in reply, reply
        assert handshake(port, s.host, f"http://{s.host}").startswith(b"HTTP/1.1 101 ")
        assert s.server.refusals.total == 1 + len(refusals)
    assert s.commands == []
    assert s.tracebacks() == []


def test_beyond_loopback_only_the_printed_address_opens_the_page(caplog):
    with Served(caplog, "0.0.0.0", TOKEN) as s:
        async def run():  # a browser keeps cookies of an IP address too
            async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as http:
                async with http.get(f"http://{s.host}/") as r:
                    assert r.status == 403
                    assert "open the address `taskpref ui` printed" in await r.text()
                with pytest.raises(aiohttp.WSServerHandshakeError) as refused:
                    await http.ws_connect(s.ws)
                assert refused.value.status == 403
                async with http.get(f"http://{s.host}/?token=wrong-token-of-nobody") as r:
                    assert r.status == 403 and "wrong token" in await r.text()
                async with http.get(f"http://{s.host}/?token={TOKEN}") as r:
                    assert r.status == 200 and COOKIE in r.cookies
                    assert r.cookies[COOKIE]["httponly"]
                async with http.ws_connect(s.ws, headers={"Origin": f"http://{s.host}"}) as ws:
                    assert (await ws.receive_json(timeout=5.0))["type"] == "state"
                    await ws.send_str(json.dumps({"type": "explain"}))
                    await asyncio.sleep(0.3)
        asyncio.run(run())
    assert s.commands == [Explain()]


def test_a_connections_work_is_bounded_and_its_refusals_counted(caplog):
    """A flood on one connection: COMMANDS_BURST taken, the rest refused with a reason each;
    explanations EXPLAIN_BURST in all; no more than MAX_PAGES connections; oversized frames
    and malformed requests: counted lines, no tracebacks."""
    with Served(caplog) as s:
        press = json.dumps({"type": "action", "demo": 0, "step": 0, "action": "bread"})

        async def flood(n: int, text: str) -> list[str]:
            async with aiohttp.ClientSession() as http, http.ws_connect(s.ws) as ws:
                await ws.receive_json(timeout=5.0)
                for _ in range(n):
                    await ws.send_str(text)
                replies = []
                with contextlib.suppress(TimeoutError):  # until a second without a reply
                    while True:
                        replies.append((await ws.receive_json(timeout=1.0))["reason"])
                return replies

        started = time.monotonic()
        reasons = asyncio.run(flood(1000, press))
        sending_s = time.monotonic() - started - 1.0  # the bucket refills meanwhile
        assert all("too many messages" in r for r in reasons), set(reasons)
        taken = [c for c in s.commands if isinstance(c, Perform)]
        assert len(taken) + len(reasons) == 1000
        assert COMMANDS_BURST <= len(taken) <= COMMANDS_BURST + COMMANDS_PER_S * sending_s + 1
        s.commands.clear()
        asyncio.run(flood(COMMANDS_BURST, json.dumps({"type": "explain"})))
        assert s.commands == [Explain()] * EXPLAIN_BURST

        async def open_many(n: int) -> list[int]:
            async with aiohttp.ClientSession() as http:
                opened, statuses = [], []
                for _ in range(n):
                    try:
                        opened.append(await http.ws_connect(s.ws))
                        statuses.append(101)
                    except aiohttp.WSServerHandshakeError as exc:
                        statuses.append(exc.status)
                for ws in opened:
                    await ws.close()
                return statuses

        assert asyncio.run(open_many(MAX_PAGES + 3)) == [101] * MAX_PAGES + [503] * 3

        async def oversized(n: int) -> None:
            async with aiohttp.ClientSession() as http:
                for _ in range(n):
                    async with http.ws_connect(s.ws) as ws:
                        await ws.send_str("x" * 70_000)
                        while (await ws.receive(timeout=5.0)).type == aiohttp.WSMsgType.TEXT:
                            pass

        asyncio.run(oversized(50))
        for n in range(300):
            raw_request(s.server.port, [
                b"GET / HTTP/1.1\r\nHost: x\r\nContent-Length: abc\r\n\r\n",
                b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03" + bytes(100) + b"\r\n\r\n",
                b"GET /" + b"a" * 9000 + b" HTTP/1.1\r\nHost: x\r\n\r\n",
            ][n % 3])
        time.sleep(1.2)  # the last second's summary
        total = s.server.refusals.total
    lines = s.lines()
    assert s.tracebacks() == [], s.tracebacks()[:3]
    assert total >= 1000 - COMMANDS_BURST + 3 + 50 + 300 - 10, total
    assert len(lines) < 80, "\n".join(lines)  # seconds, not messages
    assert any("more refused in 1 s" in line for line in lines)
    assert f"the page's server refused {total} requests and messages in all" in lines[-1]
