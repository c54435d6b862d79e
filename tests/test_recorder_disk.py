"""The recorder on a disk that refuses it: real tmpfs mounts (2 MB, root), real processes.

- Full, then room again: a recorder whose disk fills up mid-session says so in one line,
  the session goes on, and when room returns the recording goes on: its finished file
  holds every message of the session.
- Full for good: with `--hold` exceeded the recorder exits with code 1, saying so in one
  line; its file ends after its last complete chunk and `taskpref recover` reads all of it.
- Read-only at start: one line and exit code 2, nothing started.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from helpers import free_endpoint
from system_support import (
    ChannelLog,
    System,
    demo_ended,
    mcap_messages,
    start_recorder,
)
from taskpref.tools.recordings.recording import open_recording

ROBOT = "recorder-disk"
SESSION = "full"
SEED = 4
DEMOS = 8
TIMEOUT_S = 60.0
LEFT_FREE = 40 * 1024  # bytes the filler leaves: the header and a few chunks


@contextmanager
def tmpfs(where: Path, size: str = "2m") -> Iterator[Path]:
    if os.geteuid() != 0:
        pytest.skip(f"mounting a tmpfs needs root; this test runs as uid {os.geteuid()}")
    where.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                   check=True)
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def fill(disk: Path, leave: int) -> Path:
    """A file taking all of the disk's room but `leave` bytes."""
    st = os.statvfs(disk)
    filler = disk / "filler"
    filler.write_bytes(os.urandom(st.f_bavail * st.f_frsize - leave))
    return filler


def wait_for_line(proc, words: str, timeout_s: float = TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while words not in proc.output():
        assert time.monotonic() < deadline, f"{words!r} not logged:\n{proc.tail()}"
        assert proc.running, f"exited before logging {words!r}:\n{proc.tail()}"
        time.sleep(0.1)


def errors_of(proc) -> list[str]:
    return [line for line in proc.output().splitlines() if " ERROR " in line]


def session(system: System, tmp_path: Path):
    system.start_learner(tmp_path / "snapshots", SEED)
    system.start_dialogue(SEED)
    return system.start_capture(SESSION, SEED, DEMOS)


def test_a_full_disk_is_one_line_and_the_recording_goes_on_when_room_returns(tmp_path):
    with tmpfs(tmp_path / "disk") as disk, System(free_endpoint(), ROBOT, tmp_path) as system:
        out = disk / "rec.mcap"
        filler = fill(disk, LEFT_FREE)
        system.start_router()
        seen = ChannelLog(system)
        recorder = start_recorder(system, out, "--flush", "0.2")
        capture = session(system, tmp_path)
        wait_for_line(recorder, "No space left on device")
        assert capture.wait(TIMEOUT_S) == 0, system.logs()  # the session did not notice
        items = seen.wait_until(lambda i: demo_ended(i, system.keys(SESSION), DEMOS - 1),
                                TIMEOUT_S, "the session's last DemoEnded")
        assert out.stat().st_size < LEFT_FREE
        filler.unlink()
        wait_for_line(recorder, "room again")
        time.sleep(1.0)  # the messages after the last one seen, if any, written too
        recorder.signal(signal.SIGINT)
        assert recorder.wait(15.0) == 0, recorder.tail()
        items = seen.snapshot()
        kept = Path(shutil.copy(out, tmp_path))

    (error,) = errors_of(recorder)
    assert str(out) in error and "No space left on device" in error, error
    assert "Traceback" not in recorder.output()
    # A complete file (summary and footer), holding every message of the session once.
    with open_recording(kept) as rec:
        assert rec.message_count == len(items)
    assert sorted((t, d) for t, _, d in mcap_messages(kept)) == sorted(items)


def test_a_disk_full_for_good_stops_the_recorder_in_one_line_its_file_readable(tmp_path):
    with tmpfs(tmp_path / "disk") as disk, System(free_endpoint(), ROBOT, tmp_path) as system:
        out, recovered = disk / "rec.mcap", tmp_path / "recovered.mcap"
        fill(disk, LEFT_FREE)
        system.start_router()
        seen = ChannelLog(system)
        recorder = start_recorder(system, out, "--flush", "0.2", "--hold", "0.02")
        capture = session(system, tmp_path)
        assert recorder.wait(TIMEOUT_S) == 1, recorder.tail()
        assert capture.wait(TIMEOUT_S) == 0, system.logs()  # the session did not notice
        items = seen.wait_until(lambda i: demo_ended(i, system.keys(SESSION), DEMOS - 1),
                                TIMEOUT_S, "the session's last DemoEnded")
        assert system.start("recover", ["recover", str(out), "--out", str(recovered)]).wait(
            30.0) == 0, system.logs()
        kept = Path(shutil.copy(out, tmp_path))

    errors = errors_of(recorder)
    assert len(errors) == 2, errors  # the disk filling up; the recorder stopping
    assert "No space left on device" in errors[0]
    assert "recording stopped" in errors[1] and f"taskpref recover {out}" in errors[1]
    assert "Traceback" not in recorder.output()
    # The file ends after a whole record: read to its end, it is what recover keeps.
    in_file = mcap_messages(kept)
    assert in_file and in_file == mcap_messages(recovered), recorder.output()
    assert {(t, d) for t, _, d in in_file} < set(items)


def test_a_read_only_folder_is_one_line_at_start(tmp_path):
    with tmpfs(tmp_path / "disk") as disk:
        (disk / "recordings").mkdir()
        subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
        for out in (disk / "recordings" / "r.mcap", disk / "new" / "r.mcap"):
            done = subprocess.run(
                [sys.executable, "-m", "taskpref.tools.cli", "record", "--robot", ROBOT,
                 "--connect", free_endpoint(), "--out", str(out)],
                capture_output=True, text=True, timeout=60)
            assert done.returncode == 2, done.stderr
            (line,) = done.stderr.strip().splitlines()
            assert line == f"taskpref record: error: cannot record to {out}: Read-only file" \
                " system", line
