r"""Decoders of the two 1 kHz messages straight from their CDR bytes (no rclpy, no allocation),
and encoders for the 1 kHz messages the nodes publish.

The controller receives ``sensor_msgs/JointState`` and the simulator
``std_msgs/Float64MultiArray`` a thousand times a second. rclpy turns each into a Python
message object first (lists, ``array.array`` fields: tens of µs per message on this machine);
the nodes only need a stamp, a command key and one or two float arrays. With a raw
subscription (``raw=True``, the bytes DDS delivered) these decoders read exactly those, in
place, into preallocated numpy arrays.

Encoding: plain CDR as ROS 2 sends it (encapsulation ``00 01`` = little-endian CDR, XCDR1),
primitives aligned to their size counted from the first byte after the 4-byte encapsulation
header, strings as ``uint32 length (with the NUL)`` + bytes, sequences as ``uint32 count`` +
elements. The variable part before the float arrays (frame id, joint names; MultiArray
dimensions) is parsed once and then only compared byte for byte; any change re-parses.
Anything else (big-endian, truncated, other lengths) is refused (``decode`` returns False)
and the caller falls back to the regular deserialiser. ``test/test_cdr.py`` checks the decoders
against ``rclpy.serialization.serialize_message`` output. The encoders
(:class:`Float64ArrayEncoder` for the controller's command, :class:`JointStateEncoder` and
:class:`ClockEncoder` for the sim) write into the bytes of a template serialised once by rclpy
— only numbers change — and the node publishes those bytes (rclpy's ``publish_raw``).
"""
from __future__ import annotations

import struct
from collections.abc import Sequence

import numpy as np

_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")
_PAYLOAD = 4  # encapsulation header; CDR alignment is relative to the byte after it


def _align(offset: int, size: int) -> int:
    """``offset`` rounded up to a multiple of ``size`` counted from the payload start."""
    rel = offset - _PAYLOAD
    return _PAYLOAD + (rel + size - 1) // size * size


def _string(data: bytes, o: int) -> tuple[str, int]:
    """A CDR string at ``o`` (aligned to 4): (text, offset after it)."""
    o = _align(o, 4)
    (length,) = _U32.unpack_from(data, o)
    start = o + 4
    if length == 0 or start + length > len(data):
        raise ValueError("bad string")
    return data[start:start + length - 1].decode("utf-8"), start + length


def _skip_string(data: bytes, o: int) -> int:
    """The offset after the CDR string at ``o`` (aligned to 4), without decoding it."""
    o = _align(o, 4)
    (length,) = _U32.unpack_from(data, o)
    end = o + 4 + length
    if length == 0 or end > len(data):
        raise ValueError("bad string")
    return end


#: Most ``layout.dim`` entries a Float64MultiArray may have here (the policy has 3).
MAX_ARRAY_DIMS = 16


def _little_endian_cdr(data: bytes) -> bool:
    return len(data) >= 8 and data[0] == 0 and data[1] == 1


class JointStateDecoder:
    """``sensor_msgs/JointState`` CDR → stamp and positions/velocities in a fixed joint order.

    Parameters
    ----------
    joint_names
        The order of :attr:`q` and :attr:`v` (rad, rad/s); every name must be in the message.

    Attributes
    ----------
    q, v : ndarray
        Filled in place by :meth:`decode`.
    sec, nanosec, stamp_ns : int
        ``header.stamp`` of the last decoded message.
    names : list of str
        The message's joint names (as last parsed).
    """

    def __init__(self, joint_names: Sequence[str]) -> None:
        self._kernel = None  # the compiled reader, imported on first use (numba)
        self.joint_names = list(joint_names)
        n = len(self.joint_names)
        self.q = np.zeros(n)
        self.v = np.zeros(n)
        self.stamp_ns = -1
        self.names: list[str] = []
        # learnt from the first message (see _parse): frame id + names + position count as
        # bytes, [size, m, position offset, velocity offset, velocity count offset]
        self._prefix = np.zeros(0, np.uint8)
        self._layout = np.full(5, -1, dtype=np.int64)
        self._effort_at = self._efforts = 0  # effort array offset and length (the encoder's)
        self._scratch = np.zeros(0)
        self._scratch_u8 = self._scratch.view(np.uint8)
        self._index = np.zeros(n, dtype=np.intp)

    @property
    def sec(self) -> int:
        """``header.stamp.sec`` of the last decoded message."""
        return divmod(self.stamp_ns, 1_000_000_000)[0]

    @property
    def nanosec(self) -> int:
        """``header.stamp.nanosec`` of the last decoded message."""
        return divmod(self.stamp_ns, 1_000_000_000)[1]

    def decode(self, data: bytes) -> bool:
        """Read stamp, θ and θ̇ from ``data``; False if the bytes are not a usable JointState
        (then nothing is changed). One compiled call unless the layout changed."""
        if self._kernel is None:
            from aac_ros.core.tick import NOT_DECODED, decode_joint_state

            self._kernel, self._not_decoded = decode_joint_state, NOT_DECODED
        stamp = self._kernel(data, self._prefix, self._layout, self._index, self._scratch_u8,
                             self.q, self.v) if self._layout[0] >= 0 else self._not_decoded
        if stamp == self._not_decoded:
            if not self._parse(data):
                return False
            stamp = self._kernel(data, self._prefix, self._layout, self._index, self._scratch_u8,
                                 self.q, self.v)
        self.stamp_ns = stamp
        return True

    def _parse(self, data: bytes) -> bool:
        if not _little_endian_cdr(data) or len(data) < 16:
            return False
        try:
            _, o = _string(data, 12)                       # header.frame_id
            o = _align(o, 4)
            (count,) = _U32.unpack_from(data, o)
            o += 4
            names = []
            for _ in range(count):
                name, o = _string(data, o)
                names.append(name)
            o = _align(o, 4)
            (n_pos,) = _U32.unpack_from(data, o)
            prefix_end = o + 4
            pos = _align(prefix_end, 8) if n_pos else prefix_end
            o = _align(pos + 8 * n_pos, 4)
            vel_count = o
            (n_vel,) = _U32.unpack_from(data, o)
            vel = _align(o + 4, 8) if n_vel else o + 4
            o = _align(vel + 8 * n_vel, 4)
            (n_eff,) = _U32.unpack_from(data, o)
            eff = _align(o + 4, 8) if n_eff else o + 4
            end = eff + 8 * n_eff
        except (struct.error, ValueError, UnicodeDecodeError):
            return False
        # rclpy's serialize_message pads the end to a multiple of 4/8; DDS-delivered bytes not
        if not 0 <= len(data) - end < 8 or n_pos != count or n_vel != count:
            return False
        if len(set(names)) != len(names):  # which of two values of a joint is meant?
            return False
        try:
            index = [names.index(j) for j in self.joint_names]
        except ValueError:
            return False
        self.names = names
        self._index[:] = index
        self._layout[:] = (len(data), count, pos, vel, vel_count)
        self._effort_at, self._efforts = eff, n_eff
        self._prefix = np.frombuffer(data, np.uint8, prefix_end - 12, 12).copy()
        self._scratch = np.zeros(2 * count)            # float64: 8-byte aligned
        self._scratch_u8 = self._scratch.view(np.uint8)
        return True


def _float64_array_layout(data: bytes) -> tuple[int, int, int] | None:
    """Where a little-endian ``std_msgs/Float64MultiArray`` keeps ``layout.data_offset``, how
    many values it has and where they start; None if ``data`` is not one."""
    if not _little_endian_cdr(data):
        return None
    try:
        (n_dim,) = _U32.unpack_from(data, 4)
        if n_dim > MAX_ARRAY_DIMS:
            return None
        o = 8
        for _ in range(n_dim):
            o = _skip_string(data, o)                  # label
            o = _align(o, 4) + 8                       # size, stride
        offset_at = _align(o, 4)
        count_at = offset_at + 4
        (count,) = _U32.unpack_from(data, count_at)
        data_at = _align(count_at + 4, 8) if count else count_at + 4
    except (struct.error, ValueError, UnicodeDecodeError):
        return None
    if not 0 <= len(data) - (data_at + 8 * count) < 8:
        return None
    return offset_at, count, data_at


def float64_array_values(data: bytes) -> np.ndarray | None:
    """The ``data`` of a ``std_msgs/Float64MultiArray`` in CDR bytes, as a read-only view of
    those bytes (no copy, any length); None if they are not little-endian CDR of one (the
    caller may then fall back to rclpy's deserialiser)."""
    found = _float64_array_layout(data)
    if found is None:
        return None
    _, count, data_at = found
    return np.frombuffer(data, np.float64, count, data_at)


class Float64ArrayDecoder:
    """``std_msgs/Float64MultiArray`` CDR → ``layout.data_offset`` and ``data`` (length n).

    Attributes
    ----------
    data : ndarray, shape (n,)
        Filled in place by :meth:`decode`.
    data_offset : int
        ``layout.data_offset`` of the last decoded message.
    """

    def __init__(self, n: int) -> None:
        self.n = int(n)
        self.data = np.zeros(self.n)
        self.data_offset = 0
        self._prefix: bytes | None = None  # the layout dimensions, as bytes
        self._size = 0
        self._offset_at = self._data_at = 0

    def decode(self, data: bytes) -> bool:
        """Read ``data_offset`` and the values; False if not a MultiArray of ``n`` doubles."""
        prefix = self._prefix
        if (prefix is None or len(data) != self._size or data[1] != 1 or data[0] != 0
                or data[4:4 + len(prefix)] != prefix
                or _U32.unpack_from(data, self._offset_at + 4)[0] != self.n):
            if not self._parse(data):
                return False
        (self.data_offset,) = _U32.unpack_from(data, self._offset_at)
        self.data[:] = np.frombuffer(data, np.float64, self.n, self._data_at)
        return True

    def _parse(self, data: bytes) -> bool:
        found = _float64_array_layout(data)
        if found is None or found[1] != self.n:
            return False
        self._offset_at, _, self._data_at = found
        self._size = len(data)
        self._prefix = bytes(data[4:self._offset_at])
        return True


class Float64ArrayEncoder:
    """``std_msgs/Float64MultiArray`` with fixed layout dimensions → its CDR bytes, in place.

    The bytes of ``template`` (serialised once by rclpy) are kept; per message only
    ``layout.data_offset`` and the values change, written straight into that buffer, and
    :meth:`payload` hands the bytes to ``Publisher.publish`` (rclpy's ``publish_raw``: no
    message conversion).

    Attributes
    ----------
    values : ndarray, shape (n,)
        Writable float64 view of the ``data`` field in the buffer.
    """

    def __init__(self, template) -> None:
        from rclpy.serialization import serialize_message

        raw = serialize_message(template)
        layout = Float64ArrayDecoder(len(template.data))
        if not layout.decode(raw):  # pragma: no cover - rclpy's own bytes
            raise ValueError("cannot lay out this Float64MultiArray")
        self._buf = bytearray(raw)
        self._offset_at = layout._offset_at
        self.values = np.frombuffer(self._buf, np.float64, layout.n, layout._data_at)

    def set_data_offset(self, value: int) -> None:
        """Write ``layout.data_offset`` (uint32)."""
        _U32.pack_into(self._buf, self._offset_at, value)

    def payload(self) -> bytes:
        """The message's CDR bytes as they are now (a copy)."""
        return bytes(self._buf)


def _set_stamp(buf: bytearray, offset: int, t_ns: int) -> None:
    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    _STAMP.pack_into(buf, offset, sec, nanosec)


class JointStateEncoder:
    """``sensor_msgs/JointState`` with fixed names (and frame) → its CDR bytes, in place.

    Attributes
    ----------
    position, velocity, effort : ndarray, shape (n,)
        Writable float64 views of the three arrays in the buffer (message order).
    """

    def __init__(self, template) -> None:
        from rclpy.serialization import serialize_message

        raw = serialize_message(template)
        layout = JointStateDecoder(list(template.name))
        if not layout._parse(raw) or layout._efforts != len(template.name):  # pragma: no cover
            raise ValueError("a JointState template needs names, positions, velocities and "
                             "efforts of one length")
        self._buf = bytearray(raw)
        size, m, pos, vel = (int(v) for v in layout._layout[:4])
        self.position = np.frombuffer(self._buf, np.float64, m, pos)
        self.velocity = np.frombuffer(self._buf, np.float64, m, vel)
        self.effort = np.frombuffer(self._buf, np.float64, m, layout._effort_at)

    def set_stamp_ns(self, t_ns: int) -> None:
        """Write ``header.stamp`` (integer nanoseconds)."""
        _set_stamp(self._buf, 4, t_ns)

    def payload(self) -> bytes:
        """The message's CDR bytes as they are now (a copy)."""
        return bytes(self._buf)


class ClockEncoder:
    """``rosgraph_msgs/Clock`` → its CDR bytes (the 12 bytes of one stamp)."""

    def __init__(self) -> None:
        from rclpy.serialization import serialize_message
        from rosgraph_msgs.msg import Clock

        self._buf = bytearray(serialize_message(Clock()))

    def payload(self, t_ns: int) -> bytes:
        """The bytes of ``Clock(clock = t_ns)``."""
        _set_stamp(self._buf, 4, t_ns)
        return bytes(self._buf)
