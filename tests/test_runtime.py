"""The Zenoh runtime on loopback, with real processes: a router, client buses, liveliness.

A `taskpref router` subprocess listens on a free port; the buses here are clients of it
(multicast scouting off, explicit endpoints). Readiness is always a liveliness token, never
a sleep: a bus that subscribes or serves declares a token afterwards, and the other side
waits for it (declarations from one session reach the router in order). Every subprocess
is killed in a `finally`, whatever the test did.
"""

from __future__ import annotations

import argparse
import os
import queue
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
from helpers import free_endpoint, free_port
from taskpref.schemas.keys import alive_key
from taskpref.services.kit.signals import FORCED_EXIT_CODE
from taskpref.services.runtime import (
    QueryError,
    SessionOpenError,
    StopSignal,
    ZenohOptions,
    add_zenoh_arguments,
    build_config,
    open_bus,
    wait_for_liveliness,
    zenoh_options,
)
from taskpref.tools.cli import COMMANDS

ROOT = Path(__file__).resolve().parent.parent
TIMEOUT_S = 10.0
# `taskpref router` once the command is registered in tools/cli.py; the module until then.
ROUTER_ARGV = (
    ["-m", "taskpref.tools.cli", "router"] if "router" in COMMANDS
    else ["-m", "taskpref.services.runtime.router"]
)


class Process:
    """A child process whose stderr goes to a file (no pipe to fill up)."""

    def __init__(self, argv: list[str], log: Path, **kwargs):
        self.log = log
        self._log_file = open(log, "wb")  # noqa: SIM115 (closed in stop())
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.popen = subprocess.Popen(
            [sys.executable, *argv], stdin=subprocess.DEVNULL, stderr=self._log_file,
            env=env, start_new_session=True, **kwargs,
        )

    def output(self) -> str:
        return self.log.read_text(errors="replace")

    def terminate(self, timeout_s: float = 5.0) -> int:
        """SIGTERM, then the exit code; a process still running after timeout_s fails."""
        self.popen.send_signal(signal.SIGTERM)
        try:
            return self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            pytest.fail(f"pid {self.popen.pid} still running {timeout_s} s after SIGTERM:\n"
                        + self.output())

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.wait()
        self._log_file.close()


class Router(Process):
    def __init__(self, log: Path, robot: str = "nemo"):
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.robot = robot
        super().__init__([*ROUTER_ARGV, "--listen", self.endpoint, "--robot", robot], log)

    def client(self, **kwargs) -> ZenohOptions:
        # The router may still be starting: the client retries for a while.
        return ZenohOptions(mode="client", connect=(self.endpoint,), robot=self.robot,
                            connect_timeout_s=TIMEOUT_S, **kwargs)

    def token(self) -> str:
        return alive_key(self.robot, "router")


@pytest.fixture(scope="module")
def router(tmp_path_factory):
    r = Router(tmp_path_factory.mktemp("router") / "router.log")
    try:
        with open_bus(r.client()) as bus:
            try:
                wait_for_liveliness(bus, r.token(), timeout_s=TIMEOUT_S)
            except TimeoutError as exc:
                pytest.fail(f"{exc}\nrouter output:\n{r.output()}")
        yield r
    finally:
        r.stop()


@pytest.fixture
def two_buses(router):
    with open_bus(router.client()) as a, open_bus(router.client()) as b:
        yield a, b


# -- the router ------------------------------------------------------------------------


def test_router_logs_its_endpoint_and_exits_0_on_sigterm(tmp_path):
    r = Router(tmp_path / "router.log", robot="sigterm-test")
    try:
        with open_bus(r.client()) as bus:
            wait_for_liveliness(bus, r.token(), timeout_s=TIMEOUT_S)
            gone = threading.Event()
            bus.watch_liveliness(r.token(), lambda key, alive: alive or gone.set())
            started = time.monotonic()
            code = r.terminate(timeout_s=5.0)
            assert code == 0, r.output()
            assert time.monotonic() - started < 5.0
            assert gone.wait(TIMEOUT_S), "the router's token outlived it"
        out = r.output()
        assert f"listening on {r.endpoint}" in out
        assert "token taskpref/sigterm-test/alive/router" in out
    finally:
        r.stop()


def test_router_refuses_a_bad_endpoint():
    result = subprocess.run([sys.executable, *ROUTER_ARGV, "--listen", "127.0.0.1:7447"],
                            capture_output=True, text=True, timeout=30)
    assert result.returncode == 2
    assert "--listen '127.0.0.1:7447'" in result.stderr


# -- publish / subscribe ---------------------------------------------------------------


def test_200_messages_arrive_intact_and_in_order(two_buses):
    a, b = two_buses
    received: queue.Queue[tuple[str, bytes]] = queue.Queue()
    b.subscribe("test/pubsub/*", lambda key, payload: received.put((key, payload)))
    b.alive("test/ready/pubsub")
    wait_for_liveliness(a, "test/ready/pubsub", TIMEOUT_S)

    sent = [i.to_bytes(4, "big") + os.urandom(1020) for i in range(200)]
    sent[7] = b""  # an empty payload is a payload too
    sent[8] = bytes(range(256)) * 4  # every byte value, no decoding on the way
    for payload in sent:
        a.publish("test/pubsub/data", payload)
    got = [received.get(timeout=TIMEOUT_S) for _ in sent]
    assert [k for k, _ in got] == ["test/pubsub/data"] * len(sent)
    assert [p for _, p in got] == sent
    assert a.missed == b.missed == 0


def test_publishers_are_bounded_and_the_least_recently_used_is_closed(router):
    """Keys come from input too (an error about a hostile key's session names it): a bus
    keeps at most max_publishers, and a key whose publisher was closed still publishes."""
    with open_bus(router.client(), max_publishers=3) as a, open_bus(router.client()) as b:
        received: queue.Queue[tuple[str, bytes]] = queue.Queue()
        b.subscribe("test/bounded/*", lambda key, payload: received.put((key, payload)))
        b.alive("test/ready/bounded")
        wait_for_liveliness(a, "test/ready/bounded", TIMEOUT_S)
        for key in ("k0", "k1", "k2", "k0", "k3", "k4", "k1"):
            a.publish(f"test/bounded/{key}", key.encode())
        got = [received.get(timeout=TIMEOUT_S) for _ in range(7)]
        assert sorted(p for _, p in got) == sorted(
            k.encode() for k in ("k0", "k1", "k2", "k0", "k3", "k4", "k1"))
        # k0 was used again before k3 came, so k1, k2 and k0 were closed in turn
        assert list(a._publishers) == ["test/bounded/k3", "test/bounded/k4",
                                       "test/bounded/k1"]
        assert a.closed_publishers == 3


def test_a_late_subscriber_with_history_gets_the_publishers_cache(two_buses):
    a, b = two_buses
    for i in range(50):
        a.publish("test/history/data", str(i).encode())
    received: queue.Queue[bytes] = queue.Queue()
    b.subscribe("test/history/**", lambda key, payload: received.put(payload), history=True)
    assert [received.get(timeout=TIMEOUT_S) for _ in range(50)] == [
        str(i).encode() for i in range(50)
    ]


def test_a_failing_subscriber_handler_does_not_stop_the_subscription(two_buses):
    a, b = two_buses
    received: queue.Queue[bytes] = queue.Queue()

    def handler(key, payload):
        if payload == b"bad":
            raise ValueError("cannot decode")
        received.put(payload)

    b.subscribe("test/failing", handler)
    b.alive("test/ready/failing")
    wait_for_liveliness(a, "test/ready/failing", TIMEOUT_S)
    for payload in (b"bad", b"good"):
        a.publish("test/failing", payload)
    assert received.get(timeout=TIMEOUT_S) == b"good"


ECHO = textwrap.dedent("""
    import sys
    from taskpref.services.runtime import StopSignal, ZenohOptions, open_bus

    options = ZenohOptions(connect=(sys.argv[1],), connect_timeout_s=10.0)
    with StopSignal() as stop, open_bus(options) as bus:
        bus.subscribe("test/echo/ping", lambda key, payload: bus.publish("test/echo/pong", payload))
        bus.alive("test/alive/echo")
        stop.wait()
""")


def test_pubsub_with_another_process(router, tmp_path):
    echo = Process(["-c", ECHO, router.endpoint], tmp_path / "echo.log")
    try:
        with open_bus(router.client()) as bus:
            received: queue.Queue[bytes] = queue.Queue()
            bus.subscribe("test/echo/pong", lambda key, payload: received.put(payload))
            gone = threading.Event()
            wait_for_liveliness(bus, "test/alive/echo", TIMEOUT_S)
            bus.watch_liveliness("test/alive/echo", lambda key, alive: alive or gone.set())
            sent = [i.to_bytes(4, "big") * 256 for i in range(200)]
            for payload in sent:
                bus.publish("test/echo/ping", payload)
            got = [received.get(timeout=TIMEOUT_S) for _ in sent]
            assert got == sent
            assert echo.terminate() == 0, echo.output()
            assert gone.wait(TIMEOUT_S), "the echo's token outlived it"
    finally:
        echo.stop()


# -- queries ---------------------------------------------------------------------------


def test_a_queryable_on_one_bus_answers_a_query_from_another(two_buses):
    a, b = two_buses
    calls = []

    def status(key, parameters, payload):
        calls.append((key, parameters, payload))
        return b"status of " + parameters.encode() + b" " + (payload or b"-")

    a.serve("taskpref/nemo/rpc/status", status)
    a.serve("test/rpc/*", lambda key, parameters, payload: key.encode())
    a.alive("test/ready/rpc")
    wait_for_liveliness(b, "test/ready/rpc", TIMEOUT_S)

    assert b.query("taskpref/nemo/rpc/status?session=s1", b"\x00hi") == [
        ("taskpref/nemo/rpc/status", b"status of session=s1 \x00hi")
    ]
    assert calls == [("taskpref/nemo/rpc/status", "session=s1", b"\x00hi")]
    assert b.query("test/rpc/echo") == [("test/rpc/echo", b"test/rpc/echo")]
    assert b.query("test/nobody/serves/this", timeout_s=0.5) == []


def test_a_handler_exception_is_an_error_reply_and_the_queryable_lives_on(two_buses):
    a, b = two_buses

    def model(key, parameters, payload):
        if "session=missing" in parameters:
            raise KeyError("no session 'missing'")
        return b"model"

    a.serve("test/rpc/model", model)
    a.alive("test/ready/model")
    wait_for_liveliness(b, "test/ready/model", TIMEOUT_S)

    with pytest.raises(QueryError, match="KeyError") as caught:
        b.query("test/rpc/model?session=missing")
    assert caught.value.errors == ["KeyError: \"no session 'missing'\""]
    assert caught.value.replies == []
    assert b.query("test/rpc/model?session=ok") == [("test/rpc/model", b"model")]


# -- liveliness ------------------------------------------------------------------------


def test_a_token_appears_and_disappears_when_its_bus_closes(router, two_buses):
    watcher, _ = two_buses
    events: queue.Queue[tuple[str, bool]] = queue.Queue()
    watcher.watch_liveliness("taskpref/nemo/alive/*", lambda key, alive: events.put((key, alive)))
    assert events.get(timeout=TIMEOUT_S) == (router.token(), True)  # history: already there

    key = alive_key("nemo", "tester")
    with open_bus(router.client()) as tester:
        tester.alive(key)
        tester.alive(key)  # the same token twice is one token
        assert events.get(timeout=TIMEOUT_S) == (key, True)
        wait_for_liveliness(watcher, [key, router.token()], TIMEOUT_S)
    assert events.get(timeout=TIMEOUT_S) == (key, False)
    assert events.empty()


def test_waiting_for_a_missing_token_names_it(two_buses, router):
    a, _ = two_buses
    missing = alive_key("nemo", "nobody")
    started = time.monotonic()
    with pytest.raises(TimeoutError) as caught:
        wait_for_liveliness(a, [router.token(), missing], timeout_s=0.3)
    assert missing in str(caught.value)
    assert router.token() not in str(caught.value)
    assert time.monotonic() - started < 3.0


def test_a_closed_bus_refuses_work_and_closes_once(router):
    with open_bus(router.client()) as bus:
        bus.publish("test/closed", b"1")
    assert bus.closed
    bus.close()
    with pytest.raises(RuntimeError, match="closed"):
        bus.publish("test/closed", b"2")


def test_no_router_is_one_clear_error():
    options = ZenohOptions(connect=(free_endpoint(),))
    with pytest.raises(SessionOpenError, match="taskpref router"), open_bus(options):
        pass


# -- StopSignal ------------------------------------------------------------------------


def test_stop_signal_sets_the_event_and_restores_the_handlers():
    before = signal.getsignal(signal.SIGTERM)
    with StopSignal() as stop:
        assert not stop.is_set()
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.wait(TIMEOUT_S)
        assert stop.received == signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is before


def test_stop_signal_refuses_other_threads():
    errors = []

    def enter():
        try:
            with StopSignal():
                pass
        except RuntimeError as exc:
            errors.append(exc)

    t = threading.Thread(target=enter)
    t.start()
    t.join()
    assert errors and "main thread" in str(errors[0])


STUCK = textwrap.dedent("""
    import sys, threading
    from taskpref.services.runtime import StopSignal

    with StopSignal() as stop:
        print("ready", flush=True)
        stop.wait()
        print("stopping", flush=True)
        threading.Event().wait()   # a shutdown that never ends
""")


def test_a_second_signal_forces_the_exit(tmp_path):
    p = Process(["-c", STUCK], tmp_path / "stuck.log", stdout=subprocess.PIPE)
    try:
        assert p.popen.stdout.readline() == b"ready\n"
        p.popen.send_signal(signal.SIGINT)
        assert p.popen.stdout.readline() == b"stopping\n"
        p.popen.send_signal(signal.SIGINT)
        assert p.popen.wait(timeout=TIMEOUT_S) == FORCED_EXIT_CODE
    finally:
        p.stop()


# -- configuration ---------------------------------------------------------------------


def config_values(options: ZenohOptions) -> dict[str, object]:
    import json

    config = build_config(options)
    return {key: json.loads(config.get_json(key)) for key in
            ("mode", "connect/endpoints", "listen/endpoints", "scouting/multicast/enabled")}


def parse(*argv: str, default_mode: str = "client") -> ZenohOptions:
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser, default_mode=default_mode)
    return zenoh_options(parser.parse_args(argv))


def test_defaults_client_to_the_local_router_router_on_loopback_scouting_off():
    client = config_values(parse())
    assert client["mode"] == "client"
    assert client["connect/endpoints"] == ["tcp/127.0.0.1:7447"]
    assert client["scouting/multicast/enabled"] is False
    router = config_values(parse(default_mode="router"))
    assert router["mode"] == "router"
    assert router["listen/endpoints"] == ["tcp/127.0.0.1:7447"]
    assert router["connect/endpoints"] == []
    assert router["scouting/multicast/enabled"] is False
    assert parse().robot == "nemo"


def test_flags_override_the_file(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "peer", connect: { endpoints: ["tcp/10.0.0.1:7447"] },'
                    ' listen: { endpoints: ["tcp/127.0.0.1:7450"] } }')
    from_file = config_values(parse("--zenoh-config", str(path)))
    assert from_file["mode"] == "peer"
    assert from_file["connect/endpoints"] == ["tcp/10.0.0.1:7447"]
    assert from_file["listen/endpoints"] == ["tcp/127.0.0.1:7450"]
    assert from_file["scouting/multicast/enabled"] is False
    flags = config_values(parse("--zenoh-config", str(path), "--mode", "client",
                                "--connect", "tcp/127.0.0.1:7001",
                                "--connect", "tls/robot.local:7002"))
    assert flags["mode"] == "client"
    assert flags["connect/endpoints"] == ["tcp/127.0.0.1:7001", "tls/robot.local:7002"]


def test_the_file_may_turn_scouting_on(tmp_path):
    path = tmp_path / "scouting.json5"
    path.write_text("{ scouting: { multicast: { enabled: true } } }  // on purpose")
    assert config_values(ZenohOptions(config_path=path))["scouting/multicast/enabled"] is True


def test_the_shipped_configs_load():
    deploy = ROOT / "deploy" / "zenoh"
    router = config_values(ZenohOptions(config_path=deploy / "router.json5"))
    assert router["mode"] == "router"
    assert router["listen/endpoints"] == ["tcp/127.0.0.1:7447"]
    assert router["scouting/multicast/enabled"] is False
    client = config_values(ZenohOptions(config_path=deploy / "client.json5"))
    assert client["connect/endpoints"] == ["tcp/127.0.0.1:7447"]
    assert client["scouting/multicast/enabled"] is False
    for path in deploy.glob("*.json5"):
        build_config(ZenohOptions(config_path=path))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--connect", "127.0.0.1:7447"], "--connect '127.0.0.1:7447'"),
        (["--listen", "tcp/localhost"], "--listen 'tcp/localhost'"),
        (["--connect", "tpc/127.0.0.1:7447"], "unknown protocol 'tpc'"),
        (["--robot", "a/b"], "--robot"),
        (["--connect-timeout", "-1"], "--connect-timeout"),
    ],
)
def test_a_bad_option_is_a_value_error_naming_it(argv, message):
    with pytest.raises(ValueError, match=message):
        parse(*argv)


def test_a_bad_json5_file_is_a_value_error_naming_it(tmp_path):
    path = tmp_path / "broken.json5"
    path.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7447"] \n')
    with pytest.raises(ValueError, match="broken.json5: line 1") as caught:
        parse("--zenoh-config", str(path))
    assert "--zenoh-config" in str(caught.value)
    with pytest.raises(ValueError, match="missing.json5"):
        parse("--zenoh-config", str(tmp_path / "missing.json5"))
