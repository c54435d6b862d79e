"""How long `taskpref --help` and `taskpref X --help` take, for two installations alternated.

    .venv/bin/python tools/dev/help_times.py OLD/bin/taskpref .venv/bin/taskpref
    .venv/bin/python tools/dev/help_times.py A B --runs 5 --commands ,bench,up,learner

Each command's help is run --runs times by each executable in turn (a, b, a, b, ...), so
that a change in the machine's load falls on both; the median wall time of each is printed
(seconds, from starting the process to its exit), with the load average before and after.
An empty name in --commands is `taskpref --help` itself.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

COMMANDS = ",simulate,bench,bench-latency,replay,export,recover,study,demo,up,learner,dashboard"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python tools/dev/help_times.py",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("a", help="the first taskpref executable (say, the old one)")
    parser.add_argument("b", help="the second taskpref executable")
    parser.add_argument("--runs", type=int, default=5, help="runs of each (default 5)")
    parser.add_argument("--commands", default=COMMANDS,
                        help=f"comma-separated commands ('' is the top level; default {COMMANDS})")
    args = parser.parse_args(argv)
    print(f"load average before: {os.getloadavg()}")
    print(f"{'command':16s} {'a':>8s} {'b':>8s}   (median of {args.runs}, seconds)")
    for command in args.commands.split(","):
        argv_help = [command, "--help"] if command else ["--help"]
        times: dict[str, list[float]] = {args.a: [], args.b: []}
        for _ in range(args.runs):
            for exe in (args.a, args.b):
                started = time.perf_counter()
                done = subprocess.run([exe, *argv_help], capture_output=True)
                times[exe].append(time.perf_counter() - started)
                if done.returncode != 0:
                    print(f"{exe} {' '.join(argv_help)}: exit {done.returncode}\n"
                          f"{done.stderr.decode(errors='replace')}", file=sys.stderr)
                    return 1
        print(f"{command or '(--help)':16s} {statistics.median(times[args.a]):8.3f}"
              f" {statistics.median(times[args.b]):8.3f}", flush=True)
    print(f"load average after: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
