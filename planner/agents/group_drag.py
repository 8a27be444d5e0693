"""Dragged human groups: a group's ellipsoids following its handle rigidly, the handle following
the pointer within the group's motion bounds, and the velocity of a drag.

The human-group part of :class:`~planner.agents.interaction.InteractiveAgents` (see its module
docstring): a held group's ellipsoids are x' = R_rel (x₀ − p₀) + p and P' = R_rel P₀ R_relᵀ with
R_rel = R R₀ᵀ, and the truth velocity ẋ_oi of every agent of a held group is the finite
difference of its centre over the last ``velocity_window_s`` of control steps.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from planner.agents.followers import Pose, PoseFollower

MAX_CATCH_UP = 100  # follower steps at most per snapshot (a simulation that skipped ahead)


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


class GroupFollowing:
    """Human groups held by drags: their geometry, the follow of their pointers and the velocity
    of a drag (the human-group part of :class:`~planner.agents.interaction.InteractiveAgents`,
    which sets the attributes declared here)."""

    inner: Any
    dt: float
    window: int
    limit_motion: bool
    _holds: dict[str, _GroupHold]
    _history: deque[tuple[int, np.ndarray]]
    _last_step: int | None
    _last_centers: np.ndarray | None
    _last_matrices: np.ndarray | None
    _placed: bool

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

    def _inner_rotations(self, step: int) -> np.ndarray | None:
        fn = getattr(self.inner, "rotations", None)
        return None if fn is None else np.asarray(fn(step), dtype=float)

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

    def _group_velocity(self, idx: np.ndarray) -> np.ndarray | None:
        """Mean velocity of the agents ``idx`` over the last two recorded steps (None before
        two were recorded): what a group grabbed mid-motion keeps moving at (its follower
        slows it within the bounds; stopped at once it read as v/Δt of acceleration). The last
        step's, not :meth:`_velocity`'s window mean: the bound is on the next second difference."""
        if len(self._history) < 2:
            return None
        (s0, c0), (s1, c1) = self._history[-2], self._history[-1]
        if s1 <= s0:
            return None
        return np.mean(c1[idx] - c0[idx], axis=0) / ((s1 - s0) * self.dt)

    def _placed_at_rest(self, hold: _GroupHold) -> None:
        """A hold placed at once while no time passes: its agents' recorded centres move with
        it, so that the finite difference of the truth velocity reads them at rest, not at the
        jump over the window (0.3 m in 0.05 s read as 6 m/s); the placement is flagged for the
        estimator (``_placed``)."""
        centers = hold.centers()
        for _, recorded in self._history:
            recorded[hold.indices] = centers
        self._placed = True

    def _record(self, step: int, centers: np.ndarray, matrices: np.ndarray) -> None:
        if self._last_step is not None and step < self._last_step:
            self._history.clear()  # the simulation went back (reset without ours): start afresh
        if self._history and self._history[-1][0] == step:
            self._history.pop()
        self._history.append((step, centers.copy()))
        self._last_step = step
        self._last_centers = centers.copy()
        self._last_matrices = matrices.copy()

    def _group_snapshot(self, step: int) -> Any:
        """Ground truth of human agents at ``step``: scripted ones, held groups where held."""
        if step < 0:  # a look before the start (a set estimator's first measurement) leaves
            return self.inner.snapshot(step)  # no trace: no drag velocity from it, no follow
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
