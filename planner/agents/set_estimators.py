"""Estimators that attach a prediction set to the point prediction of section 4.2: people in
task space, a master robot in joint space."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from planner.agents.estimators import (
    AgentMeasurement,
    AgentPrediction,
    PredictionSet,
    velocity_estimate,
)
from planner.agents.prediction_set import MotionBounds, joint_space_set, lever_arms, task_space_set

# --------------------------------------------------------------------------------------------
# Estimators
# --------------------------------------------------------------------------------------------


def with_set(pred: AgentPrediction, pset: PredictionSet) -> AgentPrediction:
    """``pred`` planned against ``pset``: its grown ellipsoids and its approach margin."""
    return replace(pred, set=pset)


class TaskSpaceSetEstimator:
    """Prediction sets of agent ellipsoids from exact measurements of their poses.

    Args:
        dt, Tc: control period and sensor period (steps).
        bounds: declared bounds per ellipsoid.
    """

    wants_rotations: bool = True

    def __init__(self, dt: float, Tc: int, bounds: MotionBounds) -> None:
        self.dt, self.Tc, self.bounds = dt, Tc, bounds
        self._history: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]] = []

    def reset(self) -> None:
        self._history = []

    def predict(self, measurement: AgentMeasurement, N: int) -> AgentPrediction:
        """Take this replan's measurement (centres, matrices and, if known, axes)."""
        raw, matrices = measurement.task_space()
        centers = np.asarray(raw, dtype=float)
        if self._history and self._history[-1][0].shape != centers.shape:
            self._history = []
        rotations = measurement.rotations
        rot = None if rotations is None else np.asarray(rotations, dtype=float)
        self._history = [*self._history[-1:], (centers.copy(), np.asarray(matrices, float), rot)]
        nominal, pset = task_space_set(self._history, self.bounds, self.dt, self.Tc, N)
        return with_set(nominal, pset)


class JointSpaceSetEstimator:
    """Prediction sets of a master robot from exact measurements of its joints.

    Args:
        robot: the master's model; ``ellipsoids`` maps its joints to world ellipsoids.
        base_rot: R_b, the rotation of the master's base in world, (m, m) (its Jacobians are
            in the base frame); None: the identity.
    """

    wants_rotations: bool = False

    def __init__(
        self,
        dt: float,
        Tc: int,
        bounds: MotionBounds,
        robot: object,
        ellipsoids: object,
        base_rot: np.ndarray | None = None,
    ) -> None:
        self.dt, self.Tc, self.bounds, self.ellipsoids = dt, Tc, bounds, ellipsoids
        self.robot = robot
        self.base_rot = None if base_rot is None else np.asarray(base_rot, dtype=float)
        self.arms = lever_arms(robot)
        self._history: list[np.ndarray] = []

    def reset(self) -> None:
        self._history = []

    def predict(self, measurement: AgentMeasurement, N: int) -> AgentPrediction:
        """Take this replan's measurement q_m(k) and predict the set l = 1..N steps ahead."""
        q_m = measurement.joints()
        self._history = [*self._history[-1:], np.asarray(q_m, dtype=float).copy()]
        hist, h = self._history, self.Tc * self.dt
        qd_hat = velocity_estimate(hist, h, 1) if len(hist) >= 2 else np.zeros_like(hist[-1])
        qs = hist[-1][None] + self.dt * np.arange(1, N + 1)[:, None] * qd_hat[None]
        jac = self.robot.link_state(qs, np.zeros_like(qs)).jac  # type: ignore[attr-defined]
        if self.base_rot is not None:  # base frame → world
            jac = np.einsum("ab,kebn->kean", self.base_rot, jac)
        nominal, pset = joint_space_set(
            hist, self.bounds, self.arms, self.ellipsoids, self.dt, self.Tc, N, jac=jac
        )
        return with_set(nominal, pset)
