"""Rigid-body model of an arm: a URDF loaded into Pinocchio (revolute joints only).

Sign conventions (see ``docs/CONTRACT.md``): the equation of motion is

.. math:: M(\\theta)\\,\\ddot\\theta + C(\\theta,\\dot\\theta)\\,\\dot\\theta + g(\\theta) = \\tau ,

Pinocchio's ``rnea(q, v, a) = M a + C v + g``; the paper's ``N = -(C v + g)`` so the paper's
feedback-linearising torque ``tau = M u - N`` is ``rnea(q, v, u)``.

Everything is in SI units: angles rad, angular velocities rad/s, accelerations rad/s², torques
N·m, lengths m, energies J. Positions are expressed in the URDF's root frame (for the default
human arm: shoulder at the origin, x forward, y left, z up, gravity −z).
"""
from __future__ import annotations

import math
import os
import sys
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pinocchio as pin

from aac_ros.errors import UserError

__all__ = ["ArmModel", "TorqueMap", "IKError", "REVOLUTE_JOINT_TYPES"]

#: Pinocchio joint models accepted as "revolute" (one rotational DOF, nq == nv == 1).
REVOLUTE_JOINT_TYPES = frozenset(
    {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"})


class IKError(ValueError):
    """Inverse kinematics failed: the hand target is out of reach (or blocked by joint limits)."""


def _joint_kind(shortname: str) -> str:
    """Readable kind of a Pinocchio joint model, e.g. ``'prismatic, PY'``."""
    short = shortname.replace("JointModel", "")
    for key, word in (("Prismatic", "prismatic"), ("P", "prismatic"), ("FreeFlyer", "free-flyer"),
                      ("Spherical", "spherical"), ("Planar", "planar"), ("Mimic", "mimic"),
                      ("Composite", "composite")):
        if short.startswith(key):
            return f"{word}, {short}"
    return short


def _vec(x, n: int, what: str) -> np.ndarray:
    """``x`` as a contiguous float64 vector of length ``n`` (else ValueError naming ``what``)."""
    a = np.ascontiguousarray(x, dtype=np.float64)
    if a.shape != (n,):
        raise ValueError(f"{what}: expected shape ({n},), got {a.shape}")
    return a


def _read_urdf(path: Path, locked: frozenset[str] = frozenset(),
               ) -> tuple[str, list[str], frozenset[str]]:
    """Read and check a URDF file; turn ``continuous`` joints into ``revolute`` ones.

    Returns the (possibly rewritten) XML text, the names of the continuous joints (their
    range becomes infinite once Pinocchio has built the model) and the names of the links
    without ``<inertial>``. A file that is missing, not
    well-formed XML or physically invalid (see :func:`_check_links`, :func:`_check_joints`;
    joints in ``locked`` are not checked for limits) raises :class:`UserError` naming the file
    and the link or joint.
    """
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise UserError(f"cannot read URDF file {str(path)!r}: {exc.strerror or exc}") from None
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise UserError(f"URDF file {str(path)!r} is not valid XML: {exc}") from None
    if root.tag != "robot":
        raise UserError(f"URDF file {str(path)!r}: root element is <{root.tag}>, not <robot>")
    try:
        _check_links(root)
        _check_joints(root, locked)
    except ValueError as exc:
        raise UserError(f"URDF file {str(path)!r}: {exc}") from None
    continuous: list[str] = []
    for joint in root.iter("joint"):
        if joint.get("type") == "continuous":
            continuous.append(joint.get("name", "?"))
            joint.set("type", "revolute")
            limit = joint.find("limit")
            if limit is None:
                limit = ET.SubElement(joint, "limit")
            # Placeholders: replaced by ±inf after Pinocchio has built the model.
            limit.set("lower", "-1e9")
            limit.set("upper", "1e9")
            limit.set("effort", limit.get("effort", "0"))
            limit.set("velocity", limit.get("velocity", "0"))
    if continuous:
        text = ET.tostring(root, encoding="unicode")
    massless = frozenset(link.get("name", "?") for link in root.findall("link")
                         if link.find("inertial") is None)
    return text, continuous, massless


#: Relative slack of the inertia checks (URDF files print inertias rounded to a few digits).
_INERTIA_RTOL = 1e-3
#: A pivot of M(q)'s Cholesky factorisation below this fraction of its diagonal entry: singular.
_SINGULAR_RTOL = 1e-9


def _number(elem: ET.Element, attr: str, what: str, default: str | None = None) -> float:
    """``float(elem.get(attr))``; ValueError naming ``what`` if it is missing or not finite."""
    text = elem.get(attr, default)
    if text is None:
        raise ValueError(f"{what}: no {attr}")
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{what}: {attr} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{what}: {attr} {text!r} is not finite")
    return value


def _check_links(root: ET.Element) -> None:
    """Every ``<inertial>`` is physical; ValueError naming the link otherwise.

    Mass finite and >= 0; the inertia tensor (about the centre of mass) finite, symmetric
    positive semi-definite and its principal moments satisfy the triangle inequality
    ``I1 + I2 >= I3`` (within :data:`_INERTIA_RTOL` of the largest, for rounded files). A zero
    tensor (a massless placeholder link or a point mass, common in real URDFs on fixed joints)
    is accepted: whether the *moving* parts have inertia is checked on the built model
    (:func:`_check_dynamics`). A link without ``<inertial>`` is massless (Pinocchio gives it
    mass 0).
    """
    for link in root.findall("link"):
        inertial = link.find("inertial")
        if inertial is None:
            continue
        what = f"link {link.get('name', '?')!r}"
        mass_el, inertia_el = inertial.find("mass"), inertial.find("inertia")
        if mass_el is None:
            raise ValueError(f"{what}: <inertial> has no <mass>")
        if inertia_el is None:
            raise ValueError(f"{what}: <inertial> has no <inertia>")
        mass = _number(mass_el, "value", f"{what}: mass")
        if mass < 0:
            raise ValueError(f"{what}: mass {mass:g} kg is negative")
        origin = inertial.find("origin")
        if origin is not None:
            for attr in ("xyz", "rpy"):
                parts = origin.get(attr, "0 0 0").split()
                try:
                    ok = len(parts) == 3 and all(math.isfinite(float(x)) for x in parts)
                except ValueError:
                    ok = False
                if not ok:
                    raise ValueError(f"{what}: inertial origin {attr}={origin.get(attr)!r} is not "
                                     "three finite numbers")
        i = {k: _number(inertia_el, k, f"{what}: inertia", "0")
             for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
        tensor = np.array([[i["ixx"], i["ixy"], i["ixz"]], [i["ixy"], i["iyy"], i["iyz"]],
                           [i["ixz"], i["iyz"], i["izz"]]])
        moments = np.linalg.eigvalsh(tensor)  # ascending
        slack = _INERTIA_RTOL * max(abs(moments[-1]), abs(moments[0]))
        if moments[0] < -slack:
            raise ValueError(
                f"{what}: inertia matrix is not positive definite (principal moments "
                f"{', '.join(f'{m:.4g}' for m in moments)} kg m^2)")
        if moments[0] + moments[1] < moments[2] - slack:
            raise ValueError(
                f"{what}: inertia is not physical: principal moments "
                f"{', '.join(f'{m:.4g}' for m in moments)} kg m^2 violate the triangle "
                f"inequality I1 + I2 >= I3")


def _check_joints(root: ET.Element, locked: frozenset[str]) -> None:
    """Limits of the revolute / continuous / prismatic joints that are not ``locked``.

    ``<limit>`` with a finite ``effort`` > 0 N·m (the torque the actuator can give: the
    controller saturates at it and the simulator clips to it), finite ``lower <= upper``
    (revolute, prismatic) and a finite ``velocity`` >= 0. ValueError naming the joint.
    """
    for joint in root.findall("joint"):
        kind, name = joint.get("type"), joint.get("name", "?")
        if kind not in ("revolute", "continuous", "prismatic") or name in locked:
            continue
        what = f"joint {name!r}"
        limit = joint.find("limit")
        if limit is None:
            raise ValueError(f"{what}: no <limit> (an effort limit is required)")
        if limit.get("effort") is None:
            raise ValueError(f"{what}: <limit> has no effort (N m)")
        effort = _number(limit, "effort", f"{what}: limit")
        if effort <= 0:
            raise ValueError(f"{what}: effort limit {effort:g} N m must be > 0")
        velocity = _number(limit, "velocity", f"{what}: limit", "0")
        if velocity < 0:
            raise ValueError(f"{what}: velocity limit {velocity:g} must be >= 0")
        if kind != "continuous":
            lower = _number(limit, "lower", f"{what}: limit", "0")
            upper = _number(limit, "upper", f"{what}: limit", "0")
            if lower > upper:
                raise ValueError(f"{what}: lower limit {lower:g} > upper limit {upper:g}")


def _check_dynamics(model: pin.Model, massless: frozenset[str] = frozenset()) -> None:
    """Every joint moves mass, and ``M(q)`` is positive definite; ValueError naming the joint.

    A joint whose subtree has no mass and no inertia (``massless``: the links without
    ``<inertial>``, named as such in the message) would get an infinite acceleration
    from any torque. Intermediate massless links are fine as long as the subtree they carry
    has inertia; :math:`M(q)` is then factorised at the neutral posture and at a few
    deterministic pseudo-random postures within the limits: a pivot below
    :data:`_SINGULAR_RTOL` times its diagonal entry means that joint's motion is not resisted
    by any inertia independently of the joints before it (e.g. a point mass on its axis).
    """
    subtree_links: dict[int, list[str]] = {j: [] for j in range(1, model.njoints)}
    for f in model.frames:
        if f.type == pin.FrameType.BODY and int(f.parentJoint) > 0:
            for j in range(1, model.njoints):
                if int(f.parentJoint) in model.subtrees[j]:
                    subtree_links[j].append(str(f.name))
    for j in range(1, model.njoints):
        body = [model.inertias[k] for k in model.subtrees[j]]
        if all(b.mass == 0 and not np.any(b.inertia) for b in body):
            links = subtree_links[j]
            how = ", ".join(f"{name!r}" + (" (no <inertial>)" if name in massless else "")
                            for name in links)
            raise ValueError(f"joint {model.names[j]!r} moves no mass: its link(s) {how} have "
                             "zero mass and inertia")
    data = model.createData()
    lo = np.where(np.isfinite(model.lowerPositionLimit), model.lowerPositionLimit, -np.pi)
    hi = np.where(np.isfinite(model.upperPositionLimit), model.upperPositionLimit, np.pi)
    rng = np.random.default_rng(2024)
    postures = [np.clip(pin.neutral(model), lo, hi)] + [rng.uniform(lo, hi) for _ in range(8)]
    chol = np.zeros((model.nv, model.nv))
    for q in postures:
        m = pin.crba(model, data, q)
        m = np.triu(m) + np.triu(m, 1).T
        scale = float(np.diag(m).max())
        for k in range(model.nv):  # Cholesky without pivoting: pivot k is what joint k adds
            pivot = m[k, k] - chol[k, :k] @ chol[k, :k]
            if not (pivot > _SINGULAR_RTOL * m[k, k] and m[k, k] > 1e-12 * scale):
                raise ValueError(
                    f"joint {model.names[k + 1]!r}: the joint-space inertia matrix M(q) is "
                    f"singular at q = [{', '.join(f'{x:.3g}' for x in q)}] (no inertia resists "
                    "this joint independently of the joints before it; give the links it "
                    "moves mass and inertia off its axis)")
            chol[k, k] = math.sqrt(pivot)
            chol[k + 1:, k] = (m[k + 1:, k] - chol[k + 1:, :k] @ chol[k, :k]) / chol[k, k]


def _build_model(text: str, path: Path) -> pin.Model:
    """``pinocchio.buildModelFromXML`` with urdfdom's console messages caught.

    urdfdom prints its complaints ("Error: ... at line 176 in joint.cpp") to file descriptor 2
    and Pinocchio then raises a generic error — or, for some (a bad ``<inertial>``), carries
    on without the element. Both become one :class:`UserError` naming the file and urdfdom's
    first complaint; anything else it printed is passed on to stderr.
    """
    sys.stderr.flush()
    with tempfile.TemporaryFile() as log:
        saved = os.dup(2)
        os.dup2(log.fileno(), 2)
        try:
            model, failure = pin.buildModelFromXML(text), None
        except (ValueError, RuntimeError) as exc:
            model, failure = None, exc
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        log.seek(0)
        printed = log.read().decode("utf-8", errors="replace")
    complaints = [ln.strip()[len("Error:"):].strip() for ln in printed.splitlines()
                  if ln.strip().startswith("Error:")]
    if failure is None and not complaints:
        if printed:
            sys.stderr.write(printed)
        return model
    first = complaints[0] if complaints else (" ".join(str(failure).split())
                                              or type(failure).__name__)
    raise UserError(f"URDF file {str(path)!r} does not parse: {first}")


def _damped_step(jac: np.ndarray, err: np.ndarray, damping: float) -> np.ndarray:
    """Damped least-squares step ``J'(J J' + w I)⁻¹ e`` (m² damping ``w``)."""
    return jac.T @ np.linalg.solve(jac @ jac.T + damping * np.eye(jac.shape[0]), err)


class ArmModel:
    """An arm with ``n`` revolute joints, loaded from a URDF into Pinocchio.

    Use :meth:`from_urdf` (any URDF whose movable joints are revolute or continuous, the others
    possibly locked with ``locked_joints``) or :meth:`default` (the 7-DOF human arm of the
    paper, ``config/human_arm.urdf``).

    Attributes
    ----------
    n : int
        Number of joints (``nq == nv == n``).
    joint_names : list[str]
        Joint names in the order of ``q``.
    position_lower, position_upper : ndarray, shape (n,)
        Joint position limits (rad) from the URDF; ±inf for continuous joints.
    effort_limit : ndarray, shape (n,)
        Torque limits (N·m) from the URDF (finite and > 0: :meth:`from_urdf` requires them;
        ``inf`` where a ``pinocchio.Model`` given directly has 0).
    velocity_limit : ndarray, shape (n,)
        Velocity limits (rad/s) from the URDF; ``inf`` where the URDF gives 0.
    hand_frame : str
        Name of the Pinocchio frame used as the hand (end effector).
    model : pinocchio.Model
        The underlying Pinocchio model (fixed base, gravity ``(0, 0, -9.81)`` m/s²).
    """

    def __init__(self, model: pin.Model, hand_frame: str | None = None,
                 source: str = "<pinocchio.Model>") -> None:
        bad = [(model.names[i], model.joints[i].shortname()) for i in range(1, model.njoints)
               if model.joints[i].shortname() not in REVOLUTE_JOINT_TYPES]
        if bad:
            desc = ", ".join(f"{name!r} ({_joint_kind(kind)})" for name, kind in bad)
            raise ValueError(
                f"{source}: only revolute/continuous joints are supported; found {desc} "
                f"(lock them with locked_joints=[...])")
        if model.nq != model.nv or model.nq == 0:
            raise ValueError(f"{source}: need nq == nv > 0, got nq={model.nq}, nv={model.nv}")
        self.model: pin.Model = model
        self.data: pin.Data = model.createData()
        self.source = source
        self.n: int = int(model.nv)
        self.joint_names: list[str] = [str(model.names[i]) for i in range(1, model.njoints)]
        self.position_lower = np.array(model.lowerPositionLimit, dtype=np.float64)
        self.position_upper = np.array(model.upperPositionLimit, dtype=np.float64)
        eff = np.array(model.effortLimit, dtype=np.float64)
        vel = np.array(model.velocityLimit, dtype=np.float64)
        self.effort_limit = np.where(eff > 0, eff, np.inf)
        self.velocity_limit = np.where(vel > 0, vel, np.inf)
        if hand_frame is None:
            hand_frame = self._default_hand_frame()
        if not model.existFrame(hand_frame):
            names = [f.name for f in model.frames]
            raise ValueError(
                f"{source}: no frame named {hand_frame!r} (frames: {', '.join(names)})")
        self.hand_frame: str = hand_frame
        self.hand_frame_id: int = int(model.getFrameId(hand_frame))

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_urdf(cls, path: str | os.PathLike, hand_frame: str | None = None, *,
                  locked_joints: Sequence[str] | Mapping[str, float] | None = None,
                  ) -> "ArmModel":
        """Load a URDF (fixed base).

        Parameters
        ----------
        path : str or PathLike
            URDF file. Meshes are not loaded (only kinematics and inertias are needed).
        hand_frame : str, optional
            Frame used as the hand. Default: a frame named ``"hand"`` if there is one, else the
            last body (link) frame of the model.
        locked_joints : sequence of str or mapping str -> float, optional
            Joints removed from the model (``pinocchio.buildReducedModel``), locked at the given
            position (a mapping) or at their neutral position (a sequence) — e.g. the prismatic
            fingers of a gripper.

        Raises
        ------
        UserError
            The file is missing, does not parse as a URDF or describes an arm that cannot be
            simulated or controlled: a link with a negative or non-finite mass or a
            non-physical inertia, a joint without a finite effort limit > 0 or with
            lower > upper, a joint that moves no mass, a singular M(q) (see
            :func:`_check_links`, :func:`_check_joints`, :func:`_check_dynamics`; the message
            names the file and the link or joint).
        ValueError
            The model has non-revolute joints that are not locked, an unknown locked joint or
            an unknown ``hand_frame``.
        """
        p = Path(path)
        text, continuous, massless = _read_urdf(p, frozenset(locked_joints or ()))
        model = _build_model(text, p)
        for name in continuous:
            if model.existJointName(name):
                j = model.joints[model.getJointId(name)]
                model.lowerPositionLimit[j.idx_q] = -np.inf
                model.upperPositionLimit[j.idx_q] = np.inf
        if locked_joints:
            if isinstance(locked_joints, Mapping):
                items = list(locked_joints.items())
            else:
                items = [(name, None) for name in locked_joints]
            q_ref = pin.neutral(model)
            ids = []
            for name, value in items:
                if not model.existJointName(name):
                    raise ValueError(f"{p}: locked joint {name!r} is not in the model")
                jid = model.getJointId(name)
                if value is not None:
                    j = model.joints[jid]
                    if j.nq != 1:
                        raise ValueError(f"{p}: locked joint {name!r} has nq={j.nq}; give no value")
                    q_ref[j.idx_q] = float(value)
                ids.append(jid)
            model = pin.buildReducedModel(model, ids, q_ref)
        arm = cls(model, hand_frame, source=str(p))
        try:
            _check_dynamics(model, massless)
        except ValueError as exc:
            raise UserError(f"URDF file {str(p)!r}: {exc}") from None
        return arm

    @classmethod
    def default(cls) -> "ArmModel":
        """The paper's 7-DOF right human arm (``config/human_arm.urdf``, hand frame ``hand``)."""
        from aac_ros.paths import config_path

        return cls.from_urdf(config_path("human_arm.urdf"), "hand")

    def _default_hand_frame(self) -> str:
        model = self.model
        if model.existFrame("hand"):
            return "hand"
        bodies = [f.name for f in model.frames if f.type == pin.FrameType.BODY]
        if not bodies:
            return str(model.frames[len(model.frames) - 1].name)
        return str(bodies[-1])

    def __repr__(self) -> str:
        return f"ArmModel({self.source!r}, n={self.n}, hand_frame={self.hand_frame!r})"

    # ------------------------------------------------------------------ dynamics
    def mass_matrix(self, q) -> np.ndarray:
        """Joint-space inertia matrix :math:`M(\\theta)` (kg·m²), shape (n, n), symmetric.

        Pinocchio's CRBA fills the upper triangle; the lower one is mirrored here.
        """
        q = _vec(q, self.n, "q")
        m = pin.crba(self.model, self.data, q)
        return np.triu(m) + np.triu(m, 1).T

    def nonlinear_effects(self, q, v) -> np.ndarray:
        """:math:`C(\\theta,\\dot\\theta)\\dot\\theta + g(\\theta)` (N·m):
        ``rnea(q, v, 0)``, = −N."""
        return pin.nonLinearEffects(self.model, self.data, _vec(q, self.n, "q"),
                                    _vec(v, self.n, "v")).copy()

    def gravity_torque(self, q) -> np.ndarray:
        """Gravity torque :math:`g(\\theta)` (N·m): the torque holding the arm still at ``q``."""
        return pin.computeGeneralizedGravity(self.model, self.data, _vec(q, self.n, "q")).copy()

    def inverse_dynamics(self, q, v, a) -> np.ndarray:
        """:math:`\\tau = M(\\theta) a + C\\dot\\theta + g` (N·m), RNEA: the paper's ``M a − N``."""
        return pin.rnea(self.model, self.data, _vec(q, self.n, "q"), _vec(v, self.n, "v"),
                        _vec(a, self.n, "a")).copy()

    def forward_dynamics(self, q, v, tau) -> np.ndarray:
        """:math:`\\ddot\\theta = M^{-1}(\\tau - C\\dot\\theta - g)` (rad/s²) (ABA)."""
        return pin.aba(self.model, self.data, _vec(q, self.n, "q"), _vec(v, self.n, "v"),
                       _vec(tau, self.n, "tau")).copy()

    def kinetic_energy(self, q, v) -> float:
        """:math:`T = \\tfrac12 \\dot\\theta^\\top M(\\theta) \\dot\\theta` (J)."""
        return float(pin.computeKineticEnergy(self.model, self.data, _vec(q, self.n, "q"),
                                              _vec(v, self.n, "v")))

    def potential_energy(self, q) -> float:
        """:math:`V = -\\sum_i m_i\\, \\mathbf g \\cdot c_i(\\theta)` (J), 0 at the root's
        height."""
        return float(pin.computePotentialEnergy(self.model, self.data, _vec(q, self.n, "q")))

    # ------------------------------------------------------------------ kinematics
    def hand_position(self, q) -> np.ndarray:
        """Position of the hand frame in the root (world) frame (m), shape (3,)."""
        q = _vec(q, self.n, "q")
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data,
                                        self.hand_frame_id).translation.copy()

    def hand_jacobian(self, q) -> np.ndarray:
        """Linear Jacobian of the hand point, ``d hand_position / d q`` (m/rad), shape (3, n).

        Frame ``LOCAL_WORLD_ALIGNED``: velocity of the hand origin expressed in world axes.
        """
        q = _vec(q, self.n, "q")
        j = pin.computeFrameJacobian(self.model, self.data, q, self.hand_frame_id,
                                     pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        return np.array(j[:3], dtype=np.float64)

    @property
    def root_frame(self) -> str:
        """Name of the root link: the frame of :meth:`hand_position` and IK targets (fixed base:
        it coincides with Pinocchio's ``universe``)."""
        for f in self.model.frames:
            if int(f.parentJoint) == 0 and f.type == pin.FrameType.BODY:
                return str(f.name)
        return "universe"

    def clip_to_limits(self, q) -> np.ndarray:
        """``q`` clipped to ``[position_lower, position_upper]`` (a new array)."""
        return np.clip(_vec(q, self.n, "q"), self.position_lower, self.position_upper)

    def inverse_kinematics(self, target_xyz, q_posture, *, posture_weight: float = 1e-3,
                           tol: float = 1e-4, max_iter: int = 500) -> np.ndarray:
        """Joint angles that put the hand at ``target_xyz``, preferring ``q_posture``.

        Damped least squares with the posture in the null space of the hand Jacobian: with
        :math:`e = x^* - x(\\theta)`, :math:`J = \\partial x/\\partial\\theta` (3 × n),

        .. math::
            \\Delta\\theta = J^\\top (J J^\\top + w I)^{-1} e
                           + (I - J^{+} J)(\\theta_p - \\theta),
            \\qquad \\theta \\leftarrow \\operatorname{clip}(\\theta + \\Delta\\theta,
            \\theta_{lo}, \\theta_{hi})

        where :math:`w` = ``posture_weight`` (m², the Levenberg damping that keeps steps
        bounded near singular postures) and :math:`J^{+}` the exact pseudo-inverse. At a fixed
        point the hand error vanishes and :math:`\\theta - \\theta_p` is orthogonal to the
        self-motion manifold: the reached posture is locally the closest one to ``q_posture``.
        The iteration starts at ``q_posture`` (clipped to the limits) and, if it stalls, is
        restarted from a few deterministic pseudo-random postures.

        Parameters
        ----------
        target_xyz : array_like, shape (3,)
            Hand target in the root frame (m).
        q_posture : array_like, shape (n,)
            Preferred posture (rad); also the initial guess.
        posture_weight : float
            Damping ``w`` (m²) of the least-squares step.
        tol : float
            Accepted hand position error (m).
        max_iter : int
            Iterations per start.

        Returns
        -------
        ndarray, shape (n,)
            Joint angles within the joint limits with ``|hand_position(q) - target| <= tol``.

        Raises
        ------
        IKError
            The target is not reached within ``tol`` (out of reach or blocked by the joint
            limits); the message gives the closest distance found.
        """
        target = _vec(target_xyz, 3, "target_xyz")
        q_p = self.clip_to_limits(q_posture)
        if not (posture_weight >= 0 and tol > 0 and max_iter > 0):
            raise ValueError("inverse_kinematics: need posture_weight >= 0, tol > 0, max_iter > 0")
        if not (np.isfinite(target).all() and np.isfinite(q_p).all()):
            raise ValueError("inverse_kinematics: target_xyz and q_posture must be finite")
        rng = np.random.default_rng(12345)
        best_q, best_err = q_p.copy(), np.inf
        starts = [q_p]
        lo = np.where(np.isfinite(self.position_lower), self.position_lower, -np.pi)
        hi = np.where(np.isfinite(self.position_upper), self.position_upper, np.pi)
        for _ in range(6):
            starts.append(q_p + 0.5 * (rng.uniform(lo, hi) - q_p))
        eye = np.eye(self.n)
        for q0 in starts:
            q = np.clip(q0, self.position_lower, self.position_upper)
            stall, last = 0, np.inf
            for _ in range(max_iter):
                e = target - self.hand_position(q)
                err = float(np.linalg.norm(e))
                if err < best_err:
                    best_q, best_err = q.copy(), err
                if err <= tol:
                    return q
                stall = stall + 1 if err > last * (1 - 1e-6) else 0
                if stall >= 30:
                    break
                last = min(last, err)
                jac = self.hand_jacobian(q)
                step = _damped_step(jac, e, posture_weight)
                null = eye - np.linalg.pinv(jac, rcond=1e-6) @ jac
                q = np.clip(q + step + 0.5 * null @ (q_p - q), self.position_lower,
                            self.position_upper)
            # polish the best point without the posture term (pure damped Gauss-Newton)
        q = best_q.copy()
        for _ in range(max_iter):
            e = target - self.hand_position(q)
            err = float(np.linalg.norm(e))
            if err < best_err:
                best_q, best_err = q.copy(), err
            if err <= tol:
                return q
            q = np.clip(q + _damped_step(self.hand_jacobian(q), e, posture_weight),
                        self.position_lower, self.position_upper)
        raise IKError(
            f"hand target ({target[0]:.4f}, {target[1]:.4f}, {target[2]:.4f}) m not reached: "
            f"closest hand point found is {best_err * 1e3:.1f} mm away (tolerance "
            f"{tol * 1e3:.3g} mm); out of reach or blocked by the joint limits")


class TorqueMap:
    """Feedback linearisation with saturation,
    :math:`\\tau = \\mathrm{clip}(M u + C\\dot\\theta + g, \\pm\\tau_{max})`.

    This is the paper's ``tau = M(theta) u - N(theta, theta_dot)`` (Pinocchio's RNEA with
    acceleration ``u``), clipped joint-wise to the effort limits. Meant for the 1 kHz path: it
    owns its Pinocchio ``Data`` and output buffer; the call returns a view of that buffer (copy
    it to keep it past the next call).

    With ``midstep_dt = h > 0`` the torque is evaluated at the mid-step state of the planner's
    zero-order-hold model, ``(q + h/2 v + h²/8 u, v + h/2 u)``, instead of at the measured
    state: a torque held over the step then produces the mean acceleration ``u`` to O(h²)
    instead of O(h) (gravity and inertia change within the step; on the human arm's light
    wrist this is the dominant error — see README "Feedback linearisation at mid-step").

    Parameters
    ----------
    model : ArmModel
    effort_limit : array_like, shape (n,), optional
        Torque limits (N·m); default ``model.effort_limit`` (inf = no limit).
    midstep_dt : float
        Control period h (s) for the mid-step evaluation; 0 evaluates at the measured state.

    Attributes
    ----------
    saturated_last : int
        Number of joints clipped in the last call.
    saturation_count : int
        Cumulative number of clipped (call, joint) pairs.
    """

    def __init__(self, model: ArmModel, effort_limit: np.ndarray | None = None,
                 midstep_dt: float = 0.0) -> None:
        if not (np.isfinite(midstep_dt) and midstep_dt >= 0):
            raise ValueError(f"TorqueMap: midstep_dt must be >= 0 s, got {midstep_dt!r}")
        self.midstep_dt = float(midstep_dt)
        self.arm = model
        self._model = model.model
        self._data = model.model.createData()
        n = model.n
        lim = model.effort_limit if effort_limit is None else _vec(effort_limit, n, "effort_limit")
        if np.any(lim <= 0) or np.any(np.isnan(lim)):
            raise ValueError("TorqueMap: effort_limit must be > 0 (inf for no limit)")
        self.effort_limit = np.array(lim, dtype=np.float64)
        self._lo = -self.effort_limit
        self._hi = self.effort_limit.copy()
        self._tau = np.zeros(n)
        self._qm = np.zeros(n)
        self._vm = np.zeros(n)
        self.saturated_last: int = 0
        self.saturation_count: int = 0
        self.nonfinite_last: bool = False  # the last raw torque had a NaN/inf (τ set to 0)
        self.nonfinite_count: int = 0
        # compiled kernels, imported here so that users of ArmModel alone (the simulator)
        # do not load numba
        from aac_ros.core.tick import clip_count, midstep_state

        self._midstep_state, self._clip_count = midstep_state, clip_count

    def __call__(self, q, v, u) -> np.ndarray:
        """Saturated torque (N·m) at state ``(q, v)`` for the acceleration ``u`` (rad/s²)."""
        h = self.midstep_dt
        if h > 0.0:
            self._midstep_state(h, q, v, u, self._qm, self._vm)  # q + h/2 v + h²/8 u, v + h/2 u
            q, v = self._qm, self._vm
        raw = pin.rnea(self._model, self._data, q, v, u)
        k = self._clip_count(raw, self._lo, self._hi, self._tau)
        self.nonfinite_last = k < 0  # τ = 0 then: the caller must not send it
        if k < 0:
            self.nonfinite_count += 1
            k = 0
        self.saturated_last = k
        self.saturation_count += k
        return self._tau

    def set_effort_limit(self, effort_limit) -> None:
        """Replace the saturation limits (N·m, > 0) in place (e.g. a new ``effort_scale``)."""
        lim = _vec(effort_limit, self.arm.n, "effort_limit")
        if np.any(~(lim > 0)):
            raise ValueError("TorqueMap: effort_limit must be > 0 (inf for no limit)")
        self.effort_limit[:] = lim
        self._lo[:] = -lim
        self._hi[:] = lim

    def reset_counts(self) -> None:
        """Zero ``saturated_last``, ``saturation_count`` and the non-finite counts."""
        self.saturated_last = 0
        self.saturation_count = 0
        self.nonfinite_last = False
        self.nonfinite_count = 0
