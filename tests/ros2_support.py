"""Helpers of the ROS 2 tests: a domain id of the test's own, and a rosbag2 read back by
the rosbags library (independent of the export that wrote it).

    with ros_domain() as domain:            # held until the block ends
        monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    for topic, log_time_ns, text in read_bag(bag_directory): ...

No two tests running at once share a domain id.
Each id is claimed by an exclusive lock on a file of its own in the temporary directory
(released when the block ends, or when the process dies); the first free one of 1..200 is
taken, in an order of the process's own, so that tests starting together rarely try the same.
"""

from __future__ import annotations

import fcntl
import os
import random
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["ros_domain", "read_bag"]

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
