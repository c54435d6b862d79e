"""Record every message of one robot into an MCAP file, until Ctrl-C or SIGTERM.

    taskpref record                                  # out/recordings/<robot>-<date>-<time>.mcap
    taskpref record --robot r1 --out study-1.mcap --connect tcp/10.0.0.2:7447

Subscribes to taskpref/<robot>/** with the publishers' caches (what they still hold from
before the recorder started is recorded too), then holds the liveliness token
taskpref/<robot>/alive/recorder. One MCAP channel per key, JSON messages with their
channel's JSON Schema, zstd chunks flushed every second; the file is finished (summary,
footer) on SIGINT/SIGTERM, and the messages and bytes per channel are logged. A loss the
publishers' caches cannot cover goes into the file as a RecordingGap on
taskpref/<robot>/<session>/gap and into the log as an error.

A folder it cannot write in is one line and exit code 2. A disk that fills up is one line;
the recording waits in memory and goes on when there is room; if the disk stays full for
more than --hold (64 MB) of it, the recorder exits with code 1, saying so, its file readable up to
the last complete chunk (services/recorder/spool.py).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from contextlib import ExitStack
from pathlib import Path
from typing import TYPE_CHECKING

from taskpref.schemas import keys
from taskpref.schemas.shipped import default_task_path, task_file
from taskpref.services.kit.defaults import RECORDINGS_DIR

if TYPE_CHECKING:  # MCAP and the bus are imported when the recorder runs
    from taskpref.services.kit.bus import Bus
    from taskpref.services.kit.process import Plan

from .service import (
    DEFAULT_FLUSH_S,
    MAX_CHANNELS,
    SERVICE,
    CannotRecord,
    RecorderService,
    RecordingMetadata,
)
from .spool import DEFAULT_LIMIT

__all__ = ["add_arguments", "run", "plan", "default_out"]

log = logging.getLogger("taskpref.recorder")

DEFAULT_DIR = RECORDINGS_DIR
DEFAULT_HOLD_MB = DEFAULT_LIMIT / 2**20


def default_out(robot: str, now: time.struct_time | None = None) -> Path:
    """out/recordings/<robot>-<YYYYmmdd>-<HHMMSS>.mcap (local time)."""
    stamp = time.strftime("%Y%m%d-%H%M%S", now or time.localtime())
    return DEFAULT_DIR / f"{robot}-{stamp}.mcap"


def claim_new(path: Path) -> Path:
    """`path`, or <stem>-2, -3, ... if taken: created empty here, exclusively, so that two
    recorders started in the same second never write one file. A folder it cannot write
    in is CannotRecord (one line)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        for n in range(1, 1000):
            candidate = path if n == 1 else path.with_name(f"{path.stem}-{n}{path.suffix}")
            try:
                with open(candidate, "xb"):
                    return candidate
            except FileExistsError:
                continue
    except OSError as exc:
        raise CannotRecord.of(path, exc) from None
    raise ValueError(f"{path}: 999 recordings of that name already")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from taskpref.services.runtime import add_zenoh_arguments

    add_zenoh_arguments(parser, role=SERVICE)
    g = parser.add_argument_group("recorder")
    g.add_argument("--out", type=Path, default=None, metavar="FILE.mcap",
                   help=f"the recording (default {DEFAULT_DIR}/<robot>-<date>-<time>.mcap);"
                   " an existing file is kept, and the recording goes to FILE-2.mcap, -3, ...")
    g.add_argument("--task", type=task_file, default=default_task_path(),
                   help="task file or shipped name, for the recording's metadata"
                        " (default: sandwich)")
    g.add_argument("--flush", type=float, default=DEFAULT_FLUSH_S, metavar="SECONDS",
                   help=f"end the current chunk and flush at least this often"
                   f" (default {DEFAULT_FLUSH_S:g})")
    g.add_argument("--hold", type=float, default=DEFAULT_HOLD_MB, metavar="MB",
                   help="while the disk refuses to write (full, read-only), hold up to this"
                   f" much of the recording in memory, then stop (default {DEFAULT_HOLD_MB:g})")
    g.add_argument("--max-channels", type=int, default=MAX_CHANNELS, metavar="N",
                   help="channels (keys) the file holds at most; messages on more keys are"
                   f" counted and not recorded (default {MAX_CHANNELS})")


def run(args: argparse.Namespace) -> int:
    from taskpref.services.runtime import open_bus, zenoh_options

    options = zenoh_options(args)
    if args.flush <= 0:
        raise ValueError(f"--flush {args.flush}: must be positive")
    if args.max_channels < 1:
        raise ValueError(f"--max-channels {args.max_channels}: must be at least 1")
    if not args.hold > 0:
        raise ValueError(f"--hold {args.hold}: must be positive")
    from taskpref.schemas.files import load_task
    from taskpref.services.kit.process import serve_process

    task = load_task(args.task)
    out = claim_new(args.out if args.out is not None else default_out(options.robot))
    metadata = RecordingMetadata.collect(options.robot, task.name)
    return serve_process(
        SERVICE, options.robot, open_bus(options),
        lambda bus, stop, resources: plan(bus, out, metadata, resources, flush_s=args.flush,
                                          asked_for=args.out,
                                          hold_bytes=int(args.hold * 2**20),
                                          max_channels=args.max_channels),
        about=f"task {task.name}, {options.describe()}, to {out}",
    )


def plan(bus: Bus, out: Path, metadata: RecordingMetadata, resources: ExitStack, *,
         flush_s: float = DEFAULT_FLUSH_S, asked_for: Path | None = None,
         hold_bytes: int = DEFAULT_LIMIT, max_channels: int = MAX_CHANNELS) -> Plan:
    """The recording open (finished when the process ends, also on an exception) and
    subscribed to every key of the robot, with the publishers' caches; it answers
    rpc/recorded and writes what arrives until the stop event."""
    from taskpref.services.kit.process import Plan

    if asked_for is not None and out != asked_for:
        log.warning("recorder: %s exists (a recorder before this one?): kept; recording to %s",
                    asked_for, out)
    recorder = resources.enter_context(RecorderService(bus, out, metadata, flush_s=flush_s,
                                                       hold_limit=hold_bytes,
                                                       max_channels=max_channels))
    recorder.subscribe()  # into its own queue, each message stamped with its arrival

    def record(stop: threading.Event) -> None:
        while not stop.is_set() and not recorder.given_up:
            recorder.step(timeout_s=0.05)

    return Plan(
        queryables={keys.rpc_key(metadata.robot, "recorded"): recorder.query_recorded},
        start=lambda: log.info("recorder: listening on %s", recorder.key_expr), run=record,
        # 1: the file is not complete (a disk that refused it; said in the log)
        finish=lambda stop: 0 if recorder.close() else 1,
    )


if __name__ == "__main__":  # the command is `taskpref record` once registered in tools/cli.py
    parser = argparse.ArgumentParser(prog="taskpref record", description=__doc__)
    add_arguments(parser)
    sys.exit(run(parser.parse_args()))
