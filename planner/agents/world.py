"""The agents' true motion (ground truth) in the four scenarios of section 2.3.4.

The world is what the sensor block of Fig. 2.1 measures: at every control step k (t = k Δt) each
agent ellipsoid i has a centre x_oi, a matrix P_i with (x − x_oi)ᵀ P_i (x − x_oi) = 1 on its surface
(P_i = R_i diag(r_i⁻²) R_iᵀ, the geometry-consistent form of (3.2)) and a true centre velocity ẋ_oi.
The estimators of section 4.2 only see sampled (and possibly noisy) copies of these; safety is
checked against them.

Two kinds of agents share the :class:`AgentModel` protocol:

* :class:`HumanAgents` — ellipsoids whose motion is keyframed and interpolated by minimum-jerk
  segments (zero velocity and acceleration at every keyframe, a bell-shaped speed in between as in
  Fig. 2.8). Either free ellipsoids with keyframed centres (the planar worker of Fig. 2.7), or the
  ellipsoids of a 3-D skeleton (Fig. 2.10b) driven by keyframed joint angles, so limb lengths stay
  exact; centre velocities are then obtained by complex-step differentiation of the skeleton's
  forward kinematics, exact to rounding.
* :class:`MasterRobotAgents` — the link ellipsoid coordinates of a master robot (same model as the
  slave) with a base offset; its joint trajectory follows a straight end-effector path with a
  smooth trapezoidal speed profile bounded by the stated task-space speed, converted to joints by
  resolved-rate IK (:func:`planner.model.ik.track_path`) and a cubic spline in the path parameter.
  It also exposes the measured joints q_m for the joint-space estimator (4.4)–(4.5) and the
  forward map q_m ↦ ellipsoids for its prediction.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol, cast, runtime_checkable

import numpy as np
from scipy.interpolate import CubicSpline

from planner.exceptions import SpecError
from planner.model.ik import track_path
from planner.model.robot import Robot

_COMPLEX_STEP = 1e-30


# --------------------------------------------------------------------------------------------
# Common interface
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AgentSnapshot:
    """The true agent ellipsoids at one control step.

    Attributes:
        centers: x_oi, (No, m).
        matrices: P_i = R diag(r⁻²) Rᵀ, (No, m, m).
        velocities: ẋ_oi, true centre velocities, (No, m).
        rotations: the ellipsoids' axes (columns) when the model knows them, else None.
    """

    centers: np.ndarray
    matrices: np.ndarray
    velocities: np.ndarray
    rotations: np.ndarray | None = None  # axes (columns) of each ellipsoid, (No, m, m)


@runtime_checkable
class AgentModel(Protocol):
    """Ground-truth motion of a set of agent ellipsoids."""

    kind: str
    n_agents: int
    dim: int
    groups: dict[str, list[int]]
    radii: np.ndarray

    def snapshot(self, step: int) -> AgentSnapshot:
        """True ellipsoids at control step ``step`` (t = step·Δt)."""
        ...

    def rotations(self, step: int) -> np.ndarray:
        """Axes (columns) of each agent ellipsoid at ``step``, (No, m, m)."""
        ...


class MasterAgentModel(AgentModel, Protocol):
    """An agent model of ``kind == "robot"``: a master robot's ellipsoids, driven by its joints
    (:class:`MasterRobotAgents`, or a wrapper of it that delegates these)."""

    robot: Robot
    base_rot: np.ndarray

    def joint_state_at(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def joint_position(self, step: int) -> np.ndarray: ...

    def ellipsoids_from_joints(self, q_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def ellipsoid_velocities(self, q_m: np.ndarray, qd_m: np.ndarray) -> np.ndarray: ...


def as_master(agents: AgentModel) -> MasterAgentModel:
    """``agents`` as a master robot's model (``kind == "robot"``; ValueError otherwise)."""
    if agents.kind != "robot":
        raise ValueError(f"not a master robot's agents (kind {agents.kind!r})")
    return cast(MasterAgentModel, agents)


def ellipsoid_matrices(rotations: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """P = R diag(r⁻²) Rᵀ for rotations (..., No, m, m) and radii (No, m), cf. (3.1)–(3.3)."""
    return np.einsum("...ab,...b,...cb->...ac", rotations, 1.0 / radii**2, rotations)


def rotation_2d(angle: float) -> np.ndarray:
    """Planar rotation matrix."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def rotation_rpy(rpy: Sequence[float] | np.ndarray) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (URDF convention)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def base_rotation(dim: int, yaw: float) -> np.ndarray:
    """Rotation about world z by ``yaw`` in task space of dimension ``dim`` (2 or 3)."""
    rot = rotation_rpy((0.0, 0.0, yaw))
    return rot[:dim, :dim]


# --------------------------------------------------------------------------------------------
# Keyframes with minimum-jerk interpolation
# --------------------------------------------------------------------------------------------


def min_jerk(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """σ(τ) = 10τ³ − 15τ⁴ + 6τ⁵ and dσ/dτ on τ ∈ [0, 1] (clamped outside)."""
    tau = np.clip(tau, 0.0, 1.0)
    sigma = tau**3 * (10.0 + tau * (-15.0 + 6.0 * tau))
    dsigma = 30.0 * tau**2 * (1.0 - tau) ** 2
    return sigma, dsigma


@dataclass(frozen=True)
class Keyframes:
    """Values at strictly increasing times, blended by minimum-jerk segments.

    Between keyframes k and k+1, v(t) = v_k + (v_{k+1} − v_k) σ((t − t_k)/(t_{k+1} − t_k)); the
    motion rests at every keyframe and is clamped before the first and after the last one. It is
    C² (continuous acceleration) with an exactly known derivative.

    Attributes:
        times: (K,), strictly increasing.
        values: (K, d).
    """

    times: np.ndarray
    values: np.ndarray

    def __post_init__(self) -> None:
        if self.times.ndim != 1 or self.values.shape[0] != len(self.times) or len(self.times) < 1:
            raise ValueError("keyframes: times (K,) and values (K, d) must match, K ≥ 1")
        if np.any(np.diff(self.times) <= 0):
            raise ValueError("keyframes: times must be strictly increasing")

    @property
    def end(self) -> float:
        """Time of the last keyframe (the motion is at rest afterwards)."""
        return float(self.times[-1])

    def __call__(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Value and rate at times t (...,), each (..., d)."""
        t = np.asarray(t, dtype=float)
        if len(self.times) == 1:
            shape = (*t.shape, self.values.shape[1])
            return np.broadcast_to(self.values[0], shape).copy(), np.zeros(shape)
        k = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        t0, t1 = self.times[k], self.times[k + 1]
        sigma, dsigma = min_jerk((t - t0) / (t1 - t0))
        v0, dv = self.values[k], self.values[k + 1] - self.values[k]
        return v0 + sigma[..., None] * dv, (dsigma / (t1 - t0))[..., None] * dv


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


# --------------------------------------------------------------------------------------------
# Master robot
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SpeedProfile:
    """Stop-to-stop travel of a distance L with a smooth trapezoidal speed.

    The speed rises as v_p (1 − cos(π τ/T_a))/2 over the ramp time T_a, cruises at v_p and falls
    symmetrically; v_p = v_max when L ≥ v_max T_a (duration T = T_a + L/v_p), otherwise
    v_p = L/T_a (duration 2 T_a). Acceleration is continuous and zero at both ends.

    Attributes:
        length: L (m).
        max_speed: v_max (m/s).
        ramp: T_a (s).
    """

    length: float
    max_speed: float
    ramp: float

    @property
    def peak(self) -> float:
        """v_p."""
        return min(self.max_speed, self.length / self.ramp)

    @property
    def duration(self) -> float:
        """T."""
        return self.ramp + self.length / self.peak

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance travelled and speed at times t (...,) since the start."""
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        vp, ta, total = self.peak, self.ramp, self.duration

        def ramp(tt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            w = np.pi * tt / ta
            return 0.5 * vp * (tt - np.sin(w) * ta / np.pi), 0.5 * vp * (1.0 - np.cos(w))

        up_s, up_v = ramp(np.minimum(t, ta))
        down_s, down_v = ramp(np.minimum(total - t, ta))
        cruise = vp * (t - ta)
        s = np.where(t <= ta, up_s, np.where(t >= total - ta, self.length - down_s, up_s + cruise))
        v = np.where(t <= ta, up_v, np.where(t >= total - ta, down_v, vp))
        return s, v


@dataclass(frozen=True)
class _Segment:
    t0: float
    t1: float
    spline: CubicSpline | None  # q(s), s ∈ [0, 1]; None: hold
    profile: SpeedProfile | None
    reverse: bool
    q_hold: np.ndarray


@dataclass(frozen=True)
class JointTrajectory:
    """Piecewise joint trajectory: holds and traversals of joint-space splines q(s).

    Attributes:
        segments: consecutive time intervals.
        duration: end of the last segment (the robot rests afterwards).
    """

    segments: tuple[_Segment, ...]

    @property
    def duration(self) -> float:
        return self.segments[-1].t1

    def __call__(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """q and q̇ at times t (...,), each (..., n)."""
        t = np.asarray(t, dtype=float)
        n = len(self.segments[0].q_hold)
        q = np.broadcast_to(self.segments[-1].q_hold, (*t.shape, n)).copy()
        qd = np.zeros((*t.shape, n))
        for k, seg in enumerate(self.segments):
            mask = (t < seg.t1) if k == 0 else (t >= seg.t0) & (t < seg.t1)
            if not np.any(mask):
                continue
            if seg.spline is None:
                q[mask] = seg.q_hold
                continue
            assert seg.profile is not None
            dist, speed = seg.profile(t[mask] - seg.t0)
            s, sd = dist / seg.profile.length, speed / seg.profile.length
            if seg.reverse:
                s, sd = 1.0 - s, -sd
            q[mask] = seg.spline(s)
            qd[mask] = seg.spline(s, 1) * sd[:, None]
        return q, qd


class MasterRobotAgents:
    """The link ellipsoid coordinates of a master robot as agents (section 2.3.4, 4.2.2).

    World coordinates of the master's ellipsoids: x = R_b x_local + p_b, P = R_b Q R_bᵀ with the
    base rotation R_b (yaw about z) and position p_b; P_i = Q_j of its link ellipsoid coordinates.

    Attributes:
        kind: ``"robot"``.
        robot: the master's model.
        base_position: p_b, (m,).
        base_yaw: yaw of the base about world z (rad).
        base_rot: R_b, (m, m).
        trajectory: q_m(t).
        n_agents, dim, groups, radii, dt, duration: see :class:`AgentModel`.
    """

    kind = "robot"

    def __init__(
        self,
        robot: Robot,
        trajectory: JointTrajectory,
        *,
        base_position: np.ndarray,
        base_yaw: float,
        dt: float,
    ) -> None:
        self.robot = robot
        self.trajectory = trajectory
        self.dim = robot.task_dim
        self.base_position = np.asarray(base_position, dtype=float)
        self.base_yaw = float(base_yaw)
        self.base_rot = base_rotation(self.dim, self.base_yaw)
        self.dt = float(dt)
        self.n_agents = robot.n_ell
        self.radii = robot.ell_radii
        self.groups = {"master": list(range(self.n_agents))}
        self.duration = trajectory.duration

    @classmethod
    def from_route(
        cls,
        robot: Robot,
        *,
        base_position: np.ndarray,
        base_yaw: float,
        waypoints: np.ndarray,
        q_start: np.ndarray,
        max_speed: float,
        ramp_time: float,
        dwell: float,
        start_time: float = 0.0,
        cycles: int = 1,
        dt: float,
        path_step: float = 0.005,
    ) -> MasterRobotAgents:
        """A master travelling a polyline of end-effector waypoints and back (Figs. 2.14, 2.16).

        Each cycle: every leg W_k → W_{k+1} from rest to rest with a :class:`SpeedProfile`, a dwell
        at the last waypoint, then the same joint path backwards ("the same but mirrored motion").
        Joints come from resolved-rate IK along each straight leg sampled every ``path_step``,
        starting at ``q_start`` (which selects the IK branch), then a cubic spline in s.

        Args:
            robot: the master's model.
            base_position: p_b in world, (m,).
            base_yaw: base yaw about world z (rad).
            waypoints: end-effector waypoints in world, (W ≥ 2, m).
            q_start: master configuration at ``waypoints[0]``, (n,).
            max_speed: end-effector speed bound (m/s).
            ramp_time: T_a of the speed profile (s).
            dwell: rest at the last waypoint (s).
            start_time: rest at the first waypoint before moving (s).
            cycles: number of out-and-back routes.
            dt: control period.
            path_step: IK sampling step along the path (m).

        Raises:
            SpecError: a waypoint is unreachable or the path leaves the joint limits.
        """
        dim = robot.task_dim
        rot = base_rotation(dim, base_yaw)
        p_b = np.asarray(base_position, dtype=float)
        local = (np.asarray(waypoints, dtype=float) - p_b) @ rot  # R_bᵀ (x − p_b), row-wise
        q = np.asarray(q_start, dtype=float)
        legs: list[tuple[CubicSpline, SpeedProfile]] = []
        for a, b in itertools.pairwise(local):
            length = float(np.linalg.norm(b - a))
            if length <= 0:
                raise SpecError("master route: consecutive waypoints coincide")
            k = max(int(np.ceil(length / path_step)), 8)
            s = np.linspace(0.0, 1.0, k + 1)
            qs = track_path(robot, a + s[:, None] * (b - a), q)
            legs.append((CubicSpline(s, qs, axis=0), SpeedProfile(length, max_speed, ramp_time)))
            q = qs[-1]
        segments: list[_Segment] = []
        t = 0.0
        q_first = legs[0][0](0.0)

        def hold(duration: float, q_hold: np.ndarray) -> None:
            nonlocal t
            if duration > 0:
                segments.append(_Segment(t, t + duration, None, None, False, q_hold))
                t += duration

        hold(start_time, q_first)
        for _ in range(cycles):
            for spline, prof in legs:
                segments.append(_Segment(t, t + prof.duration, spline, prof, False, spline(1.0)))
                t += prof.duration
            hold(dwell, legs[-1][0](1.0))
            for spline, prof in reversed(legs):
                segments.append(_Segment(t, t + prof.duration, spline, prof, True, spline(0.0)))
                t += prof.duration
        return cls(
            robot, JointTrajectory(tuple(segments)), base_position=p_b, base_yaw=base_yaw, dt=dt
        )

    # -- the master's joints (what the estimator (4.4)-(4.5) measures) -------------------------

    def joint_state_at(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """q_m and q̇_m at times t."""
        return self.trajectory(t)

    def joint_position(self, step: int) -> np.ndarray:
        """Measured master joints q_m at control step ``step``, (n,)."""
        return self.trajectory(step * self.dt)[0]

    def joint_velocity(self, step: int) -> np.ndarray:
        """True master joint velocities at ``step``, (n,)."""
        return self.trajectory(step * self.dt)[1]

    # -- joints to world ellipsoids ------------------------------------------------------------

    def ellipsoids_from_joints(self, q_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World centres (..., No, m) and matrices P (..., No, m, m) at master joints (..., n).

        Used to predict the agents through forward kinematics from (4.5).
        """
        q_m = np.asarray(q_m, dtype=float)
        state = self.robot.link_state(q_m, np.zeros_like(q_m))
        rot = self.base_rot
        centers = state.center @ rot.T + self.base_position
        matrices = rot @ state.Q @ rot.T
        return centers, matrices

    def ellipsoid_velocities(self, q_m: np.ndarray, qd_m: np.ndarray) -> np.ndarray:
        """World centre velocities J(q_m) q̇_m, (..., No, m)."""
        state = self.robot.link_state(np.asarray(q_m, float), np.asarray(qd_m, float))
        return state.vel @ self.base_rot.T

    def end_effector_position(self, q_m: np.ndarray) -> np.ndarray:
        """World end-effector position at master joints (..., n), (..., m)."""
        return self.robot.end_effector(np.asarray(q_m, float)).pos @ self.base_rot.T + (
            self.base_position
        )

    # -- AgentModel ----------------------------------------------------------------------------

    def snapshot_at(self, t: float) -> AgentSnapshot:
        """True master ellipsoids at time t."""
        q, qd = self.trajectory(t)
        state = self.robot.link_state(q, qd)
        rot = self.base_rot
        return AgentSnapshot(
            centers=state.center @ rot.T + self.base_position,
            matrices=rot @ state.Q @ rot.T,
            velocities=state.vel @ rot.T,
            rotations=rot @ state.rotation,
        )

    def snapshot(self, step: int) -> AgentSnapshot:
        """True master ellipsoids at control step ``step``."""
        return self.snapshot_at(step * self.dt)

    def rotations(self, step: int) -> np.ndarray:
        """World axes of the master's ellipsoids at ``step``, (No, m, m)."""
        q = self.joint_position(step)
        return self.base_rot @ self.robot.link_state(q, np.zeros_like(q)).rotation
