"""Drags of agents in the browser demo, as pure numerics: the world as a person reshapes it.

:class:`InteractiveAgents` wraps a scenario's agent model and presents the same interface to the
:class:`~planner.simulation.Simulation` (``kind``, ``n_agents``, ``snapshot(step)``, … and, for a
master robot, ``joint_position(step)``), so the sensor and the estimator see a dragged agent
exactly as a camera would: through its pose at the control steps.

* Human agents: a *group* (a hand, an arm) is grabbed with the pose of its handle; afterwards its
  ellipsoids follow the handle rigidly, x' = R_rel (x₀ − p₀) + p and P' = R_rel P₀ R_relᵀ with
  R_rel = R R₀ᵀ, and its scripted motion is suspended until :meth:`InteractiveAgents.resume` or
  :meth:`InteractiveAgents.reset`. The truth velocity ẋ_oi of every agent is then the finite
  difference of its centre over the last ``velocity_window_s`` of control steps, so the momentum
  safety index (3.11) sees the velocity of the drag.
* A master robot: the draggable thing is its end-effector target. The master follows it through
  inverse kinematics (:func:`planner.model.ik.solve_ik`, seeded at its current joints) at its joint
  velocity limits, so its joints -- what the joint-space estimator (4.4) measures -- move as a real
  master's would; its ellipsoids and their velocities come from its joints and joint velocities.
  After :meth:`~InteractiveAgents.resume` it returns to its script at the same limits.

A person's hand cannot jump. With ``motion_bounds`` (per group: max speed in m/s and max
acceleration in m/s²) a dragged human group does not take the pointer's pose at once: a
:class:`MotionLimiter` (a second-order follower) moves it towards the pointer once per control step,
never faster or harder than the bounds, until it reaches the pointer when the pointer stops. A
browser that sends its pointer in jumps (a slow page, a quick flick) then still gives the
estimator a motion a person could make. While :attr:`InteractiveAgents.limit_motion` is off (the
demo is paused: no time passes) a drag places the group at once, as before.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from planner.exceptions import EllipsafeError, SpecError

#: The pointer "outruns" a follower once it is farther ahead than the follower's steady lag at
#: full speed (v²/2a, the distance it needs to stop) plus this margin (m).
OUTRUN_MARGIN = 0.02
_REACHED = 1e-9  # m (or rad): closer than this, a follower slower than one step's Δv stops on it


class MotionLimiter:
    """A point following a target with bounded speed and acceleration (a second-order follower).

    Each :meth:`step` of Δt heads for the target at the highest speed from which it can still stop
    on it (decelerating by ``max_acceleration``·Δt per step: from distance d that is
    a·Δt·(√(1/4 + 2d/(aΔt²)) − 1/2), and never more than d/Δt or ``max_speed``), changing its
    velocity by at most ``max_acceleration``·Δt. So, at every step, with p_k its positions:
    ‖p_(k+1) − p_k‖/Δt ≤ max_speed and ‖p_(k+1) − 2p_k + p_(k−1)‖/Δt² ≤ max_acceleration; a target
    that stops is reached exactly, with zero velocity, without overshooting it.

    Args:
        max_speed: bound on the speed (m/s, or rad/s for an angle), > 0.
        max_acceleration: bound on the acceleration (m/s², rad/s²), > 0.
        dt: the step Δt (s), > 0.
        position: the start (any shape: a point (m,), an angle (1,), …); it starts at rest.

    Raises:
        EllipsafeError: a bound or Δt not a positive finite number, a non-finite start.
    """

    def __init__(
        self, max_speed: float, max_acceleration: float, dt: float, position: np.ndarray
    ) -> None:
        for name, value in (
            ("max_speed", max_speed),
            ("max_acceleration", max_acceleration),
            ("dt", dt),
        ):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise EllipsafeError(
                    f"motion limiter: {name} must be a positive number, got {value!r}"
                )
        self.max_speed = float(max_speed)
        self.max_acceleration = float(max_acceleration)
        self.dt = float(dt)
        self.outrun_distance = self.max_speed**2 / (2 * self.max_acceleration) + OUTRUN_MARGIN
        self.reset(position)

    def reset(self, position: np.ndarray) -> None:
        """Put the follower at ``position``, at rest."""
        p = np.array(position, dtype=float)
        if not np.all(np.isfinite(p)):
            raise EllipsafeError("motion limiter: the position must be finite")
        self.position = p
        self.velocity = np.zeros_like(p)
        self.distance = 0.0  # to the target after the last step

    @property
    def outrun(self) -> bool:
        """The target is farther ahead than the follower can keep up with (after the last step)."""
        return self.distance > self.outrun_distance

    def stopping_speed(self, distance: float) -> float:
        """The highest speed from which the follower stops within ``distance`` (≥ 0)."""
        a_dt = self.max_acceleration * self.dt
        n = math.sqrt(0.25 + 2.0 * distance / (a_dt * self.dt)) - 0.5  # steps of braking
        return min(self.max_speed, a_dt * n, distance / self.dt)

    def step(self, target: np.ndarray) -> np.ndarray:
        """Advance one step Δt towards ``target`` (the position's shape); returns the new position.

        Raises:
            EllipsafeError: a target of another shape or not finite (the follower is unchanged).
        """
        target = np.asarray(target, dtype=float)
        if target.shape != self.position.shape or not np.all(np.isfinite(target)):
            raise EllipsafeError(
                f"motion limiter: the target must be {self.position.shape} finite numbers"
            )
        a_dt = self.max_acceleration * self.dt
        error = target - self.position
        d = float(np.linalg.norm(error))
        if d <= _REACHED and float(np.linalg.norm(self.velocity)) <= a_dt:
            self.position, self.velocity, self.distance = target.copy(), np.zeros_like(error), 0.0
            return self.position.copy()
        desired = error * (self.stopping_speed(d) / d) if d > 0 else np.zeros_like(error)
        dv = desired - self.velocity
        norm = float(np.linalg.norm(dv))
        if norm > a_dt:
            dv *= a_dt / norm
        self.velocity = self.velocity + dv  # between v and v_des: never above max_speed
        speed = float(np.linalg.norm(self.velocity))
        if speed > self.max_speed:  # guard against rounding
            self.velocity *= self.max_speed / speed
        self.position = self.position + self.velocity * self.dt
        self.distance = float(np.linalg.norm(target - self.position))
        return self.position.copy()


def _rotation_vector(r: np.ndarray) -> np.ndarray:
    """Angle (1,) of a 2-D rotation, or the rotation vector (3,) of a 3-D one (log map)."""
    if r.shape == (2, 2):
        return np.array([math.atan2(r[1, 0], r[0, 0])])
    cos = float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))
    angle = math.acos(cos)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle < 1e-9:
        return axis / 2.0
    if math.pi - angle < 1e-6:  # near a half turn: the axis from the symmetric part
        _, v = np.linalg.eigh((r + r.T) / 2.0)
        return v[:, -1] * angle
    return axis * (angle / (2.0 * math.sin(angle)))


def _rotation_matrix(w: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_rotation_vector` (Rodrigues)."""
    if w.shape == (1,):
        c, s = math.cos(w[0]), math.sin(w[0])
        return np.array([[c, -s], [s, c]])
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    k = w / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


class PoseFollower:
    """A dragged group's pose following the pointer's pose within a person's motion bounds.

    The position follows with a :class:`MotionLimiter` at (``max_speed``, ``max_acceleration``);
    the rotation (relative to the grab) follows as a rotation vector with the bounds divided by
    the group's ``reach`` ρ (its farthest surface point from the pivot), so turning alone moves
    no point of the group faster than ``max_speed`` (a turn during a move adds at most that).
    """

    def __init__(
        self, max_speed: float, max_acceleration: float, dt: float, pose: Pose, reach: float
    ) -> None:
        rho = max(float(reach), 0.05)
        self.base = pose.rotation.copy()
        self.translation = MotionLimiter(max_speed, max_acceleration, dt, pose.position)
        zero = _rotation_vector(np.eye(len(pose.position)))
        self.turn = MotionLimiter(max_speed / rho, max_acceleration / rho, dt, zero)

    def reset(self, pose: Pose) -> None:
        self.translation.reset(pose.position)
        self.turn.reset(_rotation_vector(pose.rotation @ self.base.T))

    def step(self, target: Pose) -> Pose:
        position = self.translation.step(target.position)
        w = self.turn.step(_rotation_vector(target.rotation @ self.base.T))
        return Pose(position, _rotation_matrix(w) @ self.base)

    @property
    def outrun(self) -> bool:
        return self.translation.outrun


IKSolver = Callable[[Any, np.ndarray, np.ndarray], np.ndarray | None]
"""(master robot, target in its base frame (m,), seed q (n,)) -> q, or None when out of reach."""

RETURN_TOL = 1e-6  # rad: a returning master is back on its script once this close
MAX_CATCH_UP = 100  # follower steps at most per snapshot (a simulation that skipped ahead)


@dataclass(frozen=True)
class Pose:
    """A rigid pose in task space (m = 2 or 3).

    Attributes:
        position: (m,).
        rotation: (m, m), a rotation matrix.
    """

    position: np.ndarray
    rotation: np.ndarray


def _pose(position: np.ndarray, rotation: np.ndarray | None, m: int) -> Pose:
    p = np.asarray(position, dtype=float).reshape(-1)
    if p.shape != (m,) or not np.all(np.isfinite(p)):
        raise EllipsafeError(f"drag: position must be {m} finite numbers, got {p.tolist()}")
    r = np.eye(m) if rotation is None else np.asarray(rotation, dtype=float)
    if r.shape != (m, m) or not np.allclose(r @ r.T, np.eye(m), atol=1e-6):
        raise EllipsafeError(f"drag: rotation must be a {m}x{m} rotation matrix")
    return Pose(p.copy(), r.copy())


def default_ik(robot: Any, target: np.ndarray, q_seed: np.ndarray) -> np.ndarray | None:
    """Position IK from the current joints (planner.model.ik); None when the target is out of
    reach."""
    from planner.model.ik import solve_ik

    try:
        return solve_ik(robot, target, q_seed=q_seed, restarts=0).q
    except SpecError:
        return None


@dataclass
class _GroupHold:
    """A human group taken out of its script: its geometry at the grab and the handle's pose."""

    indices: np.ndarray
    pivot0: Pose
    centers0: np.ndarray  # (k, m)
    matrices0: np.ndarray  # (k, m, m)
    rotations0: np.ndarray | None  # (k, m, m)
    pose: Pose  # where the group is (its pivot's pose)
    dragging: bool = True
    target: Pose | None = None  # where the pointer is (None: the pose)
    follower: PoseFollower | None = None  # moves pose towards target within the motion bounds
    step: int | None = None  # control step the pose belongs to

    def rel(self) -> tuple[np.ndarray, np.ndarray]:
        """R_rel and the map of a grabbed point x₀ ↦ R_rel (x₀ − p₀) + p."""
        r_rel = self.pose.rotation @ self.pivot0.rotation.T
        return r_rel, self.pose.position

    def centers(self) -> np.ndarray:
        r_rel, p = self.rel()
        return (self.centers0 - self.pivot0.position) @ r_rel.T + p

    def matrices(self) -> np.ndarray:
        r_rel, _ = self.rel()
        return np.einsum("ab,kbc,dc->kad", r_rel, self.matrices0, r_rel)

    def rotations(self) -> np.ndarray | None:
        if self.rotations0 is None:
            return None
        r_rel, _ = self.rel()
        return np.einsum("ab,kbc->kac", r_rel, self.rotations0)


@dataclass
class _MasterHold:
    """A master robot following a dragged end-effector target (world frame)."""

    target: np.ndarray
    q_goal: np.ndarray
    solved_for: np.ndarray | None = None
    reachable: bool = True
    dragging: bool = True


class InteractiveAgents:
    """An agent model with drags, presenting the wrapped model's interface.

    Args:
        inner: the scenario's agent model (humans or a master robot).
        dt: control period Δt of the simulation (s).
        velocity_window_s: window of the finite difference giving a dragged agent's velocity.
        ik: inverse kinematics of the master robot (default :func:`default_ik`).
        motion_bounds: per human group, (max speed m/s, max acceleration m/s²) of its drags
            (:class:`PoseFollower`); a group without bounds takes the pointer's pose at once.

    Attributes the wrapped model has and this class does not override (``dim``, ``radii``, the
    master's ``robot``, ``base_position``, ``ellipsoids_from_joints``, …) are forwarded to it.
    """

    def __init__(
        self,
        inner: Any,
        dt: float,
        *,
        velocity_window_s: float = 0.05,
        ik: IKSolver | None = None,
        motion_bounds: dict[str, tuple[float, float]] | None = None,
    ) -> None:
        self.inner = inner
        self.dt = float(dt)
        self.window = max(1, round(velocity_window_s / self.dt))
        self.ik = ik or default_ik
        self.motion_bounds = dict(motion_bounds or {})
        for name, (v, a) in self.motion_bounds.items():
            self._check_group(name)
            MotionLimiter(v, a, self.dt, np.zeros(1))  # refuses bounds that are not positive
        #: Drags follow the pointer within the motion bounds (off: a drag places the group at
        #: once -- the demo switches this off while paused, when no time passes).
        self.limit_motion = bool(self.motion_bounds)
        self.reset()

    def __getattr__(self, name: str) -> Any:
        if name == "inner":  # not yet set (during unpickling): avoid recursion
            raise AttributeError(name)
        return getattr(self.inner, name)

    # -- the wrapped model's interface --------------------------------------------------------

    @property
    def kind(self) -> str:
        return self.inner.kind

    @property
    def n_agents(self) -> int:
        return self.inner.n_agents

    @property
    def groups(self) -> dict[str, list[int]]:
        """Draggable groups: name -> agent indices (a master robot: its end-effector target)."""
        return dict(self.inner.groups)

    @property
    def task_dim(self) -> int:
        """m, the dimension of the agents' task space."""
        return int(self.inner.dim)

    # -- state --------------------------------------------------------------------------------

    def reset(self) -> None:
        """Every agent back on its script, no drag, no history."""
        self._holds: dict[str, _GroupHold] = {}
        self._master: _MasterHold | None = None
        self._returning = False
        self._history: deque[tuple[int, np.ndarray]] = deque(maxlen=self.window + 1)
        self._last_step: int | None = None
        self._last_centers: np.ndarray | None = None
        self._last_matrices: np.ndarray | None = None
        self._q: np.ndarray | None = None  # master joints at _last_step
        self._qd: np.ndarray | None = None

    @property
    def held(self) -> set[str]:
        """Groups whose scripted motion is suspended."""
        if self.kind == "robot":
            return set(self.groups) if self._master is not None else set()
        return set(self._holds)

    @property
    def dragging(self) -> set[str]:
        """Groups grabbed right now (between grab and release)."""
        if self.kind == "robot":
            m = self._master
            return set(self.groups) if m is not None and m.dragging else set()
        return {k for k, h in self._holds.items() if h.dragging}

    @property
    def target_reachable(self) -> bool:
        """False when a dragged master end-effector target is out of the master's reach."""
        return self._master is None or self._master.reachable

    def _check_group(self, name: str) -> None:
        if name not in self.inner.groups:
            known = ", ".join(self.inner.groups) or "none"
            raise EllipsafeError(f"no draggable group {name!r}; groups: {known}")

    # -- drags --------------------------------------------------------------------------------

    def grab(self, name: str, position: np.ndarray, rotation: np.ndarray | None = None) -> None:
        """Take hold of a group with its handle at ``position`` / ``rotation`` (task space)."""
        self._check_group(name)
        pose = _pose(position, rotation, self.task_dim)
        if self.kind == "robot":
            self._grab_master(pose)
            return
        idx = np.asarray(self.inner.groups[name], dtype=int)
        centers, matrices, rotations = self._live_geometry()
        centers0, matrices0 = centers[idx], matrices[idx]
        rot0 = None if rotations is None else rotations[idx]
        self._release_agents(name, idx)
        self._holds.pop(name, None)  # re-insert last: the newest grab owns shared agents
        hold = _GroupHold(idx, pose, centers0, matrices0, rot0, pose, dragging=True, target=pose)
        bounds = self.motion_bounds.get(name)
        if bounds is not None:
            reach = np.linalg.norm(centers0 - pose.position, axis=-1) + np.max(
                np.asarray(self.inner.radii, dtype=float)[idx], axis=-1
            )
            hold.follower = PoseFollower(*bounds, self.dt, pose, float(np.max(reach)))
            hold.step = self._last_step
        self._holds[name] = hold
        self._returning = False

    def _release_agents(self, name: str, idx: np.ndarray) -> None:
        """Overlapping groups (a hand inside an arm): other holds give up the grabbed agents."""
        for key in list(self._holds):
            if key == name:
                continue
            hold = self._holds[key]
            keep = ~np.isin(hold.indices, idx)
            if keep.all():
                continue
            if not keep.any():
                del self._holds[key]
                continue
            hold.indices = hold.indices[keep]
            hold.centers0 = hold.centers0[keep]
            hold.matrices0 = hold.matrices0[keep]
            if hold.rotations0 is not None:
                hold.rotations0 = hold.rotations0[keep]

    def drag(self, name: str, position: np.ndarray, rotation: np.ndarray | None = None) -> None:
        """Move a grabbed group's handle (grabs it first if it was not held)."""
        self._check_group(name)
        pose = _pose(position, rotation, self.task_dim)
        if self.kind == "robot":
            if self._master is None:
                self._grab_master(pose)
            self._master.target = pose.position  # type: ignore[union-attr]
            self._master.dragging = True  # type: ignore[union-attr]
            return
        hold = self._holds.get(name)
        if hold is None:
            self.grab(name, pose.position, pose.rotation)
            return
        hold.target = pose
        hold.dragging = True
        if hold.follower is None or not self.limit_motion:
            hold.pose = pose  # at once
            if hold.follower is not None:
                hold.follower.reset(pose)

    def _follow(self, step: int) -> None:
        """Move every limited hold towards its pointer, one follower step per control step."""
        for hold in self._holds.values():
            if hold.follower is None or hold.target is None:
                continue
            if hold.step is None or step < hold.step:
                hold.step = step
                continue
            n = min(step - hold.step, MAX_CATCH_UP)
            if self.limit_motion:
                for _ in range(n):
                    hold.pose = hold.follower.step(hold.target)
            hold.step = step

    @property
    def outrun(self) -> set[str]:
        """Groups whose pointer is ahead of them by more than they can keep up with."""
        return {
            k
            for k, h in self._holds.items()
            if h.follower is not None and self.limit_motion and h.follower.outrun
        }

    def release(self, name: str) -> None:
        """Let go of the handle; the group stays where it was left (its script stays suspended)."""
        self._check_group(name)
        if self.kind == "robot":
            if self._master is not None:
                self._master.dragging = False
            return
        hold = self._holds.get(name)
        if hold is not None:
            hold.dragging = False

    def resume(self, name: str | None = None) -> None:
        """Give a group (``None``: every group) back to its script."""
        if name is not None:
            self._check_group(name)
        if self.kind == "robot":
            if self._master is not None:
                self._master = None
                self._returning = True  # back to the script at the joint velocity limits
            return
        for key in [name] if name is not None else list(self._holds):
            self._holds.pop(key, None)

    def _grab_master(self, pose: Pose) -> None:
        q = self._master_q()
        self._master = _MasterHold(target=pose.position, q_goal=q.copy(), solved_for=None)
        self._returning = False

    # -- geometry -----------------------------------------------------------------------------

    def _inner_rotations(self, step: int) -> np.ndarray | None:
        fn = getattr(self.inner, "rotations", None)
        return None if fn is None else np.asarray(fn(step), dtype=float)

    def current_geometry(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres (N_o, m) and matrices (N_o, m, m) as they are now, between control steps: those
        of the last step, held groups where their handles are (for drawing while paused)."""
        centers, matrices, _ = self._live_geometry(rotations=False)
        return centers, matrices

    def _live_geometry(
        self, *, rotations: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Centres, matrices and axes as they are now: the last step, held groups where held."""
        step = self._last_step or 0
        if self._last_centers is None:
            self.snapshot(step)
        assert self._last_centers is not None and self._last_matrices is not None
        centers, matrices = self._last_centers.copy(), self._last_matrices.copy()
        axes = self._inner_rotations(step) if rotations else None
        for hold in self._holds.values():
            centers[hold.indices] = hold.centers()
            matrices[hold.indices] = hold.matrices()
            r = hold.rotations()
            if axes is not None and r is not None:
                axes[hold.indices] = r
        return centers, matrices, axes

    def _velocity(self, step: int, centers: np.ndarray) -> np.ndarray:
        """Finite difference of the centres over the window (uses the recorded history)."""
        ref = None
        for s, c in self._history:
            if s < step and step - s <= self.window:
                ref = (s, c)
                break
        if ref is None:
            return np.zeros_like(centers)
        s, c = ref
        return (centers - c) / ((step - s) * self.dt)

    def _record(self, step: int, centers: np.ndarray, matrices: np.ndarray) -> None:
        if self._last_step is not None and step < self._last_step:
            self._history.clear()  # the simulation went back (reset without ours): start afresh
        if self._history and self._history[-1][0] == step:
            self._history.pop()
        self._history.append((step, centers.copy()))
        self._last_step = step
        self._last_centers = centers.copy()
        self._last_matrices = matrices.copy()

    def snapshot(self, step: int) -> Any:
        """Ground truth at control step ``step``: scripted agents, held groups where held."""
        if self.kind == "robot":
            return self._master_snapshot(step)
        self._follow(step)
        base = self.inner.snapshot(step)
        if not self._holds:
            self._record(step, np.asarray(base.centers), np.asarray(base.matrices))
            return base
        centers = np.array(base.centers, dtype=float)
        matrices = np.array(base.matrices, dtype=float)
        velocities = np.array(base.velocities, dtype=float)
        for hold in self._holds.values():
            centers[hold.indices] = hold.centers()
            matrices[hold.indices] = hold.matrices()
        v_drag = self._velocity(step, centers)
        for hold in self._holds.values():
            velocities[hold.indices] = v_drag[hold.indices]
        self._record(step, centers, matrices)
        return replace(  # held groups turn with their handle: axes from rotations()
            base, centers=centers, matrices=matrices, velocities=velocities, rotations=None
        )

    def rotations(self, step: int) -> np.ndarray:
        """Axes of every agent ellipsoid at ``step`` (held groups turned with their handle)."""
        rot = self._inner_rotations(step)
        if rot is None:
            raise AttributeError("the wrapped agent model has no rotations()")
        rot = rot.copy()
        for hold in self._holds.values():
            r = hold.rotations()
            if r is not None:
                rot[hold.indices] = r
        return rot

    # -- master robot -------------------------------------------------------------------------

    def _master_robot(self) -> Any:
        return self.inner.robot

    def _base_offset(self) -> tuple[np.ndarray, np.ndarray]:
        """Rotation R_b (m, m) and position p_b (m,) of the master's base in the world."""
        return np.asarray(self.inner.base_rot, float), np.asarray(self.inner.base_position, float)

    def master_ee(self, q: np.ndarray) -> np.ndarray:
        """World position of the master's end-effector at joints q."""
        return np.asarray(self.inner.end_effector_position(q), dtype=float)

    def _master_ellipsoids(
        self, q: np.ndarray, qd: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World centres, matrices and centre velocities of the master at joints q, q̇."""
        centers, matrices = self.inner.ellipsoids_from_joints(q)
        return centers, matrices, self.inner.ellipsoid_velocities(q, qd)

    def _master_q(self) -> np.ndarray:
        if self._q is not None:
            return self._q
        return np.asarray(self.inner.joint_position(self._last_step or 0), dtype=float)

    def _advance(self, step: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Master joints (and joint velocities, None when on its script) at ``step``."""
        prev, prev_step = self._q, self._last_step
        if prev is not None and step == prev_step:
            return prev, self._qd
        q_script = np.asarray(self.inner.joint_position(step), dtype=float)
        on_script = self._master is None and not self._returning
        if on_script or prev is None or prev_step is None or step < prev_step:
            self._q, self._qd, self._last_step = q_script, None, step
            return q_script, None
        gap = step - prev_step
        robot = self._master_robot()
        goal = q_script if self._master is None else self._master_goal(robot, prev)
        lim = np.asarray(robot.qd_limit, dtype=float) * self.dt * gap
        q = np.clip(prev + np.clip(goal - prev, -lim, lim), robot.q_lower, robot.q_upper)
        qd: np.ndarray | None = (q - prev) / (self.dt * gap)
        if self._master is None and np.max(np.abs(q - q_script)) <= RETURN_TOL:
            self._returning = False  # back on the script
            q, qd = q_script, None
        self._q, self._qd, self._last_step = q, qd, step
        return q, qd

    def _master_goal(self, robot: Any, q_now: np.ndarray) -> np.ndarray:
        hold = self._master
        assert hold is not None
        if hold.solved_for is None or not np.array_equal(hold.solved_for, hold.target):
            rot, off = self._base_offset()
            local = rot.T @ (hold.target - off)
            sol = self.ik(robot, local, hold.q_goal if hold.reachable else q_now)
            hold.solved_for = hold.target.copy()
            hold.reachable = sol is not None
            if sol is not None:
                hold.q_goal = np.asarray(sol, dtype=float)
        return hold.q_goal

    def predict_from_joints(
        self, q: np.ndarray, qd: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The estimator's map q_m, q̇_m ↦ world ellipsoids (4.5): forward kinematics only."""
        inner = getattr(self.inner, "predict_from_joints", None)
        if inner is not None:
            return inner(q, qd)
        return self._master_ellipsoids(q, qd)

    def master_joints(self) -> np.ndarray:
        """Master joints at the last step the simulation asked for (for drawing)."""
        return self._master_q().copy()

    def joint_position(self, step: int) -> np.ndarray:
        """Master joints at ``step`` (what the joint-space estimator measures)."""
        q, _ = self._advance(step)
        return q.copy()

    def _master_snapshot(self, step: int) -> Any:
        q, qd = self._advance(step)
        base = self.inner.snapshot(step)
        if qd is None:
            self._last_centers = np.asarray(base.centers)
            self._last_matrices = np.asarray(base.matrices)
            return base
        centers, matrices, velocities = self._master_ellipsoids(q, qd)
        self._last_centers = np.asarray(centers)
        self._last_matrices = np.asarray(matrices)
        return replace(
            base,
            centers=np.asarray(centers, dtype=float),
            matrices=np.asarray(matrices, dtype=float),
            velocities=np.asarray(velocities, dtype=float),
            rotations=None,
        )

    # -- handles ------------------------------------------------------------------------------

    def anchors(self) -> dict[str, Pose]:
        """Where each group's handle belongs now: its held pose, else its centroid (or the master's
        end-effector) at the last step, axes aligned with the world."""
        m = self.task_dim
        out: dict[str, Pose] = {}
        if self.kind == "robot":
            for name in self.inner.groups:
                if self._master is not None:
                    out[name] = Pose(self._master.target.copy(), np.eye(m))
                else:
                    out[name] = Pose(self.master_ee(self._master_q()), np.eye(m))
            return out
        if self._last_centers is None:
            self.snapshot(0)
        assert self._last_centers is not None
        for name, idx in self.inner.groups.items():
            hold = self._holds.get(name)
            if hold is not None:  # where its handle was left (the group may still follow it)
                pose = hold.target or hold.pose
                out[name] = Pose(pose.position.copy(), pose.rotation.copy())
            else:
                out[name] = Pose(self._last_centers[np.asarray(idx)].mean(axis=0), np.eye(m))
        return out
