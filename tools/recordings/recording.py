"""Reading a taskpref recording: the MCAP file a recorder wrote, checked before use.

    with open_recording("out/recordings/nemo-20261212-101500.mcap") as rec:
        rec.sessions                # {"demo-...": ["taskpref/nemo/demo-.../action", ...]}
        for m in rec.messages():    # RecordedMessage, in log-time order
            ...

A file that is not MCAP, is cut off (a killed recorder: run `taskpref recover`), or holds no
taskpref channel gets a RecordingError naming the file and what is wrong. Channels whose
topic is not a taskpref channel key are counted in `other_topics` and left out.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

from taskpref.schemas import keys

if TYPE_CHECKING:
    from mcap.reader import SeekingReader
    from mcap.records import Statistics

__all__ = ["MAGIC", "RecordedMessage", "Recording", "RecordingError", "open_recording"]

MAGIC = b"\x89MCAP0\r\n"  # an MCAP file starts and ends with it


class RecordingError(ValueError):
    """A file that cannot be used as a taskpref recording; the message says why."""


@dataclass(frozen=True)
class RecordedMessage:
    """One recorded message: its key, its bytes as published, and the recorder's times."""

    key: str
    robot: str
    session: str
    channel: str
    payload: bytes
    log_time_ns: int  # when the recorder received it
    publish_time_ns: int  # the message's own stamp_ns
    sequence: int  # the message's seq


@dataclass
class Recording:
    """An open, checked recording. `sessions`: session -> its keys; `robots`: robot names."""

    path: Path
    reader: SeekingReader
    metadata: dict[str, dict[str, str]]
    statistics: Statistics | None
    topics: dict[int, str]  # channel id -> taskpref channel key
    sessions: dict[str, list[str]] = field(default_factory=dict)
    robots: set[str] = field(default_factory=set)
    other_topics: list[str] = field(default_factory=list)

    def messages(self, channels: set[str] | None = None) -> Iterator[RecordedMessage]:
        """Every message on a taskpref channel (only `channels` if given), by log time."""
        from mcap.exceptions import McapError

        ids = [i for i, key in self.topics.items()
               if channels is None or keys.parse_channel_key(key)[2] in channels]
        if not ids:
            return
        wanted = {self.topics[i] for i in ids}
        try:
            for _, channel, message in self.reader.iter_messages(
                    topics=sorted(wanted), log_time_order=True):
                robot, session, name = keys.parse_channel_key(channel.topic)
                yield RecordedMessage(channel.topic, robot, session, name, message.data,
                                      message.log_time, message.publish_time, message.sequence)
        except (McapError, OSError, EOFError) as exc:
            raise RecordingError(f"{self.path}: unreadable after the start: {exc}; "
                                 f"`taskpref recover {self.path}` keeps what can be read") from None

    @property
    def message_count(self) -> int:
        """Messages in the file (every channel), from its statistics."""
        return self.statistics.message_count if self.statistics else 0

    def count(self, channels: set[str] | None = None) -> int:
        """Messages on taskpref channels (only `channels` if given), from the statistics."""
        per_channel = self.statistics.channel_message_counts if self.statistics else {}
        return sum(per_channel.get(i, 0) for i, key in self.topics.items()
                   if channels is None or keys.parse_channel_key(key)[2] in channels)

    @property
    def duration_s(self) -> float:
        stats = self.statistics
        if stats is None or not stats.message_count:
            return 0.0
        return (stats.message_end_time - stats.message_start_time) / 1e9


@contextmanager
def open_recording(path: str | os.PathLike) -> Iterator[Recording]:
    """The recording at `path`, checked: RecordingError if it is unusable."""
    from mcap.exceptions import McapError
    from mcap.reader import SeekingReader

    path = Path(path)
    try:
        stream = open(path, "rb")  # noqa: SIM115 (closed below)
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open: {exc.strerror or exc}") from None
    with stream:
        _check_magic(path, stream)
        reader = SeekingReader(stream, validate_crcs=True)
        try:
            summary = reader.get_summary()
        except (McapError, OSError, EOFError, ValueError) as exc:
            raise RecordingError(f"{path}: its summary cannot be read ({exc}); if a recorder"
                                 f" was killed, `taskpref recover {path}` makes a complete"
                                 " copy") from None
        if summary is None:
            raise RecordingError(f"{path}: the file has no summary (a recorder that was"
                                 f" stopped early?); `taskpref recover {path}` rebuilds it")
        recording = Recording(path, reader, _metadata(path, reader), summary.statistics,
                              topics={})
        for channel_id, channel in summary.channels.items():
            try:
                robot, session, _ = keys.parse_channel_key(channel.topic)
            except ValueError:
                recording.other_topics.append(channel.topic)
                continue
            recording.topics[channel_id] = channel.topic
            recording.sessions.setdefault(session, []).append(channel.topic)
            recording.robots.add(robot)
        if not recording.topics:
            found = ", ".join(sorted(recording.other_topics)[:5]) or "no channels at all"
            raise RecordingError(f"{path}: holds no taskpref channel"
                                 f" ({keys.ROOT}/<robot>/<session>/<channel>); found: {found}")
        yield recording


def _check_magic(path: Path, stream: BinaryIO) -> None:
    head = stream.read(len(MAGIC))
    if head != MAGIC:
        what = "empty" if not head else f"starts with {head[:8]!r}"
        raise RecordingError(f"{path}: not an MCAP file ({what}; an MCAP file starts with"
                             f" {MAGIC!r})")
    size = stream.seek(0, os.SEEK_END)
    stream.seek(size - len(MAGIC))
    if size < 2 * len(MAGIC) or stream.read(len(MAGIC)) != MAGIC:
        raise RecordingError(f"{path}: truncated: it does not end with the MCAP magic (a"
                             f" recorder killed before finishing the file?); run `taskpref"
                             f" recover {path}` to write a complete copy of what it holds")
    stream.seek(0)


def _metadata(path: Path, reader: SeekingReader) -> dict[str, dict[str, str]]:
    from mcap.exceptions import McapError

    try:
        return {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    except (McapError, OSError, EOFError) as exc:
        raise RecordingError(f"{path}: a metadata record cannot be read: {exc}") from None
