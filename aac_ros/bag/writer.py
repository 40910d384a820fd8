"""A rosbag2-compatible bag writer (directory + ``metadata.yaml`` + one MCAP file).

Layout, as rosbag2 (Jazzy, metadata version 9, storage ``mcap``) writes it::

    <bag>/metadata.yaml
    <bag>/<bag name>_0.mcap

The MCAP file uses the ``ros2`` profile: one schema per message type (encoding ``ros2msg``,
the concatenated ``.msg`` definition from :mod:`aac_ros.bag.schema`), one channel per topic
(message encoding ``cdr``, channel metadata ``offered_qos_profiles``), and the messages' raw
CDR bytes exactly as received. Log time is the receive time the caller passes (ns); publish
time is the ``header.stamp`` of types whose first field is a ``std_msgs/Header`` (read straight
from the CDR bytes, no deserialisation), else the log time.

Crash safety: messages are grouped in chunks of about ``chunk_size`` bytes; when the MCAP
writer closes a chunk, the file is flushed (and ``os.fsync``-ed when ``fsync=True``), so a
``kill -9`` loses at most the chunk in progress. ``metadata.yaml`` is written when the bag is
opened, rewritten (atomically) when a topic is added or a chunk is flushed, and finally on
:meth:`BagWriter.close`. A killed bag has no MCAP summary/footer; :func:`aac_ros.bag.repair`
makes it whole again.

The writer is not thread-safe: call it from one thread (the recorder's executor thread).
This module does not import rclpy.
"""
from __future__ import annotations

import os
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from mcap.writer import CompressionType, Writer

from aac_ros.bag import schema
from aac_ros.errors import UserError

METADATA_FILE = "metadata.yaml"
METADATA_VERSION = 9
ROS_DISTRO = "jazzy"
PROFILE = "ros2"
LIBRARY = "aac_ros"
_COMPRESSION = {"none": CompressionType.NONE, "": CompressionType.NONE,
                "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}
#: ``custom_data`` keys the recorder fills: per-topic losses (a JSON object) and their sum.
LOST_KEY = "aac_ros.lost_messages"
LOST_TOTAL_KEY = "aac_ros.lost_messages_total"
#: A file in the bag directory holding disk space for the end of the bag (removed on close).
RESERVE_FILE = ".space-reserve"
RESERVE_BYTES = 64 * 1024
# RMW_DURATION_INFINITE, as rosbag2 writes it.
INFINITE_NS = 2**63 - 1


def _duration_dict(value: Any) -> dict[str, int]:
    """A QoS duration (rclpy Duration, ns int, or {sec, nsec}) -> ``{sec, nsec}``."""
    if isinstance(value, Mapping):
        return {"sec": int(value.get("sec", 0)), "nsec": int(value.get("nsec", 0))}
    ns = int(getattr(value, "nanoseconds", value) or 0)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _policy_name(value: Any) -> str:
    if isinstance(value, str):
        return value.lower()
    name = getattr(value, "name", None)
    if name is None:
        raise UserError(f"not a QoS policy value: {value!r}")
    return str(name).lower()


def qos_to_dict(profile: Any) -> dict[str, Any]:
    """One QoS profile in rosbag2's version-9 form (policy names lower-case, times sec/nsec).

    Parameters
    ----------
    profile
        An ``rclpy.qos.QoSProfile`` (duck-typed: ``history``, ``depth``, ``reliability``,
        ``durability``, ``deadline``, ``lifespan``, ``liveliness``,
        ``liveliness_lease_duration``, ``avoid_ros_namespace_conventions``) or a mapping
        with those keys.
    """
    get = profile.get if isinstance(profile, Mapping) else (
        lambda key, default=None: getattr(profile, key, default))
    return {
        "history": _policy_name(get("history", "keep_last")),
        "depth": int(get("depth", 0) or 0),
        "reliability": _policy_name(get("reliability", "reliable")),
        "durability": _policy_name(get("durability", "volatile")),
        "deadline": _duration_dict(get("deadline", 0)),
        "lifespan": _duration_dict(get("lifespan", 0)),
        "liveliness": _policy_name(get("liveliness", "automatic")),
        "liveliness_lease_duration": _duration_dict(get("liveliness_lease_duration", 0)),
        "avoid_ros_namespace_conventions": bool(get("avoid_ros_namespace_conventions", False)),
    }


def dump_qos(profiles: Any) -> str:
    """Offered QoS profiles as rosbag2 stores them: a YAML *string* holding a list.

    ``profiles`` may be that string already, one profile, or a sequence of profiles
    (see :func:`qos_to_dict`); ``None`` or an empty list gives ``""``.
    """
    if profiles is None:
        return ""
    if isinstance(profiles, str):
        return profiles
    if isinstance(profiles, Mapping) or not isinstance(profiles, Sequence):
        profiles = [profiles]
    items = [qos_to_dict(p) for p in profiles]
    if not items:
        return ""
    return yaml.safe_dump(items, sort_keys=False, default_flow_style=False)


@dataclass
class TopicInfo:
    """One topic of a bag: name, type (``pkg/msg/Type``), offered QoS (YAML string), count."""

    name: str
    type: str
    offered_qos_profiles: str = ""
    type_description_hash: str = ""
    serialization_format: str = "cdr"
    message_count: int = 0


@dataclass
class BagStats:
    """Totals over a bag: message count and log-time range (ns) of all messages."""

    message_count: int = 0
    start_ns: int = 0
    end_ns: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)


def metadata_dict(mcap_name: str, topics: Sequence[TopicInfo], message_count: int,
                  start_ns: int, end_ns: int, custom_data: Mapping[str, str] | None = None,
                  compression: str = "") -> dict[str, Any]:
    """The rosbag2 (version 9) ``metadata.yaml`` content, keys in rosbag2's order.

    ``duration`` is ``end − start`` of the log times (0 for an empty bag); ``compression``
    here is rosbag2's *file/message* compression, which this writer never uses (MCAP chunk
    compression is internal to the storage and invisible in metadata).
    """
    duration = max(0, end_ns - start_ns) if message_count else 0
    start = start_ns if message_count else 0
    _ = compression
    return {"rosbag2_bagfile_information": {
        "version": METADATA_VERSION,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": int(duration)},
        "starting_time": {"nanoseconds_since_epoch": int(start)},
        "message_count": int(message_count),
        "topics_with_message_count": [
            {"topic_metadata": {
                "name": t.name,
                "type": t.type,
                "serialization_format": t.serialization_format,
                "offered_qos_profiles": t.offered_qos_profiles,
                "type_description_hash": t.type_description_hash,
            }, "message_count": int(t.message_count)}
            for t in topics
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [mcap_name],
        "files": [{
            "path": mcap_name,
            "starting_time": {"nanoseconds_since_epoch": int(start)},
            "duration": {"nanoseconds": int(duration)},
            "message_count": int(message_count),
        }],
        "custom_data": dict(custom_data or {}),
        "ros_distro": ROS_DISTRO,
    }}


def write_metadata(bag_dir: Path, content: Mapping[str, Any]) -> None:
    """Write ``metadata.yaml`` atomically (temporary file, then rename)."""
    path = Path(bag_dir) / METADATA_FILE
    tmp = path.with_name(METADATA_FILE + ".tmp")
    try:
        tmp.write_text(yaml.safe_dump(dict(content), sort_keys=False, default_flow_style=False),
                       encoding="utf-8")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # e.g. a full disk: no empty or partial temporary file
        raise


def header_stamp_ns(data: bytes | memoryview) -> int | None:
    """``header.stamp`` (ns) of a CDR message whose first field is a ``std_msgs/Header``.

    Reads the 4-byte encapsulation header (``00 01`` little-, ``00 00`` big-endian) and the
    ``int32 sec, uint32 nanosec`` that follow; ``None`` when absent, zero or negative.
    """
    if len(data) < 12:
        return None
    fmt = "<iI" if data[1] == 0x01 else ">iI" if data[1] == 0x00 else None
    if fmt is None:
        return None
    sec, nanosec = struct.unpack_from(fmt, data, 4)
    if sec < 0 or (sec == 0 and nanosec == 0) or nanosec >= 1_000_000_000:
        return None
    return sec * 1_000_000_000 + nanosec


class BagWriter:
    """Write a rosbag2-compatible MCAP bag directory.

    Parameters
    ----------
    path
        Bag directory; created, must not exist or be empty (``overwrite=True`` replaces an
        existing bag's files).
    chunk_size
        Target uncompressed chunk size in bytes (a chunk closes once it exceeds this). At
        most one chunk is lost when the process is killed.
    compression
        MCAP chunk compression: ``"none"`` (default), ``"zstd"`` or ``"lz4"``.
    fsync
        Also ``os.fsync`` the file after each chunk (survives an OS crash, not only a
        process kill; costs a disk sync per chunk).
    custom_data
        rosbag2 ``custom_data`` strings stored in ``metadata.yaml``.

    Examples
    --------
    >>> w = BagWriter("/tmp/bag")                       # doctest: +SKIP
    >>> w.add_topic("/x", "std_msgs/msg/Float64", qos)  # doctest: +SKIP
    >>> w.write("/x", cdr_bytes, log_time_ns)           # doctest: +SKIP
    >>> w.close()                                       # doctest: +SKIP
    """

    def __init__(self, path: str | os.PathLike, chunk_size: int = 1 << 20,
                 compression: str = "none", fsync: bool = False, overwrite: bool = False,
                 custom_data: Mapping[str, str] | None = None) -> None:
        if int(chunk_size) <= 0:
            raise UserError(f"chunk_size must be positive, got {chunk_size}")
        if compression not in _COMPRESSION:
            raise UserError(f"unknown compression {compression!r} (none, zstd, lz4)")
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise UserError(f"bag path {self.path} exists and is not a directory")
        if self.path.is_dir() and any(self.path.iterdir()):
            if not overwrite:
                raise UserError(f"bag directory {self.path} already exists and is not empty")
            for old in list(self.path.glob("*.mcap")) + [self.path / METADATA_FILE]:
                old.unlink(missing_ok=True)
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"{self.path}: cannot create the bag directory: "
                            f"{exc.strerror}") from None
        self.mcap_name = f"{self.path.name}_0.mcap"
        self.mcap_path = self.path / self.mcap_name
        self.chunk_size = int(chunk_size)
        self.fsync = bool(fsync)
        self.custom_data = dict(custom_data or {})
        self.topics: dict[str, TopicInfo] = {}
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._header_first: dict[str, bool] = {}
        self._sequence: dict[str, int] = {}
        self.stats = BagStats()
        self.chunks_flushed = 0
        self.closed = False
        # Disk space kept free for the end of the bag: freed when a write fails (full disk),
        # so that the MCAP end and metadata.yaml still fit.
        self._reserve = self.path / RESERVE_FILE
        try:
            with open(self._reserve, "wb") as f:
                f.write(bytes(RESERVE_BYTES))
        except OSError as exc:
            self._reserve.unlink(missing_ok=True)
            raise UserError(f"{self.path}: cannot write in the bag directory: "
                            f"{exc.strerror}") from None
        self._good_size = 0             # file size at the end of the last complete chunk
        self._good_counts: tuple[BagStats, dict[str, int]] = (BagStats(), {})
        try:
            self._file = open(self.mcap_path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise UserError(f"{self.mcap_path}: cannot create: {exc.strerror}") from None
        self._mcap = Writer(self._file, chunk_size=self.chunk_size,
                            compression=_COMPRESSION[compression])
        try:
            self._mcap.start(profile=PROFILE, library=LIBRARY)
            self._sync()
            self._good_size = self._file.tell()
            self._write_metadata()
        except OSError as exc:
            self._fail(exc)

    # -- topics -----------------------------------------------------------------------------
    def add_topic(self, name: str, type_name: str, qos: Any = None) -> None:
        """Register a topic (idempotent for the same type).

        Parameters
        ----------
        name
            Topic name, e.g. ``/joint_states``.
        type_name
            ``pkg/msg/Type`` (or ``pkg/Type``); its definition is read from the installed
            ``.msg`` files.
        qos
            Offered QoS profiles of the topic's publishers (see :func:`dump_qos`).
        """
        self._check_open()
        full = schema.normalize_type(type_name)
        if name in self.topics:
            if self.topics[name].type != full:
                raise UserError(f"topic {name} already recorded as {self.topics[name].type}, "
                                f"not {full}")
            return
        if full not in self._schemas:
            definition = schema.message_definition(full)
            self._schemas[full] = self._mcap.register_schema(
                name=full, encoding="ros2msg", data=definition.encode("utf-8"))
            self._header_first[full] = schema.starts_with_header(full)
        qos_text = dump_qos(qos)
        info = TopicInfo(name=name, type=full, offered_qos_profiles=qos_text,
                         type_description_hash=schema.type_description_hash(full))
        self._channels[name] = self._mcap.register_channel(
            topic=name, message_encoding="cdr", schema_id=self._schemas[full],
            metadata={"offered_qos_profiles": qos_text,
                      "topic_type_hash": info.type_description_hash})
        self.topics[name] = info
        self._sequence[name] = 0
        self.stats.per_topic[name] = 0
        try:
            self._write_metadata()
        except OSError as exc:
            self._fail(exc)

    # -- messages ---------------------------------------------------------------------------
    def write(self, topic: str, data: bytes | memoryview, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Append one message (raw CDR bytes) of a registered topic.

        ``log_time_ns`` is the receive time; ``publish_time_ns`` defaults to the header
        stamp (types starting with a ``std_msgs/Header``) or the log time.
        """
        channel = self._channels.get(topic)
        if channel is None or self.closed:
            self._check_open()
            raise UserError(f"topic {topic} was not added to the bag")
        info = self.topics[topic]
        if publish_time_ns is None:
            publish_time_ns = (header_stamp_ns(data) if self._header_first[info.type]
                               else None) or log_time_ns
        before = self._file.tell()
        seq = self._sequence[topic] = (self._sequence[topic] + 1) & 0xFFFFFFFF
        try:
            self._mcap.add_message(channel_id=channel, log_time=int(log_time_ns),
                                   data=bytes(data), publish_time=int(publish_time_ns),
                                   sequence=seq)
        except OSError as exc:
            self._fail(exc)
        info.message_count += 1
        stats = self.stats
        stats.per_topic[topic] += 1
        if stats.message_count == 0:
            stats.start_ns = stats.end_ns = int(log_time_ns)
        else:
            stats.start_ns = min(stats.start_ns, int(log_time_ns))
            stats.end_ns = max(stats.end_ns, int(log_time_ns))
        stats.message_count += 1
        if self._file.tell() != before:  # the MCAP writer just closed a chunk
            self.chunks_flushed += 1
            self._chunk_done()

    def _chunk_done(self) -> None:
        """A chunk was handed to the file: push it to disk, remember it as complete."""
        try:
            self._sync()
            self._good_size = self._file.tell()
            self._good_counts = (BagStats(self.stats.message_count, self.stats.start_ns,
                                          self.stats.end_ns, dict(self.stats.per_topic)),
                                 {t: i.message_count for t, i in self.topics.items()})
            self._write_metadata()
        except OSError as exc:
            self._fail(exc)

    def flush(self) -> None:
        """Close the chunk in progress now and push it to disk (also updates metadata.yaml)."""
        self._check_open()
        before = self._file.tell()
        try:
            self._mcap.flush()
        except OSError as exc:
            self._fail(exc)
        if self._file.tell() != before:
            self.chunks_flushed += 1
        self._chunk_done()

    # -- closing ----------------------------------------------------------------------------
    def close(self) -> None:
        """Finish the MCAP file (last chunk, summary, footer) and write the final metadata.

        Safe to call twice.
        """
        if self.closed:
            return
        try:
            content = self._metadata()
            self._mcap.add_metadata("rosbag2", {"serialized_metadata": yaml.safe_dump(
                content["rosbag2_bagfile_information"], sort_keys=False)})
            self._mcap.finish()
            self._sync()
            self._file.close()
            write_metadata(self.path, self._metadata())
        except OSError as exc:
            self._fail(exc)
        finally:
            self.closed = True
            if not self._file.closed:
                self._file.close()
            self._reserve.unlink(missing_ok=True)

    def _fail(self, exc: OSError) -> None:
        """A write failed (full disk, I/O error): end the bag at its last complete chunk.

        The file is cut back to the end of the last chunk that was written whole, an MCAP
        DataEnd and a footer without summary follow (readers then scan the chunks; `aac-ros
        bag repair` adds the index), and ``metadata.yaml`` gets the counts of those chunks.

        Raises
        ------
        UserError
            Always: one line naming the file and the error.
        """
        self.closed = True
        self._reserve.unlink(missing_ok=True)
        try:
            fd = os.dup(self._file.fileno())
        except (OSError, ValueError):
            fd = -1
        try:
            self._file.close()  # its buffer may not fit either: the tail is cut below anyway
        except OSError:
            pass
        kept = "nothing kept"
        if fd >= 0:
            try:
                os.ftruncate(fd, self._good_size)
                if self._good_size:
                    os.pwrite(fd, _summaryless_end(), self._good_size)
                    os.fsync(fd)
                    kept = "closed at its last complete chunk"
            except OSError:
                kept = "its end could not be written; run `aac-ros bag repair` when there is room"
            finally:
                os.close(fd)
        self.stats, counts = self._good_counts
        for name, info in self.topics.items():
            info.message_count = counts.get(name, 0)
        try:
            write_metadata(self.path, self._metadata())
        except OSError:
            pass
        raise UserError(f"{self.mcap_path}: cannot write: {exc.strerror or exc}; bag {kept} "
                        f"({self.stats.message_count} messages)") from None

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def bytes_written(self) -> int:
        """Bytes of the MCAP file so far (flushed chunks; the open chunk is in memory)."""
        return self._file.tell() if not self.closed else self.mcap_path.stat().st_size

    # -- internals --------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self.closed:
            raise UserError(f"bag {self.path} is already closed")

    def _sync(self) -> None:
        self._file.flush()
        if self.fsync:
            os.fsync(self._file.fileno())

    def _metadata(self) -> dict[str, Any]:
        return metadata_dict(self.mcap_name, list(self.topics.values()),
                             self.stats.message_count, self.stats.start_ns, self.stats.end_ns,
                             self.custom_data)

    def _write_metadata(self) -> None:
        write_metadata(self.path, self._metadata())


def _summaryless_end() -> bytes:
    """MCAP DataEnd (no CRC) + Footer without summary + magic: a valid end for the chunks."""
    data_end = struct.pack("<BQI", 0x0F, 4, 0)
    footer = struct.pack("<BQQQI", 0x02, 20, 0, 0, 0)
    return data_end + footer + b"\x89MCAP0\r\n"
