"""How long `taskpref --help` and `taskpref X --help` take, for two installations alternated.

    .venv/bin/python tools/dev/help_times.py OLD/bin/taskpref .venv/bin/taskpref
    .venv/bin/python tools/dev/help_times.py A B --runs 5 --commands ,bench,up,learner

Each command's help is run --runs times by each executable in turn (a, b, a, b, ...), so
that a change in the machine's load falls on both; the median wall time of each is printed
(seconds, from starting the process to its exit) as a Markdown table, with the ratio a / b
and the load average before and after. An empty name in --commands is `taskpref --help`
itself; by default every command of tools/cli.py.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

from taskpref.tools.cli import COMMANDS as CLI  # names and modules: it imports no command

COMMANDS = ",".join(["", *CLI])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python tools/dev/help_times.py",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("a", help="the first taskpref executable (say, the old one)")
    parser.add_argument("b", help="the second taskpref executable")
    parser.add_argument("--runs", type=int, default=5, help="runs of each (default 5)")
    parser.add_argument("--commands", default=COMMANDS,
                        help=f"comma-separated commands ('' is the top level; default {COMMANDS})")
    args = parser.parse_args(argv)
    print(f"load average before: {os.getloadavg()}\n")
    print(f"| command | a: median of {args.runs}, s | b: median of {args.runs}, s | a / b |")
    print("|---|---:|---:|---:|")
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
        a, b = statistics.median(times[args.a]), statistics.median(times[args.b])
        name = f"`taskpref {command} --help`" if command else "`taskpref --help`"
        print(f"| {name} | {a:.2f} | {b:.2f} | {a / b:.1f} |", flush=True)
    print(f"\nload average after: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
