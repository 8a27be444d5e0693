"""Batched forward kinematics of a serial URDF chain (Jacobians: :mod:`planner.model.jacobians`).

The URDF is parsed once (yourdfpy) into a chain of revolute joints with the fixed transforms
between them collapsed: fixed joints, and *held* joints (prismatic joints such as a gripper's
fingers, or any joint the spec names in ``hold``) that stay at one value and so become fixed
transforms too (a ``<mimic>`` joint follows the held joint it mimics). Every function below then
works on numpy arrays with any leading batch shape ``(...)``, e.g. a whole planning horizon of
configurations in one call.

Conventions:
  * ``q`` has shape ``(..., n)``, n = number of actuated joints in chain order.
  * World axes ``z`` and origins ``o`` of the joints have shape ``(..., n, 3)``.
  * Position Jacobians have shape ``(..., 3, n)``.

For a revolute joint k with world axis z_k through o_k, a point p rigidly attached to a link
moved by joint k has dp/dq_k = z_k × (p − o_k); joints that do not move the link contribute 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yourdfpy

from planner.exceptions import SpecError


def _rotation_generators(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Skew matrix K of a unit axis and K², for Rodrigues' formula R = I + sinθ K + (1−cosθ) K²."""
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return k, k @ k


@dataclass(frozen=True)
class Chain:
    """A kinematic tree of revolute joints with collapsed fixed transforms.

    Attributes:
        joint_names: actuated joints in chain order.
        link_names: every link of the URDF.
        lower, upper, velocity: joint limits from the URDF, shape (n,).
        joint_parent: nearest actuated ancestor of each joint (−1: the base), shape (n,).
        joint_offset: fixed transform from the parent joint's frame to joint j's frame before
            its rotation, shape (n, 4, 4).
        joint_axis: rotation axis of each joint in its own frame, shape (n, 3).
        link_joint: nearest actuated ancestor of each link (−1: the base), shape (L,).
        link_offset: fixed transform from that joint's frame to the link frame, shape (L, 4, 4).
        moves: ``moves[l, j]`` is True when joint j moves link l, shape (L, n).
        held: the joints held at a fixed value (name, value), in URDF order; they are not
            among ``joint_names`` (a full configuration for a URDF viewer adds them back).
    """

    joint_names: tuple[str, ...]
    link_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    joint_parent: np.ndarray
    joint_offset: np.ndarray
    joint_axis: np.ndarray
    link_joint: np.ndarray
    link_offset: np.ndarray
    moves: np.ndarray
    _k: np.ndarray
    _k2: np.ndarray
    held: tuple[tuple[str, float], ...] = ()
    # Caches derived from the fields (set in __post_init__, not part of the constructor).
    _lin_b: np.ndarray = field(init=False, repr=False, compare=False)
    _lin_s: np.ndarray = field(init=False, repr=False, compare=False)
    _lin_c: np.ndarray = field(init=False, repr=False, compare=False)
    _serial: bool = field(init=False, repr=False, compare=False)
    _axis_z: bool = field(init=False, repr=False, compare=False)
    _upper_tri: np.ndarray = field(init=False, repr=False, compare=False)
    _strict_lower: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        k4 = np.zeros((self.n, 4, 4))
        k4[:, :3, :3] = self._k
        k24 = np.zeros((self.n, 4, 4))
        k24[:, :3, :3] = self._k2
        lin_s = self.joint_offset @ k4
        lin_c = self.joint_offset @ k24
        object.__setattr__(self, "_lin_b", self.joint_offset + lin_c)
        object.__setattr__(self, "_lin_s", lin_s)
        object.__setattr__(self, "_lin_c", lin_c)
        serial = bool(np.array_equal(self.joint_parent, np.arange(self.n) - 1))
        object.__setattr__(self, "_serial", serial)
        axis_z = bool(np.allclose(self.joint_axis, [0.0, 0.0, 1.0], atol=0.0))
        object.__setattr__(self, "_axis_z", axis_z)
        object.__setattr__(self, "_upper_tri", np.triu(np.ones((self.n, self.n))))
        object.__setattr__(self, "_strict_lower", np.tril(np.ones((self.n, self.n)), -1))

    @property
    def n(self) -> int:
        """Number of actuated joints."""
        return len(self.joint_names)

    @classmethod
    def from_urdf(cls, path: str | Path, hold: dict[str, float] | None = None) -> Chain:
        """Parse a URDF of revolute, continuous, prismatic and fixed joints.

        Revolute and continuous joints are planned unless ``hold`` names them; prismatic joints
        are held: at ``hold[name]`` if given, else at 0 clipped to their limits. A mimic joint
        of a held joint is held at multiplier·value + offset.

        Raises:
            SpecError: the file cannot be parsed, holds an unsupported joint type, ``hold``
                names an unknown joint or a value outside its limits, or a held joint mimics
                a planned one.
        """
        path = Path(path)
        hold = dict(hold or {})
        try:
            urdf = yourdfpy.URDF.load(
                str(path),
                build_scene_graph=False,
                load_meshes=False,
                build_collision_scene_graph=False,
            )
        except Exception as exc:  # yourdfpy raises several types on bad XML
            raise SpecError(f"{path}: cannot parse URDF ({exc})") from exc
        children: dict[str, list] = {}
        for joint in urdf.robot.joints:
            children.setdefault(joint.parent, []).append(joint)
        child_links = {joint.child for joint in urdf.robot.joints}
        roots = [link.name for link in urdf.robot.links if link.name not in child_links]
        if len(roots) != 1:
            raise SpecError(f"{path}: expected one root link, found {roots}")
        root = roots[0]
        held = _held_values(path, urdf.robot.joints, hold)

        joint_names: list[str] = []
        joint_parent: list[int] = []
        joint_offset: list[np.ndarray] = []
        joint_axis: list[np.ndarray] = []
        limits: list[tuple[float, float, float]] = []
        link_names: list[str] = [root]
        link_joint: list[int] = [-1]
        link_offset: list[np.ndarray] = [np.eye(4)]

        # Depth-first walk carrying (nearest actuated joint, transform from its frame).
        stack: list[tuple[str, int, np.ndarray]] = [(root, -1, np.eye(4))]
        while stack:
            link, anc, offset = stack.pop()
            for joint in children.get(link, []):
                origin = np.eye(4) if joint.origin is None else np.asarray(joint.origin, float)
                if joint.name in held:
                    child_anc = anc
                    child_off = offset @ origin @ _joint_motion(joint, held[joint.name])
                elif joint.type in ("revolute", "continuous"):
                    axis = np.asarray(joint.axis if joint.axis is not None else (1, 0, 0), float)
                    axis = axis / np.linalg.norm(axis)
                    joint_names.append(joint.name)
                    joint_parent.append(anc)
                    joint_offset.append(offset @ origin)
                    joint_axis.append(axis)
                    if joint.type == "continuous" or joint.limit is None:
                        lim = (-np.inf, np.inf, np.inf)
                    else:
                        lim = (
                            float(joint.limit.lower),
                            float(joint.limit.upper),
                            float(joint.limit.velocity or np.inf),
                        )
                    limits.append(lim)
                    child_anc, child_off = len(joint_names) - 1, np.eye(4)
                elif joint.type == "fixed":
                    child_anc, child_off = anc, offset @ origin
                else:
                    raise SpecError(
                        f"{path}: joint {joint.name!r} has unsupported type {joint.type}"
                    )
                link_names.append(joint.child)
                link_joint.append(child_anc)
                link_offset.append(child_off)
                stack.append((joint.child, child_anc, child_off))

        n = len(joint_names)
        moves = np.zeros((len(link_names), n), dtype=bool)
        for li, j in enumerate(link_joint):
            while j >= 0:
                moves[li, j] = True
                j = joint_parent[j]
        gens = [_rotation_generators(a) for a in joint_axis]
        lim_table = np.array(limits, dtype=float).reshape(n, 3)
        return cls(
            joint_names=tuple(joint_names),
            link_names=tuple(link_names),
            lower=lim_table[:, 0],
            upper=lim_table[:, 1],
            velocity=lim_table[:, 2],
            joint_parent=np.array(joint_parent, dtype=int),
            joint_offset=np.array(joint_offset).reshape(n, 4, 4),
            joint_axis=np.array(joint_axis).reshape(n, 3),
            link_joint=np.array(link_joint, dtype=int),
            link_offset=np.array(link_offset),
            moves=moves,
            _k=np.array([g[0] for g in gens]).reshape(n, 3, 3),
            _k2=np.array([g[1] for g in gens]).reshape(n, 3, 3),
            held=tuple((j.name, held[j.name]) for j in urdf.robot.joints if j.name in held),
        )

    def full_configuration(self, q: np.ndarray) -> dict[str, float]:
        """Every movable joint's value by name (planned from ``q``, held at theirs)."""
        out = {name: float(v) for name, v in zip(self.joint_names, np.asarray(q), strict=True)}
        out.update(self.held)
        return out

    def link_index(self, name: str) -> int:
        """Index of a link by name.

        Raises:
            SpecError: no link of that name.
        """
        try:
            return self.link_names.index(name)
        except ValueError:
            raise SpecError(f"unknown link {name!r}; links: {', '.join(self.link_names)}") from None

    def joint_frames(self, q: np.ndarray) -> np.ndarray:
        """World pose of every joint's frame after its rotation, shape (..., n, 4, 4).

        Joint j's frame is T_p · offset_j · R(q_j) with T_p its parent joint's frame (the base for
        p = −1).
        """
        q = np.asarray(q, dtype=float)
        batch = q.shape[:-1]
        n = self.n
        # Rodrigues folded into the fixed offsets: offset · R(θ) = B + sinθ·S − cosθ·C.
        s, c = np.sin(q)[..., None, None], np.cos(q)[..., None, None]
        local = self._lin_b + s * self._lin_s - c * self._lin_c  # (..., n, 4, 4)
        frames = np.empty((*batch, n, 4, 4))
        for j in range(n):  # the chain product is sequential by nature; parents come first
            p = j - 1 if self._serial else self.joint_parent[j]
            if p < 0:
                frames[..., j, :, :] = local[..., j, :, :]
            else:
                np.matmul(frames[..., p, :, :], local[..., j, :, :], out=frames[..., j, :, :])
        return frames

    def frames_ext(self, q: np.ndarray) -> np.ndarray:
        """The base frame (identity) followed by :meth:`joint_frames`, shape (..., n + 1, 4, 4).

        Index ``j + 1`` is joint j, index 0 the base, so ``link_joint + 1`` indexes a link's
        nearest actuated ancestor frame without a special case for links fixed to the base.
        """
        frames = self.joint_frames(q)
        out = np.empty((*frames.shape[:-3], self.n + 1, 4, 4))
        out[..., 0, :, :] = np.eye(4)
        out[..., 1:, :, :] = frames
        return out

    def link_poses(self, joint_frames: np.ndarray, links: np.ndarray | list[int]) -> np.ndarray:
        """World poses of the given links from :meth:`joint_frames`, (..., len(links), 4, 4)."""
        links = np.asarray(links, dtype=int)
        anc = self.link_joint[links]
        base = np.broadcast_to(np.eye(4), (*joint_frames.shape[:-3], len(links), 4, 4))
        frames = np.where(
            (anc >= 0)[:, None, None], joint_frames[..., np.maximum(anc, 0), :, :], base
        )
        return frames @ self.link_offset[links]

    def fk(self, q: np.ndarray) -> np.ndarray:
        """World pose of every link, shape (..., L, 4, 4), in the order of ``link_names``."""
        return self.frames_ext(q)[..., self.link_joint + 1, :, :] @ self.link_offset

    def axes_origins(self, joint_frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World axes z_k and origins o_k of the joints, each (..., n, 3)."""
        if self._axis_z:
            z = joint_frames[..., :3, 2]
        else:
            z = np.einsum("...ab,...b->...a", joint_frames[..., :3, :3], self.joint_axis)
        return z, joint_frames[..., :3, 3]


def rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (the URDF convention) of rpy (..., 3), shape (..., 3, 3)."""
    rpy = np.asarray(rpy, dtype=float)
    cr, cp, cy = np.cos(rpy[..., 0]), np.cos(rpy[..., 1]), np.cos(rpy[..., 2])
    sr, sp, sy = np.sin(rpy[..., 0]), np.sin(rpy[..., 1]), np.sin(rpy[..., 2])
    out = np.empty((*rpy.shape[:-1], 3, 3))
    out[..., 0, 0] = cy * cp
    out[..., 0, 1] = cy * sp * sr - sy * cr
    out[..., 0, 2] = cy * sp * cr + sy * sr
    out[..., 1, 0] = sy * cp
    out[..., 1, 1] = sy * sp * sr + cy * cr
    out[..., 1, 2] = sy * sp * cr - cy * sr
    out[..., 2, 0] = -sp
    out[..., 2, 1] = cp * sr
    out[..., 2, 2] = cp * cr
    return out


def matrix_rpy(rot: np.ndarray) -> np.ndarray:
    """The rpy (3,) of a rotation matrix, inverse of :func:`rpy_matrix` (pitch in [−π/2, π/2])."""
    pitch = math.atan2(-rot[2, 0], math.hypot(rot[0, 0], rot[1, 0]))
    if abs(math.cos(pitch)) < 1e-9:  # gimbal lock: put the whole rotation into roll
        return np.array([math.atan2(-rot[1, 2], rot[1, 1]), pitch, 0.0])
    return np.array([math.atan2(rot[2, 1], rot[2, 2]), pitch, math.atan2(rot[1, 0], rot[0, 0])])


def _unit_axis(joint: yourdfpy.Joint) -> np.ndarray:
    axis = np.asarray(joint.axis if joint.axis is not None else (1, 0, 0), float)
    return axis / np.linalg.norm(axis)


def _joint_motion(joint: yourdfpy.Joint, value: float) -> np.ndarray:
    """The 4×4 motion of a joint at ``value``: a rotation about or a shift along its axis."""
    axis = _unit_axis(joint)
    out = np.eye(4)
    if joint.type == "prismatic":
        out[:3, 3] = value * axis
    else:
        k, k2 = _rotation_generators(axis)
        out[:3, :3] += math.sin(value) * k + (1.0 - math.cos(value)) * k2
    return out


def _held_values(path: Path, joints: list, hold: dict[str, float]) -> dict[str, float]:
    """The value of every held joint: those named in ``hold``, every prismatic joint and every
    mimic of a held joint."""
    by_name = {j.name: j for j in joints}
    for name, value in hold.items():
        joint = by_name.get(name)
        if joint is None or joint.type == "fixed":
            raise SpecError(f"{path}: hold: {name!r} is not a movable joint of the URDF")
        if not math.isfinite(value):
            raise SpecError(f"{path}: hold: {name} must be finite")
        if joint.type in ("revolute", "prismatic") and joint.limit is not None:
            lo, hi = float(joint.limit.lower or 0.0), float(joint.limit.upper or 0.0)
            if not lo - 1e-12 <= value <= hi + 1e-12:
                raise SpecError(f"{path}: hold: {name} = {value:g} outside [{lo:g}, {hi:g}]")
    values: dict[str, float] = {}
    for joint in joints:
        if joint.mimic is not None:
            continue
        if joint.name in hold:
            values[joint.name] = float(hold[joint.name])
        elif joint.type == "prismatic":
            lo = hi = 0.0
            if joint.limit is not None:
                lo, hi = float(joint.limit.lower or 0.0), float(joint.limit.upper or 0.0)
            values[joint.name] = float(np.clip(0.0, lo, hi))
        elif joint.type not in ("revolute", "continuous", "fixed"):
            raise SpecError(f"{path}: joint {joint.name!r} has unsupported type {joint.type}")
    for joint in joints:
        if joint.mimic is None:
            continue
        source = joint.mimic.joint
        if source in values:
            mult = 1.0 if joint.mimic.multiplier is None else float(joint.mimic.multiplier)
            off = 0.0 if joint.mimic.offset is None else float(joint.mimic.offset)
            values[joint.name] = mult * values[source] + off
        elif joint.type == "prismatic" or joint.name in hold:
            raise SpecError(
                f"{path}: joint {joint.name!r} mimics {source!r}, which is not held "
                "(hold both, or neither)"
            )
        else:
            raise SpecError(
                f"{path}: joint {joint.name!r}: mimic joints are only supported when held"
            )
    return values
