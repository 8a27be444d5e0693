"""A dragged master robot: its end-effector target followed through inverse kinematics at the
master's joint velocity limits, and its return to the script."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from planner.exceptions import SpecError
from planner.model.ik import solve_ik

IKSolver = Callable[[Any, np.ndarray, np.ndarray], np.ndarray | None]
"""(master robot, target in its base frame (m,), seed q (n,)) -> q, or None when out of reach."""

RETURN_TOL = 1e-6  # rad: a returning master is back on its script once this close


def default_ik(robot: Any, target: np.ndarray, q_seed: np.ndarray) -> np.ndarray | None:
    """Position IK from the current joints (planner.model.ik); None when the target is out of
    reach."""
    try:
        return solve_ik(robot, target, q_seed=q_seed, restarts=0).q
    except SpecError:
        return None


@dataclass
class _MasterHold:
    """A master robot following a dragged end-effector target (world frame)."""

    target: np.ndarray
    q_goal: np.ndarray
    solved_for: np.ndarray | None = None
    reachable: bool = True
    dragging: bool = True


class MasterFollowing:
    """A master robot following a dragged end-effector target through IK at its joint velocity
    limits (the master-robot part of :class:`~planner.agents.interaction.InteractiveAgents`,
    which sets the attributes declared here)."""

    inner: Any
    dt: float
    ik: IKSolver
    _master: _MasterHold | None
    _returning: bool
    _last_step: int | None
    _last_centers: np.ndarray | None
    _last_matrices: np.ndarray | None
    _q: np.ndarray | None
    _qd: np.ndarray | None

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
