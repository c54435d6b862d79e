"""Helpers every kind of test uses: free ports and endpoints, robot names of a test's own,
waiting for a condition, and reading MCAP files with the independent `mcap` package.

(Processes: tests/system_support.py; network namespaces: tests/netns.py.)
"""

from __future__ import annotations

import re
import socket
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel as McapChannel
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader
from taskpref.schemas.keys import decoder_for, parse_channel_key
from taskpref.schemas.messages import Message
from taskpref.services.kit.bus import MemoryBus

if TYPE_CHECKING:
    from netns import Host

T = TypeVar("T")


def free_port(host: Host | None = None) -> int:
    """A TCP port nobody listens on now (bound to port 0, then released): on loopback here,
    or on every address of `host`, a network namespace of tests/netns.py (asked there)."""
    if host is None:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]
    done = host.run([sys.executable, "-c", "import socket; s = socket.socket();"
                     " s.bind(('0.0.0.0', 0)); print(s.getsockname()[1])"])
    if done.returncode != 0:
        raise RuntimeError(f"{host.name}: no free port: {done.stderr.strip()}")
    return int(done.stdout)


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


class NotingBus(MemoryBus):
    """A MemoryBus noting what a process declares, in order: ("subscribe" | "serve" |
    "alive", key)."""

    def __init__(self):
        super().__init__()
        self.calls: list[tuple[str, str]] = []

    def subscribe(self, key_expr, handler, **options):
        self.calls.append(("subscribe", key_expr))
        super().subscribe(key_expr, handler, **options)

    def serve(self, key_expr, handler):
        self.calls.append(("serve", key_expr))
        super().serve(key_expr, handler)

    def alive(self, key):
        self.calls.append(("alive", key))
        super().alive(key)


# -- MCAP files, read with the `mcap` package (not the project's own reader) ------------------


def mcap_messages(path: Path) -> list[tuple[str, int, bytes]]:
    """(topic, sequence, data) of every message of an MCAP file in file order, also of a file
    still being written or cut off by a SIGKILL: reading stops at the first incomplete
    record."""
    topics: dict[int, str] = {}
    out: list[tuple[str, int, bytes]] = []
    with open(path, "rb") as f, suppress(McapError, EOFError, ValueError):
        for record in StreamReader(f).records:
            if isinstance(record, McapChannel):
                topics[record.id] = record.topic
            elif isinstance(record, McapMessage):
                out.append((topics[record.channel_id], record.sequence, record.data))
    return out


def finished_mcap(path: Path) -> list[tuple[str, McapMessage]]:
    """(topic, message record: sequence, log_time, publish_time, data) of every message of a
    finished MCAP file, in log-time order; AssertionError if it has no summary (not closed)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None, f"{path}: no summary: the file is not finished"
        return [(channel.topic, message) for _, channel, message in reader.iter_messages()]


def decoded_messages(path: Path) -> list[tuple[str, Message]]:
    """(topic, decoded message) of every message on a channel key of a finished MCAP file, in
    log-time order (other topics are passed over)."""
    out = []
    for topic, message in finished_mcap(path):
        try:
            kind = parse_channel_key(topic)[2]
        except ValueError:
            continue
        out.append((topic, decoder_for(kind).decode(message.data)))
    return out
