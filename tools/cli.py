"""The `taskpref` command: one subcommand per tool.

Each command's module exposes `add_arguments(parser)` and `run(args) -> int`. Only the module
of the command given is imported, and a tool module imports at its top only what its options
need (the core, numpy, Zenoh, Rerun and the rest are imported when `run` starts), so that
`taskpref --help` and `taskpref X --help` answer at once (tests/test_cli.py). Errors a user
can fix (a bad file, a bad option) are reported here once, as one line, with exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> (module, one-line help)
COMMANDS = {
    "demo": ("taskpref.tools.run.demo",
             "the whole system with a virtual user, then what it learned"),
    "up": ("taskpref.tools.run.up", "start the router and every service; Ctrl-C stops them"),
    "simulate": ("taskpref.tools.experiments.simulate", "run the paper's simulation experiment"),
    "prior": ("taskpref.tools.experiments.prior",
              "fit a population prior to recorded people into a task file (`prior fit`)"),
    "bench": ("taskpref.tools.bench.selection", "time one question selection per engine"),
    "bench-latency": ("taskpref.tools.bench.latency",
                      "time an action to the learner's question, across processes"),
    "bench-sessions": (
        "taskpref.tools.bench.sessions",
        "many concurrent sessions on 1 and 2 learner processes: latency, throughput, memory",
    ),
    "bench-record": ("taskpref.tools.bench.record",
                     "recorder throughput: a replay at full speed, anything lost?"),
    "schemas": ("taskpref.tools.recordings.export_schemas", "export the messages' JSON Schemas"),
    "router": ("taskpref.services.runtime.router", "run a Zenoh router"),
    "secure": ("taskpref.tools.run.secure", "make the certificates and configs of --secure"),
    "learner": ("taskpref.services.learner.main", "run the learner/selector service"),
    "dialogue": ("taskpref.services.dialogue.main", "run the dialogue (robot speech) service"),
    "capture": ("taskpref.services.capture.main", "run the capture (action stream) service"),
    "ui": ("taskpref.services.ui.main", "serve the person's touchscreen page (teach there)"),
    "ros2": ("taskpref.services.ros2.main",
             "a ROS 2 node: a robot's topics as capture and dialogue"),
    "dashboard": ("taskpref.services.dashboard.main",
                  "show a robot's sessions live in Rerun (or save .rrd)"),
    "record": ("taskpref.services.recorder.main", "record every message of a robot into MCAP"),
    "recover": ("taskpref.tools.recordings.recover",
                "recover an MCAP recording cut off before its footer"),
    "replay": ("taskpref.tools.recordings.replay",
               "replay a recording on Zenoh, or learn it again offline"),
    "export": ("taskpref.tools.recordings.export",
               "recordings as tables: a CSV row per turn and per session"),
    "explain": ("taskpref.tools.run.explain",
                "ask a running learner what it has learned of a session"),
    "undo": ("taskpref.tools.run.undo",
             "take the last action of a session back (the page's \"That was a mistake\")"),
    "study": ("taskpref.tools.study.main", "run a study: participants, conditions, their orders"),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The command line with the options of the command `only` (whose module alone is
    imported); every other command is listed by its name and help."""
    parser = argparse.ArgumentParser(
        prog="taskpref",
        description="Robots that learn how a person likes a task done, by watching and asking.",
    )
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        if name != only:
            sub.add_parser(name, help=help_text)
            continue
        tool = importlib.import_module(module)
        p = sub.add_parser(name, help=help_text, description=tool.__doc__.split("\n\n")[0])
        tool.add_arguments(p)
        p.set_defaults(_run=tool.run)
    return parser


class _Version(argparse.Action):
    """--version: the installed distribution's, looked up only when asked for (importing
    importlib.metadata and reading the installation take as long as the rest of a help)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="show program's version number and exit"):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"taskpref {_version()}")
        parser.exit()


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("taskpref")
    except PackageNotFoundError:  # run from a source tree that is not installed
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(command if command in COMMANDS else None).parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except ValueError as exc:  # a FileFormatError too: `path: field: reason`
        print(f"taskpref {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"taskpref {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
