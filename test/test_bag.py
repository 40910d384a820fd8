"""Bag writer, reader, repair and ``aac-ros bag`` CLI, checked with independent readers.

Messages are serialised with ``rosbags`` (not rclpy: ``serialize_message`` pads JointState
with bytes rosbags rejects, see DESIGN §8), written with :class:`aac_ros.bag.BagWriter`, and
read back with ``rosbags.rosbag2.Reader`` and the ``mcap`` library's own reader.
"""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from aac_ros.bag import BagWriter, format_info, open_bag, read_messages, repair
from aac_ros.bag import schema
from aac_ros.bag.cli import info_main, main as bag_main, repair_main
from aac_ros.bag.writer import header_stamp_ns
from aac_ros.errors import UserError
from aac_ros.topics import COMMANDS, JOINT_STATES, POLICY

JAZZY = get_typestore(Stores.ROS2_JAZZY)
JS = "sensor_msgs/msg/JointState"
FMA = "std_msgs/msg/Float64MultiArray"
RECORD_OVERHEAD = 31  # MCAP Message record: opcode 1, length 8, channel 2, seq 4, 2 × time 8


def joint_state_cdr(i: int) -> bytes:
    """A JointState with content depending on i, serialised by rosbags (independent CDR)."""
    t = JAZZY.types
    msg = t[JS](header=t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=10 + i // 1000, nanosec=(i % 1000) * 1000),
        frame_id="base"), name=["shoulder", "elbow"],
        position=np.array([0.001 * i, -0.5 * i]), velocity=np.array([float(i), 2.0]),
        effort=np.array([], dtype=np.float64))
    return bytes(JAZZY.serialize_cdr(msg, JS))


def array_cdr(values: list[float]) -> bytes:
    t = JAZZY.types
    msg = t[FMA](layout=t["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
                 data=np.array(values, dtype=np.float64))
    return bytes(JAZZY.serialize_cdr(msg, FMA))


QOS_RELIABLE = [{"history": "keep_last", "depth": 10, "reliability": "reliable",
                 "durability": "volatile"}]
QOS_LATCHED = [{"history": "keep_last", "depth": 1, "reliability": "reliable",
                "durability": "transient_local"}]


def make_bag(path: Path, n: int = 300, chunk_size: int = 4096) -> list[tuple[str, bytes, int]]:
    """Write a bag of n JointStates (1 kHz log times) + an array every 10th + one latched."""
    written: list[tuple[str, bytes, int]] = []
    with BagWriter(path, chunk_size=chunk_size) as w:
        w.add_topic(JOINT_STATES, JS, QOS_RELIABLE)
        w.add_topic(POLICY, FMA, QOS_LATCHED)
        w.add_topic(COMMANDS, "std_msgs/Float64MultiArray")
        data = array_cdr([1.0, 2.0, 3.0])
        w.write(POLICY, data, 5_000_000_000)
        written.append((POLICY, data, 5_000_000_000))
        for i in range(n):
            t = 5_000_000_000 + 1_000_000 * (i + 1)
            data = joint_state_cdr(i)
            w.write(JOINT_STATES, data, t)
            written.append((JOINT_STATES, data, t))
            if i % 10 == 0:
                data = array_cdr([float(i), -float(i)])
                w.write(COMMANDS, data, t)
                written.append((COMMANDS, data, t))
    return written


def rosbags_read(path: Path) -> list[tuple[str, bytes, int]]:
    """Read a bag with rosbags, deserialising every message with the bag's own schemas."""
    store = get_typestore(Stores.EMPTY)
    out = []
    with Reader(path) as reader:
        for conn in reader.connections:
            store.register(get_types_from_msg(conn.msgdef.data, conn.msgtype))
        for conn, stamp, data in reader.messages():
            store.deserialize_cdr(data, conn.msgtype)  # raises on any size mismatch
            out.append((conn.topic, bytes(data), stamp))
    return out


# -- schemas ----------------------------------------------------------------------------------
@pytest.mark.parametrize("type_name", [
    JS, FMA, "trajectory_msgs/msg/JointTrajectory", "diagnostic_msgs/msg/DiagnosticArray",
    "rosgraph_msgs/msg/Clock", "rcl_interfaces/msg/Log", "geometry_msgs/msg/PointStamped"])
def test_concatenated_definition_matches_rosbags_builtin_types(type_name: str) -> None:
    text = schema.message_definition(type_name)
    parsed = get_types_from_msg(text, type_name)
    # every parsed type equals rosbags' own (independently shipped) Jazzy definition
    for name, (consts, fields) in parsed.items():
        ref_consts, ref_fields = JAZZY.fielddefs[name]
        assert [f[0] for f in fields] == [f[0] for f in ref_fields], name
        assert {c[0] for c in consts} == {c[0] for c in ref_consts}, name
    # and the dependency closure is complete: rosbags can build a store from it alone
    store = get_typestore(Stores.EMPTY)
    store.register(parsed)
    assert store.hash_rihs01(type_name) == JAZZY.hash_rihs01(type_name)
    assert schema.type_description_hash(type_name) == JAZZY.hash_rihs01(type_name)


def test_joint_state_definition_layout() -> None:
    text = schema.message_definition(JS)
    assert text.startswith(schema.msg_text(JS))
    blocks = text.split("\n" + "=" * 80 + "\n")
    assert [b.splitlines()[0] for b in blocks[1:]] == [
        "MSG: std_msgs/Header", "MSG: builtin_interfaces/Time"]
    assert set(get_types_from_msg(text, JS)) == {
        JS, "std_msgs/msg/Header", "builtin_interfaces/msg/Time"}


def test_schema_errors() -> None:
    with pytest.raises(UserError, match="not a ROS message type"):
        schema.message_definition("JointState")
    with pytest.raises(UserError, match="no_such_pkg"):
        schema.message_definition("no_such_pkg/msg/Foo")


def test_header_stamp() -> None:
    data = joint_state_cdr(1234)
    assert header_stamp_ns(data) == 11 * 10**9 + 234_000
    assert header_stamp_ns(b"\x00\x01\x00\x00") is None


# -- writer -> independent readers ----------------------------------------------------------
def test_writer_roundtrip_rosbags_and_mcap(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    written = make_bag(bag, n=300)
    got = rosbags_read(bag)
    assert sorted(got, key=lambda x: (x[2], x[0])) == sorted(written, key=lambda x: (x[2], x[0]))
    # contents survive deserialisation
    store = get_typestore(Stores.EMPTY)
    with Reader(bag) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert {c.topic: c.msgcount for c in reader.connections} == {
            JOINT_STATES: 300, POLICY: 1, COMMANDS: 30}
        for conn in reader.connections:
            store.register(get_types_from_msg(conn.msgdef.data, conn.msgtype))
        qos = conns[POLICY].ext.offered_qos_profiles
        assert qos[0].durability.name == "TRANSIENT_LOCAL" and qos[0].depth == 1
        positions = [store.deserialize_cdr(d, JS).position[1]
                     for c, _, d in reader.messages(connections=[conns[JOINT_STATES]])]
    assert positions == [-0.5 * i for i in range(300)]
    # the mcap library's reader: profile, encodings, times
    with open(bag / "bag_0.mcap", "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        assert summary.statistics.message_count == len(written)
        assert len(summary.chunk_indexes) > 3  # small chunks: many of them
        msgs = [(c.topic, m) for _, c, m in reader.iter_messages()]
    js = [m for t, m in msgs if t == JOINT_STATES]
    assert [m.publish_time for m in js] == [header_stamp_ns(joint_state_cdr(i))
                                            for i in range(300)]
    assert [m.log_time for m in js] == [5_000_000_000 + 1_000_000 * (i + 1) for i in range(300)]


def test_metadata_yaml_fields(tmp_path: Path) -> None:
    bag = tmp_path / "run1"
    written = make_bag(bag, n=50)
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["relative_file_paths"] == ["run1_0.mcap"] and info["ros_distro"] == "jazzy"
    assert info["message_count"] == len(written)
    assert info["starting_time"]["nanoseconds_since_epoch"] == 5_000_000_000
    assert info["duration"]["nanoseconds"] == 50 * 1_000_000
    assert info["files"][0]["message_count"] == len(written)
    assert info["compression_format"] == "" and info["compression_mode"] == ""
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    tm = topics[JOINT_STATES]["topic_metadata"]
    assert tm["type"] == JS and tm["serialization_format"] == "cdr"
    assert isinstance(tm["offered_qos_profiles"], str)  # rosbag2 stores a YAML string
    assert yaml.safe_load(tm["offered_qos_profiles"])[0]["reliability"] == "reliable"
    assert tm["type_description_hash"] == JAZZY.hash_rihs01(JS)
    assert topics[COMMANDS]["message_count"] == 5


def test_metadata_exists_while_recording_and_chunks_hit_disk(tmp_path: Path) -> None:
    bag = tmp_path / "live"
    w = BagWriter(bag, chunk_size=2048)
    w.add_topic(JOINT_STATES, JS, QOS_RELIABLE)
    assert (bag / "metadata.yaml").is_file()  # a killed recorder still leaves one
    record = len(joint_state_cdr(0)) + RECORD_OVERHEAD
    n = 400
    for i in range(n):
        w.write(JOINT_STATES, joint_state_cdr(i), 1_000 + i)
    # copy the file as it is on disk now, as if the process had been killed
    killed = tmp_path / "killed"
    shutil.copytree(bag, killed)
    w.close()
    with pytest.raises(UserError, match="truncated"):
        open_bag(killed)
    report = repair(killed)
    assert report.rewritten and not report.intact
    got = rosbags_read(killed)
    assert n - (2048 // record + 1) <= len(got) < n
    assert [d for _, d, _ in got] == [joint_state_cdr(i) for i in range(len(got))]


def test_writer_refuses_existing_bag_and_bad_topic(tmp_path: Path) -> None:
    make_bag(tmp_path / "b", n=5)
    with pytest.raises(UserError, match="already exists"):
        BagWriter(tmp_path / "b")
    with BagWriter(tmp_path / "c") as w:
        with pytest.raises(UserError, match="not added"):
            w.write("/nope", b"\x00\x01\x00\x00", 1)
        w.add_topic("/x", FMA)
        with pytest.raises(UserError, match="already recorded"):
            w.add_topic("/x", JS)
    with pytest.raises(UserError, match="chunk_size"):
        BagWriter(tmp_path / "d", chunk_size=0)


# -- repair -----------------------------------------------------------------------------------
def test_repair_truncations_recover_a_prefix(tmp_path: Path) -> None:
    bag = tmp_path / "orig"
    written = make_bag(bag, n=400, chunk_size=3000)
    size = (bag / "orig_0.mcap").stat().st_size
    previous = -1
    for frac in (0.0, 0.05, 0.2, 0.45, 0.7, 0.95, 0.999):
        cut = max(9, int(size * frac))
        bad = tmp_path / f"cut{cut}"
        shutil.copytree(bag, bad)
        mcap = bad / "orig_0.mcap"
        mcap.write_bytes(mcap.read_bytes()[:cut])
        report = repair(bad)
        assert report.rewritten
        got = rosbags_read(bad)
        assert len(got) == report.message_count >= previous  # more file, more messages
        previous = len(got)
        # recovered = exactly the first messages written, in write order
        assert [(t, d, s) for t, d, s in got] == sorted(written[:len(got)], key=lambda x: x[2])
        info = yaml.safe_load((bad / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        assert info["message_count"] == len(got)
        assert sum(t["message_count"] for t in info["topics_with_message_count"]) == len(got)
        assert {t["topic_metadata"]["name"] for t in info["topics_with_message_count"]} == {
            JOINT_STATES, POLICY, COMMANDS}
        # a second repair finds an intact file and does not touch it
        before = mcap.read_bytes()
        again = repair(bad)
        assert again.intact and not again.rewritten and mcap.read_bytes() == before
    assert previous >= len(written) - 3000 // (len(joint_state_cdr(0)) + RECORD_OVERHEAD) - 1


def test_repair_metadata_only(tmp_path: Path) -> None:
    bag = tmp_path / "m"
    make_bag(bag, n=300, chunk_size=2000)
    mcap = bag / "m_0.mcap"
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    cut = mcap.read_bytes()
    report = repair(bag, rewrite=False)
    assert not report.rewritten and mcap.read_bytes() == cut  # .mcap untouched
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    full = repair(bag)  # now rewrite: the same messages are recovered
    assert full.rewritten and 0 < full.message_count == info["message_count"]
    assert len(rosbags_read(bag)) == info["message_count"]


def test_repair_intact_bag_keeps_file_and_fixes_metadata(tmp_path: Path) -> None:
    bag = tmp_path / "ok"
    written = make_bag(bag, n=30)
    before = (bag / "ok_0.mcap").read_bytes()
    (bag / "metadata.yaml").write_text("garbage: [")
    report = repair(bag)
    assert report.intact and not report.rewritten and report.message_count == len(written)
    assert (bag / "ok_0.mcap").read_bytes() == before
    assert len(rosbags_read(bag)) == len(written)


def test_read_messages_detects_corrupt_chunk(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    make_bag(bag, n=300, chunk_size=2000)
    mcap = bag / "bag_0.mcap"
    data = bytearray(mcap.read_bytes())
    data[len(data) // 2] ^= 0xFF  # flip a byte inside some chunk's payload
    mcap.write_bytes(bytes(data))
    with pytest.raises(UserError, match="corrupt"):
        list(read_messages(bag))


# -- CLI --------------------------------------------------------------------------------------
def _one_line_error(result: subprocess.CompletedProcess[str], name: str) -> None:
    assert result.returncode == 2, result
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and name in lines[0], result.stderr
    assert "Traceback" not in result.stderr


def test_cli_info_and_repair_processes(tmp_path: Path, ros_env: dict[str, str],
                                       python: str) -> None:
    bag = tmp_path / "bag"
    written = make_bag(bag, n=40)
    cmd = [python, "-m", "aac_ros.cli", "bag"]
    ok = subprocess.run(cmd + ["info", str(bag)], env=ros_env, capture_output=True, text=True,
                        timeout=60)
    assert ok.returncode == 0 and f"Messages:          {len(written)}" in ok.stdout
    assert JOINT_STATES in ok.stdout and "40 msgs" in ok.stdout
    truncated = tmp_path / "trunc"
    shutil.copytree(bag, truncated)
    mcap = truncated / "bag_0.mcap"
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    notmcap = tmp_path / "notmcap"
    shutil.copytree(bag, notmcap)
    (notmcap / "bag_0.mcap").write_bytes(b"hello, not a bag at all" * 10)
    for bad, name in ((tmp_path / "missing", "missing"), (truncated, "bag_0.mcap"),
                      (notmcap, "bag_0.mcap")):
        for sub in ("info", "repair"):
            if sub == "repair" and bad == truncated:
                continue
            _one_line_error(subprocess.run(cmd + [sub, str(bad)], env=ros_env,
                                           capture_output=True, text=True, timeout=60), name)
    fixed = subprocess.run(cmd + ["repair", str(truncated)], env=ros_env, capture_output=True,
                           text=True, timeout=60)
    assert fixed.returncode == 0 and "damaged" in fixed.stdout and "rewritten" in fixed.stdout
    assert 0 < len(rosbags_read(truncated)) < len(written)


def test_cli_functions_in_process(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert info_main([str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert repair_main([str(tmp_path / "nope")]) == 2
    written = make_bag(tmp_path / "b", n=3)
    assert bag_main(["info", str(tmp_path / "b")]) == 0
    assert f"Messages:          {len(written)}\n" in capsys.readouterr().out
    assert bag_main(["frobnicate"]) == 2


def test_losses_in_metadata_printed_by_info_and_stack(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from aac_ros.bag.writer import LOST_KEY
    from aac_ros.stack import report_losses

    with BagWriter(tmp_path / "b", custom_data={
            LOST_KEY: '{"/joint_states": 3, "/clock": 0}'}) as w:
        w.add_topic(JOINT_STATES, JS, QOS_RELIABLE)
        w.write(JOINT_STATES, joint_state_cdr(0), 1)
    assert "Known lost:        3 (/joint_states: 3)" in format_info(open_bag(tmp_path / "b"))
    report_losses("aac-ros up", tmp_path / "b")
    assert ("aac-ros up: recorder: messages known lost: 3 (/joint_states: 3)"
            in capsys.readouterr().err)
    make_bag(tmp_path / "plain", n=3)  # not from the recorder: nothing said
    assert "Known lost" not in format_info(open_bag(tmp_path / "plain"))
    report_losses("aac-ros up", tmp_path / "plain")
    assert capsys.readouterr() == ("", "")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
