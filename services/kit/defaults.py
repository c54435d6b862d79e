"""Every default a user may meet, in one place: names, endpoints and folders.

The folders are relative to the directory a command runs in (a study keeps its own `out/`).
"""

from __future__ import annotations

from pathlib import Path

__all__ = [
    "DEFAULT_ROBOT",
    "DEFAULT_ENDPOINT",
    "OUT_DIR",
    "SNAPSHOT_DIR",
    "RECORDINGS_DIR",
    "DASHBOARDS_DIR",
]

DEFAULT_ROBOT = "nemo"
# The host's router: every service of a host connects to it (loopback unless opened up).
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

OUT_DIR = Path("out")
SNAPSHOT_DIR = OUT_DIR / "learner" / "snapshots"
RECORDINGS_DIR = OUT_DIR / "recordings"
DASHBOARDS_DIR = OUT_DIR / "dashboards"
