"""Human agents (section 2.3.4): free ellipsoids with keyframed centres (the planar worker of
Fig. 2.7) or the ellipsoids of a 3-D skeleton (Fig. 2.10b) driven by keyframed joint angles,
interpolated by minimum-jerk segments (:class:`planner.agents.world.Keyframes`)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from planner.agents.world import AgentSnapshot, Keyframes, ellipsoid_matrices

_COMPLEX_STEP = 1e-30

# --------------------------------------------------------------------------------------------
# Human agents
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FreeEllipsoids:
    """Free agent ellipsoids with keyframed centres and fixed axes (e.g. the worker of Fig. 2.7).

    Attributes:
        names: ellipsoid names, (No,).
        radii: (No, m).
        axes: fixed rotation of each ellipsoid, (No, m, m).
        paths: keyframed centre of each ellipsoid (values (K_i, m)).
    """

    names: tuple[str, ...]
    radii: np.ndarray
    axes: np.ndarray
    paths: tuple[Keyframes, ...]

    @property
    def dim(self) -> int:
        return self.radii.shape[1]

    @property
    def duration(self) -> float:
        return max(p.end for p in self.paths)

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centres (..., No, m), rotations (..., No, m, m) and centre velocities at times t."""
        t = np.asarray(t, dtype=float)
        cv = [p(t) for p in self.paths]
        centers = np.stack([c for c, _ in cv], axis=-2)
        velocities = np.stack([v for _, v in cv], axis=-2)
        rot = np.broadcast_to(self.axes, (*t.shape, *self.axes.shape)).copy()
        return centers, rot, velocities

    def joints(self, t: float) -> dict[str, np.ndarray]:
        """Named points for drawing: the ellipsoid centres."""
        centers = self.pose(np.asarray(t))[0]
        return dict(zip(self.names, centers, strict=True))


#: Degrees of freedom of :class:`Skeleton` (radians), in the order of the keyframe vectors.
SKELETON_DOFS: tuple[str, ...] = (
    "lean",
    "left_shoulder_flexion",
    "left_shoulder_abduction",
    "left_elbow_flexion",
    "right_shoulder_flexion",
    "right_shoulder_abduction",
    "right_elbow_flexion",
)

#: Segment dimensions of :class:`Skeleton` (metres).
SKELETON_DIMENSIONS: tuple[str, ...] = (
    "hip_half_width",
    "thigh",
    "shank",
    "foot",
    "lower_back",
    "upper_back",
    "chest",
    "head",
    "shoulder_half_width",
    "shoulder_drop",
    "upper_arm",
    "forearm",
    "hand",
)

#: Joints computed by :meth:`Skeleton.joints` (bone end points of the ellipsoids).
SKELETON_JOINTS: tuple[str, ...] = (
    "pelvis",
    "spine",
    "chest",
    "neck",
    "head_top",
    *(
        f"{side}_{j}"
        for side in ("left", "right")
        for j in ("hip", "knee", "ankle", "toe", "shoulder", "elbow", "wrist", "fist")
    ),
)


#: |reference axis projected off the bone| below which the bone counts as along it (0/0).
PARALLEL_TOL = 1e-6


def _normalize(v: np.ndarray) -> np.ndarray:
    """v/‖v‖ along the last axis, complex-step safe (no abs)."""
    return v / np.sqrt(np.sum(v * v, axis=-1, keepdims=True))


@dataclass(frozen=True)
class Skeleton:
    """A standing worker (Fig. 2.10): straight legs, a three-segment spine hinged at the pelvis,
    head, clavicles and two arms, built from segment lengths.

    Body frame: forward f = (cos ψ, sin ψ, 0), left l = (−sin ψ, cos ψ, 0), up u = z. The torso
    leans by ``lean`` β about l (u′ = cos β u + sin β f, f′ = cos β f − sin β u). An upper arm
    hangs along −u′ at rest; shoulder flexion φ swings it forward, abduction α sideways (outward
    positive): d_u = sin φ cos α f′ ± sin α l − cos φ cos α u′. The elbow flexes by ε about
    the axis a = normalise(l − (l·d_u) d_u): d_f = cos ε d_u + sin ε (d_u × a); the hand
    continues the forearm to the fist centre.

    Attributes:
        pelvis: pelvis position in world, (3,).
        facing: heading ψ (rad) of the forward direction f.
        dims: segment lengths, keys :data:`SKELETON_DIMENSIONS`.
    """

    pelvis: np.ndarray
    facing: float
    dims: Mapping[str, float]

    @property
    def frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Forward, left and up unit vectors (f, l, u)."""
        c, s = np.cos(self.facing), np.sin(self.facing)
        return np.array([c, s, 0.0]), np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0])

    def joints(self, dofs: np.ndarray) -> dict[str, np.ndarray]:
        """World joint positions for DOF vectors (..., len(SKELETON_DOFS)), each (..., 3).

        Works with complex ``dofs`` (complex-step differentiation).
        """
        d = self.dims
        f, l, u = self.frame
        dofs = np.asarray(dofs)
        lean = dofs[..., 0:1]
        up = np.cos(lean) * u + np.sin(lean) * f
        fwd = np.cos(lean) * f - np.sin(lean) * u
        pelvis = self.pelvis + 0 * up  # broadcast to the batch (and dtype)
        out: dict[str, np.ndarray] = {"pelvis": pelvis}
        out["spine"] = pelvis + d["lower_back"] * up
        out["chest"] = out["spine"] + d["upper_back"] * up
        out["neck"] = out["chest"] + d["chest"] * up
        out["head_top"] = out["neck"] + d["head"] * up
        for side, sign, k in (("left", 1.0, 1), ("right", -1.0, 4)):
            hip = pelvis + sign * d["hip_half_width"] * l
            out[f"{side}_hip"] = hip
            out[f"{side}_knee"] = hip - d["thigh"] * u
            out[f"{side}_ankle"] = out[f"{side}_knee"] - d["shank"] * u
            out[f"{side}_toe"] = out[f"{side}_ankle"] + d["foot"] * f
            shoulder = out["neck"] - d["shoulder_drop"] * up + sign * d["shoulder_half_width"] * l
            phi, alpha, eps = (dofs[..., j : j + 1] for j in (k, k + 1, k + 2))
            d_u = (
                np.sin(phi) * np.cos(alpha) * fwd
                + sign * np.sin(alpha) * l
                - np.cos(phi) * np.cos(alpha) * up
            )
            axis = _normalize(l - np.sum(l * d_u, axis=-1, keepdims=True) * d_u)
            d_f = np.cos(eps) * d_u + np.sin(eps) * np.cross(d_u, axis)
            out[f"{side}_shoulder"] = shoulder
            out[f"{side}_elbow"] = shoulder + d["upper_arm"] * d_u
            out[f"{side}_wrist"] = out[f"{side}_elbow"] + d["forearm"] * d_f
            out[f"{side}_fist"] = out[f"{side}_wrist"] + d["hand"] * d_f
        return out


@dataclass(frozen=True)
class BoneEllipsoid:
    """An agent ellipsoid on a skeleton bone a → b.

    Its centre is a + at·(b − a), its first axis points along the bone and its second along the
    body axis (l or f, chosen as the one most perpendicular to the bone at rest) made orthogonal.

    Attributes:
        name: ellipsoid name.
        bone: joint names (a, b).
        at: position of the centre along the bone (0.5 = midpoint, 1 = at b).
        radii: (along the bone, second axis, third axis).
    """

    name: str
    bone: tuple[str, str]
    at: float
    radii: np.ndarray


@dataclass(frozen=True)
class SkeletonMotion:
    """Ellipsoids on a keyframed :class:`Skeleton` (section 2.3.4, Figs. 2.10–2.12).

    Attributes:
        skeleton: the body.
        ellipsoids: the agent ellipsoids on its bones.
        keyframes: DOF vectors over time (values (K, len(SKELETON_DOFS))).
    """

    skeleton: Skeleton
    ellipsoids: tuple[BoneEllipsoid, ...]
    keyframes: Keyframes
    _ref: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        rest = self.skeleton.joints(self.keyframes.values[0])
        f, l, _ = self.skeleton.frame
        refs = []
        for e in self.ellipsoids:
            for j in e.bone:
                if j not in rest:
                    raise ValueError(f"ellipsoid {e.name!r}: unknown joint {j!r}")
            bone = rest[e.bone[1]] - rest[e.bone[0]]
            norm = float(np.linalg.norm(bone))
            if norm < 1e-6:
                raise ValueError(f"ellipsoid {e.name!r}: bone {e.bone} has zero length")
            refs.append(l if abs(bone @ l) / norm <= 0.7 else f)
        object.__setattr__(self, "_ref", np.array(refs))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(e.name for e in self.ellipsoids)

    @property
    def radii(self) -> np.ndarray:
        return np.array([e.radii for e in self.ellipsoids])

    @property
    def dim(self) -> int:
        return 3

    @property
    def duration(self) -> float:
        return self.keyframes.end

    def _centers(self, joints: dict[str, np.ndarray]) -> np.ndarray:
        return np.stack(
            [(1 - e.at) * joints[e.bone[0]] + e.at * joints[e.bone[1]] for e in self.ellipsoids],
            axis=-2,
        )

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centres (..., No, 3), rotations (..., No, 3, 3) and exact centre velocities at t."""
        dofs, rates = self.keyframes(t)
        # ẋ = (∂x/∂θ) θ̇ by complex-step differentiation along θ̇: x(θ + i h θ̇) = x + i h ẋ + O(h²),
        # so with h = 1e-30 the real part is x and the imaginary part h ẋ, both exact to rounding.
        pert = self.skeleton.joints(dofs + 1j * _COMPLEX_STEP * rates)
        joints = {k: np.real(v) for k, v in pert.items()}
        centers = self._centers(joints)
        velocities = np.imag(self._centers(pert)) / _COMPLEX_STEP
        a = np.stack([joints[e.bone[0]] for e in self.ellipsoids], axis=-2)
        b = np.stack([joints[e.bone[1]] for e in self.ellipsoids], axis=-2)
        e1 = _normalize(b - a)
        ref = self._ref - np.sum(self._ref * e1, axis=-1, keepdims=True) * e1
        parallel = np.sum(ref * ref, axis=-1, keepdims=True) < PARALLEL_TOL**2
        if np.any(parallel):  # a bone turned onto its reference axis: any other axis will do
            alt = np.eye(3)[np.argmin(np.abs(e1), axis=-1)]  # the axis least along the bone
            alt = alt - np.sum(alt * e1, axis=-1, keepdims=True) * e1
            ref = np.where(parallel, alt, ref)
        e2 = _normalize(ref)
        e3 = np.cross(e1, e2)
        return centers, np.stack([e1, e2, e3], axis=-1), velocities

    def joints(self, t: float) -> dict[str, np.ndarray]:
        """Skeleton joint positions at time t (for drawing)."""
        return self.skeleton.joints(self.keyframes(np.asarray(t))[0])


class HumanAgents:
    """A human worker as agent ellipsoids with keyframed ground-truth motion.

    Attributes:
        kind: ``"human"``.
        names: ellipsoid names.
        n_agents: N_o.
        dim: m.
        groups: named index groups (e.g. hands) for dragging in the app.
        radii: (No, m).
        dt: control period Δt.
        duration: time after which the worker is at rest.
        motion: the underlying :class:`FreeEllipsoids` or :class:`SkeletonMotion`.
    """

    kind = "human"

    def __init__(
        self, motion: FreeEllipsoids | SkeletonMotion, *, dt: float, groups: dict[str, list[int]]
    ) -> None:
        self.motion = motion
        self.dt = float(dt)
        self.names = motion.names
        self.radii = motion.radii
        self.n_agents = len(self.names)
        self.dim = motion.dim
        self.groups = {k: list(v) for k, v in groups.items()}
        self.duration = motion.duration

    def pose(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centres, rotations and velocities at times t (any shape, seconds)."""
        return self.motion.pose(np.asarray(t, dtype=float))

    def snapshot_at(self, t: float) -> AgentSnapshot:
        """True ellipsoids at time t."""
        centers, rot, vel = self.pose(t)
        return AgentSnapshot(centers, ellipsoid_matrices(rot, self.radii), vel, rot)

    def snapshot(self, step: int) -> AgentSnapshot:
        """True ellipsoids at control step ``step``."""
        return self.snapshot_at(step * self.dt)

    def rotations(self, step: int) -> np.ndarray:
        """Axes of each ellipsoid at ``step``, (No, m, m)."""
        return self.pose(step * self.dt)[1]

    def skeleton_joints(self, step: int) -> dict[str, np.ndarray]:
        """Named points for drawing (skeleton joints, or the free ellipsoids' centres)."""
        return self.motion.joints(step * self.dt)
