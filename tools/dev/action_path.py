"""The project files one press on the page passes, process by process, until the dashboard.

    .venv/bin/python tools/dev/action_path.py                 # the lists, on stdout
    .venv/bin/python tools/dev/action_path.py --json out.json --strategy A

A development script (not part of the package). It starts a Zenoh router and the learner,
dashboard and ui processes on loopback, the last three under a tracer: `sys.setprofile` on
every thread, zenoh's callback threads included (the runtime's declarations are wrapped so
that a callback sets the profile on its thread first). It opens the page's websocket as the
browser does, starts a demonstration and performs one action and its answer to warm up
(first imports, first compilations), then measures two windows in each traced process:

    press   from the press of the next action until the learner's turn is over (or its
            question asked) on the bus and the page shows it, and `--settle` seconds more
            for the dashboard to log it
    idle    as long again with nothing pressed: what the processes run anyway (ticks,
            polls, liveliness)

A file counts when a Python function of it starts in the window. Project files are those
under services/, schemas/, tools/ and deploy/ (this directory excepted); files run in the
idle window too are marked "(idle too)".
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import ExitStack
from importlib import metadata
from pathlib import Path

from taskpref.tools.run.supervisor import free_port

ROOT = Path(__file__).resolve().parents[2]
PROJECT = tuple(str(ROOT / d) + os.sep for d in ("services", "schemas", "tools", "deploy"))
HERE = str(Path(__file__).resolve().parent) + os.sep
CONTROL = "ACTION_PATH_DIR"  # where the driver and the traced processes meet
TRACED = ("learner", "dashboard", "ui")
ROBOT = "trace"
SESSION = "trace-1"
DEMO = ["bread", "butter", "ham", "cheese", "serve"]
STARTUP_S = 30.0


# -- in a traced process ---------------------------------------------------------------------


class Tracer:
    """The project files whose functions start while a window is open, on any thread.

    The driver writes `<dir>/window` ("open <label>" or "close <label>"); a thread of the
    tracer's own (not traced) sees it within 10 ms, says `<dir>/<name>.<label>.open`, and at
    the close writes `<dir>/<name>.<label>.json`.
    """

    def __init__(self, name: str, directory: Path):
        self.name = name
        self.dir = directory
        self.active = False
        self.seen: set[str] = set()
        self._project: dict[str, bool] = {}

    def profile(self, frame, event, arg):
        if event == "call" and self.active:
            filename = frame.f_code.co_filename
            known = self._project.get(filename)
            if known is None:
                known = self._project[filename] = (filename.startswith(PROJECT)
                                                   and not filename.startswith(HERE))
            if known:
                self.seen.add(filename)

    def install(self) -> None:
        threading.setprofile(self.profile)
        sys.setprofile(self.profile)
        self._wrap_zenoh_callbacks()
        threading.Thread(target=self._watch, name="action-path", daemon=True).start()

    def _wrap_zenoh_callbacks(self) -> None:
        """zenoh calls Python back on threads of its own, which threading.setprofile does not
        reach: every callable handed to a declaration sets the profile first."""
        from taskpref.services.runtime import zenoh_bus

        declare, profile = zenoh_bus._declare, self.profile

        def on_its_thread(fn):
            def run(*args, **kwargs):
                if sys.getprofile() is None:
                    sys.setprofile(profile)
                return fn(*args, **kwargs)
            return run

        def traced_declare(what, fn, *args, **kwargs):
            args = [on_its_thread(a) if _is_python_callable(a) else a for a in args]
            kwargs = {k: on_its_thread(v) if _is_python_callable(v) else v
                      for k, v in kwargs.items()}
            return declare(what, fn, *args, **kwargs)

        zenoh_bus._declare = traced_declare

    def _watch(self) -> None:
        sys.setprofile(None)
        control = self.dir / "window"
        last = None
        while True:
            time.sleep(0.01)
            try:
                text = control.read_text()
            except OSError:
                continue
            if text == last or not text.endswith("\n"):
                continue
            last = text
            what, label = text.split()
            if what == "open":
                self.seen = set()
                self.active = True
                (self.dir / f"{self.name}.{label}.open").touch()
            else:
                self.active = False
                files = sorted(str(Path(f).relative_to(ROOT)) for f in self.seen)
                out = self.dir / f"{self.name}.{label}.json"
                out.with_suffix(".tmp").write_text(json.dumps(files))
                out.with_suffix(".tmp").rename(out)


def _is_python_callable(x) -> bool:
    return hasattr(x, "__code__") or hasattr(x, "__func__")


def run_cli(argv: list[str]) -> int:
    """The `taskpref` command (its console-script entry point) with argv."""
    [entry] = [e for e in metadata.entry_points(group="console_scripts") if e.name == "taskpref"]
    sys.argv = ["taskpref", *argv]
    return entry.load()()


# -- the driver ----------------------------------------------------------------------------


class Processes:
    """The router and the traced services, each `python <this file> --run NAME ...`."""

    def __init__(self, directory: Path, endpoint: str):
        self.dir = directory
        self.endpoint = endpoint
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs = []

    def start(self, name: str, argv: list[str], traced: bool) -> None:
        log = open(self.dir / f"{name}.log", "wb")  # noqa: SIM115 (closed in stop())
        self._logs.append(log)
        env = {**os.environ, CONTROL: str(self.dir)}
        command = [sys.executable, __file__, "--run", name, *(["--traced"] if traced else []),
                   "--", *argv]
        self.procs[name] = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, env=env,
                                            start_new_session=True)

    def connect(self) -> list[str]:
        return ["--connect", self.endpoint, "--robot", ROBOT,
                "--connect-timeout", str(STARTUP_S)]

    def stop(self) -> None:
        for proc in reversed(self.procs.values()):
            if proc.poll() is None:
                proc.terminate()
        for proc in reversed(self.procs.values()):
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for log in self._logs:
            log.close()

    def tail(self, name: str) -> str:
        return "\n".join((self.dir / f"{name}.log").read_text(errors="replace")
                         .splitlines()[-30:])


def window(directory: Path, what: str, label: str, timeout_s: float = 10.0) -> None:
    """Open or close a window in every traced process; wait until each has done it."""
    (directory / "window").write_text(f"{what} {label}\n")
    suffix = "open" if what == "open" else "json"
    deadline = time.monotonic() + timeout_s
    while not all((directory / f"{n}.{label}.{suffix}").exists() for n in TRACED):
        if time.monotonic() > deadline:
            raise TimeoutError(f"the traced processes did not {what} window {label!r}")
        time.sleep(0.01)


class Page:
    """The page's websocket, as the browser's page.js uses it: a reader task takes every
    state (and answers the server's pings) while the driver waits."""

    def __init__(self, ws):
        self.ws = ws
        self.state: dict = {}
        self._changed = asyncio.Condition()
        self._reader = asyncio.create_task(self._read())

    async def _read(self) -> None:
        async for message in self.ws:
            data = json.loads(message.data)
            if data.get("type") == "state":
                async with self._changed:
                    self.state = data["state"]
                    self._changed.notify_all()

    async def send(self, command: dict) -> None:
        await self.ws.send_str(json.dumps(command))

    async def until(self, predicate, timeout_s: float = 120.0) -> dict:
        async with self._changed:
            await asyncio.wait_for(
                self._changed.wait_for(lambda: self.state and predicate(self.state)), timeout_s)
            return self.state

    async def act(self, action: str) -> dict:
        """Press `action`; the state once the learner's turn is over."""
        demo, step = self.state["demo"], self.state["step"]
        await self.send({"type": "action", "demo": demo, "step": step, "action": action})
        return await self.until(lambda s: s["step"] == step + 1
                                and s["phase"] in ("demonstrating", "question"))

    async def answer_first(self) -> None:
        while self.state["phase"] == "question":
            q = self.state["question"]
            await self.send({"type": "answer", "question_id": q["id"],
                             "answer": q["options"][0]["answer"]})
            await self.until(lambda s, qid=q["id"]: s["phase"] != "question"
                             or s["question"]["id"] != qid)


async def drive(directory: Path, page_port: int, turn_over, settle_s: float) -> float:
    """Warm up, then the press window; returns its length in seconds."""
    import aiohttp

    loop = asyncio.get_running_loop()
    async with aiohttp.ClientSession() as http, \
            http.ws_connect(f"http://127.0.0.1:{page_port}/ws") as ws:
        page = Page(ws)
        await page.until(lambda s: s["phase"] == "ready", STARTUP_S)
        await page.send({"type": "start", "demo": 0, "step": 0})
        await page.until(lambda s: s["phase"] == "demonstrating")
        for action in DEMO[:2]:  # the first turn compiles what the learner needs
            await page.act(action)
            await page.answer_first()
        await asyncio.sleep(settle_s)
        step = page.state["step"]
        await loop.run_in_executor(None, window, directory, "open", "press")
        t0 = time.monotonic()
        await page.act(DEMO[step])
        await loop.run_in_executor(None, turn_over, step)
        await asyncio.sleep(settle_s)
        await loop.run_in_executor(None, window, directory, "close", "press")
        length = time.monotonic() - t0
        await loop.run_in_executor(None, window, directory, "open", "idle")
        await asyncio.sleep(length)
        await loop.run_in_executor(None, window, directory, "close", "idle")
        return length


def measure(strategy: str, settle_s: float, keep: Path | None) -> dict:
    from taskpref.schemas.keys import SessionKeys, alive_key, decoder_for
    from taskpref.schemas.messages import QuestionAsked, TurnEnded
    from taskpref.services.runtime import ZenohOptions, open_bus

    with ExitStack() as stack:
        directory = keep or Path(stack.enter_context(tempfile.TemporaryDirectory()))
        directory.mkdir(parents=True, exist_ok=True)
        endpoint, page_port = f"tcp/127.0.0.1:{free_port()}", free_port()
        procs = Processes(directory, endpoint)
        stack.callback(procs.stop)
        procs.start("router", ["router", "--listen", endpoint, "--robot", ROBOT], traced=False)
        bus = None
        deadline = time.monotonic() + STARTUP_S
        while bus is None:
            try:
                bus = stack.enter_context(open_bus(ZenohOptions(
                    connect=(endpoint,), robot=ROBOT, connect_timeout_s=2.0)))
            except Exception:
                if time.monotonic() > deadline:
                    raise
        ended = threading.Condition()
        turns: set[int] = set()

        def on_question(key: str, payload: bytes) -> None:
            m = decoder_for("question").decode(payload)
            if isinstance(m, TurnEnded | QuestionAsked):  # the turn is over or waits
                with ended:
                    turns.add(m.step)
                    ended.notify_all()

        def turn_over(step: int) -> None:
            with ended:
                if not ended.wait_for(lambda: step in turns, 60.0):
                    raise TimeoutError(f"no TurnEnded or QuestionAsked for step {step}")

        bus.subscribe(SessionKeys(ROBOT, SESSION).question, on_question)
        procs.start("learner", ["learner", *procs.connect(), "--strategy", strategy,
                                "--snapshot-dir", str(directory / "snapshots")], traced=True)
        procs.start("dashboard", ["dashboard", *procs.connect(), "--viewer", "save",
                                  "--out", str(directory / "dashboards")], traced=True)
        procs.start("ui", ["ui", *procs.connect(), "--session", SESSION, "--demos", "2",
                           "--no-speech", "--ui-port", str(page_port)], traced=True)
        for name in TRACED:
            try:
                bus.wait_for_liveliness(alive_key(ROBOT, name), STARTUP_S)
            except TimeoutError:
                raise SystemExit(f"{name} did not come up:\n{procs.tail(name)}") from None
        length = asyncio.run(drive(directory, page_port, turn_over, settle_s))
        read = {(n, w): json.loads((directory / f"{n}.{w}.json").read_text())
                for n in TRACED for w in ("press", "idle")}
    return {"strategy": strategy, "window_s": round(length, 3),
            "processes": {n: {"press": read[n, "press"], "idle": read[n, "idle"]}
                          for n in TRACED}}


def report(result: dict) -> str:
    lines = [f"one press on the page (learner {result['strategy']}), a window of"
             f" {result['window_s']} s:"]
    union: set[str] = set()
    for name, files in result["processes"].items():
        press, idle = files["press"], set(files["idle"])
        union |= set(press)
        lines.append(f"\n{name}: {len(press)} files")
        lines += [f"  {f}{'  (idle too)' if f in idle else ''}" for f in press]
    lines.append(f"\n{len(union)} distinct project files in {len(result['processes'])}"
                 " processes; by room:")
    rooms: dict[str, list[str]] = {}
    for f in sorted(union):
        rooms.setdefault(_room(f), []).append(f)
    lines += [f"  {room}: {len(files)}" for room, files in sorted(rooms.items())]
    return "\n".join(lines)


def _room(path: str) -> str:
    """services/<room>, schemas or tools/<room> of a project file's path."""
    parts = Path(path).parts
    return parts[0] if parts[0] == "schemas" or len(parts) < 3 else f"{parts[0]}/{parts[1]}"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--run"]:  # a process of the measurement
        name, rest = argv[1], argv[2:]
        traced = rest[:1] == ["--traced"]
        rest = rest[1:] if traced else rest
        if traced:
            Tracer(name, Path(os.environ[CONTROL])).install()
        return run_cli(rest[1:] if rest[:1] == ["--"] else rest) or 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--strategy", default="T", choices=("P", "A", "R", "T"),
                        help="the learner's strategy (default T)")
    parser.add_argument("--settle", type=float, default=1.5,
                        help="seconds after the turn for the dashboard to log it (default 1.5)")
    parser.add_argument("--keep", type=Path, default=None,
                        help="keep the processes' logs and windows in this directory")
    parser.add_argument("--json", type=Path, default=None, help="also write the lists here")
    args = parser.parse_args(argv)
    result = measure(args.strategy, args.settle, args.keep)
    print(report(result))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
