"""RecorderService: every message on taskpref/<robot>/** into one MCAP file.

    with RecorderService(bus, "out/recordings/r1.mcap", RecordingMetadata.collect("r1",
                         "sandwich")) as recorder:
        recorder.subscribe()
        while not stop.is_set():
            recorder.step(timeout_s=0.05)

The file:
- one MCAP channel per concrete key (`taskpref/<robot>/<session>/<channel>`), created on its
  first message: topic = the key, message encoding "json", schema = the channel's JSON
  Schema (schemas/jsonschema.channel_schema, encoding "jsonschema"), one schema per
  channel type shared by every session's key;
- each message once (a copy with the same key, seq and bytes is not written again; a key
  whose first message is not seq 0 has its publisher's cache fetched again, see
  `_backfill`), as it arrived, bytes unchanged: log_time = when the recorder received it
  (the transport callback's clock, ns since the epoch), publish_time = the message's own
  stamp_ns, sequence = its seq;
- zstd-compressed chunks, the current chunk ended and flushed to the OS at least every
  `flush_s` (1 s), so a recorder killed with SIGKILL loses at most about that much (the
  file then lacks its summary and footer; MCAP tools can recover the chunks written);
- one metadata record "taskpref": task, robot and software versions; and for each session a
  metadata record "taskpref.session.<session>" from its learner's first SessionConfigured
  (the learner configuration and fingerprint as JSON, the task name, fingerprint and file,
  the learner's software versions as JSON), written when that message arrives;
- CRCs of every chunk, of the data section and of the summary;
- written through a Spool (spool.py): a disk that refuses a write (full, read-only, failing)
  is said in one line, the file keeps every whole record before it, and what arrives waits
  in memory until there is room again, when the recording goes on; with more than the
  spool's limit waiting the recorder stops, its file readable up to its last complete
  chunk (`taskpref recover` makes it whole). A file that cannot be created is one line;
- a `RecordingGap` on `taskpref/<robot>/<session>/gap` for every loss the transport could not
  recover from the publisher's cache (`missed`): the key whose messages are missing (the
  subscription's key expression and session "unknown" if no message of that publisher had
  arrived), how many, the publisher's id; seq counts the recording's gap records,
  stamp_ns and log_time are when the loss was detected. Each is also logged as an error.

A payload that does not decode as its channel's messages (or is over the bus's
`--max-payload`) is not recorded: it is counted and logged once per key. Nothing that
arrives can stop the recorder or leave its file without a summary: a message that fails
to be written is counted as skipped and logged likewise. Keys that are not channel keys
(rpc, alive) are ignored likewise.
The transport callbacks (`receive`, `missed`) only take the time and enqueue; the file is
written by the thread that calls `step`/`drain`.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from contextlib import ExitStack, suppress
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from taskpref.schemas import keys
from taskpref.schemas.jsonschema import channel_schema
from taskpref.schemas.messages import RecordingGap, SessionConfigured, encode
from taskpref.schemas.topology import RECORDER, ROLES
from taskpref.services.kit.boundary import RefusalLog
from taskpref.services.kit.bus import Bus
from taskpref.services.kit.versions import software_versions

from .spool import DEFAULT_LIMIT, Spool

if TYPE_CHECKING:
    from mcap.writer import Writer

__all__ = ["RecorderService", "RecordingMetadata", "ChannelStats", "METADATA_NAME",
           "UNKNOWN_SESSION", "SERVICE", "software_versions", "session_metadata",
           "CannotRecord"]

log = logging.getLogger("taskpref.recorder")

SERVICE = RECORDER
METADATA_NAME = "taskpref"
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
DEFAULT_FLUSH_S = 1.0
# Channels a file holds at most: a session has a few, so this is thousands of sessions, and
# a flood of made-up session names stops making channels here (docs/operations.md, "Floods").
MAX_CHANNELS = 10_000
# Chunks end at this size as well as every flush_s; a recording at our rates rarely fills one.
CHUNK_SIZE = 1024 * 1024

@dataclass(frozen=True)
class RecordingMetadata:
    """What the "taskpref" metadata record says (every value a string in the file)."""

    robot: str
    task: str
    versions: dict[str, str] = field(default_factory=dict)
    started_ns: int = 0

    def __post_init__(self):
        keys.check_name("robot", self.robot)

    @classmethod
    def collect(cls, robot: str, task: str) -> RecordingMetadata:
        return cls(robot=robot, task=task, versions=software_versions(),
                   started_ns=time.time_ns())

    def record(self) -> dict[str, str]:
        out = {k: str(v) for k, v in asdict(self).items() if k != "versions"}
        out.update({f"version.{k}": v for k, v in self.versions.items()})
        return out


@dataclass(frozen=True)
class _Loss:
    """A loss the transport reported, as queued for the worker."""

    detected_ns: int
    key_expr: str  # of the subscription
    missed: int
    source: str
    key: str | None  # the publisher's key, if known


UNKNOWN_SESSION = keys.UNKNOWN_SESSION


class CannotRecord(ValueError):
    """The recording's file cannot be made: said in one line, nothing started."""

    @classmethod
    def of(cls, path: Path, exc: OSError) -> CannotRecord:
        return cls(f"cannot record to {path}: {exc.strerror or exc}")


def session_metadata(configured: SessionConfigured) -> dict[str, str]:
    """A session's metadata record: its learner configuration and task (strings only)."""
    return {
        "service": configured.service,
        "config": json.dumps(configured.config, sort_keys=True),
        "config_fingerprint": configured.config_fingerprint,
        "task": configured.task,
        "task_fingerprint": configured.task_fingerprint,
        "task_toml": configured.task_toml or "",
        "versions": json.dumps(configured.versions, sort_keys=True),
        "machine": json.dumps(configured.machine, sort_keys=True),
    }


@dataclass
class ChannelStats:
    messages: int = 0
    bytes: int = 0


class RecorderService:
    """Records one robot's channels into `writer_path`; a context manager owning the file.

    clock() gives the receive time (ns since the epoch); monotonic() paces the flushes.
    """

    def __init__(
        self,
        bus: Bus,
        writer_path: str | Path,
        metadata: RecordingMetadata,
        clock: Callable[[], int] = time.time_ns,
        *,
        flush_s: float = DEFAULT_FLUSH_S,
        monotonic: Callable[[], float] = time.monotonic,
        hold_limit: int = DEFAULT_LIMIT,
        max_channels: int = MAX_CHANNELS,
    ):
        if flush_s <= 0:
            raise ValueError(f"flush_s {flush_s}: must be positive")
        self.bus = bus
        self.path = Path(writer_path)
        self.metadata = metadata
        self.clock = clock
        self.flush_s = flush_s
        self.monotonic = monotonic
        (self.key_expr,) = ROLES[SERVICE].subscription_keys(metadata.robot)  # every key
        self.stats: dict[str, ChannelStats] = defaultdict(ChannelStats)
        self.skipped: Counter[str] = Counter()
        self._refusals = RefusalLog(log, SERVICE)
        self.gaps: list[RecordingGap] = []  # written into the file, in order
        # Not a SimpleQueue: in CPython 3.11 its get(timeout) interrupted by a signal near the
        # end of the timeout waits forever, and a recorder then ignores SIGTERM once traffic
        # stops (2 of 81 stops after a session). Queue.get rechecks the time left.
        self._queue: queue.Queue[tuple[int, str, bytes | str] | _Loss] = queue.Queue()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        if max_channels < 1:
            raise ValueError(f"max_channels {max_channels}: must be at least 1")
        self.max_channels = max_channels
        self.over_channels = 0  # messages on new keys once the file had max_channels
        self._described: set[str] = set()  # sessions with their metadata record
        self._written: set[tuple[str, int, int]] = set()  # (key, seq, hash of the bytes)
        self.duplicates = 0  # messages received again (a backfill, a republished outbox)
        # (session, key, publisher, epoch) -> the highest seq written: rpc/recorded
        self._latest: dict[tuple[str, str, str, int], int] = {}
        self._history = False  # subscribed with the publishers' caches (history)
        self._stack: ExitStack | None = None
        self._writer: Writer | None = None
        self._pending = 0  # messages written since the last flush
        self._last_flush = 0.0
        self._lock = threading.Lock()
        self.hold_limit = hold_limit
        self._spool: Spool | None = None
        self.given_up = False  # the disk refused more than hold_limit: nothing more written
        self.complete = False  # once closed: the file finished, summary and footer on disk

    # -- the file --------------------------------------------------------------------------

    def __enter__(self) -> RecorderService:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            spool = Spool(self.path, limit=self.hold_limit, monotonic=self.monotonic)
        except OSError as exc:
            raise CannotRecord.of(self.path, exc) from None
        from mcap.writer import CompressionType, Writer  # here: `taskpref record --help` is quick

        with ExitStack() as stack:
            stack.callback(spool.close)
            self._spool = spool
            writer = Writer(spool, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD,
                            enable_data_crcs=True)
            version = self.metadata.versions.get("taskpref", "unknown")
            writer.start(profile="", library=f"taskpref {version} recorder")
            writer.add_metadata(METADATA_NAME, self.metadata.record())
            stack.callback(self._finish)
            self._writer = writer
            self._last_flush = self.monotonic()
            self._stack = stack.pop_all()
        log.info("recorder: writing %s", self.path)
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> bool:
        """Finish and close the file (once); whether it is complete (summary and footer on
        disk); when not, why is said in one line."""
        stack, self._stack = self._stack, None
        if stack is not None:
            stack.close()
        return self.complete

    def _finish(self) -> None:
        """Write what is queued, then the summary and footer, and close the file."""
        with self._lock:
            if not self.given_up:
                self.drain()
            writer, self._writer = self._writer, None
            if writer is not None and not self.given_up:
                writer.finish()
            spool = self._spool
            spool.close()  # a last try at what the disk refused
            self.complete = not self.given_up and spool.held == 0
        self.log_summary()
        if not self.complete:
            stopped = (f" with {spool.held} bytes waiting in memory (--hold): recording stopped"
                       if self.given_up else "")
            log.error("recorder: %s: not finished: %s%s; the file holds its first %d bytes,"
                      " each chunk written whole (`taskpref recover %s` makes a complete copy)",
                      self.path, _why(spool), stopped, spool.on_disk, self.path)

    # -- input -----------------------------------------------------------------------------

    def subscribe(self) -> None:
        """Subscribe to taskpref/<robot>/**, with the publishers' caches where the bus has
        them (a MemoryBus has none), and its loss reports."""
        self._history = self.bus.publisher_caches
        self.bus.subscribe(self.key_expr, self.receive, history=self._history,
                           on_miss=self.missed)

    def receive(self, key: str, payload: bytes) -> None:
        """The transport callback: stamp the receive time and enqueue (an oversized payload
        as its size only)."""
        reason = self.bus.payload_limit.exceeded_by(len(payload))
        self._queue.put((self.clock(), key, payload if reason is None else reason))

    def missed(self, key_expr: str, missed: int, source: str = "", key: str | None = None
               ) -> None:
        """The transport's loss callback: `missed` messages from publisher `source` (of
        `key`, if known) are lost for good; stamp the time and enqueue a gap record."""
        self._queue.put(_Loss(self.clock(), key_expr, missed, source, key))

    # -- the worker ------------------------------------------------------------------------

    def step(self, timeout_s: float = 0.05) -> None:
        """Write what arrives within timeout_s (at least one message if any), and flush when
        flush_s has passed since the last flush."""
        try:
            item = self._queue.get(timeout=timeout_s)
        except queue.Empty:
            item = None
        with self._lock:
            if self.given_up:
                return
            if item is not None:
                self._write(item)
                self.drain()
            self.tick(self.monotonic())
            self._refusals.tick()
            if self._spool is not None and self._spool.overflowing:
                self._give_up()

    def _give_up(self) -> None:
        """More than hold_limit waits for a disk that refuses it: stop writing (said when the
        file is closed, which the recorder's process does next)."""
        self.given_up = True

    def drain(self) -> int:
        """Write everything queued now; returns how many items were taken."""
        n = 0
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return n
            self._write(item)
            n += 1

    def _write(self, item: tuple[int, str, bytes | str] | _Loss) -> None:
        try:
            if isinstance(item, _Loss):
                self.on_loss(item)
            elif isinstance(item[2], str):  # refused on arrival: the reason
                self._skip(item[1], item[2])
            else:
                self.on_message(*item)
        except Exception as exc:  # the file must stay valid whatever arrives
            key = item.key_expr if isinstance(item, _Loss) else item[1]
            if not self.skipped[key]:
                log.exception("recorder: could not record an item of %s", key)
            self._skip(key, f"could not be written: {type(exc).__name__}: {exc}")

    def on_message(self, log_time: int, key: str, payload: bytes) -> None:
        writer = self._writer
        if writer is None:
            raise RuntimeError("the recorder's file is not open (use it as a context manager)")
        try:
            _, _, channel = keys.parse_channel_key(key)
        except ValueError:
            self._skip(key, "not a channel key")
            return
        try:
            message = keys.decoder_for(channel).decode(payload)
        except Exception as exc:  # msgspec.DecodeError / ValidationError
            self._skip(key, f"does not decode as a {channel} message: {exc}")
            return
        if key not in self._channels and len(self._channels) >= self.max_channels:
            self.over_channels += 1  # a flood of names must not make a channel each
            self._refusals.refused(key, f"not recorded: the file has its {self.max_channels}"
                                   " channels (--max-channels)")
            return
        seen = (key, message.seq, hash(payload))
        if seen in self._written:
            self.duplicates += 1
            return
        self._written.add(seen)
        channel_id = self._channels.get(key)
        if channel_id is None:
            if message.seq > 0:
                self._backfill(key, message.seq)
            channel_id = self._channels[key] = writer.register_channel(
                topic=key, message_encoding=MESSAGE_ENCODING,
                schema_id=self._schema_id(writer, channel),
            )
        writer.add_message(channel_id, log_time=log_time, data=payload,
                           publish_time=message.stamp_ns, sequence=message.seq)
        latest = (message.session, key, message.publisher, message.epoch)
        if message.seq > self._latest.get(latest, -1):
            self._latest[latest] = message.seq
        if isinstance(message, SessionConfigured) and message.session not in self._described:
            self._described.add(message.session)
            writer.add_metadata(f"{METADATA_NAME}.session.{message.session}",
                                session_metadata(message))
        stats = self.stats[key]
        stats.messages += 1
        stats.bytes += len(payload)
        self._pending += 1

    def query_recorded(self, key: str, parameters: str, payload: bytes | None = None) -> bytes:
        """rpc/recorded?session=<name>: for each key and publisher stream of the session, the
        highest sequence number in the file (a publisher about to exit asks it whether its
        last messages are held)."""
        session = dict(p.partition("=")[::2] for p in parameters.replace("&", ";").split(";"))
        name = session.get("session", "").strip()
        held = [{"key": k, "publisher": p, "epoch": e, "seq": seq}
                for (s, k, p, e), seq in list(self._latest.items()) if s == name]
        return json.dumps({"service": SERVICE, "session": name, "file": str(self.path),
                           "held": held}).encode()

    def _backfill(self, key: str, first_seq: int) -> None:
        """A key's first message is not its publisher's first: ask its cache once more.

        The subscription's history query should have brought the earlier ones; in zenoh-ext
        1.10.2 a live sample that overtakes the reply sometimes makes the subscriber drop
        the cached samples without reporting a miss (a restarted recorder lacked a key's
        first 70-380 messages in about 1 run in 6). A second history subscription on just
        this key fetches the cache again; what arrives twice is written once."""
        if not self._history:
            return
        log.info("recorder: %s starts at seq %d: fetching its publisher's cache again",
                 key, first_seq)
        self.bus.subscribe(key, self.receive, history=True)

    def on_loss(self, loss: _Loss) -> None:
        """Write the loss as the next RecordingGap, on the gap key of the lost key's session."""
        key, session = loss.key_expr, UNKNOWN_SESSION
        if loss.key is not None:
            key = loss.key
            with suppress(ValueError):  # a publisher outside the channel keys
                session = keys.parse_channel_key(loss.key)[1]
        gap = RecordingGap(session=session, seq=len(self.gaps), stamp_ns=loss.detected_ns,
                           key=key, missed=loss.missed, source=loss.source)
        gap_key = keys.channel_key(self.metadata.robot, session, "gap")
        self.on_message(loss.detected_ns, gap_key, encode(gap))
        self.gaps.append(gap)
        log.error("recorder: %d message(s) of %s lost, not recoverable from publisher %s:"
                  " gap record %d on %s", gap.missed, key, gap.source or "unknown", gap.seq,
                  gap_key)

    def tick(self, now_s: float) -> None:
        """End the current chunk and flush it to the OS if flush_s has passed; write what
        the disk refused, if it takes it now."""
        if now_s - self._last_flush >= self.flush_s:
            self.flush()
            self._last_flush = now_s
        if self._spool is not None:
            self._spool.retry()

    def flush(self) -> None:
        """Mcap's Writer.flush: the chunk in progress is compressed and written, then the
        stream is flushed (no fsync: a killed process loses nothing the OS has)."""
        if self._writer is not None and self._pending:
            self._writer.flush()
            self._pending = 0

    def _schema_id(self, writer: Writer, channel: str) -> int:
        if channel not in self._schemas:
            data = json.dumps(channel_schema(channel), sort_keys=True).encode()
            self._schemas[channel] = writer.register_schema(
                name=f"taskpref.{channel}", encoding=SCHEMA_ENCODING, data=data)
        return self._schemas[channel]

    def _skip(self, key: str, reason: str) -> None:
        """Count it; the first of each key is logged (a flood of keys: a line a second)."""
        if not self.skipped[key]:
            self._refusals.refused(key, f"not recorded: {reason} (logged once per key)")
        self.skipped[key] += 1

    # -- reporting -------------------------------------------------------------------------

    @property
    def messages(self) -> int:
        return sum(s.messages for s in self.stats.values())

    @property
    def lost(self) -> int:
        """Messages lost in transport, as the gap records count them."""
        return sum(g.missed for g in self.gaps)

    def log_summary(self) -> None:
        self._refusals.flush()
        total_bytes = sum(s.bytes for s in self.stats.values())
        log.info("recorder: %s: %d messages, %d bytes on %d channels", self.path,
                 self.messages, total_bytes, len(self.stats))
        if self.gaps:
            log.error("recorder: %s: %d gap record(s): %d message(s) lost in transport",
                      self.path, len(self.gaps), self.lost)
        else:
            log.info("recorder: %s: no gaps", self.path)
        if self.duplicates:
            log.info("recorder: %s: %d message(s) received twice, written once", self.path,
                     self.duplicates)
        if self.over_channels:
            log.warning("recorder: %s: %d message(s) on keys beyond the file's %d channels"
                        " not recorded", self.path, self.over_channels, self.max_channels)
        for key in sorted(self.stats):
            s = self.stats[key]
            log.info("recorder:   %s: %d messages, %d bytes", key, s.messages, s.bytes)
        for key in sorted(self.skipped):
            log.info("recorder:   %s: %d skipped", key, self.skipped[key])


def _why(spool: Spool) -> str:
    return (spool.refusal.strerror or str(spool.refusal)) if spool.refusal else "no room"
