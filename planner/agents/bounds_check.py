"""Ground-truth check of the agents' declared motion bounds (the log's ``within_bounds``).

Every control step the true agents are compared with the bounds the prediction set assumes
(:class:`planner.agents.prediction_set.MotionBounds`): for a person, the axis end points and
diagonals of each ellipsoid (its material points, through the ellipsoid's axes) must move with mean
speed ‖Δx‖/Δt ≤ v_max over the last step and second difference ‖Δ²x‖/Δt² ≤ a_max over the last two;
for a master robot, its joints likewise against q̇_max and q̈_max. A motion within its bounds at
every instant passes (a mean of bounded values is bounded), so a step flagged here is one where
an agent did something its declared bounds exclude (a drag that jumps, a script faster than
declared).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from planner.agents.prediction_set import per_agent

#: Relative slack of the check (rounding of the finite differences).
BOUNDS_RTOL = 1e-6


def material_points(centers: np.ndarray, rotations: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Axis end points and diagonal points of every ellipsoid, (N_o, D, m)."""
    m = centers.shape[-1]
    axes = np.eye(m)
    diag = np.array(np.meshgrid(*[[-1.0, 1.0]] * m)).reshape(m, -1).T / np.sqrt(m)
    dirs = np.concatenate([axes, -axes, diag])
    return centers[:, None, :] + np.einsum("iab,ib,db->ida", rotations, radii, dirs)


class BoundsMonitor:
    """Keeps the last two observations and says whether the agents stayed within bounds."""

    def __init__(self, scenario: Any) -> None:
        self.agents = scenario.agents
        self.bounds = scenario.agent_bounds
        self.dt = scenario.dt
        self._last: list[tuple[int, np.ndarray]] = []

    def _state(self, step: int, snapshot: Any) -> np.ndarray:
        if self.bounds.joint_space:
            return np.asarray(self.agents.joint_position(step), dtype=float)
        rot = getattr(snapshot, "rotations", None)
        if rot is None:
            try:
                rot = self.agents.rotations(step)
            except AttributeError:
                _, rot = np.linalg.eigh(snapshot.matrices)
        radii = 1.0 / np.sqrt(np.einsum("iab,iac,icb->ib", rot, snapshot.matrices, rot))
        return material_points(np.asarray(snapshot.centers, float), rot, radii)

    def observe(self, step: int, snapshot: Any) -> bool:
        """Record the agents at ``step``; True if their motion into it kept the bounds."""
        x = self._state(step, snapshot)
        if self._last and (self._last[-1][0] != step - 1 or self._last[-1][1].shape != x.shape):
            self._last = []  # a jump in time (reset) or another scenario: start afresh
        self._last = [*self._last[-2:], (step, x)]
        hist = [h[1] for h in self._last]
        if len(hist) < 2:
            return True
        joint = self.bounds.joint_space
        vmax, amax = self.bounds.max_speed, self.bounds.max_acceleration
        if not joint:  # per ellipsoid, the same bound for each of its points
            n = len(hist[-1])
            vmax, amax = per_agent(vmax, n)[:, None], per_agent(amax, n)[:, None]

        def size(d: np.ndarray) -> np.ndarray:
            return np.abs(d) if joint else np.linalg.norm(d, axis=-1)

        ok = bool(np.all(size(hist[-1] - hist[-2]) / self.dt <= vmax * (1 + BOUNDS_RTOL)))
        if len(hist) == 3:
            d2 = (hist[-1] - 2 * hist[-2] + hist[-3]) / self.dt**2
            ok = ok and bool(np.all(size(d2) <= amax * (1 + BOUNDS_RTOL) + 1e-9))
        return ok
