"""Ask a running learner "what have you learned?" about a session, and print its answer.

    taskpref explain --session study-p01-threshold
    taskpref explain --session s1 --connect tcp/robot.local:7447 --robot lab2

The question goes to `taskpref/<robot>/rpc/explain?session=<name>` (the learner's English
summary, the same words as the dashboard's and `taskpref demo`'s closing lines). Exit code 0
with the summary, 1 when no learner answered or none knows the session (its reply is said).
"""

from __future__ import annotations

import argparse
import json
import sys

from taskpref.schemas import keys

__all__ = ["add_arguments", "run", "ask"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from taskpref.services.runtime import add_zenoh_arguments

    parser.add_argument("--session", required=True, help="the session to explain")
    parser.add_argument("--timeout", type=float, default=5.0, metavar="SECONDS",
                        help="how long to wait for the learner's reply (default 5)")
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from taskpref.services.runtime import open_bus, zenoh_options

    keys.check_name("session", args.session)
    if not args.timeout > 0:
        raise ValueError(f"--timeout {args.timeout:g}: must be positive")
    with open_bus(zenoh_options(args)) as bus:
        ok, text = ask(bus, args.robot, args.session, args.timeout)
    print(text, file=sys.stdout if ok else sys.stderr)
    return 0 if ok else 1


def ask(bus, robot: str, session: str, timeout_s: float = 5.0) -> tuple[bool, str]:
    """(True, the summary) from the first learner that knows the session, else (False, why)."""
    selector = f"{keys.rpc_key(robot, 'explain')}?session={session}"
    errors = []
    for _, payload in bus.query(selector, timeout_s=timeout_s):
        try:
            reply = json.loads(payload)
        except ValueError:
            continue
        if isinstance(reply, dict) and isinstance(reply.get("lines"), list):
            return True, "\n".join(str(line) for line in reply["lines"])
        if isinstance(reply, dict) and "error" in reply:
            errors.append(f"{reply.get('service', 'a learner')}: {reply['error']}")
    if errors:
        return False, f"explain: {'; '.join(errors)}"
    return False, (f"explain: no learner of robot {robot!r} answered {selector} within"
                   f" {timeout_s:g} s (is one running, on this router?)")
