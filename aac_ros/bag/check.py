"""Check an MCAP file's summary and chunk indexes against its data section.

:func:`check_index` walks the data section record by record (chunks decoded, CRC checked;
message index records parsed) and compares what it finds with the summary the footer points
at: the summary CRC, the summary offsets, every Chunk Index (chunk offset, length, start/end
times, message-index offsets and length, compression, sizes), and the Statistics (message,
chunk, schema and channel counts, per-channel message counts, time range). It returns an
empty string when they agree, otherwise a short description of the first mismatches.
Readers such as ``rosbags`` trust the summary; a wrong one makes them fail or lose
messages, so :func:`aac_ros.bag.repair.repair` rebuilds the file from the data then.

This module does not import rclpy.
"""
from __future__ import annotations

import mmap
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Chunk
from mcap.stream_reader import get_chunk_data_stream

from aac_ros.bag.reader import DECODE_ERRORS, FOOTER_RECORD_SIZE, MAGIC

OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX = 0x03, 0x04, 0x05, 0x06, 0x07
OP_CHUNK_INDEX, OP_STATISTICS, OP_SUMMARY_OFFSET, OP_DATA_END = 0x08, 0x0B, 0x0E, 0x0F
MAX_PROBLEMS = 3  # mismatches named in the one-line answer


class _Bad(Exception):
    """The file's structure is broken at some point (message: what and where)."""


@dataclass
class _ChunkFacts:
    """One Chunk record as found in the data section."""

    offset: int
    length: int
    start: int
    end: int
    compression: str
    compressed_size: int
    uncompressed_size: int
    index_offsets: dict[int, int] = field(default_factory=dict)
    index_length: int = 0


@dataclass
class _Facts:
    """What a scan of the data section finds."""

    chunks: list[_ChunkFacts] = field(default_factory=list)
    counts: dict[int, int] = field(default_factory=dict)
    schemas: set[int] = field(default_factory=set)
    channels: set[int] = field(default_factory=set)
    start: int | None = None
    end: int = 0
    data_end: int = 0               # offset just past the DataEnd record


def _u(fmt: str, buf: bytes | mmap.mmap, pos: int) -> tuple[int, ...]:
    try:
        return struct.unpack_from("<" + fmt, buf, pos)
    except struct.error:
        raise _Bad(f"record cut short at byte {pos}") from None


def _string(buf: bytes | mmap.mmap, pos: int) -> tuple[str, int]:
    (n,) = _u("I", buf, pos)
    raw = bytes(buf[pos + 4:pos + 4 + n])
    if len(raw) != n:
        raise _Bad(f"string cut short at byte {pos}")
    try:
        return raw.decode("utf-8"), pos + 4 + n
    except UnicodeDecodeError:
        raise _Bad(f"bad string at byte {pos}") from None


def _records(buf: bytes | mmap.mmap, pos: int, end: int):
    """(offset, opcode, body start, body end) of the records between pos and end."""
    while pos < end:
        op, length = _u("BQ", buf, pos)
        body = pos + 9
        if body + length > end:
            raise _Bad(f"record at byte {pos} runs past byte {end}")
        yield pos, op, body, body + length
        pos = body + length


def _chunk(buf: bytes | mmap.mmap, pos: int, body: int, stop: int, facts: _Facts) -> _ChunkFacts:
    start, end, usize, ucrc = _u("QQQI", buf, body)
    compression, p = _string(buf, body + 28)
    (size,) = _u("Q", buf, p)
    if p + 8 + size != stop:
        raise _Bad(f"chunk at byte {pos}: its records length does not fit the record")
    chunk = Chunk(compression=compression, data=bytes(buf[p + 8:stop]), message_end_time=end,
                  message_start_time=start, uncompressed_crc=ucrc, uncompressed_size=usize)
    try:
        stream, n = get_chunk_data_stream(chunk, validate_crc=True)
        raw = stream.read(n)
    except DECODE_ERRORS as exc:
        raise _Bad(f"chunk at byte {pos} unreadable ({type(exc).__name__})") from None
    found = _ChunkFacts(offset=pos, length=stop - pos, start=start, end=end,
                        compression=compression, compressed_size=size, uncompressed_size=usize)
    times: list[int] = []
    for _, op, b, _e in _records(raw, 0, len(raw)):
        if op == OP_SCHEMA:
            facts.schemas.add(_u("H", raw, b)[0])
        elif op == OP_CHANNEL:
            facts.channels.add(_u("H", raw, b)[0])
        elif op == OP_MESSAGE:
            cid, _seq, log_time = _u("HIQ", raw, b)
            facts.counts[cid] = facts.counts.get(cid, 0) + 1
            times.append(log_time)
    if times and (min(times), max(times)) != (start, end):
        raise _Bad(f"chunk at byte {pos}: header times {start}..{end} but messages "
                   f"{min(times)}..{max(times)}")
    if times:
        facts.start = min(times) if facts.start is None else min(facts.start, min(times))
        facts.end = max(facts.end, max(times))
    found.raw = raw  # type: ignore[attr-defined]  # kept for the message-index check
    return found


def _message_index(buf: bytes | mmap.mmap, pos: int, body: int, stop: int,
                   chunk: _ChunkFacts | None) -> None:
    if chunk is None:
        raise _Bad(f"message index at byte {pos} before any chunk")
    cid, n = _u("HI", buf, body)
    if body + 6 + n != stop or n % 16:
        raise _Bad(f"message index at byte {pos}: bad length")
    raw: bytes = chunk.raw  # type: ignore[attr-defined]
    for i in range(n // 16):
        stamp, offset = _u("QQ", buf, body + 6 + 16 * i)
        try:
            op, _len, mcid, _seq, log_time = struct.unpack_from("<BQHIQ", raw, offset)
        except struct.error:
            op = mcid = log_time = -1
        if op != OP_MESSAGE or mcid != cid or log_time != stamp:
            raise _Bad(f"message index at byte {pos} (channel {cid}) entry {i} does not point "
                       f"at its message in the chunk at byte {chunk.offset}")
    chunk.index_offsets[cid] = pos
    chunk.index_length += stop - pos


def _scan_data(buf: bytes | mmap.mmap, limit: int) -> _Facts:
    facts = _Facts()
    current: _ChunkFacts | None = None
    for pos, op, body, stop in _records(buf, len(MAGIC), limit):
        if op == OP_CHUNK:
            current = _chunk(buf, pos, body, stop, facts)
            facts.chunks.append(current)
        elif op == OP_MESSAGE_INDEX:
            _message_index(buf, pos, body, stop, current)
        elif op == OP_SCHEMA:
            facts.schemas.add(_u("H", buf, body)[0])
        elif op == OP_CHANNEL:
            facts.channels.add(_u("H", buf, body)[0])
        elif op == OP_MESSAGE:
            raise _Bad(f"message outside a chunk at byte {pos} (not written by this recorder)")
        elif op == OP_DATA_END:
            facts.data_end = stop
            return facts
        else:
            current = None  # message indexes follow their chunk directly
    raise _Bad("no DataEnd record before the footer")


def _compare_chunk_index(buf: bytes | mmap.mmap, pos: int, body: int, stop: int,
                         chunks: dict[int, _ChunkFacts], seen: set[int]) -> list[str]:
    start, end, offset, length, n = _u("QQQQI", buf, body)
    if n % 10:
        raise _Bad(f"chunk index at byte {pos}: bad offsets length")
    offsets = {}
    for i in range(n // 10):
        cid, off = _u("HQ", buf, body + 36 + 10 * i)
        offsets[cid] = off
    p = body + 36 + n
    (index_length,) = _u("Q", buf, p)
    compression, p = _string(buf, p + 8)
    compressed, uncompressed = _u("QQ", buf, p)
    if p + 16 != stop:
        raise _Bad(f"chunk index at byte {pos}: fields do not fill the record")
    chunk = chunks.get(offset)
    if chunk is None:
        return [f"chunk index at byte {pos}: chunk offset {offset} is not a chunk"]
    if offset in seen:
        return [f"chunk index at byte {pos}: chunk at byte {offset} indexed twice"]
    seen.add(offset)
    wrong = [name for name, got, want in (
        ("start time", start, chunk.start), ("end time", end, chunk.end),
        ("length", length, chunk.length), ("message-index offsets", offsets,
                                          chunk.index_offsets),
        ("message-index length", index_length, chunk.index_length),
        ("compression", compression, chunk.compression),
        ("compressed size", compressed, chunk.compressed_size),
        ("uncompressed size", uncompressed, chunk.uncompressed_size)) if got != want]
    return [f"chunk index for the chunk at byte {offset}: wrong {', '.join(wrong)}"] if wrong \
        else []


def _compare_statistics(buf: bytes | mmap.mmap, body: int, facts: _Facts) -> list[str]:
    count, schemas, channels, _att, _meta, chunks, start, end, n = _u("QHIIIIQQI", buf, body)
    per: dict[int, int] = {}
    for i in range(n // 10):
        cid, c = _u("HQ", buf, body + 46 + 10 * i)
        per[cid] = c
    want = {k: v for k, v in facts.counts.items() if v}
    total = sum(want.values())
    wrong = [name for name, got, exp in (
        ("message count", count, total), ("chunk count", chunks, len(facts.chunks)),
        ("schema count", schemas, len(facts.schemas)),
        ("channel count", channels, len(facts.channels)),
        ("per-channel message counts", {k: v for k, v in per.items() if v}, want),
        ("time range", (start, end) if total else None,
         (facts.start, facts.end) if total else None)) if got != exp]
    return [f"statistics: wrong {', '.join(wrong)}"] if wrong else []


def _check_summary(buf: bytes | mmap.mmap, facts: _Facts, summary_start: int,
                   offsets_start: int, footer: int) -> list[str]:
    problems: list[str] = []
    if summary_start != facts.data_end:
        return [f"footer's summary start {summary_start} is not the end of the data "
                f"({facts.data_end})"]
    if not summary_start <= offsets_start <= footer and offsets_start != 0:
        return [f"footer's summary offset start {offsets_start} is outside the summary"]
    chunks = {c.offset: c for c in facts.chunks}
    seen: set[int] = set()
    groups: dict[int, tuple[int, int]] = {}
    stats = 0
    end_groups = offsets_start or footer
    for pos, op, body, stop in _records(buf, summary_start, footer):
        if pos < end_groups:
            first, _last = groups.get(op, (pos, pos))
            groups[op] = (first, stop)
        if op == OP_CHUNK_INDEX:
            problems += _compare_chunk_index(buf, pos, body, stop, chunks, seen)
        elif op == OP_STATISTICS:
            stats += 1
            problems += _compare_statistics(buf, body, facts)
        elif op == OP_SUMMARY_OFFSET:
            group, gstart, glen = _u("BQQ", buf, body)
            if groups.get(group, (gstart, gstart)) != (gstart, gstart + glen):
                problems.append(f"summary offset for opcode {group:#04x} points at "
                                f"{gstart}+{glen}, not at its records")
    missing = len(facts.chunks) - len(seen)
    if missing:
        problems.append(f"{missing} of {len(facts.chunks)} chunks have no chunk index")
    if stats != 1:
        problems.append(f"{stats} statistics records (expected 1)")
    return problems


def check_index(path: Path) -> str:
    """'' if the MCAP file's summary and chunk indexes agree with its data, otherwise what
    is wrong (one line). A file without a summary or footer is not checked here ('')."""
    with open(path, "rb") as f:
        size = f.seek(0, 2)
        if size < 2 * len(MAGIC) + FOOTER_RECORD_SIZE:
            return ""
        buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    try:
        footer = size - len(MAGIC) - FOOTER_RECORD_SIZE
        op, _len, summary_start, offsets_start, crc = _u("BQQQI", buf, footer)
        if op != 0x02 or summary_start == 0:
            return ""
        if not len(MAGIC) < summary_start <= footer:
            return f"footer's summary start {summary_start} is outside the file"
        if crc and zlib.crc32(buf[summary_start:size - len(MAGIC) - 4]) != crc:
            problems = ["summary CRC mismatch"]
        else:
            problems = []
        try:
            facts = _scan_data(buf, footer)
            problems += _check_summary(buf, facts, summary_start, offsets_start, footer)
        except _Bad as exc:
            problems.append(str(exc))
    finally:
        buf.close()
    if len(problems) > MAX_PROBLEMS:
        problems = problems[:MAX_PROBLEMS] + [f"{len(problems) - MAX_PROBLEMS} more"]
    return "; ".join(problems)
