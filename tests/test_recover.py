"""`taskpref recover` (tools/recordings/salvage.py): an MCAP file cut off anywhere is recovered
up to its last whole chunk."""

from __future__ import annotations

import argparse
import json
import struct
from io import BytesIO
from pathlib import Path

import pytest
import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer
from taskpref.tools.cli import main as cli
from taskpref.tools.recordings import recover as tool
from taskpref.tools.recordings import salvage
from taskpref.tools.recordings.recording import MAGIC

TOPICS = ["taskpref/r1/s1/actions", "taskpref/r1/s1/questions", "taskpref/r1/s2/actions"]
METADATA = {"robot": "r1", "task": "sandwich", "version.mcap": "1.6.0"}


def schema_data(topic: str) -> bytes:
    kind = topic.rsplit("/", 1)[-1]
    return json.dumps({"title": f"taskpref {kind} channel", "type": "object"}).encode()


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A finished MCAP file: 3 json channels (2 schemas), metadata, 90 messages, many
    small zstd chunks."""
    path = tmp_path_factory.mktemp("rec") / "r1.mcap"
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=600, compression=CompressionType.ZSTD)
        writer.start(profile="", library="taskpref test recorder")
        writer.add_metadata("taskpref", METADATA)
        schemas = {}
        channels = {}
        for i in range(90):
            topic = TOPICS[i % 3]
            if topic not in channels:
                kind = topic.rsplit("/", 1)[-1]
                if kind not in schemas:
                    schemas[kind] = writer.register_schema(kind, "jsonschema",
                                                           schema_data(topic))
                channels[topic] = writer.register_channel(topic, "json", schemas[kind])
            data = json.dumps({"seq": i, "payload": "x" * (i % 17)}).encode()
            writer.add_message(channels[topic], log_time=1_000_000 + i * 1000, data=data,
                               publish_time=500_000 + i, sequence=i)
        writer.finish()
    return path


def chunks(path: Path) -> list[tuple[int, int, list[tuple]]]:
    """(start, end offset, messages as (topic, log_time, publish_time, sequence, data)) of
    every chunk, read alone from the file's bytes."""
    raw = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.id: c.topic for c in summary.channels.values()}
    out = []
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        start, end = index.chunk_start_offset, index.chunk_start_offset + index.chunk_length
        chunk = Chunk.read(ReadDataStream(BytesIO(raw[start + 9:end])))  # after opcode, length
        records = breakup_chunk(chunk, validate_crc=True)
        messages = [(topics[m.channel_id], m.log_time, m.publish_time, m.sequence, m.data)
                    for m in records if isinstance(m, Message)]
        out.append((start, end, messages))
    return out


def read_back(path: Path):
    """The messages, schemas, channels and metadata of a file, through the indexed reader."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        messages = [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                    for _, c, m in reader.iter_messages()]
        assert summary.statistics.message_count == len(messages)
        metadata = [(m.name, m.metadata) for m in reader.iter_metadata()]
        channels = {c.topic: (c.message_encoding, summary.schemas[c.schema_id])
                    for c in summary.channels.values()}
    return messages, channels, metadata


def cut(source: Path, tmp_path: Path, size: int) -> Path:
    path = tmp_path / f"cut{size}.mcap"
    path.write_bytes(source.read_bytes()[:size])
    return path


def expected_until(recording: Path, size: int) -> list[tuple]:
    return [m for _, end, messages in chunks(recording) if end <= size for m in messages]


def test_fixture_has_many_chunks(recording):
    assert len(chunks(recording)) >= 8


@pytest.mark.parametrize("where", ["inside last chunk", "after a chunk", "middle",
                                   "inside a chunk header", "end of data"])
def test_truncated_file_keeps_the_complete_chunks(recording, tmp_path, where):
    spans = chunks(recording)
    start, end, _ = spans[-1]
    size = {
        "inside last chunk": (start + end) // 2,
        "after a chunk": spans[-3][1],
        "middle": recording.stat().st_size // 2,
        "inside a chunk header": spans[4][0] + 5,
        "end of data": spans[-1][1] + 1,
    }[where]
    expected = expected_until(recording, size)
    assert 0 < len(expected) < 90 or where == "end of data"

    result = salvage.recover(cut(recording, tmp_path, size))

    assert result.out == tmp_path / f"cut{size}.recovered.mcap"
    messages, channels, metadata = read_back(result.out)
    assert messages == expected
    assert sum(result.messages.values()) == len(expected)
    assert metadata == [("taskpref", METADATA)]
    assert not result.complete
    last_end = max([end for _, end, _ in spans if end <= size], default=0)
    assert last_end <= result.kept_bytes <= size
    assert result.lost_bytes == size - result.kept_bytes
    if where == "after a chunk":
        assert result.lost_bytes == 0
    else:
        assert result.lost_bytes > 0
    for topic, (encoding, schema) in channels.items():
        assert encoding == "json"
        assert schema.encoding == "jsonschema"
        assert schema.data == schema_data(topic)
    # every topic the kept chunks carry, with its schema
    assert set(channels) >= {m[0] for m in expected}
    # survey counts the same without writing a file
    counted = salvage.survey(cut(recording, tmp_path, size))
    assert counted.messages == result.messages and counted.kept_bytes == result.kept_bytes
    assert (counted.chunks, counted.complete) == (result.chunks, result.complete)


def test_complete_file_is_copied_whole(recording, tmp_path):
    out = tmp_path / "copy.mcap"
    result = salvage.recover(recording, out)
    assert result.complete and result.lost_bytes == 0
    messages, channels, metadata = read_back(out)
    original, original_channels, original_metadata = read_back(recording)
    assert messages == original and len(messages) == 90
    assert metadata == original_metadata
    assert {t: (e, s.name, s.data) for t, (e, s) in channels.items()} == {
        t: (e, s.name, s.data) for t, (e, s) in original_channels.items()}


def test_corrupt_chunk_stops_the_recovery(recording, tmp_path):
    raw = bytearray(recording.read_bytes())
    spans = chunks(recording)
    start, end, _ = spans[3]
    for i in range(end - 40, end - 10):  # inside the compressed data
        raw[i] ^= 0xFF
    path = tmp_path / "corrupt.mcap"
    path.write_bytes(bytes(raw))
    result = salvage.recover(path)
    messages, _, _ = read_back(result.out)
    assert messages == [m for _, _, ms in spans[:3] for m in ms]
    assert result.kept_bytes == start and "chunk" in result.broken


def test_cli_prints_what_it_kept_and_dropped(recording, tmp_path, capsys):
    path = cut(recording, tmp_path, chunks(recording)[-2][1] + 7)
    parser = argparse.ArgumentParser()
    tool.add_arguments(parser)
    out = tmp_path / "fixed.mcap"
    assert tool.run(parser.parse_args([str(path), "--out", str(out)])) == 0
    text = capsys.readouterr().out
    assert str(out) in text and TOPICS[0] in text
    assert "dropped: the last" in text and "bytes" in text
    assert out.exists()


def test_not_mcap_is_refused(tmp_path):
    path = tmp_path / "notes.txt"
    path.write_bytes(b"hello, this is not an MCAP file at all")
    with pytest.raises(ValueError, match="not an MCAP file") as info:
        salvage.recover(path)
    assert str(path) in str(info.value)
    assert not (tmp_path / "notes.txt.recovered.mcap").exists()


def test_empty_and_header_only_files(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty"):
        salvage.recover(empty)
    header_only = tmp_path / "header.mcap"
    with open(header_only, "wb") as f:
        Writer(f).start()
    with pytest.raises(ValueError, match="only the MCAP header"):
        salvage.recover(header_only)
    assert not (tmp_path / "header.recovered.mcap").exists()
    magic_only = tmp_path / "magic.mcap"
    magic_only.write_bytes(MAGIC + b"\x01\x02")
    with pytest.raises(ValueError, match="without its header"):
        salvage.recover(magic_only)


def test_refuses_to_overwrite_the_source(recording, tmp_path):
    path = cut(recording, tmp_path, 2000)
    before = path.read_bytes()
    with pytest.raises(ValueError, match="overwrite"):
        salvage.recover(path, path)
    assert path.read_bytes() == before


def test_recorder_killed_mid_recording(tmp_path):
    """The recorder's own file, copied as a SIGKILL would leave it: two flushed batches on
    disk, a third still in memory; then cut inside the second batch's chunk."""
    from taskpref.schemas.keys import SessionKeys
    from taskpref.schemas.messages import ActionObserved, DemoStarted, NoQuestion
    from taskpref.services.kit.bus import MemoryBus, MessageWriter
    from taskpref.services.recorder.service import (
        METADATA_NAME,
        RecorderService,
        RecordingMetadata,
    )

    bus = MemoryBus()
    path = tmp_path / "rec.mcap"
    killed = tmp_path / "killed.mcap"
    times = iter(range(1_000, 1_000_000, 7))
    metadata = RecordingMetadata.collect("rec1", "sandwich")
    with RecorderService(bus, path, metadata, clock=lambda: next(times)) as recorder:
        recorder.subscribe()
        sender = MessageWriter(bus)
        for session in ("s1", "s2", "s3"):
            k = SessionKeys("rec1", session)
            sender.send(k.demo, DemoStarted, session, demo=0)
            sender.send(k.action, ActionObserved, session, demo=0, step=0, action="bread")
            sender.send(k.question, NoQuestion, session, demo=0, step=0, reason="threshold")
            recorder.drain()
            if session != "s3":
                recorder.flush()
        killed.write_bytes(path.read_bytes())
    full, _, full_metadata = read_back(path)

    def session_of(m):
        return m[0].split("/")[2]

    result = salvage.recover(killed)
    messages, channels, meta = read_back(result.out)
    assert messages == [m for m in full if session_of(m) in ("s1", "s2")]
    assert len(messages) == 6 and not result.complete
    assert meta == full_metadata and meta[0][0] == METADATA_NAME
    assert all(schema.encoding == "jsonschema" and enc == "json"
               for enc, schema in channels.values())

    # the finished file starts with the killed one's bytes: cut inside its second chunk
    assert path.read_bytes().startswith(killed.read_bytes())
    start, end, _ = chunks(path)[1]
    assert end <= killed.stat().st_size
    shorter = cut(killed, tmp_path, (start + end) // 2)
    messages, _, _ = read_back(salvage.recover(shorter).out)
    assert messages == [m for m in full if session_of(m) == "s1"]


def _first_chunk_end(path: Path) -> int:
    raw, pos = path.read_bytes(), len(MAGIC)
    while True:
        opcode, length = struct.unpack_from("<BQ", raw, pos)
        pos += 9 + length
        if opcode == Opcode.CHUNK:
            return pos


def test_a_forged_record_length_is_a_broken_record_never_read(recording, tmp_path):
    """A length of 2^62 once made recover allocate it (MemoryError); one past the end of the
    file, or over MAX_RECORD, is where reading stops, and says so."""
    end = _first_chunk_end(recording)
    good = recording.read_bytes()[:end]
    forged = tmp_path / "forged.mcap"
    forged.write_bytes(good + struct.pack("<BQ", Opcode.CHUNK, 2**62) + b"x" * 100)
    result = salvage.recover(forged)
    assert result.chunks == 1 and result.kept_bytes == end
    assert f"its length says {2**62} bytes, 100 are left" in result.broken
    assert read_back(result.out)[0] == expected_until(recording, end)


def test_a_forged_chunk_size_is_not_decompressed(recording, tmp_path):
    end = _first_chunk_end(recording)
    builder = RecordBuilder()
    Chunk(compression="zstd", data=zstandard.ZstdCompressor(write_content_size=False).compress(
        b"\0" * 100), message_start_time=0, message_end_time=0, uncompressed_crc=0,
        uncompressed_size=2**40).write(builder)
    forged = tmp_path / "forged.mcap"
    forged.write_bytes(recording.read_bytes()[:end] + builder.end())
    result = salvage.recover(forged)
    assert result.chunks == 1 and f"a chunk of {2**40} bytes decompressed" in result.broken


def test_never_overwrites_a_file(recording, tmp_path, capsys):
    """Neither a file given as --out nor one at the default name (an earlier recovery) is
    replaced: one line, exit code 2, the file as it was."""
    path = cut(recording, tmp_path, 2000)
    taken = tmp_path / "taken.mcap"
    taken.write_bytes(b"a recording of its own")
    earlier = tool.default_out(path)
    earlier.write_bytes(b"an earlier recovery")
    for out, args in ((taken, ["--out", str(taken)]), (earlier, [])):
        assert cli(["recover", str(path), *args]) == 2
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert str(out) in line and "never overwrites" in line, line
    assert taken.read_bytes() == b"a recording of its own"
    assert earlier.read_bytes() == b"an earlier recovery"


def test_the_copy_is_moved_into_place_only_if_its_name_is_free(recording, tmp_path,
                                                               monkeypatch):
    """A file made at OUT while recover works is kept: the copy is not moved over it."""
    from taskpref.services.kit import atomic

    path = cut(recording, tmp_path, 2000)
    out = tmp_path / "late.mcap"
    real = atomic._move_exclusively

    def someone_else_first(tmp, target):
        target.write_bytes(b"made meanwhile")
        real(tmp, target)

    monkeypatch.setattr(atomic, "_move_exclusively", someone_else_first)
    with pytest.raises(ValueError, match="made while recovering"):
        salvage.recover(path, out)
    assert out.read_bytes() == b"made meanwhile"
    assert not list(tmp_path.glob(".late.mcap.*.tmp"))
