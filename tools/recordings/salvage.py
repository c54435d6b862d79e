"""An MCAP file read record by record up to its first broken record, and written again whole.

What `taskpref recover` (tools/recordings/recover.py) does: OUT keeps every schema, channel and
metadata record of FILE, and every message of every complete chunk (and any message outside
chunks), with the same topics, encodings, schema data, log_time, publish_time, sequence and
bytes. Reading stops at the first broken record: one cut off by the end of the file, or a
chunk that does not decompress or parse; that record and everything after it (the lost tail)
are dropped. Schema and channel ids may be renumbered. A complete file is copied the same way
(its summary is rebuilt); `survey` counts what would be kept without writing anything.

Bounded: a record whose length runs past the end of the file, or that is over MAX_RECORD
(a chunk's decompressed size too), is a broken record, never read. OUT is never a file that
exists: one is refused before anything is read, and the finished copy is moved into place
only if its name is still free.
"""

from __future__ import annotations

import struct
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import MAGIC_SIZE, breakup_chunk
from mcap.writer import CompressionType, Writer
from taskpref.services.kit.atomic import write_atomically
from taskpref.tools.recordings.recording import MAGIC
from taskpref.tools.recordings.recover import default_out

__all__ = ["Recovery", "recover", "survey"]

RECORD_PREFIX = 9  # opcode (1 byte) + record length (8 bytes)
CHUNK_SIZE = 1024 * 1024
# The largest record (and decompressed chunk) read: a recorder's chunks are about 1 MB.
MAX_RECORD = 256 * 1024 * 1024
# Errors that a cut-off or corrupt record raises while it is parsed or decompressed.
_PARSE_ERRORS = (McapError, struct.error, UnicodeDecodeError, ValueError, zlib.error,
                 MemoryError, OverflowError, IndexError, KeyError)


@dataclass
class Recovery:
    """What `recover` kept and dropped."""

    source: Path
    out: Path
    size: int = 0  # bytes of the source file
    kept_bytes: int = 0  # bytes of the source up to the end of the last record read
    messages: Counter[str] = field(default_factory=Counter)  # topic -> messages kept
    schemas: int = 0
    channels: int = 0
    metadata: int = 0
    chunks: int = 0  # complete chunks read
    complete: bool = False  # the data section ended normally (DataEnd or Footer)
    broken: str = ""  # why reading stopped before the end, if it did
    orphans: int = 0  # messages on a channel that no kept record defines (dropped)

    @property
    def lost_bytes(self) -> int:
        return self.size - self.kept_bytes if not self.complete else 0

    def report(self) -> str:
        lines = [f"recovered {self.source} -> {self.out}"]
        lines.append(f"  kept: {self.schemas} schemas, {self.channels} channels, "
                     f"{self.metadata} metadata, {self.chunks} chunks, "
                     f"{sum(self.messages.values())} messages")
        for topic in sorted(self.messages):
            lines.append(f"    {self.messages[topic]:>8}  {topic}")
        if self.complete:
            lines.append("  dropped: nothing (the file's data section was complete)")
        elif self.lost_bytes == 0:
            lines.append(f"  dropped: nothing, but {self.broken}")
        else:
            lines.append(f"  dropped: the last {self.lost_bytes} bytes (from byte "
                         f"{self.kept_bytes} of {self.size}): {self.broken}")
        if self.orphans:
            lines.append(f"  dropped: {self.orphans} messages on channels never defined")
        return "\n".join(lines)


def recover(source: str | Path, out: str | Path | None = None) -> Recovery:
    """Read `source` up to its first broken record and write what it holds into `out`."""
    source = Path(source)
    out = default_out(source) if out is None else Path(out)
    if out.resolve() == source.resolve():
        raise ValueError(f"{source}: refusing to overwrite the file being recovered; "
                         "choose another --out")
    if out.exists():
        raise ValueError(f"{out}: exists; recover never overwrites a file: choose another"
                         " --out (or remove it)")
    result = Recovery(source=source, out=out, size=source.stat().st_size)
    with open(source, "rb") as stream:
        header = _read_header(stream, source)
        if stream.tell() == result.size:
            raise ValueError(f"{source}: holds only the MCAP header, no records: "
                             "nothing to recover")

        def write(f: BinaryIO) -> None:
            writer = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD,
                            enable_data_crcs=True)
            writer.start(profile=header.profile, library=header.library)
            _copy(stream, writer, result)
            writer.finish()

        try:
            write_atomically(out, write, exclusive=True)
        except FileExistsError:
            raise ValueError(f"{out}: made while recovering; recover never overwrites a file:"
                             " choose another --out (or remove it)") from None
    return result


def survey(source: str | Path) -> Recovery:
    """What `recover` would keep of `source`, counted without writing anything: also for a
    file a recorder is still writing. `out` is `source` itself."""
    source = Path(source)
    result = Recovery(source=source, out=source, size=source.stat().st_size)
    with open(source, "rb") as stream:
        _read_header(stream, source)
        _copy(stream, None, result)
    return result


def _read_header(stream: BinaryIO, source: Path) -> Header:
    magic = stream.read(MAGIC_SIZE)
    if not magic:
        raise ValueError(f"{source}: the file is empty, not an MCAP recording")
    if len(magic) < MAGIC_SIZE and MAGIC.startswith(magic):
        raise ValueError(f"{source}: cut off inside the MCAP magic: nothing to recover")
    if magic != MAGIC:
        raise ValueError(f"{source}: not an MCAP file (bad magic {magic[:8]!r})")
    try:
        record = _next_record(stream, source.stat().st_size)
    except (EOFError, _Broken):
        record = None
    if not isinstance(record, Header):
        raise ValueError(f"{source}: an MCAP file without its header record: "
                         "nothing to recover")
    return record


class _Broken(Exception):
    """The record at the stream's position is cut off or corrupt."""


def _next_record(stream: BinaryIO, size: int) -> McapRecord | None:
    """The next record of a file of `size` bytes (None for one of a type that is not
    parsed), or _Broken; EOFError at the end of the file exactly."""
    prefix = stream.read(RECORD_PREFIX)
    if not prefix:
        raise EOFError
    if len(prefix) < RECORD_PREFIX:
        raise _Broken("a record cut off in its opcode/length")
    opcode, length = struct.unpack("<BQ", prefix)
    left = size - stream.tell()
    if length > left:
        raise _Broken(f"a {_name(opcode)} record cut off (its length says {length} bytes,"
                      f" {left} are left in the file)")
    if length > MAX_RECORD:
        raise _Broken(f"a {_name(opcode)} record of {length} bytes, over the {MAX_RECORD}"
                      " that recover reads")
    body = stream.read(length)
    if len(body) < length:
        raise _Broken(f"a {_name(opcode)} record cut off ({len(body)} of {length} bytes)")
    parse = _PARSERS.get(opcode)
    if parse is None:
        return None
    try:
        data = ReadDataStream(BytesIO(body))
        record = parse(data, length)
        if data.count > length:
            raise ValueError("record longer than its length")
    except _PARSE_ERRORS as exc:
        raise _Broken(f"a {_name(opcode)} record that does not parse ({exc!r})") from exc
    return record


def _complete_records(stream: BinaryIO, result: Recovery) -> Iterator[McapRecord | None]:
    """Every record of `stream` (just after the header), chunks opened into theirs, until
    the data section ends or a record is broken; `result` says which, and how far it got."""
    result.kept_bytes = stream.tell()
    while True:
        try:
            record = _next_record(stream, result.size)
            records = _chunk_records(record) if isinstance(record, Chunk) else [record]
        except EOFError:
            result.broken = "the file ends without a data end record or footer"
            return
        except _Broken as exc:
            result.broken = str(exc)
            return
        if isinstance(record, Chunk):
            result.chunks += 1
        yield from records
        result.kept_bytes = stream.tell()
        if isinstance(record, _END):
            result.complete = True
            return


def _copy(stream: BinaryIO, writer: Writer | None, result: Recovery) -> None:
    """Copy the complete records of `stream` into `writer` (None: only count them)."""
    schema_ids: dict[int, int] = {0: 0}  # source schema id -> written id (0: no schema)
    channels: dict[int, tuple[int, str]] = {}  # source channel id -> (written id, topic)
    for r in _complete_records(stream, result):
        if isinstance(r, Schema):
            if r.id not in schema_ids:
                schema_ids[r.id] = (r.id if writer is None else
                                    writer.register_schema(r.name, r.encoding, r.data))
                result.schemas += 1
        elif isinstance(r, Channel):
            if r.id not in channels:
                schema_id = schema_ids.get(r.schema_id, 0)
                new = r.id if writer is None else writer.register_channel(
                    r.topic, r.message_encoding, schema_id, dict(r.metadata))
                channels[r.id] = (new, r.topic)
                result.channels += 1
        elif isinstance(r, Message):
            if r.channel_id not in channels:
                result.orphans += 1
                continue
            new, topic = channels[r.channel_id]
            if writer is not None:
                writer.add_message(new, log_time=r.log_time, data=r.data,
                                   publish_time=r.publish_time, sequence=r.sequence)
            result.messages[topic] += 1
        elif isinstance(r, Metadata):
            if writer is not None:
                writer.add_metadata(r.name, dict(r.metadata))
            result.metadata += 1


def _chunk_records(chunk: Chunk) -> list[McapRecord]:
    """The chunk's schemas, channels and messages, or _Broken."""
    if chunk.uncompressed_size > MAX_RECORD:
        raise _Broken(f"a chunk of {chunk.uncompressed_size} bytes decompressed, over the"
                      f" {MAX_RECORD} that recover reads")
    try:
        if len(chunk.data) == 0 and chunk.uncompressed_size:
            raise ValueError("chunk without data")
        records = breakup_chunk(chunk, validate_crc=True)
    except _PARSE_ERRORS as exc:
        raise _Broken(f"a chunk that does not decompress or parse ({exc!r})") from exc
    except Exception as exc:  # zstandard.ZstdError and other codec errors
        raise _Broken(f"a chunk that does not decompress ({exc!r})") from exc
    return records


def _name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower()
    except ValueError:
        return f"unknown (opcode {opcode:#x})"


_PARSERS = {
    Opcode.HEADER: lambda s, n: Header.read(s),
    Opcode.SCHEMA: lambda s, n: Schema.read(s),
    Opcode.CHANNEL: lambda s, n: Channel.read(s),
    Opcode.MESSAGE: lambda s, n: Message.read(s, n),
    Opcode.CHUNK: lambda s, n: Chunk.read(s),
    Opcode.METADATA: lambda s, n: Metadata.read(s),
    Opcode.DATA_END: lambda s, n: DataEnd.read(s),
    Opcode.FOOTER: lambda s, n: Footer.read(s),
}
_END = (DataEnd, Footer)
