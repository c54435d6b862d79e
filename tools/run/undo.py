"""Take the last action of a session back, from the experimenter's terminal.

    taskpref undo --session paper-p01-threshold
    taskpref undo --session s1 --connect tcp/robot.local:7447 --robot lab2

The same as the person's "That was a mistake" on the page: the query goes to
`taskpref/<robot>/rpc/undo?session=<name>`, which the session's page process (`taskpref ui`)
answers; its capture publishes ActionRetracted and the learner takes the action and its turn
back (docs/architecture.md, "Taking an action back"). A capture at a terminal takes `undo`
typed there instead. Exit code 0 once the page's process has the request (whether there was
an action to take back shows on the page and in its log), 1 when none answered.
"""

from __future__ import annotations

import argparse
import json
import sys

from taskpref.schemas import keys

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from taskpref.services.runtime import add_zenoh_arguments

    parser.add_argument("--session", required=True, help="the session whose last action goes")
    parser.add_argument("--timeout", type=float, default=5.0, metavar="SECONDS",
                        help="how long to wait for the page's reply (default 5)")
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from taskpref.services.runtime import open_bus, zenoh_options

    keys.check_name("session", args.session)
    if not args.timeout > 0:
        raise ValueError(f"--timeout {args.timeout:g}: must be positive")
    selector = f"{keys.rpc_key(args.robot, 'undo')}?session={args.session}"
    with open_bus(zenoh_options(args)) as bus:
        replies = bus.query(selector, timeout_s=args.timeout)
    for _, payload in replies:
        try:
            reply = json.loads(payload)
        except ValueError:
            continue
        if isinstance(reply, dict) and reply.get("asked"):
            print(f"undo: the last action of {args.session} is being taken back")
            return 0
    print(f"undo: no page of session {args.session!r} (robot {args.robot!r}) answered"
          f" {selector} within {args.timeout:g} s", file=sys.stderr)
    return 1
