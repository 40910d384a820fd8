"""Locating the package's data files (config/) in a colcon install, a pip install or a checkout."""
from __future__ import annotations

import os
import sys
from pathlib import Path

PACKAGE = "aac_ros"


def _candidates() -> list[Path]:
    dirs: list[Path] = []
    try:  # colcon install / ROS machine: <prefix>/share/aac_ros/config
        from ament_index_python.packages import get_package_share_directory

        dirs.append(Path(get_package_share_directory(PACKAGE)) / "config")
    except Exception:  # noqa: BLE001 - not installed through the ament index
        pass
    dirs.append(Path(__file__).resolve().parent.parent / "config")  # source checkout / -e install
    dirs.append(Path(sys.prefix) / "share" / PACKAGE / "config")  # pip install .
    return dirs


def config_dir() -> Path:
    """Directory holding the package's config files (URDF, parameter YAML, task definitions)."""
    override = os.environ.get("AAC_ROS_CONFIG_DIR")
    if override:
        return Path(override)
    for d in _candidates():
        if d.is_dir():
            return d
    raise FileNotFoundError("aac_ros: cannot find the config/ directory of the package")


def config_path(name: str) -> Path:
    """Path of one file in :func:`config_dir` (e.g. ``human_arm.urdf``)."""
    return config_dir() / name


def ensure_ament_prefix() -> None:
    """Make rclpy's type support find the message packages of a pip (wheel) ROS install.

    The ROS wheels install the ament index under ``sys.prefix/share/ament_index``; without
    ``AMENT_PREFIX_PATH`` pointing there, ``ament_index_python`` (and ``.msg`` lookup) fail.
    """
    prefix = sys.prefix
    if (Path(prefix) / "share" / "ament_index").is_dir():
        current = os.environ.get("AMENT_PREFIX_PATH", "")
        if prefix not in current.split(os.pathsep):
            os.environ["AMENT_PREFIX_PATH"] = (
                prefix + (os.pathsep + current if current else ""))
