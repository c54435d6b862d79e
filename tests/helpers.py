"""Helpers every kind of test uses: free ports and endpoints, robot names of a test's own,
waiting for a condition, and reading MCAP files with the independent `mcap` reader.

(Processes: tests/system_support.py; network namespaces: tests/netns.py.)
"""

from __future__ import annotations

import re
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TypeVar

T = TypeVar("T")


def free_port() -> int:
    """A TCP port nobody listens on now (bound to port 0, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_endpoint(scheme: str = "tcp", host: str = "127.0.0.1") -> str:
    """A Zenoh endpoint on a free port, e.g. tcp/127.0.0.1:40123."""
    return f"{scheme}/{host}:{free_port()}"


@contextmanager
def taken_port() -> Iterator[int]:
    """A loopback port somebody (this test) listens on, for as long as the block lasts."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


def robot_name(request, prefix: str = "", suffix: str = "") -> str:
    """A robot name of the test's own (a key chunk: at most 60 safe characters), so tests
    running at the same time never share keys."""
    return re.sub(r"[^A-Za-z0-9_.\-]", "-", f"{prefix}{request.node.name}{suffix}")[:60]


def wait_until(condition: Callable[[], T], timeout_s: float, what: str | Callable[[], str],
               poll_s: float = 0.1) -> T:
    """condition()'s first true value, asked every poll_s (for what has no notification: a
    file, a log); AssertionError saying `what` (or what it returns then) after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what if isinstance(what, str) else what()}"
                                 f" (not within {timeout_s:g} s)")
        time.sleep(poll_s)
