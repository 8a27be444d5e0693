"""The agents' true motion (ground truth) in the four scenarios of section 2.3.4.

The world is what the sensor block of Fig. 2.1 measures: at every control step k (t = k Δt) each
agent ellipsoid i has a centre x_oi, a matrix P_i with (x − x_oi)ᵀ P_i (x − x_oi) = 1 on its surface
(P_i = R_i diag(r_i⁻²) R_iᵀ, the geometry-consistent form of (3.2)) and a true centre velocity ẋ_oi.
The estimators of section 4.2 only see sampled (and possibly noisy) copies of these; safety is
checked against them.

Two kinds of agents share the :class:`AgentModel` protocol:

* :class:`~planner.agents.human.HumanAgents` — ellipsoids whose motion is keyframed and interpolated
  by minimum-jerk segments (zero velocity and acceleration at every keyframe, a bell-shaped speed in
  between as in Fig. 2.8). Either free ellipsoids with keyframed centres (the planar worker of Fig.
  2.7), or the ellipsoids of a 3-D skeleton (Fig. 2.10b) driven by keyframed joint angles, so limb
  lengths stay exact; centre velocities are then obtained by complex-step differentiation of the
  skeleton's forward kinematics, exact to rounding.
* :class:`~planner.agents.master_robot.MasterRobotAgents` — the link ellipsoid coordinates of a
  master robot (same model as the slave) with a base offset; its joint trajectory follows a straight
  end-effector path with a smooth trapezoidal speed profile bounded by the stated task-space speed,
  converted to joints by resolved-rate IK (:func:`planner.model.ik.track_path`) and a cubic spline
  in the path parameter. It also exposes the measured joints q_m for the joint-space estimator
  (4.4)–(4.5) and the forward map q_m ↦ ellipsoids for its prediction.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, cast, runtime_checkable

import numpy as np

from planner.model.robot import Robot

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
