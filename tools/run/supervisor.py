"""Child processes of `taskpref up`: started in order, stopped in reverse, none left behind.

Each service is its own OS process running `python -m taskpref.tools.cli <service> ...`
(a fresh interpreter: no process that holds a Zenoh session is ever forked). Stopping
sends SIGTERM, waits, and kills what is still running after the grace period. `wait_alive`
waits for children's liveliness tokens (`up`, `study` and the benchmarks start the same way).
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Child", "ChildExited", "Supervisor", "children_output_to", "free_endpoint", "free_port",
           "wait_alive"]

log = logging.getLogger("taskpref.up")


@dataclass
class Child:
    name: str
    argv: list[str]
    process: subprocess.Popen = field(repr=False)
    interactive: bool = False

    @property
    def running(self) -> bool:
        return self.process.poll() is None


class Supervisor:
    """Owns the child processes; `with Supervisor() as sup:` stops them all on exit."""

    def __init__(self, *, grace_s: float = 5.0, env: dict[str, str] | None = None):
        self.grace_s = grace_s
        self.env = env
        self.children: list[Child] = []

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()

    def start(self, name: str, args: list[str], *, interactive: bool = False) -> Child:
        """Start `taskpref <args>` as a child process; its output goes to ours.

        interactive: the child reads this terminal (a person answering), so it shares our
        stdin and stays in the foreground process group (elsewhere reading would stop it).
        """
        argv = [sys.executable, "-m", "taskpref.tools.cli", *args]
        env = dict(os.environ if self.env is None else self.env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        # Otherwise its own process group: a Ctrl-C in the terminal reaches `up`, which
        # stops the children in order, instead of reaching every child at once.
        process = subprocess.Popen(argv, env=env,
                                   stdin=None if interactive else subprocess.DEVNULL,
                                   start_new_session=not interactive)
        child = Child(name, argv, process, interactive)
        self.children.append(child)
        log.info("started %s (pid %d): %s", name, process.pid, " ".join(args))
        return child

    def restart(self, child: Child) -> Child:
        """The same command again, in place of `child` (which has exited)."""
        self.children.remove(child)
        return self.start(child.name, child.argv[3:], interactive=child.interactive)

    def failed(self) -> list[Child]:
        """Children that have exited on their own."""
        return [c for c in self.children if not c.running]

    def stop(self, child: Child) -> int:
        """SIGTERM, then SIGKILL after the grace period; returns the exit code."""
        if child.running and child.interactive:
            # It shares our terminal: a Ctrl-C reached it too and it is stopping already;
            # a SIGTERM now would be its second signal, which forces an exit without cleanup.
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.process.wait(timeout=1.0)
        if child.running:
            child.process.send_signal(signal.SIGTERM)
            try:
                child.process.wait(timeout=self.grace_s)
            except subprocess.TimeoutExpired:
                log.error("%s did not stop within %.0f s: killed", child.name, self.grace_s)
                child.process.kill()
                child.process.wait()
        code = child.process.returncode
        log.info("%s exited with code %d", child.name, code)
        return code

    def stop_all(self) -> dict[str, int]:
        """Stop every child, the last started first."""
        codes = {}
        while self.children:
            child = self.children.pop()
            codes[child.name] = self.stop(child)
        return codes


@contextmanager
def children_output_to(path: Path) -> Iterator[None]:
    """Children started inside inherit `path` as their stdout and stderr (this process keeps
    its own: fds 1 and 2 are put back on exit)."""
    sys.stdout.flush()
    sys.stderr.flush()
    with open(path, "ab") as log:
        saved = os.dup(1), os.dup(2)
        try:
            os.dup2(log.fileno(), 1)
            os.dup2(log.fileno(), 2)
            yield
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])


def free_port() -> int:
    """A loopback TCP port the kernel just handed out (bound to 0, then closed)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_endpoint() -> str:
    """tcp/127.0.0.1:<port> on a free port (free_port)."""
    return f"tcp/127.0.0.1:{free_port()}"


class ChildExited(RuntimeError):
    """Children exited while they were waited for; `children` are they."""

    def __init__(self, children: list[Child]):
        self.children = children
        super().__init__(", ".join(f"{c.name} exited with code {c.process.returncode}"
                                   " before it was up" for c in children))


def wait_alive(bus, tokens: Iterable[str], children: Iterable[Child], timeout_s: float, *,
               slice_s: float = 0.2) -> None:
    """Wait until every liveliness token of `tokens` is up. A child of `children` that exits
    meanwhile ends the wait at once (ChildExited); TimeoutError after timeout_s, naming the
    tokens."""
    tokens, children = list(tokens), list(children)
    deadline = time.monotonic() + timeout_s
    while True:
        dead = [c for c in children if not c.running]
        if dead:
            raise ChildExited(dead)
        try:
            bus.wait_for_liveliness(tokens, max(0.01, min(slice_s, deadline - time.monotonic())))
            return
        except TimeoutError:
            if time.monotonic() >= deadline:
                raise TimeoutError(f"no liveliness token after {timeout_s:g} s on:"
                                   f" {', '.join(tokens)}") from None
