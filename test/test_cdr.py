"""The raw CDR decoders and the command encoder (aac_ros/cdr.py) against rclpy's own
serialisation of real messages."""
from __future__ import annotations

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from aac_ros.cdr import (ClockEncoder, Float64ArrayDecoder, Float64ArrayEncoder,
                         JointStateDecoder, JointStateEncoder, float64_array_values)


def _padding_zeroed(raw: bytes, kind: str) -> bytes:
    """``raw`` with its alignment padding (and trailing bytes) zeroed: rclpy does not clear
    padding, so its bytes there are whatever the heap held (two serialisations of the same
    message can differ only there). ``kind``: "multiarray" or "joint_state"."""
    b = bytearray(raw)

    def pad(o: int, k: int) -> int:
        end = 4 + (o - 4 + k - 1) // k * k
        b[o:end] = bytes(end - o)
        return end

    def u32(o: int) -> int:
        return int.from_bytes(b[o:o + 4], "little")

    def string(o: int) -> int:
        o = pad(o, 4)
        return o + 4 + u32(o)

    def doubles(o: int) -> int:
        o = pad(o, 4)
        count, o = u32(o), o + 4
        return (pad(o, 8) if count else o) + 8 * count

    if kind == "multiarray":
        o = 8
        for _ in range(u32(4)):
            o = pad(string(o), 4) + 8      # label, size, stride
        o = doubles(pad(o, 4) + 4)         # data_offset, data
    else:
        o = string(12)                     # stamp, frame_id
        o = pad(o, 4)
        count, o = u32(o), o + 4
        for _ in range(count):
            o = string(o)
        for _ in range(3):                 # position, velocity, effort
            o = doubles(o)
    b[o:] = bytes(len(b) - o)
    return bytes(b)


def _joint_state(names, frame="", sec=12, nsec=345_678_901, effort=True, seed=0):
    rng = np.random.default_rng(seed)
    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = sec, nsec
    m.header.frame_id = frame
    m.name = list(names)
    m.position = rng.normal(size=len(names)).tolist()
    m.velocity = rng.normal(size=len(names)).tolist()
    m.effort = rng.normal(size=len(names)).tolist() if effort else []
    return m


# name and frame lengths that move the float arrays across every 8-byte alignment
@pytest.mark.parametrize("names, frame", [
    (["a"], ""), (["ab", "c"], "b"), (["shoulder", "elbow", "w"], "base_link"),
    ([f"joint_{i}" for i in range(7)], "xyz"), (["x" * 13, "y" * 6, "z"], "fr"),
])
@pytest.mark.parametrize("effort", [True, False])
def test_joint_state_decoder_equals_rclpy(names, frame, effort):
    dec = JointStateDecoder(list(reversed(names)))  # another order than the message's
    for seed in range(3):  # first call parses, the next ones take the cached fast path
        m = _joint_state(names, frame, sec=10 + seed, effort=effort, seed=seed)
        assert dec.decode(serialize_message(m))
        assert dec.stamp_ns == (10 + seed) * 1_000_000_000 + 345_678_901
        assert (dec.sec, dec.nanosec) == (10 + seed, 345_678_901)
        np.testing.assert_array_equal(dec.q, list(reversed(m.position)))
        np.testing.assert_array_equal(dec.v, list(reversed(m.velocity)))
    assert dec.names == names


def test_joint_state_decoder_reads_a_negative_stamp():
    dec = JointStateDecoder(["a"])
    for sec in (5, -3):        # the second message takes the compiled path
        assert dec.decode(serialize_message(_joint_state(["a"], sec=sec, nsec=7)))
        assert dec.stamp_ns == sec * 1_000_000_000 + 7 and (dec.sec, dec.nanosec) == (sec, 7)


def test_joint_state_decoder_follows_a_change_and_refuses_bad_bytes():
    dec = JointStateDecoder(["b", "a"])
    assert dec.decode(serialize_message(_joint_state(["a", "b"])))
    m = _joint_state(["b", "a", "c"], frame="other", seed=5)  # new names and frame: re-parse
    assert dec.decode(serialize_message(m))
    np.testing.assert_array_equal(dec.q, m.position[:2])
    q_before = dec.q.copy()
    raw = serialize_message(m)
    for bad in (raw[:-9], b"\x00\x00" + raw[2:], raw[:10],
                serialize_message(_joint_state(["a"])),  # joint b missing
                serialize_message(_joint_state(["a", "b", "a"])),  # which a is meant?
                serialize_message(_joint_state(["b", "a", "b"])),
                serialize_message(JointState(name=["a", "b"], position=[1.0, 2.0],
                                             velocity=[1.0]))):  # lengths differ
        assert not dec.decode(bad)
        np.testing.assert_array_equal(dec.q, q_before)  # nothing changed


@pytest.mark.parametrize("labels", [[], ["joint"], ["a", "bcdef"]])
@pytest.mark.parametrize("n", [1, 6, 7])
def test_float64_array_decoder_equals_rclpy(labels, n):
    dec = Float64ArrayDecoder(n)
    rng = np.random.default_rng(n)
    for offset in (0, 123_456, 2**32 - 1):
        m = Float64MultiArray()
        m.layout.dim = [MultiArrayDimension(label=lab, size=n, stride=n) for lab in labels]
        m.layout.data_offset = offset
        m.data = rng.normal(size=n).tolist()
        assert dec.decode(serialize_message(m))
        assert dec.data_offset == offset
        np.testing.assert_array_equal(dec.data, m.data)
    wrong = Float64MultiArray(data=[1.0] * (n + 1))
    assert not dec.decode(serialize_message(wrong))
    assert not dec.decode(serialize_message(m)[:-8])


def test_padding_zeroed_keeps_every_value_byte():
    """The helper above zeroes padding only: the message still decodes to the same values."""
    m = Float64MultiArray()
    m.layout.dim = [MultiArrayDimension(label=lab, size=3, stride=3) for lab in ("a", "bcdef")]
    m.layout.data_offset = 2**32 - 1
    m.data = [1.5, -2.0, 3.25]
    back = deserialize_message(_padding_zeroed(serialize_message(m), "multiarray"),
                               Float64MultiArray)
    assert back == m
    js = _joint_state(["x" * 13, "y" * 6, "z"], "fr", seed=3)
    assert deserialize_message(_padding_zeroed(serialize_message(js), "joint_state"),
                               JointState) == js


@pytest.mark.parametrize("labels", [[], ["step"], ["a", "bcdef", "gh"]])
@pytest.mark.parametrize("n", [0, 1, 5, 1000])
def test_float64_array_values_view_what_rclpy_reads(labels, n):
    m = Float64MultiArray()
    m.layout.dim = [MultiArrayDimension(label=lab, size=n, stride=n) for lab in labels]
    m.layout.data_offset = 15
    m.data = np.random.default_rng(n).normal(size=n).tolist()
    raw = serialize_message(m)
    values = float64_array_values(raw)
    np.testing.assert_array_equal(values, deserialize_message(raw, Float64MultiArray).data)
    assert values.base is not None and not values.flags.writeable  # a view of the bytes
    for bad in ([raw[:-8]] if n else []) + [b"\x00\x00" + raw[2:], raw[:6]]:
        assert float64_array_values(bad) is None


@pytest.mark.parametrize("labels", [[], ["joint"], ["a", "bcdef"]])
@pytest.mark.parametrize("n", [1, 7])
def test_float64_array_encoder_equals_rclpy(labels, n):
    template = Float64MultiArray()
    template.layout.dim = [MultiArrayDimension(label=lb, size=n, stride=n) for lb in labels]
    template.data = [0.0] * n
    enc = Float64ArrayEncoder(template)
    rng = np.random.default_rng(n)
    for key in (0, 123_456, 2 ** 32 - 1):
        values = rng.normal(size=n)
        enc.values[:] = values
        enc.set_data_offset(key)
        m = Float64MultiArray()
        m.layout.dim = template.layout.dim
        m.layout.data_offset = key
        m.data = values.tolist()
        assert (_padding_zeroed(enc.payload(), "multiarray")   # byte for byte (but for
                == _padding_zeroed(serialize_message(m), "multiarray"))  # rclpy's padding)
        back = deserialize_message(enc.payload(), Float64MultiArray)
        assert back.layout.data_offset == key and list(back.data) == values.tolist()


@pytest.mark.parametrize("names, frame", [(["a"], ""), ([f"joint_{i}" for i in range(7)], "xyz"),
                                          (["x" * 13, "y" * 6, "z"], "fr")])
def test_joint_state_encoder_equals_rclpy(names, frame):
    template = _joint_state(names, frame)
    enc = JointStateEncoder(template)
    for seed, t_ns in enumerate((0, 12_345_678_901, -3 * 10 ** 9 + 7)):
        m = _joint_state(names, frame, seed=seed + 1)
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(t_ns, 1_000_000_000)
        enc.set_stamp_ns(t_ns)
        enc.position[:] = m.position
        enc.velocity[:] = m.velocity
        enc.effort[:] = m.effort
        assert (_padding_zeroed(enc.payload(), "joint_state")  # byte for byte (but for
                == _padding_zeroed(serialize_message(m), "joint_state"))  # rclpy's padding)


def test_clock_encoder_equals_rclpy():
    from rosgraph_msgs.msg import Clock

    enc = ClockEncoder()
    for t_ns in (0, 1, 10 ** 9 + 5, 86_400 * 10 ** 9 + 999_999_999):
        m = Clock()
        m.clock.sec, m.clock.nanosec = divmod(t_ns, 1_000_000_000)
        assert enc.payload(t_ns) == serialize_message(m)


def test_joint_state_view_refuses_a_joint_named_twice():
    from aac_ros.nodes.common import JointStateView

    view = JointStateView(["b", "a"])
    good = _joint_state(["a", "b"])
    assert view.read(good) and view.bad == 0
    assert not view.read(_joint_state(["a", "b", "a"], seed=2)) and view.bad == 1
    assert view.read(good)
