"""Model files are validated: physically invalid URDFs give one error naming the link or joint.

Each bad-URDF class is checked on :meth:`ArmModel.from_urdf` directly; one of each family at
the start-up of each node that loads a URDF (``sim_arm``, ``controller``, ``planner``; two per
node, run concurrently): exit 2, one line
``<node>: error: ...`` naming the link or joint and the problem, no traceback, nothing printed
by urdfdom. Valid files with legitimately massless parts still load.
"""
from __future__ import annotations

import glob
import subprocess
import sys
import xml.etree.ElementTree as ET
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from aac_ros.core.model import ArmModel
from aac_ros.errors import UserError
from ros_harness import assert_one_line_error, run_cli

INERTIA = '<inertia ixx="{i}" ixy="0" ixz="0" iyy="{i}" iyz="0" izz="{i}"/>'
BOB = ('<inertial><origin xyz="0 0 -0.5"/><mass value="2.0"/>'
       + INERTIA.format(i=0.01) + '</inertial>')
LIMIT = '<limit lower="-1" upper="1" effort="5" velocity="3"/>'


def _urdf(bob: str = BOB, limit: str = LIMIT, extra: str = "", jtype: str = "revolute") -> str:
    """A one-joint pendulum ``base -swing-> bob`` plus ``extra`` links and joints."""
    return f"""<?xml version="1.0"?>
<robot name="pendulum">
  <link name="base"/>
  <joint name="swing" type="{jtype}">
    <parent link="base"/><child link="bob"/><axis xyz="0 1 0"/>{limit}
  </joint>
  <link name="bob">{bob}</link>{extra}
</robot>
"""


def _two_joints(mid: str, second_axis: str, tip: str = BOB) -> str:
    """``base -j1(z)-> mid -j2(second_axis)-> tip``, both joints at the origin."""
    return f"""<?xml version="1.0"?>
<robot name="two">
  <link name="base"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="mid"/>
    <axis xyz="0 0 1"/>{LIMIT}</joint>
  <link name="mid">{mid}</link>
  <joint name="j2" type="revolute"><parent link="mid"/><child link="tip"/>
    <axis xyz="{second_axis}"/>{LIMIT}</joint>
  <link name="tip">{tip}</link>
</robot>
"""


def _inertial(mass="2.0", ixx="0.01", iyy="0.01", izz="0.01", ixy="0", xyz="0 0 -0.5") -> str:
    return (f'<inertial><origin xyz="{xyz}"/><mass value="{mass}"/>'
            f'<inertia ixx="{ixx}" ixy="{ixy}" ixz="0" iyy="{iyy}" iyz="0" izz="{izz}"/>'
            '</inertial>')


# name -> (URDF text, words the one-line error must contain)
BAD = {
    "moving_link_without_inertial": (_urdf(bob=""), ["joint 'swing'", "'bob'", "no <inertial>",
                                                     "no mass"]),
    "moving_link_zero_mass_and_inertia": (_urdf(bob=_inertial("0", "0", "0", "0")),
                                          ["joint 'swing'", "'bob'", "no mass"]),
    "massless_subtree_behind_massive_link": (
        _two_joints(mid=BOB, second_axis="1 0 0", tip=""), ["joint 'j2'", "'tip'", "no mass"]),
    "point_mass_on_the_axis": (_urdf(bob=_inertial("2.0", "0", "0", "0", xyz="0 0 0")),
                               ["joint 'swing'", "singular"]),
    "gimbal_with_massless_link_between": (
        _two_joints(mid="", second_axis="0 0 1", tip=_inertial(xyz="0.3 0 0")),
        ["joint 'j2'", "singular"]),
    "negative_mass": (_urdf(bob=_inertial(mass="-2")), ["link 'bob'", "negative"]),
    "nan_mass": (_urdf(bob=_inertial(mass="nan")), ["link 'bob'", "not finite"]),
    "inf_inertia": (_urdf(bob=_inertial(ixx="inf")), ["link 'bob'", "not finite"]),
    "inertia_not_positive_definite": (_urdf(bob=_inertial(ixx="-0.01")),
                                      ["link 'bob'", "not positive definite"]),
    "inertia_violates_triangle_inequality": (
        _urdf(bob=_inertial(ixx="0.001", iyy="0.001", izz="0.01")),
        ["link 'bob'", "triangle inequality"]),
    "inertial_without_mass": (_urdf(bob='<inertial>' + INERTIA.format(i=0.01) + '</inertial>'),
                              ["link 'bob'", "no <mass>"]),
    "lower_above_upper": (_urdf(limit='<limit lower="1" upper="-1" effort="5" velocity="3"/>'),
                          ["joint 'swing'", "lower limit 1 > upper limit -1"]),
    "zero_effort": (_urdf(limit='<limit lower="-1" upper="1" effort="0" velocity="3"/>'),
                    ["joint 'swing'", "effort limit 0", "> 0"]),
    "missing_effort": (_urdf(limit='<limit lower="-1" upper="1" velocity="3"/>'),
                       ["joint 'swing'", "no effort"]),
    "continuous_without_limit": (_urdf(limit="", jtype="continuous"),
                                 ["joint 'swing'", "effort limit is required"]),
    "inf_effort": (_urdf(limit='<limit lower="-1" upper="1" effort="inf" velocity="3"/>'),
                   ["joint 'swing'", "effort", "not finite"]),
    "nan_lower_limit": (_urdf(limit='<limit lower="nan" upper="1" effort="5" velocity="3"/>'),
                        ["joint 'swing'", "lower", "not finite"]),
}


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / f"{name}.urdf"
    p.write_text(text)
    return p


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_urdf_is_one_line_user_error(tmp_path, capfd, case):
    text, needles = BAD[case]
    p = _write(tmp_path, case, text)
    with pytest.raises(UserError) as info:
        ArmModel.from_urdf(p)
    message = str(info.value)
    assert "\n" not in message
    for needle in [str(p), *needles]:
        assert needle in message, f"{needle!r} not in {message!r}"
    out, err = capfd.readouterr()
    assert "Error" not in err and "Error" not in out, err  # urdfdom printed nothing


def test_urdfdom_complaints_become_the_message(tmp_path, capfd):
    """What only urdfdom checks (a joint naming a missing link) is its first complaint, once."""
    p = _write(tmp_path, "dangling", _urdf().replace('<child link="bob"/>',
                                                     '<child link="nowhere"/>'))
    with pytest.raises(UserError, match=r"dangling\.urdf.*does not parse: .*nowhere"):
        ArmModel.from_urdf(p)
    _, err = capfd.readouterr()
    assert "Error" not in err, err


def test_massless_intermediate_links_and_fixed_tools_load(tmp_path):
    """Massless links are legitimate where the subtree they move has inertia: an
    intermediate link between two joints, a tool frame on a fixed joint (with a zero
    ``<inertial>`` or none), as in the Panda's ``panda_link8`` / ``panda_hand_tcp``."""
    tools = """
  <joint name="tool_fixed" type="fixed"><parent link="tip"/><child link="tool"/></joint>
  <link name="tool"><inertial><mass value="0"/>
    <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>
  <joint name="tcp_fixed" type="fixed"><parent link="tool"/><child link="tcp"/></joint>
  <link name="tcp"/>
"""
    text = _two_joints(mid="", second_axis="1 0 0").replace("</robot>", tools + "</robot>")
    m = ArmModel.from_urdf(_write(tmp_path, "massless_mid", text))
    assert m.n == 2 and m.hand_frame == "tcp"
    assert np.linalg.eigvalsh(m.mass_matrix([0.3, 0.4])).min() > 0


def test_point_mass_off_the_axis_loads(tmp_path):
    """A point mass (zero inertia tensor) away from the axis is a valid pendulum."""
    m = ArmModel.from_urdf(_write(tmp_path, "point", _urdf(bob=_inertial("2", "0", "0", "0"))))
    assert m.mass_matrix([0.0])[0, 0] == pytest.approx(2.0 * 0.25)


def test_locked_joints_are_not_checked_for_limits(tmp_path):
    """A locked joint is removed from the model: its limits do not matter."""
    finger = """
  <joint name="finger" type="prismatic"><parent link="bob"/><child link="pad"/>
    <axis xyz="1 0 0"/><limit lower="0.04" upper="0" effort="0" velocity="0.2"/></joint>
  <link name="pad">""" + _inertial("0.01", "1e-6", "1e-6", "1e-6", xyz="0 0 0") + "</link>"
    p = _write(tmp_path, "finger", _urdf(extra=finger))
    with pytest.raises(UserError, match="joint 'finger'"):
        ArmModel.from_urdf(p)
    assert ArmModel.from_urdf(p, locked_joints=["finger"]).n == 1


def test_default_arm_and_example_robots_load():
    """The human arm (small-inertia intermediate shoulder links) and real robots of
    example-robot-data (zero-inertia links on fixed joints) are accepted."""
    assert ArmModel.default().n == 7
    pattern = "lib/python*/site-packages/cmeel.prefix/share/example-robot-data/robots/"
    roots = sorted(glob.glob(str(Path(sys.prefix) / pattern)))
    if not roots:
        pytest.skip("example-robot-data is not installed")
    for rel, n in [("panda_description/urdf/panda.urdf", 7),
                   ("ur_description/urdf/ur5_robot.urdf", 6)]:
        path = Path(roots[0]) / rel
        lock = [j.get("name") for j in ET.parse(path).getroot().findall("joint")
                if j.get("type") == "prismatic"]
        assert ArmModel.from_urdf(path, locked_joints=lock).n == n, rel


# ---------------------------------------------------------------------------- node start-up
NODES = ["sim_arm", "controller", "planner"]
#: One case of each family (massless moving part, singular M(q), bad mass, bad inertia, bad
#: range, bad effort), two per node: every node loads its URDF through the same
#: ``aac_ros.nodes.common.load_model``, the test above covers every case on the model.
STARTUP_CASES = ["moving_link_without_inertial", "zero_effort",
                 "gimbal_with_massless_link_between", "inertia_violates_triangle_inequality",
                 "nan_mass", "lower_above_upper"]


def test_nodes_refuse_bad_urdf_at_startup(tmp_path, ros_env):
    """Bad URDFs at the start-up of each node (run concurrently): exit 2 and one line
    ``<node>: error: ...`` naming the file and the link/joint."""
    assert set(STARTUP_CASES) <= set(BAD)
    jobs = [(NODES[k * len(NODES) // len(STARTUP_CASES)], case,
             _write(tmp_path, case, BAD[case][0])) for k, case in enumerate(STARTUP_CASES)]

    def start(job) -> subprocess.CompletedProcess:
        node, _case, path = job
        return run_cli("run", node, "--ros-args", "-p", f"urdf_path:={path}", env=ros_env,
                       timeout=120)

    with ThreadPoolExecutor(max_workers=3) as pool:
        results = list(pool.map(start, jobs))
    assert {node for node, _, _ in jobs} == set(NODES)
    for (node, case, path), r in zip(jobs, results):
        assert r.returncode == 2, f"{node} / {case}: exit {r.returncode}\n{r.stderr}"
        assert_one_line_error(r.stderr, f"{node}: error:", str(path), *BAD[case][1])
        assert "Error:" not in r.stderr, r.stderr  # no urdfdom console output either
