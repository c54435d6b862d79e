"""`taskpref schemas`: write the JSON Schemas of every message and channel into schemas/json/
(schemas/jsonschema.py makes them); `--check` compares instead and exits 1 when stale."""

from __future__ import annotations

import argparse
from pathlib import Path

from taskpref.schemas.jsonschema import SCHEMA_DIR, expected_files, stale_files
from taskpref.tools.report.output import write_atomically


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--check", action="store_true",
                        help="only compare with the files in schemas/json; exit 1 if stale")
    parser.add_argument("--out", type=Path, default=SCHEMA_DIR,
                        help=f"directory (default: {SCHEMA_DIR})")


def run(args: argparse.Namespace) -> int:
    if args.check:
        stale = stale_files(args.out)
        for name in stale:
            print(f"stale: {args.out / name}")
        if stale:
            print("run `taskpref schemas` to export them")
        return 1 if stale else 0
    args.out.mkdir(parents=True, exist_ok=True)
    for old in args.out.glob("*.schema.json"):
        if old.name not in expected_files():
            old.unlink()
    for name, text in expected_files().items():
        write_atomically(args.out / name, lambda f, t=text: f.write(t.encode()))
    print(f"wrote {len(expected_files())} schemas to {args.out}")
    return 0
