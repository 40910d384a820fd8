"""Faults while writing or repairing bags: a full disk, an unwritable path, malformed files.

A full disk is a tiny tmpfs (mounted here, so the tests need root; they are skipped
otherwise). Every fault must give one line on stderr and a non-zero exit code, and what was
written must stay readable by the independent readers ``rosbags`` and ``mcap``.
"""
from __future__ import annotations

import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader

from aac_ros.bag import BagWriter, read_messages
from aac_ros.errors import UserError
from aac_ros.topics import JOINT_STATES
from test_bag import JS, QOS_RELIABLE, joint_state_cdr, make_bag, rosbags_read
from test_recorder_replay import FLOOD, _start, _stop, _wait_line


@pytest.fixture
def tiny_disk(tmp_path: Path):
    """A 300 KiB tmpfs, unmounted afterwards."""
    mnt = tmp_path / f"tiny_{uuid.uuid4().hex[:6]}"
    mnt.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(mnt)],
                         capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {res.stderr.strip() or res.returncode}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _mcap_count(path: Path) -> int:
    with open(path, "rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages())


def _no_temp_files(bag: Path) -> None:
    left = [p.name for p in bag.iterdir() if p.name.endswith((".tmp", ".repair-tmp"))]
    assert not left, left


def _one_line(res: subprocess.CompletedProcess[str], *needles: str) -> None:
    assert res.returncode != 0, res
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert "Traceback" not in res.stderr
    for needle in needles:
        assert needle in lines[0], res.stderr


def test_writer_full_disk_ends_bag_at_last_complete_chunk(tiny_disk: Path) -> None:
    bag = tiny_disk / "bag"
    w = BagWriter(bag, chunk_size=4096)
    w.add_topic(JOINT_STATES, JS, QOS_RELIABLE)
    written = 0
    with pytest.raises(UserError) as err:
        for i in range(100_000):
            w.write(JOINT_STATES, joint_state_cdr(i), 1_000 + i)
            written += 1
    text = str(err.value)
    assert "No space left on device" in text and "\n" not in text
    assert "last complete chunk" in text
    assert w.closed
    got = rosbags_read(bag)
    record = len(joint_state_cdr(0)) + 31
    # the write that failed may have completed the chunk holding its own message
    assert written - 4096 // record - 1 <= len(got) <= written + 1
    assert [d for _, d, _ in got] == [joint_state_cdr(i) for i in range(len(got))]
    assert _mcap_count(bag / "bag_0.mcap") == len(got)
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["message_count"] == len(got)
    assert info["topics_with_message_count"][0]["message_count"] == len(got)
    _no_temp_files(bag)


def test_recorder_full_disk_one_line_error_readable_bag(tiny_disk: Path, tmp_path: Path,
                                                        ros_env: dict[str, str],
                                                        python: str) -> None:
    script = tmp_path / "flood.py"
    script.write_text(FLOOD)
    pub = _start([python, str(script)], ros_env)
    bag = tiny_disk / "rec"
    try:
        _wait_line(pub, "ready")
        rec = subprocess.run(
            [python, "-m", "aac_ros.cli", "run", "recorder", "--ros-args", "-p",
             f"bag_path:={bag}", "-p", "topics:=['/flood']", "-p", "chunk_size:=4096",
             "-p", "diagnostics_period:=0.0"],
            env=ros_env, capture_output=True, text=True, timeout=120)
    finally:
        _stop(pub)
    assert rec.returncode == 2, rec.stderr
    errors = [line for line in rec.stderr.splitlines() if "error" in line.lower()]
    assert len(errors) == 1 and "No space left on device" in errors[0], rec.stderr
    assert errors[0].startswith("recorder: error: ") and "Traceback" not in rec.stderr
    got = rosbags_read(bag)
    assert len(got) > 100 and _mcap_count(bag / "rec_0.mcap") == len(got)
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["message_count"] == len(got)
    _no_temp_files(bag)


def test_recorder_unwritable_bag_path(tmp_path: Path, ros_env: dict[str, str],
                                      python: str) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    res = subprocess.run(
        [python, "-m", "aac_ros.cli", "run", "recorder", "--ros-args", "-p",
         f"bag_path:={blocker / 'bag'}"], env=ros_env, capture_output=True, text=True,
        timeout=120)
    _one_line(res, "recorder: error:", str(blocker / "bag"))
    assert res.returncode == 2


def test_repair_full_disk_one_line_error_no_temp_file(tiny_disk: Path, tmp_path: Path,
                                                      ros_env: dict[str, str],
                                                      python: str) -> None:
    src = tmp_path / "big"
    make_bag(src, n=1200, chunk_size=4096)
    bag = tiny_disk / "big"
    shutil.copytree(src, bag)
    mcap = bag / "big_0.mcap"
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size - 100])  # killed: no footer
    assert mcap.stat().st_size > 150_000  # the copy repair writes cannot fit
    before = mcap.read_bytes()
    res = subprocess.run([python, "-m", "aac_ros.cli", "bag", "repair", str(bag)],
                         env=ros_env, capture_output=True, text=True, timeout=120)
    _one_line(res, "No space left on device")
    assert res.returncode == 2
    _no_temp_files(bag)
    assert mcap.read_bytes() == before  # the original is untouched


@pytest.mark.parametrize("content", ["[" * 50_000, "{a: " * 20_000, "- - - [x\n", "\x00\xff"])
def test_malformed_metadata_one_line_error(content: str, tmp_path: Path,
                                           ros_env: dict[str, str], python: str) -> None:
    bag = tmp_path / "bag"
    written = make_bag(bag, n=20)
    (bag / "metadata.yaml").write_text(content, encoding="utf-8", errors="surrogateescape")
    with pytest.raises(UserError, match="metadata.yaml"):
        list(read_messages(bag))
    info = subprocess.run([python, "-m", "aac_ros.cli", "bag", "info", str(bag)], env=ros_env,
                          capture_output=True, text=True, timeout=60)
    _one_line(info, "metadata.yaml")
    # repair rebuilds a broken metadata.yaml from the MCAP file
    fixed = subprocess.run([python, "-m", "aac_ros.cli", "bag", "repair", str(bag)],
                           env=ros_env, capture_output=True, text=True, timeout=60)
    assert fixed.returncode == 0, fixed.stderr
    assert len(rosbags_read(bag)) == len(written)


def test_malformed_mcap_one_line_error(tmp_path: Path, ros_env: dict[str, str],
                                       python: str) -> None:
    bag = tmp_path / "bag"
    make_bag(bag, n=20)
    mcap = bag / "bag_0.mcap"
    raw = mcap.read_bytes()
    mcap.write_bytes(raw[:8] + bytes(range(256)) * 20 + raw[-37:])  # magic, garbage, footer
    for sub in ("info", "repair"):
        res = subprocess.run([python, "-m", "aac_ros.cli", "bag", sub, str(bag)], env=ros_env,
                             capture_output=True, text=True, timeout=60)
        if res.returncode == 0:  # repair may keep nothing but must then leave a valid bag
            assert sub == "repair" and rosbags_read(bag) == []
            continue
        _one_line(res, "bag_0.mcap")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
