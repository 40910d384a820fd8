"""ArmModel / TorqueMap: dynamics identities, the human-arm URDF, a second URDF, IK, errors."""
from __future__ import annotations

import glob
import math
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from aac_ros.core.model import ArmModel, IKError, TorqueMap
from aac_ros.errors import UserError
from aac_ros.paths import config_path

RHO_ICE = 917.0
BODY_MASS = 73.0
# de Leva (1996) male: length (m), mass fraction
SEGMENTS = {"upper_arm": (0.2817, 0.0271), "forearm": (0.2689, 0.0162),
            "hand_link": (0.0862, 0.0061)}


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel.default()


def _panda_urdf() -> Path:
    pattern = "lib/python*/site-packages/cmeel.prefix/share/example-robot-data/robots/" \
              "panda_description/urdf/panda.urdf"
    hits = sorted(glob.glob(str(Path(sys.prefix) / pattern)))
    if not hits:
        pytest.skip("example-robot-data's Panda URDF is not installed")
    return Path(hits[0])


@pytest.fixture(scope="module")
def panda() -> ArmModel:
    fingers = [j.get("name") for j in ET.parse(_panda_urdf()).getroot().iter("joint")
               if j.get("type") == "prismatic"]
    return ArmModel.from_urdf(_panda_urdf(), locked_joints=fingers)


def _random_postures(model: ArmModel, count: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(model.position_lower), model.position_lower, -np.pi)
    hi = np.where(np.isfinite(model.position_upper), model.position_upper, np.pi)
    return rng.uniform(lo, hi, size=(count, model.n))


# ---------------------------------------------------------------- dynamics identities
@pytest.mark.parametrize("which", ["arm", "panda"])
def test_dynamics_identities(which, request):
    model: ArmModel = request.getfixturevalue(which)
    rng = np.random.default_rng(1)
    for q in _random_postures(model, 25):
        v = rng.normal(0, 2, model.n)
        a = rng.normal(0, 5, model.n)
        tau = rng.normal(0, 5, model.n)
        nle = model.nonlinear_effects(q, v)
        np.testing.assert_allclose(model.inverse_dynamics(q, v, np.zeros(model.n)), nle,
                                   atol=1e-10)
        np.testing.assert_allclose(nle, pin.nonLinearEffects(model.model, model.model.createData(),
                                                             q, v), atol=1e-12)
        np.testing.assert_allclose(model.inverse_dynamics(q, v, model.forward_dynamics(q, v, tau)),
                                   tau, atol=1e-8)
        m = model.mass_matrix(q)
        np.testing.assert_array_equal(m, m.T)
        assert np.linalg.eigvalsh(m).min() > 0
        # M column by column from RNEA: M e_j = rnea(q, 0, e_j) - g(q) (independent of CRBA)
        g = model.gravity_torque(q)
        cols = np.column_stack([model.inverse_dynamics(q, np.zeros(model.n), e) - g
                                for e in np.eye(model.n)])
        np.testing.assert_allclose(m, cols, atol=1e-10)
        np.testing.assert_allclose(model.inverse_dynamics(q, v, a), m @ a + nle, atol=1e-9)
        assert model.kinetic_energy(q, v) == pytest.approx(0.5 * v @ m @ v, rel=1e-10)
        np.testing.assert_allclose(g, model.inverse_dynamics(q, np.zeros(model.n),
                                                             np.zeros(model.n)), atol=1e-12)


@pytest.mark.parametrize("which", ["arm", "panda"])
def test_gravity_is_gradient_of_potential_and_jacobian_matches_fd(which, request):
    model: ArmModel = request.getfixturevalue(which)
    eps = 1e-6
    for q in _random_postures(model, 5, seed=2):
        eye = np.eye(model.n)
        grad = np.array([(model.potential_energy(q + eps * e) - model.potential_energy(q - eps * e))
                         / (2 * eps) for e in eye])
        np.testing.assert_allclose(model.gravity_torque(q), grad, atol=1e-6)
        jac_fd = np.column_stack([(model.hand_position(q + eps * e)
                                   - model.hand_position(q - eps * e)) / (2 * eps) for e in eye])
        np.testing.assert_allclose(model.hand_jacobian(q), jac_fd, atol=1e-7)


# ---------------------------------------------------------------- the human arm URDF
def test_human_arm_structure(arm):
    assert arm.n == 7
    assert arm.joint_names == ["shoulder_flexion", "shoulder_abduction", "shoulder_rotation",
                               "elbow_flexion", "elbow_pronation", "wrist_flexion",
                               "wrist_deviation"]
    assert arm.hand_frame == "hand"
    L1, L2, L3 = (SEGMENTS[k][0] for k in ("upper_arm", "forearm", "hand_link"))
    # hanging straight down at q = 0; hand frame at the middle of the hand segment
    np.testing.assert_allclose(arm.hand_position(np.zeros(7)), [0, 0, -(L1 + L2 + L3 / 2)],
                               atol=1e-12)
    # flexion 90 deg: arm points forward (+x); abduction 90 deg: out to the right (-y)
    q = np.zeros(7)
    q[0] = np.pi / 2
    np.testing.assert_allclose(arm.hand_position(q), [L1 + L2 + L3 / 2, 0, 0], atol=1e-12)
    q = np.zeros(7)
    q[1] = np.pi / 2
    np.testing.assert_allclose(arm.hand_position(q), [0, -(L1 + L2 + L3 / 2), 0], atol=1e-12)
    # elbow flexion 90 deg moves the forearm forward
    q = np.zeros(7)
    q[3] = np.pi / 2
    np.testing.assert_allclose(arm.hand_position(q), [L2 + L3 / 2, 0, -L1], atol=1e-12)
    # limits: clinical ranges include the neutral posture; effort limits as documented
    assert np.all(arm.position_lower <= 0) and np.all(arm.position_upper > 0)
    assert np.all(arm.position_upper - arm.position_lower > np.radians(45))
    assert 80 <= arm.effort_limit[0] <= 100 and 80 <= arm.effort_limit[1] <= 100
    assert 50 <= arm.effort_limit[3] <= 70
    assert 5 <= arm.effort_limit[4] <= 15
    assert np.all((arm.effort_limit[5:] >= 10) & (arm.effort_limit[5:] <= 25))
    assert np.all(np.isfinite(arm.velocity_limit)) and np.all(arm.velocity_limit > 0)


def test_human_arm_segments_are_ice_ellipsoids():
    root = ET.parse(config_path("human_arm.urdf")).getroot()
    links = {link.get("name"): link for link in root.iter("link")}
    radii = {}
    for name, (length, frac) in SEGMENTS.items():
        inertial = links[name].find("inertial")
        mass = float(inertial.find("mass").get("value"))
        assert mass == pytest.approx(frac * BODY_MASS, rel=1e-5)
        a = length / 2
        r = math.sqrt(mass / (RHO_ICE * 4 / 3 * math.pi * a))
        radii[name] = r
        inertia = inertial.find("inertia")
        ixx, iyy, izz = (float(inertia.get(k)) for k in ("ixx", "iyy", "izz"))
        assert ixx == pytest.approx(mass * (r * r + a * a) / 5, rel=1e-5)
        assert iyy == pytest.approx(ixx)
        assert izz == pytest.approx(2 * mass * r * r / 5, rel=1e-5)
        com = [float(x) for x in inertial.find("origin").get("xyz").split()]
        np.testing.assert_allclose(com, [0, 0, -a], atol=1e-6)
    # the radii quoted in DESIGN.md: about 6.1, 4.8, 5.2 cm
    np.testing.assert_allclose([radii["upper_arm"], radii["forearm"], radii["hand_link"]],
                               [0.061, 0.048, 0.052], atol=0.0015)


def test_mass_matrix_conditioning_incl_gimbal_lock(arm):
    conds = [np.linalg.cond(arm.mass_matrix(q)) for q in _random_postures(arm, 500, seed=3)]
    assert max(conds) < 1e5
    # 90 deg abduction: shoulder rotation axis parallel to the flexion axis (gimbal lock)
    for flex in (0.0, 0.7, 1.5):
        q = np.zeros(7)
        q[0], q[1] = flex, np.pi / 2
        m = arm.mass_matrix(q)
        assert np.linalg.eigvalsh(m).min() > 1e-6
        assert np.linalg.cond(m) < 1e5
        # the kinematics alone are singular there: flexion and rotation move the hand alike
        assert np.linalg.matrix_rank(arm.hand_jacobian(q)[:, :3], tol=1e-9) < 3


def test_total_mass_and_gravity_torque_hand_computed(arm):
    q = np.zeros(7)
    q[0] = np.pi / 2  # arm horizontal, forward
    g = 9.81
    (L1, f1), (L2, f2), (L3, f3) = SEGMENTS.values()
    m1, m2, m3 = (f * BODY_MASS for f in (f1, f2, f3))
    small = 0.05  # intermediate links: 2 at the shoulder (on the axis), 1 at elbow, 1 at wrist
    moment = m1 * L1 / 2 + m2 * (L1 + L2 / 2) + m3 * (L1 + L2 + L3 / 2) + small * (L1 + L1 + L2)
    assert arm.gravity_torque(q)[0] == pytest.approx(g * moment, rel=1e-9)
    assert pin.computeTotalMass(arm.model) == pytest.approx(m1 + m2 + m3 + 4 * small)


# ---------------------------------------------------------------- other URDFs
def test_panda_loads_with_locked_fingers(panda):
    assert panda.n == 7
    assert panda.joint_names == [f"panda_joint{i}" for i in range(1, 8)]
    np.testing.assert_allclose(panda.effort_limit, [87, 87, 87, 87, 12, 12, 12])
    assert panda.position_lower[3] == pytest.approx(-3.0718)
    # default hand frame: the last body frame
    assert panda.hand_frame == [f.name for f in panda.model.frames
                                if f.type == pin.FrameType.BODY][-1]


def test_panda_prismatic_fingers_rejected_without_locking():
    root = ET.parse(_panda_urdf()).getroot()
    if not any(j.get("type") == "prismatic" for j in root.iter("joint")):
        pytest.skip("this example-robot-data Panda has no prismatic fingers")
    with pytest.raises(ValueError, match="'panda_finger_joint1' \\(prismatic"):
        ArmModel.from_urdf(_panda_urdf())


def test_panda_hand_frame_choice_and_ik(panda):
    fingers = [j.get("name") for j in ET.parse(_panda_urdf()).getroot().iter("joint")
               if j.get("type") == "prismatic"]
    m = ArmModel.from_urdf(_panda_urdf(), "panda_hand_tcp",
                           locked_joints={name: 0.02 for name in fingers})
    q_goal = np.array([0.3, -0.4, 0.2, -2.0, 0.1, 1.8, 0.5])
    target = m.hand_position(q_goal)
    q = m.inverse_kinematics(target, np.array([0, -0.2, 0, -1.8, 0, 1.6, 0.8]))
    assert np.linalg.norm(m.hand_position(q) - target) <= 1e-3
    assert np.all(q >= m.position_lower) and np.all(q <= m.position_upper)
    with pytest.raises(ValueError, match="nope"):
        ArmModel.from_urdf(_panda_urdf(), "nope", locked_joints=fingers)
    with pytest.raises(ValueError, match="not_a_joint"):
        ArmModel.from_urdf(_panda_urdf(), locked_joints=["not_a_joint"])


PENDULUM = """<?xml version="1.0"?>
<robot name="pendulum">
  <link name="base"/>
  <joint name="swing" type="{jtype}">
    <parent link="base"/><child link="bob"/>
    <origin xyz="0 0 0"/><axis xyz="0 1 0"/>
    {limit}
  </joint>
  <link name="bob">
    <inertial><origin xyz="0 0 -0.5"/><mass value="2.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
</robot>
"""


def test_continuous_joint_gets_infinite_limits(tmp_path):
    p = tmp_path / "cont.urdf"
    p.write_text(PENDULUM.format(jtype="continuous", limit='<limit effort="5" velocity="3"/>'))
    m = ArmModel.from_urdf(p)
    assert m.n == 1 and m.joint_names == ["swing"]
    assert m.position_lower[0] == -np.inf and m.position_upper[0] == np.inf
    assert m.effort_limit[0] == 5 and m.velocity_limit[0] == 3
    assert m.hand_frame == "bob"
    # 1 DOF: M = I_yy + m l^2
    assert m.mass_matrix([0.3])[0, 0] == pytest.approx(0.01 + 2.0 * 0.25)


def test_prismatic_joint_rejected(tmp_path):
    p = tmp_path / "slider.urdf"
    p.write_text(PENDULUM.format(jtype="prismatic",
                                 limit='<limit lower="-1" upper="1" effort="5" velocity="3"/>'))
    with pytest.raises(ValueError, match="revolute.*'swing' \\(prismatic"):
        ArmModel.from_urdf(p)


@pytest.mark.parametrize("content", [
    "<robot name='x'><link name='a'/><joint ",           # truncated XML
    "not xml at all",
    "<robot name='x'><link name='a'/><joint name='j' type='revolute'><parent link='a'/>"
    "<child link='missing'/><axis xyz='0 0 1'/><limit lower='0' upper='1' effort='1' "
    "velocity='1'/></joint></robot>",                     # well-formed, not a valid URDF
    "<robots/>",
])
def test_corrupt_urdf_is_user_error_naming_file(tmp_path, content):
    p = tmp_path / "broken_arm.urdf"
    p.write_text(content)
    with pytest.raises(UserError, match="broken_arm.urdf"):
        ArmModel.from_urdf(p)


def test_missing_urdf_is_user_error(tmp_path):
    with pytest.raises(UserError, match="no_such.urdf"):
        ArmModel.from_urdf(tmp_path / "no_such.urdf")


# ---------------------------------------------------------------- inverse kinematics
def test_ik_reaches_reachable_points(arm):
    rng = np.random.default_rng(4)
    q_posture = np.array([0.5, 0.3, 0.0, 1.2, 0.0, 0.0, 0.0])
    for _ in range(10):
        q_true = rng.uniform(arm.position_lower, arm.position_upper)
        target = arm.hand_position(q_true)
        q = arm.inverse_kinematics(target, q_posture)
        assert np.linalg.norm(arm.hand_position(q) - target) <= 1e-3
        assert np.all(q >= arm.position_lower) and np.all(q <= arm.position_upper)


def test_ik_prefers_posture(arm):
    q_posture = np.array([0.6, 0.2, 0.1, 1.3, 0.1, 0.1, 0.0])
    target = arm.hand_position(q_posture) + np.array([0.01, 0.0, 0.005])
    q = arm.inverse_kinematics(target, q_posture)
    assert np.linalg.norm(arm.hand_position(q) - target) <= 1e-4
    assert np.linalg.norm(q - q_posture) < 0.1  # a small move, not a far-away solution
    # at the solution, q - q_posture has no component in the Jacobian's null space
    jac = arm.hand_jacobian(q)
    null = np.eye(7) - np.linalg.pinv(jac) @ jac
    assert np.linalg.norm(null @ (q - q_posture)) < 1e-3


def test_ik_unreachable_raises(arm):
    with pytest.raises(IKError, match="not reached"):
        arm.inverse_kinematics([1.0, 0.0, 0.0], np.zeros(7))
    with pytest.raises(ValueError):  # IKError is a ValueError
        arm.inverse_kinematics([0.0, 0.0, 0.7], np.zeros(7))


def test_bad_shapes_raise(arm):
    with pytest.raises(ValueError, match="q"):
        arm.mass_matrix(np.zeros(6))
    with pytest.raises(ValueError, match="target_xyz"):
        arm.inverse_kinematics([0.1, 0.2], np.zeros(7))


# ---------------------------------------------------------------- TorqueMap
def test_torque_map_unsaturated_equals_rnea(arm):
    tm = TorqueMap(arm)
    q = np.array([0.4, 0.3, -0.2, 1.0, 0.2, 0.1, 0.0])
    v = np.array([0.5, -0.3, 0.2, 0.4, -0.1, 0.3, 0.2])
    u = np.array([1.0, -2.0, 0.5, 1.5, 0.3, -0.4, 0.2])
    tau = tm(q, v, u)
    np.testing.assert_allclose(tau, arm.inverse_dynamics(q, v, u), atol=1e-12)
    assert tm.saturated_last == 0 and tm.saturation_count == 0


def test_torque_map_saturates_exactly_and_counts(arm):
    lim = arm.effort_limit
    tm = TorqueMap(arm)
    q = np.array([0.4, 0.3, -0.2, 1.0, 0.2, 0.1, 0.0])
    v = np.zeros(7)
    u = np.array([2000.0, -2000.0, 0.0, 0.0, 0.0, 0.0, 3e5])  # joints 0, 1, 6 far beyond limits
    raw = arm.inverse_dynamics(q, v, u)
    expect_sat = np.abs(raw) > lim
    assert expect_sat.sum() >= 2
    tau = tm(q, v, u).copy()
    np.testing.assert_array_equal(tau[expect_sat], np.sign(raw[expect_sat]) * lim[expect_sat])
    np.testing.assert_allclose(tau[~expect_sat], raw[~expect_sat], atol=1e-12)
    assert tm.saturated_last == expect_sat.sum()
    tm(q, v, u)
    tm(q, v, np.zeros(7))
    assert tm.saturated_last == 0
    assert tm.saturation_count == 2 * expect_sat.sum()
    # custom limits; the output is a reused buffer
    tm2 = TorqueMap(arm, effort_limit=np.full(7, 1.0))
    out1 = tm2(q, v, u)
    assert np.all(np.abs(out1) <= 1.0) and tm2.saturated_last >= 3
    out2 = tm2(q, v, np.zeros(7))
    assert out1 is out2
    with pytest.raises(ValueError):
        TorqueMap(arm, effort_limit=np.zeros(7))
