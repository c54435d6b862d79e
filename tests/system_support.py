"""Helpers of tests/test_system.py: real service processes on loopback, and the same session
computed in-process.

`System` owns every process it starts (each `python -m taskpref.tools.cli <service>` in its
own process group, its output in a log file) and a client bus of the test's own; leaving the
`with` block closes the bus and stops every process: SIGTERM, then SIGKILL of its group
after a grace period, whatever the test did. Readiness is always a liveliness token.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from contextlib import ExitStack, suppress
from pathlib import Path
from typing import Any

import numpy as np
from helpers import mcap_messages, wait_until
from taskpref.schemas.files import default_task_path, load_task, load_user
from taskpref.schemas.keys import (
    SessionKeys,
    alive_key,
    decoder_for,
    parse_channel_key,
    rpc_key,
)
from taskpref.schemas.messages import DemoEnded, Message, ModelUpdated
from taskpref.services.capture.service import demonstrations
from taskpref.services.dialogue.answerers import VirtualTeacher
from taskpref.services.learner.service import LearnerConfig, new_learner
from taskpref.services.runtime import ZenohBus, ZenohOptions, open_bus

ROOT = Path(__file__).resolve().parent.parent
TASK_PATH = default_task_path()
USER_PATH = ROOT / "deploy" / "users" / "deli.toml"
STARTUP_S = 20.0


# -- processes ---------------------------------------------------------------------------------


class Proc:
    """`python -m taskpref.tools.cli <args>` in its own session; stdout+stderr to `log`.

    prefix: put before the command line, e.g. a network namespace's `ip netns exec NAME`
    (which execs the program: the pid stays the program's)."""

    def __init__(self, name: str, args: list[str], log: Path, prefix: Iterable[str] = (),
                 *, typed: bool = False):
        self.name = name
        self.args = args
        self.log = log
        self.prefix = list(prefix)
        self.typed = typed  # its stdin is ours to write (type_line), else /dev/null
        self._log_file = open(log, "wb")  # noqa: SIM115 (closed in stop())
        self.popen = subprocess.Popen(
            [*self.prefix, sys.executable, "-m", "taskpref.tools.cli", *args],
            stdin=subprocess.PIPE if typed else subprocess.DEVNULL,
            stdout=self._log_file, stderr=subprocess.STDOUT,
            env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True,
        )

    @property
    def pid(self) -> int:
        return self.popen.pid

    @property
    def running(self) -> bool:
        return self.popen.poll() is None

    def output(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_for_line(self, text: str, timeout_s: float) -> str:
        """The first line of its output that contains `text` (its log is a file: polled);
        AssertionError with its log if it exits before, or none comes within timeout_s."""
        def line() -> str | None:
            found = next((ln for ln in self.output().splitlines() if text in ln), None)
            assert found is not None or self.running, (
                f"{self.name} (pid {self.pid}) exited with no line with {text!r}:\n{self.tail()}")
            return found

        return wait_until(line, timeout_s,
                          lambda: f"{self.name}: no line with {text!r}:\n{self.tail()}")

    def wait(self, timeout_s: float) -> int:
        """The exit code; AssertionError with the log if still running after timeout_s."""
        try:
            return self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"{self.name} (pid {self.pid}) still running after {timeout_s:g} s:\n"
                + self.tail()
            ) from None

    def type_line(self, line: str) -> None:
        """Write a line to its stdin, as a person at its terminal would (typed=True)."""
        self.popen.stdin.write(f"{line}\n".encode())
        self.popen.stdin.flush()

    def end_input(self) -> None:
        with suppress(OSError):
            self.popen.stdin.close()

    def signal(self, sig: signal.Signals) -> None:
        if self.running:
            self.popen.send_signal(sig)

    def kill(self) -> None:
        """SIGKILL the process and anything it started in its process group."""
        if self.popen.returncode is None:
            with suppress(ProcessLookupError):
                os.killpg(self.pid, signal.SIGKILL)
            self.popen.wait()

    def stop(self, grace_s: float = 5.0) -> int | None:
        """SIGTERM, SIGKILL after grace_s; the exit code. Always closes the log."""
        try:
            if self.running:
                self.popen.send_signal(signal.SIGTERM)
                with suppress(subprocess.TimeoutExpired):
                    self.popen.wait(timeout=grace_s)
            self.kill()
            return self.popen.returncode
        finally:
            if self.typed:
                self.end_input()
            self._log_file.close()

    def tail(self, n: int = 60) -> str:
        return "\n".join(self.output().splitlines()[-n:])


class System:
    """Processes of one robot on one router endpoint, and the test's own client bus.

    with System(endpoint, robot, tmp_path) as sys_:
        sys_.start_router(); sys_.start_learner(...); ...

    prefix: put before every command line (a host's `ip netns exec NAME`); bus: makes the
    test's client (default: a ZenohBus of this process on `endpoint`; a host's RemoteBus for
    processes in another network namespace). Log files are named <name><n>.log, with `tag`
    before them if given (several Systems in one directory). secure: a `taskpref secure
    init` directory every process and the test's bus use (`--secure`; the test's bus is a
    monitor).
    """

    def __init__(self, endpoint: str, robot: str, directory: Path, *,
                 prefix: Iterable[str] = (), bus: Callable[[], Any] | None = None,
                 tag: str = "", secure: Path | None = None):
        self.endpoint = endpoint
        self.secure = secure
        self.robot = robot
        self.dir = directory
        self.prefix = list(prefix)
        self.tag = tag
        self.procs: list[Proc] = []
        self._stack = ExitStack()
        self._bus_factory = bus
        self._bus: Any = None

    def __enter__(self) -> System:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        try:
            self._stack.close()  # the client bus first: it is a client of our router
        finally:
            for p in reversed(self.procs):
                p.stop()

    # -- starting services ---------------------------------------------------------------

    def start(self, name: str, args: list[str], *, typed: bool = False) -> Proc:
        n = sum(p.name == name for p in self.procs)
        proc = Proc(name, args, self.dir / f"{self.tag}{name}{n or ''}.log", self.prefix,
                    typed=typed)
        self.procs.append(proc)
        return proc

    def restart(self, proc: Proc) -> Proc:
        """The same command again, as a new process (the old one must have exited)."""
        assert not proc.running, f"{proc.name} (pid {proc.pid}) is still running"
        return self.start(proc.name, proc.args, typed=proc.typed)

    def connect_args(self) -> list[str]:
        return ["--connect", self.endpoint, "--robot", self.robot,
                "--connect-timeout", str(STARTUP_S), *self.secure_args()]

    def secure_args(self) -> list[str]:
        return [] if self.secure is None else ["--secure", str(self.secure)]

    def start_router(self, *extra: str, listen: str | None = None, wait: bool = True) -> Proc:
        """A router listening on `listen` (default: the system's endpoint)."""
        proc = self.start("router", ["router", "--listen", listen or self.endpoint,
                                     "--robot", self.robot, *self.secure_args(), *extra])
        if wait:
            self.wait_alive("router", proc)
        return proc

    def start_learner(self, snapshot_dir: Path, seed: int, *extra: str, wait: bool = True) -> Proc:
        proc = self.start("learner", [
            "learner", *self.connect_args(), "--task", str(TASK_PATH), "--strategy", "T",
            "--engine", "exact", "--seed", str(seed), "--snapshot-dir", str(snapshot_dir),
            *extra,
        ])
        if wait:
            self.wait_alive("learner", proc)
        return proc

    def start_dialogue(self, seed: int, *extra: str, wait: bool = True) -> Proc:
        proc = self.start("dialogue", [
            "dialogue", *self.connect_args(), "--task", str(TASK_PATH), "--answerer", "virtual",
            "--user", str(USER_PATH), "--seed", str(seed), "--no-speech", *extra,
        ])
        if wait:
            self.wait_alive("dialogue", proc)
        return proc

    def start_dashboard(self, out: Path, *extra: str, wait: bool = True) -> Proc:
        """`taskpref dashboard --viewer save --out out` (an .rrd per session)."""
        proc = self.start("dashboard", ["dashboard", *self.connect_args(), "--viewer", "save",
                                        "--out", str(out), *extra])
        if wait:
            self.wait_alive("dashboard", proc)
        return proc

    def start_capture(self, session: str, seed: int, demos: int, *extra: str) -> Proc:
        return self.start("capture", [
            "capture", *self.connect_args(), "--session", session, "--task", str(TASK_PATH),
            "--source", "virtual", "--user", str(USER_PATH), "--seed", str(seed),
            "--demos", str(demos), *extra,
        ])

    def start_typed_capture(self, session: str, demos: int, *extra: str) -> Proc:
        """A capture whose actions the test types (`--source terminal`): see typed_actions."""
        return self.start("capture", [
            "capture", *self.connect_args(), "--session", session, "--task", str(TASK_PATH),
            "--source", "terminal", "--demos", str(demos), *extra,
        ], typed=True)

    # -- the test's own client ---------------------------------------------------------------

    @property
    def bus(self) -> ZenohBus:
        if self._bus is None:
            if self._bus_factory is not None:
                self._bus = self._stack.enter_context(self._bus_factory())
            else:
                secure = {} if self.secure is None else {"secure": self.secure,
                                                          "role": "monitor"}
                options = ZenohOptions(connect=(self.endpoint,), robot=self.robot,
                                       connect_timeout_s=STARTUP_S, **secure)
                self._bus = self._stack.enter_context(open_bus(options))
        return self._bus

    def wait_alive(self, service: str, proc: Proc | None = None,
                   timeout_s: float = STARTUP_S) -> None:
        try:
            self.bus.wait_for_liveliness(alive_key(self.robot, service), timeout_s)
        except TimeoutError as exc:
            log = f"\n{proc.name} log:\n{proc.tail()}" if proc is not None else ""
            raise AssertionError(f"{exc}{log}") from None

    def keys(self, session: str) -> SessionKeys:
        return SessionKeys(self.robot, session)

    def collect(self, session: str, channel: str,
                condition: threading.Condition | None = None) -> Collector:
        """Every message on the session's channel from now on, decoded, in arrival order.

        Collectors given one `condition` wake each other's `wait_until`."""
        collector = Collector(channel, condition)
        self.bus.subscribe(getattr(self.keys(session), channel), collector.put)
        return collector

    def model(self, session: str, timeout_s: float = 5.0) -> ModelUpdated:
        """The learner's answer to rpc/model?session=<session>, decoded."""
        replies = self.bus.query(f"{rpc_key(self.robot, 'model')}?session={session}",
                                 timeout_s=timeout_s)
        assert len(replies) == 1, f"rpc/model: {len(replies)} replies: {replies!r}"
        return decoder_for("model").decode(replies[0][1])

    def logs(self) -> str:
        return "\n".join(f"--- {self.tag}{p.name} (pid {p.pid}, rc {p.popen.returncode}) ---\n"
                         f"{p.tail()}" for p in self.procs)


class Collector:
    """A subscriber's messages in arrival order: (key, decoded message or None, payload)."""

    def __init__(self, channel: str, condition: threading.Condition | None = None):
        self.channel = channel
        self._lock = condition or threading.Condition()
        self.items: list[tuple[str, Message | None, bytes]] = []

    def put(self, key: str, payload: bytes) -> None:
        try:
            message: Message | None = decoder_for(self.channel).decode(payload)
        except Exception:
            message = None
        with self._lock:
            self.items.append((key, message, payload))
            self._lock.notify_all()

    @property
    def messages(self) -> list[Message]:
        with self._lock:
            return [m for _, m, _ in self.items if m is not None]

    def payload_of(self, message: Message) -> bytes:
        """The bytes `message` arrived as."""
        with self._lock:
            return next(p for _, m, p in self.items if m == message)

    def wait_until(self, predicate: Callable[[list[Message]], bool], timeout_s: float,
                   what: str) -> list[Message]:
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while True:
                messages = [m for _, m, _ in self.items if m is not None]
                if predicate(messages):
                    return messages
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AssertionError(f"{what}: not seen within {timeout_s:g} s")
                self._lock.wait(remaining)


# -- the same session, in-process --------------------------------------------------------------


def in_process_session(session: str, seed: int, demos: int,
                       demo_seed: int | None = None, learner_options: str = "default",
                       ) -> ModelUpdated | dict:
    """What the learner service should end a session with: the same core learner
    (`new_learner`, strategy T, exact engine, the learner's --seed and --learner-options),
    the same demonstrations (the capture's --seed: `demo_seed`, if it is not `seed`) and the
    virtual teacher's answers (the dialogue's --seed, `seed`), played as simulate plays them
    (the question phase after each demonstration included).

    Returns {"start_alpha", "transition_alpha" (float64 arrays), "questions_asked",
    "reviewed" (questions asked in the question phases)}.
    """
    task = load_task(TASK_PATH)
    user = load_user(USER_PATH, task)
    config = LearnerConfig(strategy="T", engine="exact", seed=seed,
                           learner_options=learner_options)
    learner = new_learner(task, config, session)
    teacher = VirtualTeacher(task, user, seed).teacher  # DeterministicTeacher on seed's truth
    demo_seed = seed if demo_seed is None else demo_seed
    reviewed = 0
    for demo in demonstrations(task, user, demo_seed, demos):
        learner.begin_demonstration()
        for action in demo:
            turn = learner.observe(action)
            if turn.question is not None:
                learner.answer(turn.question, teacher.answer(turn.question))
        while (turn := learner.review()).question is not None:
            learner.answer(turn.question, teacher.answer(turn.question))
            reviewed += 1
    learner.begin_demonstration()
    return {
        "start_alpha": np.array(learner.model.start, dtype=np.float64),
        "transition_alpha": np.array(learner.model.transitions, dtype=np.float64),
        "questions_asked": learner.questions_asked,
        "reviewed": reviewed,
    }


def typed_actions(seed: int, demos: int) -> list[str]:
    """The virtual user's demonstrations for `seed` as a person types them into a terminal
    capture (action ids, each demonstration ending with the task's end action): the session
    `in_process_session(..., demo_seed=seed)` learns."""
    task = load_task(TASK_PATH)
    return [task.ids[a] for demo in demonstrations(task, load_user(USER_PATH, task), seed, demos)
            for a in demo]


def assert_same_model(model: ModelUpdated, expected: dict) -> None:
    start = np.array(model.start_alpha, dtype=np.float64)
    trans = np.array(model.transition_alpha, dtype=np.float64)
    assert np.array_equal(start, expected["start_alpha"]), (
        f"start alphas differ:\n service    {start.tolist()}\n in-process"
        f" {expected['start_alpha'].tolist()}"
    )
    diff = np.argwhere(trans != expected["transition_alpha"])
    assert np.array_equal(trans, expected["transition_alpha"]), (
        f"transition alphas differ at {diff.tolist()}: service"
        f" {[trans[tuple(i)] for i in diff]}, in-process"
        f" {[expected['transition_alpha'][tuple(i)] for i in diff]}"
    )
    assert model.questions_asked == expected["questions_asked"]


def pids_mentioning(text: str, exclude: Iterable[int] = ()) -> list[tuple[int, str]]:
    """Processes whose command line contains `text` (from /proc), but not those excluded."""
    skip = {os.getpid(), *exclude}
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) in skip:
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(
                errors="replace")
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if text in cmdline and state != "Z":
            found.append((int(entry.name), cmdline.strip()))
    return found


# -- the independent MCAP reader (tests/mcap_js) -----------------------------------------------

MCAP_JS = ROOT / "tests" / "mcap_js"
MCAP_JS_INSTALL = "`make test`, or `npm ci --no-audit --no-fund --prefix tests/mcap_js`"


class McapCheck:
    """What tests/mcap_js/check_mcap.mjs said of a file: its exit code, its JSON report (None
    when it printed none: an invalid file) and its stderr."""

    def __init__(self, returncode: int, report: dict | None, stderr: str):
        self.returncode = returncode
        self.report = report
        self.stderr = stderr


def check_mcap(path: Path, timeout_s: float = 60.0) -> McapCheck:
    """Read `path` with the TypeScript MCAP implementation (node + @mcap/core).

    AssertionError, saying how to install them, if node or the locked packages are missing."""
    import json
    import shutil

    node = shutil.which("node")
    if node is None:
        raise AssertionError("node is not on PATH: the MCAP check needs Node.js 20 or newer")
    if not (MCAP_JS / "node_modules" / "@mcap" / "core").is_dir():
        raise AssertionError(f"{MCAP_JS / 'node_modules'} is missing: run {MCAP_JS_INSTALL}")
    done = subprocess.run([node, str(MCAP_JS / "check_mcap.mjs"), str(path)],
                          stdin=subprocess.DEVNULL, capture_output=True, timeout=timeout_s)
    report = json.loads(done.stdout) if done.stdout.strip() else None
    return McapCheck(done.returncode, report, done.stderr.decode(errors="replace"))


def wait_subscription_routed(endpoint: str, robot: str, probe_key: str,
                             seen: threading.Event, timeout_s: float = STARTUP_S) -> None:
    """Publish on `probe_key` from a client session of our own until `seen` is set (by a
    subscriber, elsewhere, whose key expression covers the key): then the router routes
    that subscriber's key expression, and nothing published from now on can miss it."""
    options = ZenohOptions(connect=(endpoint,), robot=robot, connect_timeout_s=STARTUP_S)
    deadline = time.monotonic() + timeout_s
    with open_bus(options) as probe:
        while True:
            probe.publish(probe_key, b"probe")
            if seen.wait(0.05):
                return
            if time.monotonic() > deadline:
                raise AssertionError(f"{probe_key}: our subscriber did not see the probe"
                                     f" within {timeout_s:g} s")


# -- the recorder and its files ----------------------------------------------------------------


def start_recorder(system: System, out: Path, *extra: str) -> Proc:
    """`taskpref record --out out` on the system's router, once its liveliness token is up."""
    proc = system.start("recorder", ["record", *system.connect_args(), "--out", str(out),
                                     *extra])
    system.wait_alive("recorder", proc)
    return proc


class LivelinessWatch:
    """The liveliness tokens on `key` as `bus` sees them, from now on.

    Declare it while the token is there, wait_until(True), then cause the change: a
    subscriber declared just as a token goes away may get the token from history but never
    its removal (zenoh 1.10.2), so a watch declared after a SIGKILL can wait forever."""

    def __init__(self, bus: ZenohBus, key: str):
        self.key = key
        self._changed = threading.Condition()
        self._present: set[str] = set()
        bus.watch_liveliness(key, self._on_change)  # with history: the tokens there now first

    def _on_change(self, token: str, alive: bool) -> None:
        with self._changed:
            (self._present.add if alive else self._present.discard)(token)
            self._changed.notify_all()

    def wait_until(self, alive: bool, timeout_s: float = STARTUP_S) -> None:
        with self._changed:
            if not self._changed.wait_for(lambda: bool(self._present) == alive, timeout_s):
                state = "no token" if alive else "the token still there"
                raise AssertionError(f"{self.key}: {state} after {timeout_s:g} s")


class ChannelLog:
    """Every (key, payload) on a robot's channel keys from now on, in arrival order: the
    test's own record of a session, to compare recordings with."""

    def __init__(self, system: System):
        self._changed = threading.Condition()
        self.items: list[tuple[str, bytes]] = []
        system.bus.subscribe(f"taskpref/{system.robot}/**", self._put)

    def _put(self, key: str, payload: bytes) -> None:
        try:
            parse_channel_key(key)
        except ValueError:
            return
        with self._changed:
            self.items.append((key, payload))
            self._changed.notify_all()

    def snapshot(self) -> list[tuple[str, bytes]]:
        with self._changed:
            return list(self.items)

    def wait_until(self, predicate: Callable[[list[tuple[str, bytes]]], bool], timeout_s: float,
                   what: str) -> list[tuple[str, bytes]]:
        with self._changed:
            if not self._changed.wait_for(lambda: predicate(self.items), timeout_s):
                raise AssertionError(f"{what}: not seen within {timeout_s:g} s")
            return list(self.items)


def wait_until_recorded(path: Path, expected: Iterable[tuple[str, bytes]], timeout_s: float,
                        poll_s: float = 0.05) -> Counter:
    """Read the file being recorded until it holds every (topic, data) of `expected` (as
    often as there); returns what it holds. The recorder flushes every --flush seconds."""
    wanted = Counter(expected)
    deadline = time.monotonic() + timeout_s
    while True:
        held = Counter((topic, data) for topic, _, data in mcap_messages(path))
        if not wanted - held:
            return held
        if time.monotonic() > deadline:
            missing = wanted - held
            raise AssertionError(f"{path}: {sum(missing.values())} message(s) not recorded"
                                 f" within {timeout_s:g} s, e.g. {next(iter(missing))!r}")
        time.sleep(poll_s)  # a file has no change notification; poll it


def demo_ended(items: Iterable[tuple[str, bytes]], keys: SessionKeys, demo: int) -> bool:
    """Whether `items` hold the session's DemoEnded of demonstration `demo` (the capture
    publishes the last one when the learner's last turn is over; nothing answers it)."""
    for key, payload in items:
        if key == keys.demo:
            message = decoder_for("demo").decode(payload)
            if isinstance(message, DemoEnded) and message.demo == demo:
                return True
    return False


class KillAfterActions:
    """A subscriber callback that SIGKILLs `proc` once the learner has published its model
    for `actions` actions, at the first message then seen on channel `when` ("model": at
    once; "answer": as the dialogue's next answer appears). Subscribe it to the session's
    model key (and to the `when` key); `killed` is set once the signal is sent."""

    def __init__(self, proc: Proc, actions: int, when: str = "model"):
        self.proc, self.actions, self.when = proc, actions, when
        self.modelled = 0
        self.killed = threading.Event()

    def __call__(self, key: str, payload: bytes) -> None:
        channel = key.rsplit("/", 1)[1]
        if channel == "model" and decoder_for("model").decode(payload).cause == "action":
            self.modelled += 1
        if not self.killed.is_set() and self.modelled >= self.actions and channel == self.when:
            self.proc.popen.send_signal(signal.SIGKILL)  # at once, on the transport thread
            self.killed.set()
