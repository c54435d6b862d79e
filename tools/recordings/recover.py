"""Recover an MCAP recording cut off before its footer (a recorder killed with SIGKILL).

`taskpref recover FILE [--out OUT]` reads FILE record by record and writes OUT (default:
FILE with the suffix `.recovered.mcap`), a complete MCAP file with zstd chunks, its summary
and footer. OUT keeps every schema, channel and metadata record of FILE, and every message
of every complete chunk (and any message outside chunks), with the same topics, encodings,
schema data, log_time, publish_time, sequence and bytes. Reading stops at the first broken
record: one cut off by the end of the file, or a chunk that does not decompress or parse;
that record and everything after it (the lost tail) are dropped. Schema and channel ids
may be renumbered. A complete file is copied the same way (its summary is rebuilt). OUT is
never a file that exists (one line, exit code 2), and no record is read past the end of
FILE or over 256 MB (salvage.MAX_RECORD).
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["SUFFIX", "add_arguments", "default_out", "run"]

SUFFIX = ".recovered.mcap"


def default_out(path: str | Path) -> Path:
    """r1.mcap -> r1.recovered.mcap (a name without .mcap gets the suffix appended)."""
    path = Path(path)
    stem = path.name[: -len(".mcap")] if path.name.endswith(".mcap") else path.name
    return path.with_name(stem + SUFFIX)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="the MCAP file to recover (left unchanged)")
    parser.add_argument("--out", type=Path, default=None,
                        help=f"where to write (default: FILE with the suffix {SUFFIX})")


def run(args: argparse.Namespace) -> int:
    from taskpref.tools.recordings.salvage import recover

    if not args.file.is_file():
        raise ValueError(f"{args.file}: no such file")
    result = recover(args.file, args.out)
    print(result.report())
    return 0
