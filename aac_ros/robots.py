"""Arms the demo runs besides the package's human arm: URDFs from ``example-robot-data``.

Each entry names the URDF inside example-robot-data's ``robots/`` directory, the joints to
lock (a gripper's fingers), a home posture inside the joint limits and a joint-space move out
and back, so that ``aac-ros demo --robot NAME`` runs the whole stack on that arm.
"""
from __future__ import annotations

import glob
import sys
from dataclasses import dataclass
from pathlib import Path

from aac_ros.errors import UserError


@dataclass(frozen=True)
class Robot:
    """One demo arm (angles in rad, joint order of the URDF)."""

    urdf: str                       # path inside example-robot-data's robots/
    locked: tuple[str, ...]         # joints left out of the model (fixed at 0)
    home: tuple[float, ...]         # start posture
    offset: tuple[float, ...]       # the demo's move: home + offset, then back home


ROBOTS: dict[str, Robot] = {
    "panda": Robot("panda_description/urdf/panda.urdf",
                   ("panda_finger_joint1", "panda_finger_joint2"),
                   (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785),
                   (0.5, 0.3, -0.4, 0.4, 0.5, -0.3, 0.6)),
    "ur5": Robot("ur_description/urdf/ur5_robot.urdf", (),
                 (0.0, -1.571, 1.571, -1.571, -1.571, 0.0),
                 (0.6, 0.4, -0.5, 0.5, 0.5, 0.6)),
}
NAMES = ("human", *ROBOTS)


def robots_dir() -> Path:
    """example-robot-data's ``robots/`` directory (pip wheel or /opt/openrobots)."""
    patterns = [str(Path(sys.prefix) / "lib" / "python*" / "site-packages" / "cmeel.prefix"
                    / "share" / "example-robot-data" / "robots"),
                "/opt/openrobots/share/example-robot-data/robots"]
    for pattern in patterns:
        hits = sorted(glob.glob(pattern))
        if hits:
            return Path(hits[0])
    raise UserError("example-robot-data is not installed (pip install example-robot-data)")


def robot(name: str) -> tuple[Robot, Path]:
    """The entry and its URDF path; :class:`UserError` for an unknown name or a missing file."""
    if name not in ROBOTS:
        raise UserError(f"unknown robot {name!r} (choose from {', '.join(NAMES)})")
    entry = ROBOTS[name]
    path = robots_dir() / entry.urdf
    if not path.is_file():
        raise UserError(f"{path} is missing (example-robot-data too old?)")
    return entry, path


def demo_goals(entry: Robot) -> list[dict]:
    """The demo's two joint-space moves (goal dicts of :func:`aac_ros.core.goal.parse_goals`)."""
    out = [h + d for h, d in zip(entry.home, entry.offset)]
    return [
        {"id": "out", "start_delay": 0.3, "settle": 0.3,
         "points": [{"time": 1.0, "positions": out}]},
        {"id": "home", "start_delay": 0.3, "settle": 0.3,
         "points": [{"time": 0.8, "positions": list(entry.home)}]},
    ]
