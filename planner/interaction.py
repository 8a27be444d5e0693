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
  inverse kinematics (:func:`planner.ik.solve_ik`, seeded at its current joints) at its joint
  velocity limits, so its joints -- what the joint-space estimator (4.4) measures -- move as a real
  master's would; its ellipsoids and their velocities come from its joints and joint velocities.
  After :meth:`~InteractiveAgents.resume` it returns to its script at the same limits.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from planner.exceptions import EllipsafeError, SpecError

IKSolver = Callable[[Any, np.ndarray, np.ndarray], np.ndarray | None]
"""(master robot, target in its base frame (m,), seed q (n,)) -> q, or None when out of reach."""

RETURN_TOL = 1e-6  # rad: a returning master is back on its script once this close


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
    """Position IK from the current joints (planner.ik); None when the target is out of reach."""
    from planner.ik import solve_ik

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
    pose: Pose
    dragging: bool = True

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
    ) -> None:
        self.inner = inner
        self.dt = float(dt)
        self.window = max(1, round(velocity_window_s / self.dt))
        self.ik = ik or default_ik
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
        self._holds[name] = _GroupHold(idx, pose, centers0, matrices0, rot0, pose, dragging=True)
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
        hold.pose = pose
        hold.dragging = True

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
            if hold is not None:
                out[name] = Pose(hold.pose.position.copy(), hold.pose.rotation.copy())
            else:
                out[name] = Pose(self._last_centers[np.asarray(idx)].mean(axis=0), np.eye(m))
        return out
