"""The package metadata that colcon and ``ros2 run`` rely on is consistent."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from catkin_pkg.package import parse_package

ROOT = Path(__file__).resolve().parent.parent


def test_package_xml_is_valid_ament_python():
    pkg = parse_package(str(ROOT / "package.xml"))  # raises on an invalid file or e-mail
    assert pkg.name == "aac_ros"
    assert pkg.package_format == 3
    assert [e.content for e in pkg.exports if e.tagname == "build_type"] == ["ament_python"]
    assert {d.name for d in pkg.exec_depends} >= {"rclpy", "sensor_msgs", "std_msgs",
                                                   "trajectory_msgs", "diagnostic_msgs"}


def test_setup_declares_every_node_executable_and_index_marker():
    setup_py = (ROOT / "setup.py").read_text()
    from aac_ros.cli import NODES

    declared = set(re.search(r"EXECUTABLES = \(([^)]*)\)", setup_py).group(1).replace('"', "")
                   .replace(" ", "").split(","))
    assert declared - {""} == set(NODES)
    assert (ROOT / "resource" / "aac_ros").is_file()
    cfg = (ROOT / "setup.cfg").read_text()
    assert "install_scripts=$base/lib/aac_ros" in cfg and "script_dir=$base/lib/aac_ros" in cfg


def test_cli_help_lists_commands_and_unknown_command_fails():
    ok = subprocess.run([sys.executable, "-m", "aac_ros.cli", "--help"],
                        capture_output=True, text=True)
    assert ok.returncode == 0 and "bench plan" in ok.stdout and "run EXE" in ok.stdout
    bad = subprocess.run([sys.executable, "-m", "aac_ros.cli", "frobnicate"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "unknown command" in bad.stderr and "Traceback" not in bad.stderr
