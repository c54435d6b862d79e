"""The system on three hosts (tests/netns.py), as the several-machines section deploys it:

    robot         router, capture, dialogue
    server        router, learner
    workstation   router, recorder, dashboard

Each host's router listens on 0.0.0.0:<a free port of that host>; the server's router
connects to the robot's and the workstation's over their links (robot <-> server <->
workstation: taking a link down cuts the hosts apart, no other path). Services are clients
of their host's router on loopback. The test has a client in every host (a RemoteBus) and,
through each, an independent `ChannelLog` of taskpref/<robot>/**: what any publisher
published reaches at least the log on its own host.

    with Network(HOSTS, LINKS) as net, Deployment(net, robot, tmp_path) as d:
        d.start_routers(); d.start_services(seed); capture = d.start_capture("s1", seed, 3)

`Deployment(..., secure=True)` is the same over mutual TLS with the ACL by role: a `taskpref
secure init` directory for the robot, the routers' certificate naming every link address,
every endpoint tls/, every process with `--secure` (the test's clients as monitors).

`Deployment(net, ..., hosts=...)` deploys other hosts (tests/test_takeover_hosts.py: two
servers): the router of every host whose name starts with "server" connects to the routers
of the hosts it has a link to.
"""

from __future__ import annotations

from collections.abc import Iterable
from contextlib import ExitStack
from pathlib import Path

from helpers import free_port
from netns import Network, RemoteBus
from system_support import STARTUP_S, ChannelLog, Proc, System, start_recorder
from taskpref.schemas.keys import alive_key

__all__ = ["HOSTS", "LINKS", "HOST_OF", "Deployment"]

HOSTS = ("robot", "server", "workstation")
LINKS = (("robot", "server"), ("server", "workstation"))
HOST_OF = {"capture": "robot", "dialogue": "robot", "learner": "server",
           "recorder": "workstation", "dashboard": "workstation"}


class Deployment:
    """A System per host of `net` (same robot, one directory), their routers joined."""

    def __init__(self, net: Network, robot: str, directory: Path, *, secure: bool = False,
                 hosts: Iterable[str] = HOSTS):
        self.hosts = tuple(hosts)
        self.net = net
        self.robot = robot
        self.dir = directory
        self.proto = "tls" if secure else "tcp"
        self.secure = self._secure_dir() if secure else None
        self.ports = {host: free_port(net[host]) for host in self.hosts}
        self.systems: dict[str, System] = {}
        for host in self.hosts:
            endpoint = f"{self.proto}/127.0.0.1:{self.ports[host]}"
            self.systems[host] = System(
                endpoint, robot, directory, prefix=net[host].prefix, tag=f"{host}-",
                bus=self._bus_factory(host, endpoint), secure=self.secure)
        self.routers: dict[str, Proc] = {}
        self.observers: dict[str, ChannelLog] = {}
        self._stack = ExitStack()

    def _secure_dir(self) -> Path:
        from taskpref.tools.run.secure import init

        addresses = [a for link in self.net.links.values() for a in link.addresses.values()]
        return init(self.dir / "secure", self.robot, addresses).path

    def _bus_factory(self, host: str, endpoint: str):
        log = self.dir / f"{host}-agent.log"
        return lambda: RemoteBus(self.net[host], endpoint, self.robot, log, STARTUP_S,
                                 secure=self.secure)

    def __enter__(self) -> Deployment:
        for system in self.systems.values():
            self._stack.push(system)
        return self

    def __exit__(self, *exc) -> None:
        self._stack.close()

    def __getitem__(self, host: str) -> System:
        return self.systems[host]

    def on(self, service: str) -> System:
        """The System of the host that runs `service`."""
        return self.systems[HOST_OF[service]]

    # -- starting ------------------------------------------------------------------------------

    def router_args(self, host: str) -> list[str]:
        """`taskpref router` options of a host (after --listen and --robot)."""
        if not host.startswith("server"):
            return []
        peers = list(self.net[host].addresses)  # the hosts it has a link to
        return [arg for peer in peers for arg in
                ("--connect",
                 f"{self.proto}/{self.net[peer].address(host)}:{self.ports[peer]}")]

    def start_router(self, host: str, *, wait: bool = True) -> Proc:
        proc = self.systems[host].start_router(
            *self.router_args(host), listen=f"{self.proto}/0.0.0.0:{self.ports[host]}",
            wait=wait)
        self.routers[host] = proc
        return proc

    def start_routers(self) -> None:
        """The three routers at once, then until each is up and they are joined."""
        for host in self.hosts:
            self.start_router(host, wait=False)
        for host in self.hosts:
            self.systems[host].wait_alive("router", self.routers[host])
        self.wait_joined()

    def wait_joined(self, timeout_s: float = STARTUP_S) -> None:
        """Every host sees a token of the test's client in every host: the routers are
        joined (their own tokens all say "router"). The test's clients are monitors: their
        tokens are under alive/monitor."""
        def token(host: str) -> str:
            return f"{alive_key(self.robot, 'monitor')}/{host}"

        for host in self.hosts:
            self.systems[host].bus.alive(token(host))
        for host in self.hosts:
            self.systems[host].bus.wait_for_liveliness([token(h) for h in self.hosts],
                                                       timeout_s)

    def observe(self, hosts: Iterable[str] | None = None) -> dict[str, ChannelLog]:
        """An independent log of every channel message, in each host, from now on."""
        for host in self.hosts if hosts is None else hosts:
            self.observers[host] = ChannelLog(self.systems[host])
        return self.observers

    def seen(self) -> set[tuple[str, bytes]]:
        """Every (key, payload) any observer saw."""
        return {item for log in self.observers.values() for item in log.snapshot()}

    def logs(self) -> str:
        return "\n".join(self.systems[h].logs() for h in self.hosts)

    def start_recorder(self, out: Path, *extra: str) -> Proc:
        return start_recorder(self.on("recorder"), out, *extra)
