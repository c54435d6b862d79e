"""Run the whole system on this machine with a virtual user, and say what was learned.

The router, the learner, the dialogue (with a virtual teacher) and the capture (with a
virtual user) run as separate processes over Zenoh on loopback; the session is printed as
it happens, and at the end the learner's answer to "what have you learned?".
"""

from __future__ import annotations

import argparse

from taskpref.tools.run import up


def add_arguments(parser: argparse.ArgumentParser) -> None:
    up.add_arguments(parser, demo=True)


def run(args: argparse.Namespace) -> int:
    return up.run_demo(args)
