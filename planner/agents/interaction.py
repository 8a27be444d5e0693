"""Drags of agents in the browser demo, as pure numerics: the world as a person reshapes it.

:class:`InteractiveAgents` wraps a scenario's agent model and presents the same interface to the
:class:`~planner.simulation.Simulation` (``kind``, ``n_agents``, ``snapshot(step)``, … and, for a
master robot, ``joint_position(step)``), so the sensor and the estimator see a dragged agent
exactly as a camera would: through its pose at the control steps. The numerics of a held human
group are in :class:`~planner.agents.group_drag.GroupFollowing`, those of a dragged master robot in
:class:`~planner.agents.master_drag.MasterFollowing`.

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

from collections import deque
from typing import Any

import numpy as np

from planner.agents.followers import MotionLimiter, Pose, PoseFollower
from planner.agents.group_drag import GroupFollowing, _GroupHold
from planner.agents.master_drag import IKSolver, MasterFollowing, _MasterHold, default_ik
from planner.exceptions import EllipsafeError


def _pose(position: np.ndarray, rotation: np.ndarray | None, m: int) -> Pose:
    p = np.asarray(position, dtype=float).reshape(-1)
    if p.shape != (m,) or not np.all(np.isfinite(p)):
        raise EllipsafeError(f"drag: position must be {m} finite numbers, got {p.tolist()}")
    r = np.eye(m) if rotation is None else np.asarray(rotation, dtype=float)
    if r.shape != (m, m) or not np.allclose(r @ r.T, np.eye(m), atol=1e-6):
        raise EllipsafeError(f"drag: rotation must be a {m}x{m} rotation matrix")
    return Pose(p.copy(), r.copy())


class InteractiveAgents(GroupFollowing, MasterFollowing):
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
        #: once, at rest, flagged for take_placement -- the demo switches this off while
        #: paused, when no time passes).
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
        self._placed = False  # a group was placed at once since take_placement() last asked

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
            hold.follower = PoseFollower(
                *bounds, self.dt, pose, float(np.max(reach)), self._group_velocity(idx)
            )
            hold.step = self._last_step
        self._holds[name] = hold
        self._returning = False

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
                if not self.limit_motion:  # a bounded group placed while paused, at rest
                    self._placed_at_rest(hold)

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
            hold = self._holds.pop(key, None)
            if hold is not None and hold.follower is not None and not self.limit_motion:
                self._placed = True  # back on its script at once while paused: a jump

    def take_placement(self) -> bool:
        """Whether a group was placed (or given back to its script) at once, while no time
        passed, since the last call; the flag is cleared. An estimator must not read such a
        jump between two of its measurements as a velocity: the simulation then forgets the
        agents' measurements (:meth:`planner.simulation.Simulation._measure_and_predict`)."""
        placed, self._placed = self._placed, False
        return placed

    def _grab_master(self, pose: Pose) -> None:
        q = self._master_q()
        self._master = _MasterHold(target=pose.position, q_goal=q.copy(), solved_for=None)
        self._returning = False

    # -- geometry -----------------------------------------------------------------------------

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

    def snapshot(self, step: int) -> Any:
        """Ground truth at control step ``step``: scripted agents, held groups where held."""
        if self.kind == "robot":
            return self._master_snapshot(step)
        return self._group_snapshot(step)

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
