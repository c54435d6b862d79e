"""The page's web server: the assets, and one websocket per open page (aiohttp).

    with PageServer("127.0.0.1", 8080, on_command, current_state) as server:
        server.show(state)          # from any thread: every open page gets it
        server.farewell(last, 3.0)  # at the end: the last state, until each page shows it

It runs its own asyncio loop on a thread of its own, so the service's worker thread never
waits for a browser. A page that connects is sent the whole state at once (that is how a
page that lost its connection, or whose server was restarted, is put back where it was),
then every new state. What a page sends is decoded here (`commands.py`): a command goes to
`on_command`; anything else is answered with `{"type": "refused", "reason": ...}` and one
log line, and the connection stays.

Before the system stops, `farewell` sends every open page the last state (the session done,
or paused) and waits, a few seconds at most, until each page says it shows it
(`{"type": "shown", ...}`): a page whose server then goes away keeps showing that state,
not a lost connection.

Who may open it (access.py): requests from another site (`Origin`) or for another host
(`Host`) are refused with 403 and their reason, and so is the page and its WebSocket without
the token when it is served beyond loopback. The work a connection can cause is bounded: at
most MAX_PAGES open at once, COMMANDS_PER_S frames a second on each, EXPLAIN_PER_S
"what have you learned?" a second on each and on all of them together; what is over is
refused with its reason. Each refusal is counted (`refusals.total`) and logged through one
RefusalLog (a line a second in a flood), aiohttp's own lines about requests it could not
parse included (no tracebacks: `_QuietRequests`).

The assets (index.html, page.js, page.css) are package data, read with importlib.resources:
nothing is fetched from elsewhere.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import threading
from collections.abc import Callable
from importlib import resources

from aiohttp import WSMsgType, web
from aiohttp.http_exceptions import HttpProcessingError
from taskpref.services.kit.boundary import RefusalLog
from taskpref.services.kit.rate import RateLimit

from .access import COOKIE, PageAccess
from .commands import Command, CommandError, Explain, Shown, decode_command

__all__ = ["PageServer", "ASSETS"]

log = logging.getLogger(__name__)

MAX_FRAME_BYTES = 65536
MAX_PAGES = 16  # open connections at once (a kiosk, a tablet, a reload or two)
COMMANDS_PER_S, COMMANDS_BURST = 20.0, 40  # frames of one connection (a press is one)
EXPLAIN_PER_S, EXPLAIN_BURST = 0.5, 2  # "what have you learned?", per connection and in all
MAX_QUEUED = 1000  # messages waiting to go to one page: more, and it is not reading
AIOHTTP_LOGGERS = ("aiohttp.server", "aiohttp.web", "aiohttp.websocket", "aiohttp.access")
ASSETS = {"index.html": "text/html", "page.js": "text/javascript", "page.css": "text/css"}


def _asset(name: str) -> bytes:
    return resources.files("taskpref.services.ui").joinpath("static", name).read_bytes()


class PageServer:
    """Serves the page on host:port (port 0: a free one, then `port` says which).

    on_command(command): called on the server's thread; it must only enqueue.
    current: the state to send a page that connects.
    access: who may open it (default: loopback only, no token; access.py).
    """

    def __init__(self, host: str, port: int, on_command: Callable[[Command], None],
                 current: Callable[[], dict], *, access: PageAccess | None = None,
                 start_timeout_s: float = 10.0):
        self.host = host
        self.port = port
        self.on_command = on_command
        self.current = current
        self.access = access or PageAccess(host)
        self.start_timeout_s = start_timeout_s
        self._assets = {name: _asset(name) for name in ASSETS}
        self.refusals = RefusalLog(log, "ui")
        self._explain = RateLimit(EXPLAIN_PER_S, EXPLAIN_BURST)  # of every page together
        self._quiet = _QuietRequests(self.refusals)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._outboxes: dict[web.WebSocketResponse, asyncio.Queue[str]] = {}
        self._closing: set[web.WebSocketResponse] = set()  # closed for not reading
        self._last_phase: str | None = None  # the phase of farewell's state
        self._shown_last: set[asyncio.Queue[str]] = set()  # the pages that show it
        self._ready = threading.Event()
        self._failure: BaseException | None = None
        self._stopped: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._run, name="ui-server", daemon=True)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def __enter__(self) -> PageServer:
        self._quiet.install()
        self._thread.start()
        if not self._ready.wait(self.start_timeout_s):
            raise TimeoutError(f"the page's server did not start within {self.start_timeout_s:g}"
                               " s")
        if self._failure is not None:
            raise ValueError(f"--ui-bind {self.host} --ui-port {self.port}: cannot serve the"
                             f" page there: {self._failure}") from None
        return self

    def __exit__(self, *exc) -> None:
        if self._loop is not None and self._stopped is not None:
            self._loop.call_soon_threadsafe(self._stopped.set)
        self._thread.join(10.0)
        self._quiet.remove()
        if self.refusals.total:
            log.info("ui: the page's server refused %d requests and messages in all",
                     self.refusals.total)

    def show(self, state: dict) -> None:
        """Send `state` to every open page (any thread)."""
        if self._loop is None:
            return
        text = json.dumps({"type": "state", "state": state})
        with contextlib.suppress(RuntimeError):  # the loop is closed: the server is stopping
            self._loop.call_soon_threadsafe(self._broadcast, text)

    def farewell(self, state: dict, timeout_s: float) -> tuple[int, int]:
        """Send every open page `state`, the last one, and wait until each says it shows it
        (at most timeout_s); (the pages that did, the pages open). Any thread but the
        server's."""
        if self._loop is None:
            return 0, 0
        text = json.dumps({"type": "state", "state": state})
        done = asyncio.run_coroutine_threadsafe(
            self._farewell(text, state["phase"], timeout_s), self._loop)
        return done.result()

    # -- the server's thread ---------------------------------------------------------------

    async def _farewell(self, text: str, phase: str, timeout_s: float) -> tuple[int, int]:
        self._last_phase, self._shown_last = phase, set()
        self._broadcast(text)
        deadline = self._loop.time() + timeout_s
        while (self._loop.time() < deadline
               and not set(self._outboxes.values()) <= self._shown_last):
            await asyncio.sleep(0.02)
        open_pages = set(self._outboxes.values())
        return len(open_pages & self._shown_last), len(open_pages)

    def _run(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as exc:  # told to the starting thread, which raises it
            self._failure = exc
            self._ready.set()

    async def _serve(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stopped = asyncio.Event()
        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._websocket)
        app.router.add_get("/{name}", self._static)
        runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await runner.setup()
        try:
            await web.TCPSite(runner, self.host, self.port).start()
            self.port = runner.addresses[0][1]
            self._ready.set()
            while not self._stopped.is_set():  # a flood's summary line, once it is over
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._stopped.wait(), 1.0)
                self.refusals.tick()
            for ws in list(self._outboxes):
                await ws.close()
        finally:
            self.refusals.flush()
            await runner.cleanup()

    async def _index(self, request: web.Request) -> web.Response:
        refused = self._refused(request)
        if refused is not None:
            return refused
        response = self._response("index.html")
        if self.access.token is not None and "token" in request.query:
            # the address the terminal printed: the browser keeps the token for the socket
            response.set_cookie(COOKIE, self.access.token, httponly=True, samesite="Lax")
        return response

    def _refused(self, request: web.Request) -> web.Response | None:
        """A 403 with its reason for a request from another origin, for another host, or
        without the token the page needs; None if it is taken."""
        reason = self.access.refusal(
            host=request.headers.get("Host"), origin=request.headers.get("Origin"),
            port=self.port, token=request.query.get("token") or request.cookies.get(COOKIE))
        if reason is None:
            return None
        self.refusals.refused(f"a request for {request.path} from {request.remote}", reason)
        return web.Response(status=403, text=f"taskpref page: refused: {reason}\n")

    async def _static(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in ASSETS:
            raise web.HTTPNotFound()
        refused = self._refused(request)
        return refused if refused is not None else self._response(name)

    def _response(self, name: str) -> web.Response:
        return web.Response(body=self._assets[name], content_type=ASSETS[name],
                            headers={"Cache-Control": "no-cache"})

    async def _websocket(self, request: web.Request) -> web.WebSocketResponse:
        # A frame past max_msg_size closes the connection (aiohttp); one past a command's
        # size but under it is refused with its reason, like any other non-command.
        refused = self._refused(request)
        if refused is not None:
            return refused
        if len(self._outboxes) >= MAX_PAGES:
            self.refusals.refused(f"a page from {request.remote}",
                                  f"{MAX_PAGES} pages are open, the most at once")
            return web.Response(status=503, text=f"taskpref page: refused: {MAX_PAGES} pages"
                                                 " are open, the most at once\n")
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=MAX_FRAME_BYTES)
        await ws.prepare(request)
        outbox: asyncio.Queue[str] = asyncio.Queue(MAX_QUEUED)
        self._outboxes[ws] = outbox  # before the state is read: no change falls in between
        outbox.put_nowait(json.dumps({"type": "state", "state": self.current()}))
        sender = asyncio.create_task(self._send(ws, outbox))
        page = _Page(f"the page of {request.remote}", outbox, ws)
        try:
            async for message in ws:
                if message.type == WSMsgType.TEXT:
                    self._take(page, message.data)
                elif message.type == WSMsgType.BINARY:
                    self._refuse(page, f"a binary frame of {len(message.data)} bytes;"
                                       " a command is a JSON text")
                elif message.type == WSMsgType.ERROR:  # a frame over MAX_FRAME_BYTES, ...
                    self.refusals.refused(page.who, f"its connection closed: {ws.exception()}")
        finally:
            del self._outboxes[ws]
            self._closing.discard(ws)
            sender.cancel()
        return ws

    @staticmethod
    async def _send(ws: web.WebSocketResponse, outbox: asyncio.Queue[str]) -> None:
        """One sender per page: its messages go out in the order they were queued."""
        while not ws.closed:
            text = await outbox.get()
            try:
                await ws.send_str(text)
            except ConnectionError:  # the page went away; its handler ends too
                return

    def _take(self, page: _Page, data: str) -> None:
        now = self._loop.time()
        if not page.commands.take(now):
            self._refuse(page, f"too many messages: {page.commands.describe()}")
            return
        try:
            command = decode_command(data)
        except CommandError as exc:
            self._refuse(page, str(exc))
            return
        if isinstance(command, Shown):  # for the server itself: see farewell
            if command.phase == self._last_phase:
                self._shown_last.add(page.outbox)
            return
        if isinstance(command, Explain) and not (page.explain.take(now)
                                                 and self._explain.take(now)):
            self._refuse(page, "asked too often what the robot has learned:"
                               f" {self._explain.describe()}")
            return
        self.on_command(command)

    def _refuse(self, page: _Page, reason: str) -> None:
        """The one place a page's message is refused: told to that page, and logged (a
        flood of them as one line a second)."""
        self.refusals.refused(page.who, reason)
        self._queue(page.outbox, json.dumps({"type": "refused", "reason": reason}))

    def _broadcast(self, text: str) -> None:
        for outbox in self._outboxes.values():
            self._queue(outbox, text)

    def _queue(self, outbox: asyncio.Queue[str], text: str) -> None:
        """A message for one page; a page that has MAX_QUEUED waiting is not reading them,
        and is closed (a page that reconnects is sent the whole state)."""
        try:
            outbox.put_nowait(text)
        except asyncio.QueueFull:
            for ws, box in list(self._outboxes.items()):
                if box is outbox and ws not in self._closing:
                    self._closing.add(ws)
                    self.refusals.refused("a page", f"{MAX_QUEUED} messages to it wait to be"
                                                    " sent: closed")
                    asyncio.ensure_future(ws.close(code=1008, message=b"not reading"))


class _Page:
    """One open connection: who it is (for the log), what waits to go to it, its rates."""

    def __init__(self, who: str, outbox: asyncio.Queue[str], ws: web.WebSocketResponse):
        self.who, self.outbox, self.ws = who, outbox, ws
        self.commands = RateLimit(COMMANDS_PER_S, COMMANDS_BURST)
        self.explain = RateLimit(EXPLAIN_PER_S, EXPLAIN_BURST)


class _QuietRequests(logging.Filter):
    """aiohttp's lines about a request it could not parse (a traceback each; at DEBUG for
    bytes that are not HTTP at all), taken as counted refusals instead; every other line of
    aiohttp goes through as it would have."""

    def __init__(self, refusals: RefusalLog):
        super().__init__()
        self.refusals = refusals
        self._levels: dict[str, int] = {}  # logger -> its level before
        self._effective: dict[str, int] = {}  # logger -> the level its lines had to reach

    def install(self) -> None:
        for name in AIOHTTP_LOGGERS:
            logger = logging.getLogger(name)
            self._levels[name], self._effective[name] = logger.level, logger.getEffectiveLevel()
            logger.setLevel(logging.DEBUG)  # the not-HTTP requests too
            logger.addFilter(self)

    def remove(self) -> None:
        for name, level in self._levels.items():
            logging.getLogger(name).removeFilter(self)
            logging.getLogger(name).setLevel(level)

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, HttpProcessingError | ConnectionError | TimeoutError):
            text = " ".join(str(getattr(exc, "message", "") or exc).split())
            peer = record.getMessage().rpartition(" from ")[2] or "a client"
            self.refusals.refused(f"a malformed request from {peer}",
                                  text[:200] or type(exc).__name__)
            return False
        return record.levelno >= self._effective.get(record.name, logging.DEBUG)
