"""Hosts for tests: Linux network namespaces joined by veth pairs.

    with Network(["robot", "server"], [("robot", "server")]) as net:
        port = free_port(net["server"])   # tests/helpers.py
        proc = Proc("router", [...], log, prefix=net["server"].prefix)
        net.link("robot", "server").cut(30.0)   # down for 30 s, then up again

Each host is a namespace of its own name (unique per Network: tests run in parallel with
other tests on the same machine), with its loopback up; each link is a veth pair with an
address per side on a private /24 of its own (10.77.<n>.1 and .2: namespaces do not see
each other's addresses, so these need not be unique across tests). A link outage is the two
ends taken down (this kernel has neither tc netem nor iptables): the connected routes go,
sockets over the link see nothing until it is up again.

Leaving the `with` block deletes every namespace, and with them their veths, also when the
test failed; processes still running in a namespace then (the test's own, started there)
are killed by pid first, or the namespace would outlive its name. `RemoteBus` is a client of
a host's router for the test itself, whose process stays in the root namespace: a helper
process in the host (tests/netns_agent.py) holds the Zenoh session and relays over pipes.
"""

from __future__ import annotations

import base64
import itertools
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from contextlib import suppress
from pathlib import Path

from taskpref.services.runtime import QueryError

__all__ = ["Host", "Link", "Network", "RemoteBus", "netns_unavailable"]

AGENT = Path(__file__).resolve().parent / "netns_agent.py"
_IP_TIMEOUT_S = 20.0
_names = itertools.count()


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    done = subprocess.run(["ip", *args], stdin=subprocess.DEVNULL, capture_output=True,
                          text=True, timeout=_IP_TIMEOUT_S)
    if check and done.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: exit {done.returncode}: {done.stderr.strip()}")
    return done


def netns_list() -> set[str]:
    """The names of the namespaces `ip netns` knows now."""
    return {line.split()[0] for line in _ip("netns", "list").stdout.splitlines() if line.strip()}


def netns_unavailable() -> str | None:
    """Why hosts cannot be made here, or None: they need root and a working `ip netns`
    (checked once at the start of a session that runs tests marked netns: tests/tiers.py)."""
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add); this test runs as uid" \
               f" {os.geteuid()}"
    if shutil.which("ip") is None:
        return "network namespaces need the `ip` program, which is not on PATH (Debian:" \
               " apt-get install iproute2)"
    probe = f"tpprobe-{os.getpid()}-{secrets.token_hex(3)}"
    added = _ip("netns", "add", probe, check=False)
    if added.returncode != 0:
        return f"`ip netns add` fails here: {added.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


class Host:
    """A network namespace: run a program in it with `prefix + argv`."""

    def __init__(self, name: str, netns: str):
        self.name = name
        self.netns = netns
        self.addresses: dict[str, str] = {}  # peer host -> this host's address on that link

    @property
    def prefix(self) -> list[str]:
        """Put before a command line to run it in this host (the program is exec'd: the pid
        is the program's own)."""
        return ["ip", "netns", "exec", self.netns]

    def run(self, argv: list[str], timeout_s: float = 30.0) -> subprocess.CompletedProcess:
        return subprocess.run([*self.prefix, *argv], stdin=subprocess.DEVNULL,
                              capture_output=True, text=True, timeout=timeout_s)

    def address(self, peer: str) -> str:
        """This host's address on its link to `peer`."""
        return self.addresses[peer]

    def pids(self) -> list[int]:
        done = _ip("netns", "pids", self.netns, check=False)
        return [int(p) for p in done.stdout.split()] if done.returncode == 0 else []

    def __repr__(self) -> str:
        return f"Host({self.name!r}, netns {self.netns!r})"


class Link:
    """A veth pair between two hosts; `down()`/`up()` take both ends down or up."""

    def __init__(self, a: Host, b: Host, subnet: int):
        self.a, self.b = a, b
        self.ends = ((a, _ifname(b.name)), (b, _ifname(a.name)))
        self.addresses = {a.name: f"10.77.{subnet}.1", b.name: f"10.77.{subnet}.2"}
        self.is_up = False
        self.events: list[tuple[float, str]] = []  # (time.time(), "down" | "up")

    def create(self) -> None:
        (a, a_if), (b, b_if) = self.ends
        _ip("link", "add", a_if, "netns", a.netns, "type", "veth",
            "peer", "name", b_if, "netns", b.netns)
        for host, ifname in self.ends:
            address = self.addresses[host.name]
            _ip("-n", host.netns, "addr", "add", f"{address}/24", "dev", ifname)
        self.a.addresses[self.b.name] = self.addresses[self.a.name]
        self.b.addresses[self.a.name] = self.addresses[self.b.name]
        self.up()

    def down(self) -> None:
        for host, ifname in self.ends:
            _ip("-n", host.netns, "link", "set", ifname, "down")
        self.is_up = False
        self.events.append((time.time(), "down"))

    def up(self) -> None:
        for host, ifname in self.ends:
            _ip("-n", host.netns, "link", "set", ifname, "up")
        self.is_up = True
        self.events.append((time.time(), "up"))

    def cut(self, seconds: float, stop: threading.Event | None = None) -> None:
        """Down for `seconds` (less if `stop` is set), then up again, whatever happens."""
        self.down()
        try:
            (stop or threading.Event()).wait(seconds)
        finally:
            self.up()

    def cut_in_background(self, seconds: float) -> threading.Thread:
        """`cut(seconds)` on a thread of its own, started; join it to know the link is up."""
        thread = threading.Thread(target=self.cut, args=(seconds,), name=f"cut {self}",
                                  daemon=True)
        thread.start()
        return thread

    def __repr__(self) -> str:
        return f"Link({self.a.name} <-> {self.b.name})"


def _ifname(peer: str) -> str:
    """The interface towards `peer` (at most 15 characters, the kernel's limit)."""
    return f"to-{peer}"[:15]


class Network:
    """Hosts and links, made on entering and all deleted on leaving the `with` block."""

    def __init__(self, hosts: Iterable[str], links: Iterable[tuple[str, str]] = ()):
        token = f"tp{os.getpid()}{secrets.token_hex(2)}{next(_names)}"
        self.hosts = {name: Host(name, f"{token}-{name}") for name in hosts}
        self.links: dict[frozenset[str], Link] = {}
        for n, (a, b) in enumerate(links):
            if frozenset((a, b)) in self.links or a == b:
                raise ValueError(f"link {a} <-> {b}: given twice, or a host to itself")
            self.links[frozenset((a, b))] = Link(self.hosts[a], self.hosts[b], n)

    def __getitem__(self, host: str) -> Host:
        return self.hosts[host]

    def link(self, a: str, b: str) -> Link:
        return self.links[frozenset((a, b))]

    def __enter__(self) -> Network:
        try:
            for host in self.hosts.values():
                _ip("netns", "add", host.netns)
                _ip("-n", host.netns, "link", "set", "lo", "up")
            for link in self.links.values():
                link.create()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def left_behind(self) -> set[str]:
        """This network's namespaces that still exist (none once the `with` block is left).
        Only its own: tests of other runs on the machine make and delete theirs meanwhile."""
        return {host.netns for host in self.hosts.values()} & netns_list()

    def close(self) -> None:
        """Kill what still runs in the hosts (by pid), delete the namespaces; RuntimeError if
        one is left."""
        names = {host.netns for host in self.hosts.values()}
        for host in self.hosts.values():
            if host.netns not in netns_list():
                continue
            for pid in host.pids():
                with suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            _ip("netns", "del", host.netns, check=False)
        left = names & netns_list()
        if left:
            raise RuntimeError(f"network namespaces left behind: {sorted(left)}")


# -- the test's own client of a host's router ------------------------------------------------


class RemoteBus:
    """A Zenoh client in a host, for the test: the parts of ZenohBus that tests use
    (subscribe, publish, query, alive, wait_for_liveliness, watch_liveliness, missed,
    close).

    Handlers run on this object's reader thread, in the order the agent received samples;
    keep them short (record and notify)."""

    def __init__(self, host: Host, endpoint: str, robot: str, log: Path,
                 connect_timeout_s: float = 20.0, secure: Path | None = None):
        self.host = host
        self.log = log
        self._log_file = open(log, "wb")  # noqa: SIM115 (closed in close())
        self.popen = subprocess.Popen(
            [*host.prefix, sys.executable, str(AGENT), "--connect", endpoint, "--robot", robot,
             "--connect-timeout", str(connect_timeout_s),
             *([] if secure is None else ["--secure", str(secure)])],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log_file,
            env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True,
        )
        self.missed = 0
        self._lock = threading.Condition()
        self._ids = itertools.count()
        self._handlers: dict[int, Callable] = {}
        self._replies: dict[int, dict] = {}
        self._ready: dict | None = None
        self._eof = False
        self._closed = False
        self._reader = threading.Thread(target=self._read, name=f"agent {host.name}",
                                        daemon=True)
        self._reader.start()
        with self._lock:
            if not self._lock.wait_for(lambda: self._ready or self._eof, connect_timeout_s + 10):
                self.close()
                raise AssertionError(f"the agent in {host.name} did not start:\n{self.tail()}")
            if self._ready is None or "error" in self._ready:
                error = (self._ready or {}).get("error", "exited")
                self.close()
                raise AssertionError(f"the agent in {host.name} did not start: {error}\n"
                                     f"{self.tail()}")

    @property
    def zid(self) -> str:
        return self._ready["zid"]

    # -- the bus -----------------------------------------------------------------------------

    def subscribe(self, key_expr: str, handler: Callable[[str, bytes], None], *,
                  history: bool = False, on_miss: Callable | None = None) -> None:
        def on_event(event: dict) -> None:
            if event["ev"] == "sample":
                handler(event["key"], base64.b64decode(event["payload"]))
            elif event["ev"] == "miss":
                with self._lock:
                    self.missed += event["missed"]
                if on_miss is not None:
                    on_miss(key_expr, event["missed"], event["source"], event["key"])

        self._call({"op": "subscribe", "key_expr": key_expr, "history": history}, on_event)

    def publish(self, key: str, payload: bytes) -> None:
        self._call({"op": "publish", "key": key,
                    "payload": base64.b64encode(payload).decode()})

    def query(self, selector: str, payload: bytes | None = None,
              timeout_s: float = 2.0) -> list[tuple[str, bytes]]:
        reply = self._call({"op": "query", "selector": selector, "timeout_s": timeout_s,
                            "payload": None if payload is None
                            else base64.b64encode(payload).decode()},
                           wait_s=timeout_s + 10.0)
        ok = [(key, base64.b64decode(p)) for key, p in reply["replies"]]
        if reply["errors"]:
            raise QueryError(selector, reply["errors"], ok)
        return ok

    def alive(self, key: str) -> None:
        """Hold a liveliness token on `key` until the bus closes."""
        self._call({"op": "alive", "key": key})

    def wait_for_liveliness(self, keys: str | Iterable[str], timeout_s: float = 10.0) -> None:
        keys = [keys] if isinstance(keys, str) else list(keys)
        reply = self._call({"op": "wait_alive", "keys": keys, "timeout_s": timeout_s},
                           wait_s=timeout_s + 10.0)
        if reply.get("timeout"):
            raise TimeoutError(reply["timeout"])

    def watch_liveliness(self, key_expr: str, on_change: Callable[[str, bool], None], *,
                         history: bool = True) -> None:
        def on_event(event: dict) -> None:
            if event["ev"] == "liveliness":
                on_change(event["key"], event["alive"])

        self._call({"op": "watch", "key_expr": key_expr, "history": history}, on_event)

    def close(self) -> None:
        """Close the agent's session (its stdin), kill it if it does not go within 5 s."""
        if self._closed:
            return
        self._closed = True
        with suppress(OSError):
            self.popen.stdin.close()
        try:
            self.popen.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            with suppress(ProcessLookupError):
                os.killpg(self.popen.pid, signal.SIGKILL)
            self.popen.wait()
        self._reader.join(5.0)
        self.popen.stdout.close()
        self._log_file.close()

    def __enter__(self) -> RemoteBus:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def tail(self, n: int = 40) -> str:
        return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])

    # -- the pipe ----------------------------------------------------------------------------

    def _call(self, command: dict, on_event: Callable[[dict], None] | None = None,
              wait_s: float = 30.0) -> dict:
        with self._lock:
            if self._eof or self._closed:
                raise AssertionError(f"the agent in {self.host.name} is gone:\n{self.tail()}")
            call = next(self._ids)
            if on_event is not None:
                self._handlers[call] = on_event
            line = json.dumps({**command, "id": call}) + "\n"
            self.popen.stdin.write(line.encode())
            self.popen.stdin.flush()
            if not self._lock.wait_for(lambda: call in self._replies or self._eof, wait_s):
                raise AssertionError(f"the agent in {self.host.name} did not answer"
                                     f" {command['op']} within {wait_s:g} s")
            if call not in self._replies:
                raise AssertionError(f"the agent in {self.host.name} exited during"
                                     f" {command['op']}:\n{self.tail()}")
            reply = self._replies.pop(call)
        if "error" in reply:
            raise AssertionError(f"the agent in {self.host.name}: {command['op']}:"
                                 f" {reply['error']}")
        return reply

    def _read(self) -> None:
        for line in self.popen.stdout:
            event = json.loads(line)
            kind = event["ev"]
            with self._lock:
                if kind == "ready":
                    self._ready = event
                elif kind == "done":
                    self._replies[event["id"]] = event
                handler = self._handlers.get(event.get("id"))
                self._lock.notify_all()
            if kind not in ("ready", "done") and handler is not None:
                try:
                    handler(event)
                except Exception as exc:  # a test's handler: say so, keep reading
                    print(f"RemoteBus {self.host.name}: handler failed: {exc!r}",
                          file=sys.stderr)
        with self._lock:
            self._eof = True
            self._lock.notify_all()
