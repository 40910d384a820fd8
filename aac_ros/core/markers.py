"""Marker geometry of an arm from its joint angles: the URDF's visual shapes placed by Pinocchio
forward kinematics, and hand points (plan, trail, targets), for RViz / Foxglove.

Pure numpy / pinocchio (never imports rclpy): :class:`ArmMarkers` returns plain
:class:`Shape` records (position, orientation quaternion, scale, colour in the conventions of
``visualization_msgs/Marker``); the ``viz`` node (:mod:`aac_ros.nodes.viz`) turns them into
messages.

Shapes, per link, from the URDF ``<visual>`` elements (read from the URDF file; Pinocchio gives
the link placements):

* ``box`` (size x y z) → a box, scale = size;
* ``cylinder`` (radius r, length L; axis = the visual frame's z, as in RViz) → a cylinder,
  scale = (2r, 2r, L); ``capsule`` likewise;
* ``sphere`` (radius r) → a sphere, scale = (2r, 2r, 2r) (a sphere with unequal scale is an
  ellipsoid);
* ``mesh`` → a cylinder from the link's origin (its parent joint) to each child joint's origin
  ("bone"; radius :data:`BONE_RADIUS_FRACTION` of its length, within
  [:data:`BONE_RADIUS_MIN`, :data:`BONE_RADIUS_MAX`]); a mesh on a link without child joints
  becomes a sphere at the visual origin.

A URDF without any ``<visual>`` gets bones for every link, and so does a model whose URDF
file is not at hand (:func:`model_bones`, from the Pinocchio model's joint placements).
Colours: the visual's ``<material><color rgba>`` (or the robot-level material of that name), else
:data:`DEFAULT_COLOR`. Every pose is in the model's root frame (:attr:`ArmModel.root_frame`,
``base_link`` for the human arm).
"""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from aac_ros.core.model import ArmModel
from aac_ros.errors import UserError

__all__ = ["ArmMarkers", "Shape", "Visual", "parse_visuals", "model_bones", "plan_at",
           "quaternion_xyzw", "DEFAULT_COLOR"]

#: RGBA of links whose URDF visual has no colour (skin).
DEFAULT_COLOR = (0.93, 0.76, 0.64, 1.0)
BONE_RADIUS_FRACTION = 0.12
BONE_RADIUS_MIN = 0.01
BONE_RADIUS_MAX = 0.05
_MIN_BONE_LENGTH = 1e-3  # m: child joints closer to the link origin get no bone


@dataclass(frozen=True)
class Visual:
    """One shape fixed to a link.

    Attributes
    ----------
    link : str
        URDF link name (a Pinocchio body frame).
    kind : str
        ``box``, ``cylinder`` or ``sphere``.
    origin : ndarray, shape (4, 4)
        Pose of the shape in the link frame (homogeneous transform).
    scale : ndarray, shape (3,)
        Marker scale (m): box size; cylinder (2r, 2r, length); sphere (2r, 2r, 2r).
    color : tuple of 4 floats
        RGBA in [0, 1].
    source : str
        What the URDF said: ``box``, ``cylinder``, ``capsule``, ``sphere``, ``mesh`` or
        ``none`` (a bone of a URDF without visuals).
    """

    link: str
    kind: str
    origin: np.ndarray
    scale: np.ndarray
    color: tuple[float, float, float, float]
    source: str


@dataclass(frozen=True)
class Shape:
    """A placed :class:`Visual`: what one ``visualization_msgs/Marker`` shows.

    ``position`` (m) and ``orientation`` (quaternion x, y, z, w) in the root frame;
    ``kind``, ``scale``, ``color``, ``link`` as in :class:`Visual`.
    """

    link: str
    kind: str
    position: np.ndarray
    orientation: np.ndarray
    scale: np.ndarray
    color: tuple[float, float, float, float]


def _floats(text: str | None, n: int, what: str, default: Sequence[float] | None = None
            ) -> np.ndarray:
    if text is None:
        if default is None:
            raise ValueError(f"{what}: missing")
        return np.asarray(default, dtype=np.float64)
    try:
        values = np.array([float(t) for t in text.split()], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{what}: {text!r} is not {n} numbers") from None
    if values.shape != (n,) or not np.all(np.isfinite(values)):
        raise ValueError(f"{what}: {text!r} is not {n} finite numbers")
    return values


def _origin(elem: ET.Element | None, what: str) -> np.ndarray:
    """The 4x4 transform of a URDF ``<origin xyz rpy>`` (identity when absent)."""
    T = np.eye(4)
    if elem is None:
        return T
    xyz = _floats(elem.get("xyz"), 3, f"{what} origin xyz", (0.0, 0.0, 0.0))
    rpy = _floats(elem.get("rpy"), 3, f"{what} origin rpy", (0.0, 0.0, 0.0))
    T[:3, :3] = pin.rpy.rpyToMatrix(*rpy)
    T[:3, 3] = xyz
    return T


def _color(visual: ET.Element, materials: dict[str, tuple]) -> tuple[float, float, float, float]:
    mat = visual.find("material")
    if mat is not None:
        color = mat.find("color")
        if color is not None and color.get("rgba"):
            try:
                rgba = _floats(color.get("rgba"), 4, "material rgba")
                return tuple(float(c) for c in np.clip(rgba, 0.0, 1.0))  # type: ignore[return-value]
            except ValueError:
                pass
        if mat.get("name") in materials:
            return materials[mat.get("name")]
    return DEFAULT_COLOR


def _bone(link: str, end: np.ndarray, color, source: str) -> Visual | None:
    """A cylinder from the link origin to ``end`` (link frame), or None if too short."""
    length = float(np.linalg.norm(end))
    if length < _MIN_BONE_LENGTH:
        return None
    z = end / length
    # any rotation taking the cylinder's z axis onto the bone direction
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = end / 2.0
    r = min(max(BONE_RADIUS_FRACTION * length, BONE_RADIUS_MIN), BONE_RADIUS_MAX)
    return Visual(link, "cylinder", T, np.array([2 * r, 2 * r, length]), color, source)


def parse_visuals(urdf: str | os.PathLike) -> list[Visual]:
    """The visual shapes of a URDF (a file path, or the XML text itself), in file order.

    Raises
    ------
    UserError
        The file cannot be read, is not XML, or a visual is malformed (one line naming the
        file and the link).
    """
    text = str(urdf)
    where = "URDF text"
    if not text.lstrip().startswith("<"):
        where = f"URDF file {text!r}"
        try:
            text = Path(urdf).read_text(encoding="utf-8")
        except OSError as exc:
            raise UserError(f"cannot read {where}: {exc.strerror or exc}") from None
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise UserError(f"{where} is not valid XML: {exc}") from None
    materials: dict[str, tuple] = {}
    for mat in root.findall("material"):
        color = mat.find("color")
        if mat.get("name") and color is not None:
            try:
                materials[mat.get("name")] = tuple(
                    float(c) for c in np.clip(_floats(color.get("rgba"), 4, "rgba"), 0, 1))
            except ValueError:
                pass
    children: dict[str, list[np.ndarray]] = {}
    for joint in root.findall("joint"):
        parent = joint.find("parent")
        if parent is None or not parent.get("link"):
            continue
        try:
            T = _origin(joint.find("origin"), f"joint {joint.get('name')!r}")
        except ValueError as exc:
            raise UserError(f"{where}: {exc}") from None
        children.setdefault(parent.get("link"), []).append(T[:3, 3].copy())
    links = root.findall("link")
    any_visual = any(link.find("visual") is not None for link in links)
    out: list[Visual] = []
    for link in links:
        name = link.get("name", "")
        if not any_visual:
            for end in children.get(name, []):
                bone = _bone(name, end, DEFAULT_COLOR, "none")
                if bone is not None:
                    out.append(bone)
            continue
        for visual in link.findall("visual"):
            what = f"link {name!r} visual"
            try:
                T = _origin(visual.find("origin"), what)
                geom = visual.find("geometry")
                shape = None if geom is None else next(iter(geom), None)
                if shape is None:
                    continue
                color = _color(visual, materials)
                tag = shape.tag
                if tag == "box":
                    size = _floats(shape.get("size"), 3, f"{what} box size")
                    out.append(Visual(name, "box", T, size, color, tag))
                elif tag in ("cylinder", "capsule"):
                    r = float(_floats(shape.get("radius"), 1, f"{what} {tag} radius")[0])
                    length = float(_floats(shape.get("length"), 1, f"{what} {tag} length")[0])
                    out.append(Visual(name, "cylinder", T, np.array([2 * r, 2 * r, length]),
                                      color, tag))
                elif tag == "sphere":
                    r = float(_floats(shape.get("radius"), 1, f"{what} sphere radius")[0])
                    out.append(Visual(name, "sphere", T, np.full(3, 2 * r), color, tag))
                elif tag == "mesh":
                    ends = children.get(name, [])
                    bones = [b for b in (_bone(name, e, color, "mesh") for e in ends) if b]
                    if bones:
                        out.extend(bones)
                    else:
                        out.append(Visual(name, "sphere", T, np.full(3, 2 * BONE_RADIUS_MAX),
                                          color, "mesh"))
            except ValueError as exc:
                raise UserError(f"{where}: {exc}") from None
    return out


def model_bones(model: ArmModel) -> list[Visual]:
    """Without a URDF: a cylinder from each joint to each of its child joints, fixed to the
    parent joint's link (from the Pinocchio model's joint placements)."""
    m = model.model
    link_of: dict[int, str] = {}
    for f in m.frames:  # the body frame that sits at its joint (identity placement)
        if f.type == pin.FrameType.BODY and int(f.parentJoint) not in link_of and np.allclose(
                f.placement.homogeneous, np.eye(4)):
            link_of[int(f.parentJoint)] = str(f.name)
    out = []
    for j in range(1, m.njoints):
        parent = int(m.parents[j])
        if parent in link_of:
            bone = _bone(link_of[parent], np.array(m.jointPlacements[j].translation),
                         DEFAULT_COLOR, "none")
            if bone is not None:
                out.append(bone)
    hand = m.frames[model.hand_frame_id]  # and from the last joint to the hand
    if int(hand.parentJoint) in link_of:
        bone = _bone(link_of[int(hand.parentJoint)], np.array(hand.placement.translation),
                     DEFAULT_COLOR, "none")
        if bone is not None:
            out.append(bone)
    return out


def quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix, w >= 0."""
    q = np.array(pin.Quaternion(np.asarray(R, dtype=np.float64)).coeffs(), dtype=np.float64)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


class ArmMarkers:
    """Shapes and hand points of an arm at given joint angles.

    Parameters
    ----------
    model : ArmModel
        The arm (its Pinocchio model places the links; a model with locked joints works).
    urdf : path or XML text, optional
        Where the visuals are read from; default ``model.source`` (the file the model was
        loaded from).
    """

    def __init__(self, model: ArmModel, urdf: str | os.PathLike | None = None) -> None:
        self.model = model
        self.root_frame = model.root_frame
        self._data = model.model.createData()  # own data: never disturbs the model's
        if urdf is not None:
            visuals = parse_visuals(urdf)
        elif Path(model.source).is_file():
            visuals = parse_visuals(model.source)
        else:  # e.g. a model built from a /robot_description that is gone: bones only
            visuals = model_bones(model)
        frames = model.model
        self.visuals: list[Visual] = []
        self._frame_ids: list[int] = []
        for v in visuals:
            if frames.existFrame(v.link, pin.FrameType.BODY):
                self.visuals.append(v)
                self._frame_ids.append(int(frames.getFrameId(v.link, pin.FrameType.BODY)))
        self._hand = model.hand_frame_id

    def _fk(self, q) -> None:
        q = np.ascontiguousarray(q, dtype=np.float64)
        if q.shape != (self.model.n,):
            raise ValueError(f"q: expected shape ({self.model.n},), got {q.shape}")
        pin.forwardKinematics(self.model.model, self._data, q)
        pin.updateFramePlacements(self.model.model, self._data)

    def shapes(self, q) -> list[Shape]:
        """Every visual at joint angles ``q`` (model order, rad), root frame."""
        self._fk(q)
        out = []
        for v, fid in zip(self.visuals, self._frame_ids):
            placement = self._data.oMf[fid]
            R = placement.rotation @ v.origin[:3, :3]
            p = placement.rotation @ v.origin[:3, 3] + placement.translation
            out.append(Shape(v.link, v.kind, np.array(p), quaternion_xyzw(R), v.scale.copy(),
                             v.color))
        return out

    def hand(self, q) -> np.ndarray:
        """Hand position (m, root frame) at ``q``."""
        self._fk(q)
        return np.array(self._data.oMf[self._hand].translation)

    def hand_points(self, Q) -> np.ndarray:
        """Hand positions (N, 3) along joint vectors ``Q`` (N, n)."""
        Q = np.asarray(Q, dtype=np.float64).reshape(-1, self.model.n)
        return np.array([self.hand(q) for q in Q]).reshape(-1, 3)

    def joint_vector(self, names: Sequence[str], values: Sequence[float],
                     fill=None) -> np.ndarray | None:
        """``values`` given for ``names`` in model order; joints not named from ``fill`` (model
        order; None: they must all be named). None if a model joint is missing or lengths
        differ."""
        if len(names) != len(values):
            return None
        where = {str(n): i for i, n in enumerate(names)}
        out = np.empty(self.model.n)
        for i, j in enumerate(self.model.joint_names):
            if j in where:
                out[i] = float(values[where[j]])
            elif fill is not None:
                out[i] = float(fill[i])
            else:
                return None
        return out


def plan_at(times, positions, t: float) -> np.ndarray | None:
    """The planned angles at ``t`` s after a plan's start: linear interpolation between its
    points (``times`` (K,), ``positions`` (K, n)), the last point after its end; None before
    its start or for an empty plan."""
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    if len(times) == 0 or t < times[0]:
        return None
    positions = np.asarray(positions, dtype=np.float64).reshape(len(times), -1)
    if t >= times[-1]:
        return positions[-1].copy()
    return np.array([np.interp(t, times, positions[:, j]) for j in range(positions.shape[1])])
