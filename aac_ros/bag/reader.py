"""Reading bag directories written by :class:`aac_ros.bag.BagWriter` (or rosbag2 with mcap).

:func:`open_bag` validates a bag (directory, ``metadata.yaml``, the MCAP file, its magic and
footer) and returns a :class:`Bag`; :func:`read_messages` yields the raw messages in log-time
order. Every problem is a :class:`aac_ros.errors.UserError` whose one-line message names the
file and what is wrong (a killed recording: "truncated ... run `aac-ros bag repair`").
This module does not import rclpy.
"""
from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.stream_reader import CRCValidationError

from aac_ros.bag.writer import LOST_KEY, METADATA_FILE, TopicInfo
from aac_ros.errors import UserError

MAGIC = b"\x89MCAP0\r\n"
FOOTER_RECORD_SIZE = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, crc
# Errors a damaged MCAP file can raise inside the mcap library and its decompressors.
DECODE_ERRORS: tuple[type[BaseException], ...] = (
    McapError, CRCValidationError, struct.error, zlib.error, EOFError, ValueError,
    UnicodeDecodeError, KeyError, IndexError, MemoryError, OverflowError)
try:  # optional decompressors: their errors are not ValueError subclasses
    import zstandard

    DECODE_ERRORS += (zstandard.ZstdError,)
except ImportError:  # pragma: no cover
    pass


@dataclass
class BagMessage:
    """One recorded message: raw CDR bytes and its times (ns)."""

    topic: str
    type: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int
    sequence: int = 0


@dataclass
class Bag:
    """A validated bag directory: its files, metadata and topics."""

    path: Path
    mcap_path: Path
    metadata: dict[str, Any]
    topics: dict[str, TopicInfo] = field(default_factory=dict)
    message_count: int = 0
    start_ns: int = 0
    duration_ns: int = 0


def _load_metadata(bag_dir: Path) -> dict[str, Any]:
    meta_path = bag_dir / METADATA_FILE
    if not meta_path.is_file():
        raise UserError(f"{meta_path}: missing (not a bag directory?)")
    try:
        content = yaml.safe_load(meta_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{meta_path}: cannot read: {exc}") from exc
    except yaml.YAMLError as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise UserError(f"{meta_path}: not valid YAML ({first})") from exc
    except RecursionError:
        raise UserError(f"{meta_path}: malformed (nested too deeply)") from None
    info = content.get("rosbag2_bagfile_information") if isinstance(content, dict) else None
    if not isinstance(info, dict):
        raise UserError(f"{meta_path}: no rosbag2_bagfile_information mapping")
    return info


def parse_metadata(bag_dir: str | os.PathLike) -> tuple[dict[str, Any], dict[str, TopicInfo]]:
    """``metadata.yaml`` of a bag: the ``rosbag2_bagfile_information`` mapping and its topics."""
    bag_dir = Path(bag_dir)
    info = _load_metadata(bag_dir)
    meta_path = bag_dir / METADATA_FILE
    try:
        version = int(info["version"])
        storage = info["storage_identifier"]
        topics: dict[str, TopicInfo] = {}
        for entry in info.get("topics_with_message_count") or []:
            tm = entry["topic_metadata"]
            qos = tm.get("offered_qos_profiles", "")
            topics[tm["name"]] = TopicInfo(
                name=str(tm["name"]), type=str(tm["type"]),
                offered_qos_profiles=qos if isinstance(qos, str) else yaml.safe_dump(qos),
                type_description_hash=str(tm.get("type_description_hash") or ""),
                serialization_format=str(tm.get("serialization_format", "cdr")),
                message_count=int(entry.get("message_count", 0)))
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(f"{meta_path}: malformed rosbag2 metadata ({type(exc).__name__}: "
                        f"{exc})") from exc
    if version > 9:
        raise UserError(f"{meta_path}: rosbag2 metadata version {version} is not supported")
    if storage != "mcap":
        raise UserError(f"{meta_path}: storage {storage!r} is not supported (only mcap)")
    return info, topics


def find_mcap(bag_dir: Path, info: dict[str, Any] | None) -> Path:
    """The MCAP file of a bag (from ``relative_file_paths``, else the only ``*.mcap``)."""
    if info is not None:
        paths = info.get("relative_file_paths") or []
        if len(paths) > 1:
            raise UserError(f"{bag_dir / METADATA_FILE}: split bags ({len(paths)} files) "
                            "are not supported")
        if paths:
            path = bag_dir / Path(str(paths[0])).name
            if not path.is_file():
                raise UserError(f"{path}: MCAP file listed in metadata.yaml is missing")
            return path
    found = sorted(bag_dir.glob("*.mcap"))
    if len(found) != 1:
        raise UserError(f"{bag_dir}: expected one .mcap file, found {len(found)}")
    return found[0]


def check_mcap_ends(path: Path) -> None:
    """Check the MCAP magic at both ends and the footer record; raise UserError if not."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
            if head != MAGIC:
                raise UserError(f"{path}: not an MCAP file (bad magic)")
            if size < 2 * len(MAGIC) + FOOTER_RECORD_SIZE:
                raise UserError(f"{path}: truncated ({size} bytes, no footer; recorder killed?)"
                                " - run `aac-ros bag repair` on the bag directory")
            f.seek(size - len(MAGIC) - FOOTER_RECORD_SIZE)
            tail = f.read()
    except OSError as exc:
        raise UserError(f"{path}: cannot read: {exc.strerror}") from exc
    if tail[-len(MAGIC):] != MAGIC or tail[0] != 0x02:
        raise UserError(f"{path}: truncated or corrupt (no MCAP footer; recorder killed?) - "
                        "run `aac-ros bag repair` on the bag directory")


def open_bag(path: str | os.PathLike) -> Bag:
    """Validate a bag directory and read its metadata.

    Raises
    ------
    UserError
        Missing directory or files, malformed ``metadata.yaml``, unsupported storage, a
        non-MCAP or truncated (no footer) MCAP file.
    """
    bag_dir = Path(path)
    if not bag_dir.exists():
        raise UserError(f"{bag_dir}: bag directory does not exist")
    if not bag_dir.is_dir():
        raise UserError(f"{bag_dir}: not a directory (a bag is a directory with metadata.yaml)")
    info, topics = parse_metadata(bag_dir)
    mcap_path = find_mcap(bag_dir, info)
    check_mcap_ends(mcap_path)
    try:
        count = int(info.get("message_count", 0))
        start = int((info.get("starting_time") or {}).get("nanoseconds_since_epoch", 0))
        duration = int((info.get("duration") or {}).get("nanoseconds", 0))
    except (TypeError, ValueError, AttributeError) as exc:
        raise UserError(f"{bag_dir / METADATA_FILE}: malformed times or counts ({exc})") from exc
    return Bag(path=bag_dir, mcap_path=mcap_path, metadata=info, topics=topics,
               message_count=count, start_ns=start, duration_ns=duration)


def iter_bag(bag: Bag, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
    """Messages of an opened bag in log-time order, optionally only some topics."""
    wanted = None if topics is None else set(topics)
    try:
        with open(bag.mcap_path, "rb") as f:
            reader = SeekingReader(f, validate_crcs=True)
            summary = reader.get_summary()
            if summary is None:
                raise UserError(f"{bag.mcap_path}: MCAP file has no summary (index); "
                                "run `aac-ros bag repair` on the bag directory")
            for schema, channel, message in reader.iter_messages(
                    topics=None if wanted is None else sorted(wanted), log_time_order=True):
                yield BagMessage(topic=channel.topic,
                                 type=schema.name if schema is not None else "",
                                 data=message.data, log_time_ns=message.log_time,
                                 publish_time_ns=message.publish_time,
                                 sequence=message.sequence)
    except UserError:
        raise
    except OSError as exc:
        raise UserError(f"{bag.mcap_path}: cannot read: {exc.strerror}") from exc
    except DECODE_ERRORS as exc:
        raise UserError(f"{bag.mcap_path}: corrupt MCAP data ({type(exc).__name__}: "
                        f"{exc})".replace("\n", " ")) from exc


def read_messages(path: str | os.PathLike,
                  topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
    """Validate the bag at ``path`` (see :func:`open_bag`) and yield its messages in log-time
    order (raw CDR bytes)."""
    bag = open_bag(path)
    yield from iter_bag(bag, topics)


def summary_counts(bag: Bag) -> dict[str, int]:
    """Per-topic message counts from the MCAP summary statistics (the file's own truth)."""
    try:
        with open(bag.mcap_path, "rb") as f:
            summary = SeekingReader(f).get_summary()
    except OSError as exc:
        raise UserError(f"{bag.mcap_path}: cannot read: {exc.strerror}") from exc
    except DECODE_ERRORS as exc:
        raise UserError(f"{bag.mcap_path}: corrupt MCAP summary ({type(exc).__name__})") from exc
    if summary is None or summary.statistics is None:
        raise UserError(f"{bag.mcap_path}: MCAP file has no statistics; run `aac-ros bag repair`")
    counts: dict[str, int] = {}
    for cid, channel in summary.channels.items():
        counts[channel.topic] = counts.get(channel.topic, 0) + int(
            summary.statistics.channel_message_counts.get(cid, 0))
    return counts


def recorded_losses(info: dict[str, Any]) -> dict[str, int] | None:
    """Per-topic messages the recorder knows it missed, from ``custom_data``.

    Parameters
    ----------
    info : dict
        The ``rosbag2_bagfile_information`` mapping of ``metadata.yaml``.

    Returns
    -------
    dict of str to int, or None
        Topic -> count; None if the bag has no such record (not written by the recorder)
        or it is malformed.
    """
    import json

    custom = info.get("custom_data")
    text = custom.get(LOST_KEY) if isinstance(custom, dict) else None
    if not isinstance(text, str):
        return None
    try:
        lost = json.loads(text)
        return {str(k): int(v) for k, v in lost.items()}
    except (ValueError, TypeError, AttributeError, RecursionError):
        return None


def format_losses(lost: dict[str, int]) -> str:
    """``"none"`` or ``"N (topic: n, ...)"`` for the topics with losses."""
    total = sum(lost.values())
    if not total:
        return "none"
    return f"{total} ({', '.join(f'{t}: {n}' for t, n in sorted(lost.items()) if n)})"


def format_info(bag: Bag) -> str:
    """A human summary of a bag, like ``ros2 bag info``."""
    counts = summary_counts(bag)
    size = bag.mcap_path.stat().st_size
    lines = [
        f"Files:             {bag.mcap_path.name}",
        f"Bag size:          {size / 1024:.1f} KiB",
        "Storage id:        mcap",
        f"ROS distro:        {bag.metadata.get('ros_distro', '')}",
        f"Duration:          {bag.duration_ns / 1e9:.3f} s",
        f"Start:             {bag.start_ns / 1e9:.9f} s",
        f"Messages:          {bag.message_count}",
        "Topic information:",
    ]
    names = sorted(set(bag.topics) | set(counts))
    for name in names:
        t = bag.topics.get(name)
        kind = t.type if t else "?"
        lines.append(f"  {name:<32} {kind:<40} {counts.get(name, 0):>9} msgs")
    lost = recorded_losses(bag.metadata)
    if lost is not None:
        lines.append(f"Known lost:        {format_losses(lost)}")
    mismatch = [n for n in names
                if (bag.topics[n].message_count if n in bag.topics else 0) != counts.get(n, 0)]
    if mismatch or sum(counts.values()) != bag.message_count:
        lines.append("warning: metadata.yaml counts differ from the MCAP file "
                     f"({', '.join(mismatch) or 'total'}); run `aac-ros bag repair`")
    return "\n".join(lines)
