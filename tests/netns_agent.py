"""A Zenoh client for a test whose own process is outside the host: run in the host's
network namespace by tests/netns.py's RemoteBus, it holds one ZenohBus and relays it.

stdin: one JSON command per line, each with an "id":
    {"op": "subscribe", "key_expr", "history"}       then a "sample" per sample, a "miss" per loss
    {"op": "watch", "key_expr", "history"}           then a "liveliness" per change
    {"op": "publish", "key", "payload" (base64)}
    {"op": "alive", "key"}                           a liveliness token until the end
    {"op": "query", "selector", "payload", "timeout_s"}
    {"op": "wait_alive", "keys", "timeout_s"}
stdout: one JSON event per line: "ready" (zid, or error) first; "done" once per command (its
result: replies and errors of a query, "timeout" of a wait, "error" if it failed); events
carry the id of the command that asked for them. The end of stdin closes the bus and exits.
"""

from __future__ import annotations

import argparse
import base64
import json
import sys
import threading
import time

from taskpref.services.runtime import QueryError, ZenohOptions, open_bus

_out = threading.Lock()


def emit(event: dict) -> None:
    line = json.dumps(event) + "\n"
    with _out:
        sys.stdout.write(line)
        sys.stdout.flush()


def handle(bus, command: dict) -> None:
    call, op = command["id"], command["op"]
    try:
        if op == "subscribe":
            def on_sample(key: str, payload: bytes) -> None:
                emit({"ev": "sample", "id": call, "key": key, "t_ns": time.time_ns(),
                      "payload": base64.b64encode(payload).decode()})

            def on_miss(key_expr: str, missed: int, source: str, key: str | None) -> None:
                emit({"ev": "miss", "id": call, "missed": missed, "source": source,
                      "key": key})

            bus.subscribe(command["key_expr"], on_sample, history=command["history"],
                          on_miss=on_miss)
            emit({"ev": "done", "id": call})
        elif op == "watch":
            bus.watch_liveliness(
                command["key_expr"],
                lambda key, alive: emit({"ev": "liveliness", "id": call, "key": key,
                                         "alive": alive}),
                history=command["history"])
            emit({"ev": "done", "id": call})
        elif op == "alive":
            bus.alive(command["key"])
            emit({"ev": "done", "id": call})
        elif op == "publish":
            bus.publish(command["key"], base64.b64decode(command["payload"]))
            emit({"ev": "done", "id": call})
        elif op == "query":
            payload = command["payload"]
            try:
                replies = bus.query(command["selector"],
                                    None if payload is None else base64.b64decode(payload),
                                    timeout_s=command["timeout_s"])
                errors: list[str] = []
            except QueryError as exc:
                replies, errors = exc.replies, exc.errors
            emit({"ev": "done", "id": call, "errors": errors,
                  "replies": [(k, base64.b64encode(p).decode()) for k, p in replies]})
        elif op == "wait_alive":
            try:
                bus.wait_for_liveliness(command["keys"], command["timeout_s"])
                emit({"ev": "done", "id": call})
            except TimeoutError as exc:
                emit({"ev": "done", "id": call, "timeout": str(exc)})
        else:
            emit({"ev": "done", "id": call, "error": f"unknown op {op!r}"})
    except Exception as exc:
        emit({"ev": "done", "id": call, "error": f"{type(exc).__name__}: {exc}"})


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--connect", required=True)
    parser.add_argument("--robot", required=True)
    parser.add_argument("--connect-timeout", type=float, default=20.0)
    parser.add_argument("--secure", default=None, help="as the services' --secure; a monitor")
    args = parser.parse_args()
    secure = {} if args.secure is None else {"secure": args.secure, "role": "monitor"}
    options = ZenohOptions(connect=(args.connect,), robot=args.robot,
                           connect_timeout_s=args.connect_timeout, **secure)
    try:
        bus_context = open_bus(options)
        bus = bus_context.__enter__()
    except Exception as exc:
        emit({"ev": "ready", "error": f"{type(exc).__name__}: {exc}"})
        return 1
    try:
        emit({"ev": "ready", "zid": bus.zid})
        for line in sys.stdin:
            if line.strip():
                threading.Thread(target=handle, args=(bus, json.loads(line)),
                                 daemon=True).start()
    finally:
        bus_context.__exit__(None, None, None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
