"""Run the host's Zenoh router: every service on this host connects to it as a client.

A Python session in mode "router" (zenohd is not needed). It listens on tcp/127.0.0.1:7447
unless told otherwise (--listen tcp/0.0.0.0:7447 opens it to other hosts; --connect
tcp/<other-host>:7447 joins another host's router), holds the liveliness token
taskpref/<robot>/alive/router, logs one line with its endpoints and zenoh id, and runs until
SIGINT or SIGTERM, then closes its session and exits 0. Under access control (--secure, or
a config file's), what zenoh refuses (a link, a message) is in its log (zenoh_log.py),
counted: the last line says how many in all.

    taskpref router
    taskpref router --zenoh-config router   # deploy/zenoh/router.json5
    taskpref router --secure DIR --listen tls/0.0.0.0:7447   # mutual TLS, the ACL by role
    python -m taskpref.services.runtime.router --listen tcp/127.0.0.1:7448
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from contextlib import nullcontext

from taskpref.schemas.keys import alive_key
from taskpref.schemas.topology import ROUTER as SERVICE
from taskpref.services.kit.bootstrap import configure_logging
from taskpref.services.kit.signals import StopSignal

from .config import add_zenoh_arguments, build_config, zenoh_options
from .zenoh_log import refusals_logged

__all__ = ["add_arguments", "run", "SERVICE"]

log = logging.getLogger("taskpref.router")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(parser, default_mode="router", role=SERVICE)


def run(args: argparse.Namespace) -> int:
    from .zenoh_bus import open_bus

    options = zenoh_options(args)
    if options.mode != "router":
        raise ValueError(f"--mode {options.mode}: `taskpref router` runs a router (--mode router)")
    configure_logging()
    config = build_config(options)
    listen = _endpoints(config.get_json("listen/endpoints"))
    connect = _endpoints(config.get_json("connect/endpoints"))
    token = alive_key(options.robot, SERVICE)
    with StopSignal() as stop, _zenoh_log(config) as refusals, open_bus(config) as bus:
        bus.alive(token)
        log.info(
            "router %s listening on %s%s; robot %s, token %s",
            bus.zid, ", ".join(listen) or "nothing",
            f", connecting to {', '.join(connect)}" if connect else "",
            options.robot, token,
        )
        stop.wait()
        log.info("router %s: %s received, closing%s", bus.zid, stop.received.name,
                 "" if refusals is None else
                 f" ({refusals.total} refused by the access control in all)")
    return 0


def _zenoh_log(config):
    """Under access control (--secure, or a file's), zenoh's refusals in the router's log."""
    if json.loads(config.get_json("access_control/enabled")):
        return refusals_logged(log, SERVICE)
    return nullcontext()


def _endpoints(value: str) -> list[str]:
    endpoints = json.loads(value)
    if isinstance(endpoints, dict):  # the per-mode form of a config file
        endpoints = endpoints.get("router") or []
    return list(endpoints)



def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="taskpref router", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except ValueError as exc:
        print(f"taskpref router: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
