"""Recover a bag whose recorder was killed (no MCAP summary/footer, maybe a torn last chunk).

:func:`repair` reads the MCAP file front to back with the mcap library's streaming reader
(``StreamReader``, which needs no summary), keeps every record up to the first damaged or
missing byte (a chunk is kept only if it is complete and its CRC matches). A file with a
summary also has its summary and chunk indexes checked against the data
(:func:`aac_ros.bag.check.check_index`); if they disagree it is rebuilt from the data like a
truncated one, and the report says what was wrong. Then it

* rewrites a valid MCAP file with the recovered schemas, channels and messages (into a
  temporary file next to it, then an atomic ``os.replace``), unless the file was already
  intact or ``rewrite=False``;
* rewrites ``metadata.yaml`` (when it differs) with the true per-topic counts and time
  range. Topics listed in the old ``metadata.yaml`` but with no recovered channel are kept
  with count 0; its ``custom_data`` is kept.

This module does not import rclpy.
"""
from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from aac_ros.bag import schema as schema_mod
from aac_ros.bag.check import check_index
from aac_ros.bag.reader import DECODE_ERRORS, MAGIC, check_mcap_ends, find_mcap, parse_metadata
from aac_ros.bag.writer import (LIBRARY, METADATA_FILE, PROFILE, RESERVE_FILE, TopicInfo,
                                metadata_dict, write_metadata)
from aac_ros.errors import UserError


@dataclass
class RepairReport:
    """What :func:`repair` found and did."""

    path: Path
    mcap_path: Path
    intact: bool                      # footer present, no damaged record
    rewritten: bool                   # a new MCAP file replaced the old one
    message_count: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    start_ns: int = 0
    end_ns: int = 0
    problem: str = ""                 # why reading stopped early ('' if intact)
    index_problem: str = ""           # summary/chunk index disagreeing with the data
    metadata_rewritten: bool = True   # metadata.yaml was wrong (or missing) and was rewritten

    def summary(self) -> str:
        """One line for the CLI."""
        if self.intact:
            state = "intact"
        elif self.index_problem and not self.problem:
            state = (f"rebuilt: {self.index_problem}" if self.rewritten
                     else f"summary wrong ({self.index_problem})")
        else:
            state = f"damaged ({self.problem})"
        action = "MCAP rewritten, " if self.rewritten else ""
        topics = ", ".join(f"{t}: {n}" for t, n in sorted(self.per_topic.items()))
        meta = "metadata.yaml rewritten" if self.metadata_rewritten else "metadata.yaml correct"
        return (f"{self.path}: {state}; {action}{meta}; "
                f"{self.message_count} messages recovered ({topics or 'no topics'})")


@dataclass
class _Scan:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    profile: str = ""
    intact: bool = False
    indexed: bool = False
    problem: str = ""
    problem_at: int = 0               # byte offset where reading stopped early
    data_end: int = 0                 # byte offset past the DataEnd record (0: not reached)


def _records(path: Path, scan: _Scan) -> Iterator[Any]:
    """Records of an MCAP file up to the first damaged byte; fills ``scan`` as it goes.

    Chunks are decoded here (CRC and size checked) so that a torn chunk is dropped whole.
    """
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False, emit_chunks=True, validate_crcs=False)
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                scan.intact = True
                return
            except DECODE_ERRORS:
                scan.problem = f"truncated or unreadable record near byte {f.tell()}"
                scan.problem_at = f.tell()
                return
            if isinstance(record, Chunk):
                if record.compression == "" and len(record.data) != record.uncompressed_size:
                    scan.problem = f"incomplete chunk near byte {f.tell()}"
                    return
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except DECODE_ERRORS as exc:
                    scan.problem = (f"incomplete or corrupt chunk near byte {f.tell()} "
                                    f"({type(exc).__name__})")
                    return
                for item in inner:
                    yield from _track(item, scan)
            elif isinstance(record, Footer):
                scan.intact = True
                yield record
                return
            elif isinstance(record, DataEnd):
                scan.data_end = f.tell()
            else:
                yield from _track(record, scan)


def _track(record: Any, scan: _Scan) -> Iterator[Any]:
    if isinstance(record, Header):
        scan.profile = record.profile
    elif isinstance(record, Schema):
        scan.schemas[record.id] = record
    elif isinstance(record, Channel):
        scan.channels[record.id] = record
    yield record


def _copy(mcap_path: Path, report: RepairReport,
          rewrite_to: Path | None) -> tuple[_Scan, dict[int, int]]:
    """Scan ``mcap_path``; count messages into ``report``; if ``rewrite_to`` is given, copy
    the recovered records into a new indexed MCAP file that atomically replaces it."""
    scan = _Scan()
    counts: dict[int, int] = {}
    tmp = mcap_path.with_name(mcap_path.name + ".repair-tmp")
    out_file = None
    writer = None
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    started = False
    try:
        if rewrite_to is not None:
            out_file = open(tmp, "wb")  # noqa: SIM115 - closed in finally
            writer = Writer(out_file, compression=CompressionType.NONE)
        for record in _records(mcap_path, scan):
            if isinstance(record, Header) and writer is not None and not started:
                writer.start(profile=record.profile or PROFILE, library=LIBRARY + " repair")
                started = True
            elif isinstance(record, Footer):
                scan.indexed = record.summary_start != 0
            elif isinstance(record, Schema) and writer is not None \
                    and record.id not in schema_ids:
                schema_ids[record.id] = writer.register_schema(
                    record.name, record.encoding, record.data)
            elif isinstance(record, Channel) and writer is not None \
                    and record.id not in channel_ids:
                channel_ids[record.id] = writer.register_channel(
                    record.topic, record.message_encoding,
                    schema_ids.get(record.schema_id, 0), dict(record.metadata))
            elif isinstance(record, Message):
                if record.channel_id not in scan.channels:
                    continue  # a message without its channel cannot be interpreted
                counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
                if report.message_count == 0:
                    report.start_ns = report.end_ns = record.log_time
                report.start_ns = min(report.start_ns, record.log_time)
                report.end_ns = max(report.end_ns, record.log_time)
                report.message_count += 1
                if writer is not None:
                    writer.add_message(channel_ids[record.channel_id], record.log_time,
                                       record.data, record.publish_time, record.sequence)
        if writer is not None and out_file is not None and rewrite_to is not None:
            if not started:
                writer.start(profile=PROFILE, library=LIBRARY + " repair")
            writer.finish()
            out_file.flush()
            os.fsync(out_file.fileno())
            out_file.close()
            out_file = None
            os.replace(tmp, rewrite_to)
            report.rewritten = True
    finally:
        if out_file is not None:
            try:
                out_file.close()
            except OSError:  # a full disk: the buffer does not fit either
                pass
        tmp.unlink(missing_ok=True)
    return scan, counts


def repair(path: str | os.PathLike, rewrite: bool = True) -> RepairReport:
    """Make a killed recording a valid bag again; see the module docstring.

    Parameters
    ----------
    path
        The bag directory.
    rewrite
        Write a new, indexed MCAP file when the old one lacks its footer or has a damaged
        tail (``False``: only ``metadata.yaml`` is rewritten).

    Raises
    ------
    UserError
        No such directory, no MCAP file, or a file that is not MCAP at all.
    """
    bag_dir = Path(path)
    if not bag_dir.is_dir():
        raise UserError(f"{bag_dir}: bag directory does not exist")
    old_info: dict[str, Any] | None = None
    old_topics: dict[str, TopicInfo] = {}
    try:
        old_info, old_topics = parse_metadata(bag_dir)
    except UserError:
        old_info = None  # a missing or broken metadata.yaml is rebuilt from the MCAP file
    mcap_path = find_mcap(bag_dir, old_info) if old_info else find_mcap(bag_dir, None)
    try:
        with open(mcap_path, "rb") as f:
            if f.read(len(MAGIC)) != MAGIC:
                raise UserError(f"{mcap_path}: not an MCAP file (bad magic); cannot repair")
    except OSError as exc:
        raise UserError(f"{mcap_path}: cannot read: {exc.strerror}") from exc

    footer_ok = True
    try:
        check_mcap_ends(mcap_path)
    except UserError:
        footer_ok = False
    report = RepairReport(path=bag_dir, mcap_path=mcap_path, intact=False, rewritten=False)
    scan, counts = _copy(mcap_path, report, None if footer_ok or not rewrite else mcap_path)
    report.intact = footer_ok and scan.intact and scan.indexed
    report.problem = scan.problem or ("" if report.intact else "no MCAP footer/summary")
    if footer_ok and scan.indexed or footer_ok and scan.problem_at >= scan.data_end > 0:
        # the summary is there: it must agree with the data (readers trust it)
        report.index_problem = check_index(mcap_path)
        if report.index_problem:
            report.intact = False
            if scan.problem_at >= scan.data_end > 0:
                report.problem = ""  # only the summary was unreadable: rebuilt from the data
    if rewrite and not report.intact and not report.rewritten:
        # the footer looked fine but the data section is damaged: copy what is readable
        report.message_count = 0
        scan, counts = _copy(mcap_path, report, mcap_path)

    topics: dict[str, TopicInfo] = {}
    for cid, channel in scan.channels.items():
        sch = scan.schemas.get(channel.schema_id)
        type_name = sch.name if sch is not None else ""
        old = old_topics.get(channel.topic)
        qos = channel.metadata.get("offered_qos_profiles", old.offered_qos_profiles if old else "")
        type_hash = channel.metadata.get("topic_type_hash", "") or (
            old.type_description_hash if old else "")
        if not type_hash and type_name:
            try:
                type_hash = schema_mod.type_description_hash(type_name)
            except UserError:
                type_hash = ""
        info = topics.setdefault(channel.topic, TopicInfo(
            name=channel.topic, type=type_name, offered_qos_profiles=qos,
            type_description_hash=type_hash,
            serialization_format=channel.message_encoding or "cdr"))
        info.message_count += counts.get(cid, 0)
    for name, old in old_topics.items():
        if name not in topics:
            topics[name] = TopicInfo(name=old.name, type=old.type,
                                     offered_qos_profiles=old.offered_qos_profiles,
                                     type_description_hash=old.type_description_hash,
                                     serialization_format=old.serialization_format)
    (bag_dir / RESERVE_FILE).unlink(missing_ok=True)  # left by a killed recorder
    report.per_topic = {t.name: t.message_count for t in topics.values()}
    custom = (old_info or {}).get("custom_data") or {}
    content = metadata_dict(
        mcap_path.name, list(topics.values()), report.message_count, report.start_ns,
        report.end_ns, custom_data={str(k): str(v) for k, v in dict(custom).items()})
    meta = bag_dir / METADATA_FILE
    try:
        same = meta.read_text(encoding="utf-8") == yaml.safe_dump(
            dict(content), sort_keys=False, default_flow_style=False)
    except (OSError, UnicodeDecodeError):
        same = False
    if not same:
        write_metadata(bag_dir, content)
    report.metadata_rewritten = not same
    return report


def load_metadata_text(path: str | os.PathLike) -> dict[str, Any]:
    """``metadata.yaml`` of a bag as a dict (for tests and tools)."""
    return yaml.safe_load((Path(path) / METADATA_FILE).read_text(encoding="utf-8"))
