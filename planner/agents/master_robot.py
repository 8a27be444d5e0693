"""A master robot as the agents (section 2.3.4): its link ellipsoid coordinates along a straight
end-effector path with a smooth trapezoidal speed profile, converted to joints by resolved-rate
IK (:func:`planner.model.ik.track_path`)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from planner.agents.world import AgentSnapshot, base_rotation
from planner.exceptions import SpecError
from planner.model.ik import track_path
from planner.model.robot import Robot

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
