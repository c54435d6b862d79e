"""Helpers of the ROS 2 tests: a domain id of the test's own, and a rosbag2 read back by
the rosbags library (independent of the export that wrote it).

    with ros_domain() as domain:            # held until the block ends
        monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    for topic, log_time_ns, text in read_bag(bag_directory): ...
    robot = RobotProcess([], log, seed, demos, "--bad-first")  # tests/ros2_robot.py

No two tests running at once share a domain id.
Each id is claimed by an exclusive lock on a file of its own in the temporary directory
(released when the block ends, or when the process dies); the first free one of 1..200 is
taken, in an order of the process's own, so that tests starting together rarely try the same.
"""

from __future__ import annotations

import fcntl
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from system_support import TASK_PATH, USER_PATH

__all__ = ["ros_domain", "read_bag", "RobotProcess"]

ROBOT_PROGRAM = Path(__file__).resolve().parent / "ros2_robot.py"

# Fast DDS's default ports for domain d are 7400 + 250 d + ...: ids up to 232 fit in 16 bits.
DOMAINS = range(1, 201)


@contextmanager
def ros_domain() -> Iterator[int]:
    order = list(DOMAINS)
    random.Random(os.getpid()).shuffle(order)
    for domain in order:
        path = Path(tempfile.gettempdir()) / f"taskpref-ros-domain-{domain}.lock"
        fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            continue
        try:
            yield domain
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
        return
    raise RuntimeError(f"every ROS domain id of {DOMAINS.start}..{DOMAINS.stop - 1} is taken")


def read_bag(bag: Path) -> list[tuple[str, int, str]]:
    """(topic, log time, text) of every message of a rosbag2 of std_msgs/String, in order."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_KILTED)) as reader:
        assert {c.msgtype for c in reader.connections} == {"std_msgs/msg/String"}
        return [(c.topic, t, reader.deserialize(raw, c.msgtype).data)
                for c, t, raw in reader.messages()]


class RobotProcess:
    """tests/ros2_robot.py (in a host: `prefix`): its JSON events collected as they come."""

    def __init__(self, prefix: list[str], log: Path, seed: int, demos: int, *args: str):
        self.log = log
        self.popen = subprocess.Popen(
            [*prefix, sys.executable, str(ROBOT_PROGRAM), "--task", str(TASK_PATH), "--user",
             str(USER_PATH), "--seed", str(seed), "--demos", str(demos), *args],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=log.open("wb"), text=True)
        self.events: list[dict] = []
        self._changed = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        with self.log.with_suffix(".jsonl").open("w") as kept:  # for a look afterwards
            for line in self.popen.stdout:
                kept.write(line)
                with self._changed:
                    self.events.append(json.loads(line))
                    self._changed.notify_all()

    def of(self, event: str) -> list[dict]:
        with self._changed:
            return [e for e in self.events if e["event"] == event]

    def refusals(self, expected_again: tuple[str, ...] = ("duplicate",)) -> list[dict]:
        """The errors the robot got on its error topic, less those its own giving again
        explains: codes in expected_again, and a refused answer it gave again (its question
        still open a second later: the answer may race the question's close; docs/robots.md)."""
        again = [f"'{e['question_id']} " for e in self.of("answer") if e["again"]]
        return [e for e in (json.loads(e["data"]) for e in self.of("error"))
                if e["code"] not in expected_again and not (
                    e["topic"].endswith("/answer") and any(q in e["reason"] for q in again))]

    def wait_for(self, predicate, timeout_s: float, what: str) -> None:
        with self._changed:
            if not self._changed.wait_for(lambda: predicate(self), timeout_s):
                raise AssertionError(f"{what}: not within {timeout_s:g} s; stderr:\n"
                                     f"{self.log.read_text()[-3000:]}")

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(10.0)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
