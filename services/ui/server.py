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
from taskpref.services.kit.boundary import RefusalLog

from .commands import Command, CommandError, Shown, decode_command

__all__ = ["PageServer", "ASSETS"]

log = logging.getLogger(__name__)

MAX_FRAME_BYTES = 65536
ASSETS = {"index.html": "text/html", "page.js": "text/javascript", "page.css": "text/css"}


def _asset(name: str) -> bytes:
    return resources.files("taskpref.services.ui").joinpath("static", name).read_bytes()


class PageServer:
    """Serves the page on host:port (port 0: a free one, then `port` says which).

    on_command(command): called on the server's thread; it must only enqueue.
    current: the state to send a page that connects.
    """

    def __init__(self, host: str, port: int, on_command: Callable[[Command], None],
                 current: Callable[[], dict], *, start_timeout_s: float = 10.0):
        self.host = host
        self.port = port
        self.on_command = on_command
        self.current = current
        self.start_timeout_s = start_timeout_s
        self._assets = {name: _asset(name) for name in ASSETS}
        self.refusals = RefusalLog(log, "ui")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._outboxes: dict[web.WebSocketResponse, asyncio.Queue[str]] = {}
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
        return self._response("index.html")

    async def _static(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in ASSETS:
            raise web.HTTPNotFound()
        return self._response(name)

    def _response(self, name: str) -> web.Response:
        return web.Response(body=self._assets[name], content_type=ASSETS[name],
                            headers={"Cache-Control": "no-cache"})

    async def _websocket(self, request: web.Request) -> web.WebSocketResponse:
        # A frame past max_msg_size closes the connection (aiohttp); one past a command's
        # size but under it is refused with its reason, like any other non-command.
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=MAX_FRAME_BYTES)
        await ws.prepare(request)
        outbox: asyncio.Queue[str] = asyncio.Queue()
        self._outboxes[ws] = outbox  # before the state is read: no change falls in between
        outbox.put_nowait(json.dumps({"type": "state", "state": self.current()}))
        sender = asyncio.create_task(self._send(ws, outbox))
        who = f"the page of {request.remote}"
        try:
            async for message in ws:
                if message.type == WSMsgType.TEXT:
                    self._take(outbox, who, message.data)
                elif message.type == WSMsgType.BINARY:
                    self._refuse(outbox, who, f"a binary frame of {len(message.data)} bytes;"
                                              " a command is a JSON text")
                elif message.type == WSMsgType.ERROR:
                    log.info("ui: a page's connection failed: %s", ws.exception())
        finally:
            del self._outboxes[ws]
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

    def _take(self, outbox: asyncio.Queue[str], who: str, data: str) -> None:
        try:
            command = decode_command(data)
        except CommandError as exc:
            self._refuse(outbox, who, str(exc))
            return
        if isinstance(command, Shown):  # for the server itself: see farewell
            if command.phase == self._last_phase:
                self._shown_last.add(outbox)
            return
        self.on_command(command)

    def _refuse(self, outbox: asyncio.Queue[str], who: str, reason: str) -> None:
        """The one place a page's message is refused: told to that page, and logged (a
        flood of them as one line a second)."""
        self.refusals.refused(who, reason)
        outbox.put_nowait(json.dumps({"type": "refused", "reason": reason}))

    def _broadcast(self, text: str) -> None:
        for outbox in self._outboxes.values():
            outbox.put_nowait(text)
