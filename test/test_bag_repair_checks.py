"""``aac-ros bag repair`` checks the MCAP summary and every chunk index against the data.

A bag recorded by the real recorder node (separate processes, real DDS) has its summary
damaged in place: a chunk index's chunk offset, end time or message-index offset, the
statistics' message or per-channel counts (each with the summary CRC recomputed, so only the
content check can catch it), or bytes of a chunk-index record flipped (CRC left stale).
Repair must say ``rebuilt: <what>`` and afterwards ``rosbags`` and the ``mcap`` library read
every message of the original. An intact bag stays ``intact`` and byte for byte unchanged.
The records are located here by a walk of the MCAP bytes written for this test (not the
checker's code).
"""
from __future__ import annotations

import shutil
import signal
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import pytest
from mcap.reader import make_reader
from rosbags.rosbag2 import Reader

from aac_ros.bag import repair
from aac_ros.bag.cli import repair_main
from test_recorder_replay import _record

MAGIC_LEN, FOOTER_LEN = 8, 29
OP_CHUNK_INDEX, OP_STATISTICS = 0x08, 0x0B


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list]:
    """A bag of the recorder node in several chunks, and its messages as rosbags reads them."""
    import os

    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    tmp = tmp_path_factory.mktemp("rec_checks")
    bag = tmp / "bag"
    _, rec = _record(tmp, env, sys.executable, bag, 200, 0.002, signal.SIGINT,
                     "chunk_size:=4000")
    assert rec.returncode == 0, rec.stderr
    messages = _rosbags_messages(bag)
    assert len({t for t, _, _ in messages}) >= 3 and len(messages) >= 400
    assert len(_summary_records(bag, OP_CHUNK_INDEX)) >= 5  # several chunks to damage
    return bag, messages


def _rosbags_messages(bag: Path) -> list[tuple[str, bytes, int]]:
    with Reader(bag) as reader:
        return [(c.topic, bytes(d), t) for c, t, d in reader.messages()]


def _mcap_file(bag: Path) -> Path:
    (found,) = bag.glob("*.mcap")
    return found


def _summary_records(bag: Path, opcode: int) -> list[int]:
    """Body offsets of the summary records with ``opcode``."""
    data = _mcap_file(bag).read_bytes()
    footer = len(data) - MAGIC_LEN - FOOTER_LEN
    (summary_start,) = struct.unpack_from("<Q", data, footer + 9)
    pos, out = summary_start, []
    while pos < footer:
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == opcode:
            out.append(pos + 9)
        pos += 9 + length
    return out


def _patch(bag: Path, offset: int, fmt: str, change, fix_crc: bool = True) -> None:
    path = _mcap_file(bag)
    data = bytearray(path.read_bytes())
    (old,) = struct.unpack_from("<" + fmt, data, offset)
    struct.pack_into("<" + fmt, data, offset, change(old))
    if fix_crc:  # the summary CRC covers summary start .. the footer's summary_offset_start
        footer = len(data) - MAGIC_LEN - FOOTER_LEN
        (summary_start,) = struct.unpack_from("<Q", data, footer + 9)
        struct.pack_into("<I", data, len(data) - MAGIC_LEN - 4,
                         zlib.crc32(bytes(data[summary_start:len(data) - MAGIC_LEN - 4])))
    path.write_bytes(bytes(data))


def _chunk_index(i: int, field: int):
    return lambda bag: _summary_records(bag, OP_CHUNK_INDEX)[i] + field


def _statistics(field: int):
    return lambda bag: _summary_records(bag, OP_STATISTICS)[0] + field


# (where, struct format, change, CRC recomputed, words expected in the summary line)
DAMAGE = {
    "chunk_offset": (_chunk_index(2, 16), "Q", lambda v: v + 1, True, "not a chunk"),
    "chunk_end_time": (_chunk_index(1, 8), "Q", lambda v: v - 5, True, "end time"),
    "message_index_offset": (_chunk_index(3, 38), "Q", lambda v: v + 9, True,
                             "message-index offsets"),
    "statistics_message_count": (_statistics(0), "Q", lambda v: v - 1, True, "message count"),
    "statistics_channel_count": (_statistics(48), "Q", lambda v: v + 3, True,
                                 "per-channel message counts"),
    "statistics_chunk_count": (_statistics(22), "I", lambda v: v - 1, True, "chunk count"),
    "chunk_index_bytes_flipped": (_chunk_index(0, 20), "I", lambda v: v ^ 0x00FF00FF, False,
                                  "CRC"),
}


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_damaged_summary_is_rebuilt_and_every_message_read(
        damage: str, recorded, tmp_path: Path) -> None:
    bag, original = recorded
    bad = tmp_path / "bad"
    shutil.copytree(bag, bad)
    where, fmt, change, fix_crc, words = DAMAGE[damage]
    _patch(bad, where(bad), fmt, change, fix_crc)
    report = repair(bad)
    line = report.summary()
    assert not report.intact and report.rewritten, line
    assert f"{bad}: rebuilt: " in line and words in line, line
    assert "\n" not in line
    assert sorted(_rosbags_messages(bad)) == sorted(original)
    with open(_mcap_file(bad), "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        got = [(c.topic, m.data, m.log_time) for _, c, m in reader.iter_messages(
            log_time_order=True)]
        stats = reader.get_summary().statistics
    assert sorted(got) == sorted(original)
    assert stats.message_count == len(original)
    again = repair(bad)  # the rebuilt file is intact now
    assert again.intact and not again.rewritten, again.summary()


def test_intact_recorded_bag_stays_byte_for_byte(recorded, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    bag, original = recorded
    copy = tmp_path / "ok"
    shutil.copytree(bag, copy)
    before = {p.name: p.read_bytes() for p in copy.iterdir()}
    assert repair_main([str(copy)]) == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith(f"{copy}: intact;") and "rebuilt" not in out, out
    assert {p.name: p.read_bytes() for p in copy.iterdir()} == before
    assert sorted(_rosbags_messages(copy)) == sorted(original)


def test_cli_process_reports_rebuilt(recorded, tmp_path: Path, ros_env: dict[str, str],
                                     python: str) -> None:
    bag, original = recorded
    bad = tmp_path / "cli"
    shutil.copytree(bag, bad)
    where, fmt, change, fix_crc, words = DAMAGE["chunk_offset"]
    _patch(bad, where(bad), fmt, change, fix_crc)
    result = subprocess.run([python, "-m", "aac_ros.cli", "bag", "repair", str(bad)],
                            env=ros_env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1 and "rebuilt: " in lines[0] and words in lines[0], result.stdout
    assert sorted(_rosbags_messages(bad)) == sorted(original)
