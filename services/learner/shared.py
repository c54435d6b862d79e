"""Learners sharing one snapshot directory: each owns a folder, and takes a dead one's.

    <root>/                      instance "main" (the layout of a single learner)
    <root>/learners/<instance>/  every other instance
        <session>.json, archive/<session>.json, .learner.lock

Ownership is the file's place: a session belongs to the instance whose folder holds its
snapshot, and only that instance reads or writes it. Each instance holds an exclusive
`flock` on its `.learner.lock` for as long as its process lives (the kernel drops it however
the process ends), so "is that instance alive?" is asked of the lock, which is never wrong on
one host, rather than of the network. A session of a dead instance is taken by moving its
file into the taker's folder while holding the dead one's lock (`os.replace`, atomic): two
takers cannot both have it, and a restarted instance finds in its folder exactly what was
not taken meanwhile.

On several hosts the root would have to be shared storage with working `flock` (NFS v4,
CephFS) for a session's file to move; learners that share no root take a dead one's
sessions over from the replicas it told them instead (replicas.py).
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from taskpref.schemas import keys

from .ring import DEFAULT_INSTANCE
from .snapshot import snapshot_path

__all__ = ["ARCHIVE", "LEARNERS", "LOCK", "instance_dir", "Located", "SharedSnapshots",
           "hold_instance", "set_aside"]

log = logging.getLogger("taskpref.learner")

ARCHIVE = "archive"  # an instance's archived sessions (store.py), in its folder
LEARNERS = "learners"
LOCK = ".learner.lock"


def instance_dir(root: Path, instance: str) -> Path:
    """The folder of an instance's snapshots under the shared root."""
    keys.check_name("instance", instance)
    return Path(root) if instance == DEFAULT_INSTANCE else Path(root) / LEARNERS / instance


def set_aside(directory: Path, keep: Iterable[str] = ()) -> list[str]:
    """Before learners start on `directory`: every live session an earlier run left there
    (stopped or crashed before its end), in the folder itself and in each instance's
    (`learners/<instance>/`), but those in `keep`, goes to that folder's archive, so that
    the new learners neither resume nor announce it; a capture given its name takes it up
    again from there (a learner revives an archived session on its first input). The names
    set aside, sorted, each once (docs/recordings.md, "One run, its own sessions")."""
    directory = Path(directory)
    folders = [directory, *sorted(p for p in (directory / LEARNERS).glob("*") if p.is_dir())]
    kept = set(keep)
    moved = set()
    for folder in folders:
        for path in sorted(folder.glob("*.json")):
            if path.stem in kept:
                continue
            finished = _finished(path)
            if finished is None:  # not a snapshot: the learner says so and moves it aside
                continue
            target = snapshot_path(folder / ARCHIVE, path.stem)
            target.parent.mkdir(exist_ok=True)
            path.replace(target)
            if not finished:  # a finished one's place is the archive anyway
                moved.add(path.stem)
    return sorted(moved)


def _finished(path: Path) -> bool | None:
    """Whether a snapshot file's session had ended (None: not a readable snapshot)."""
    try:
        data = json.loads(path.read_bytes())
    except (OSError, ValueError):
        return None
    return bool(data.get("finished")) if isinstance(data, dict) else None


@contextmanager
def hold_instance(root: Path, instance: str, *, patience_s: float = 2.0) -> Iterator[Path]:
    """Hold an instance's folder for this process (its lock, with the pid inside); ValueError
    if another process holds it for longer than patience_s (a learner taking a session from
    the folder holds the lock for a moment). Yields the folder."""
    folder = instance_dir(root, instance)
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / LOCK, "a+") as lock:
        deadline = time.monotonic() + patience_s
        while not _try_lock(lock):
            if time.monotonic() >= deadline:
                lock.seek(0)
                holder = lock.read().strip() or "unknown"
                raise ValueError(f"--snapshot-dir {root}: learner instance {instance!r} runs"
                                 f" there already (pid {holder}); give this one another"
                                 " --instance")
            time.sleep(0.05)
        lock.seek(0)
        lock.truncate()
        lock.write(str(os.getpid()))
        lock.flush()
        try:
            yield folder
        finally:
            lock.truncate(0)


@dataclass(frozen=True)
class Located:
    """Where a session's snapshot is: the instance's folder, live or archived."""

    instance: str
    archived: bool


class SharedSnapshots:
    """The root seen by one instance (`me`), whose folder it holds (hold_instance)."""

    def __init__(self, root: Path, me: str):
        self.root = Path(root)
        self.me = keys.check_name("instance", me)
        self.folder = instance_dir(self.root, me)

    def instances(self) -> list[str]:
        """Every instance with a folder here (this one included)."""
        found = {self.me}
        if any(self.root.glob("*.json")) or (self.root / ARCHIVE).is_dir() or (
                self.root / LOCK).exists():
            found.add(DEFAULT_INSTANCE)
        learners = self.root / LEARNERS
        if learners.is_dir():
            for d in learners.iterdir():
                if d.is_dir() and _valid(d.name):
                    found.add(d.name)
        return sorted(found)

    def alive(self, instance: str) -> bool:
        """Whether a process holds the instance's lock (this one counts as alive)."""
        if instance == self.me:
            return True
        path = instance_dir(self.root, instance) / LOCK
        try:
            with open(path, "rb") as f:
                try:
                    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    return True
                fcntl.flock(f, fcntl.LOCK_UN)
                return False
        except FileNotFoundError:
            return False

    def sharers(self) -> list[str]:
        """The live instances of this root: those a dead instance's session may go to."""
        return [i for i in self.instances() if self.alive(i)]

    def locate(self, session: str) -> Located | None:
        """Whose folder holds the session's snapshot (this instance's first)."""
        ordered = [self.me, *(i for i in self.instances() if i != self.me)]
        for instance in ordered:
            folder = instance_dir(self.root, instance)
            if (folder / f"{session}.json").is_file():
                return Located(instance, False)
            if (folder / ARCHIVE / f"{session}.json").is_file():
                return Located(instance, True)
        return None

    def orphans(self) -> list[tuple[str, str]]:
        """(instance, session) of every live snapshot in a dead instance's folder."""
        out = []
        for instance in self.instances():
            if instance == self.me or self.alive(instance):
                continue
            folder = instance_dir(self.root, instance)
            out += [(instance, p.stem) for p in sorted(folder.glob("*.json")) if _valid(p.stem)]
        return out

    def adopt(self, where: Located, session: str) -> bool:
        """Move a dead instance's snapshot of the session into this folder (live stays live,
        archived stays archived), holding the dead instance's lock; False if it is alive or
        the file is gone."""
        source = instance_dir(self.root, where.instance)
        sub = ARCHIVE if where.archived else ""
        try:
            with open(source / LOCK, "a+") as lock:
                try:
                    fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    return False  # it came back
                try:
                    target = self.folder / sub / f"{session}.json"
                    target.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(source / sub / f"{session}.json", target)
                finally:
                    fcntl.flock(lock, fcntl.LOCK_UN)
        except FileNotFoundError:
            return False
        except OSError as exc:
            log.error("learner: cannot take session %s from instance %s's folder %s: %s",
                      session, where.instance, source, exc)
            return False
        return True


def _try_lock(f) -> bool:
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def _valid(name: str) -> bool:
    try:
        keys.check_name("name", name)
    except ValueError:
        return False
    return True
