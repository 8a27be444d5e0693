"""Agent position estimation block (section 4.2): measurements in, predicted ellipsoids out.

Every T_c control steps the sensor reports the agents; the estimator turns the current and the
previous report into a constant-velocity prediction over the planning horizon:

* humans, in task space: v = (x_(k) − x_(k−T_c)) / (T_c Δt) (4.1), x_(k+l) = x_(k) + l Δt v (4.2),
  P unchanged (4.3);
* a master robot, in joint space: q̇_m = (q_m(k) − q_m(k−T_c)) / (T_c Δt) (4.4),
  q_m(k+l) = q_m(k) + l Δt q̇_m (4.5), its ellipsoids through forward kinematics.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class AgentMeasurement:
    """One sensor reading of the agents, taken every T_c control steps (section 4.2).

    People and other free ellipsoids are measured in task space: their centres x_oi(k), from
    which (4.1) estimates the velocity and (4.2) extrapolates, their matrices P_i(k), kept over
    the horizon by (4.3), and, where an estimator asks for them, their axes. A master robot is
    measured in joint space: q_m(k), from which (4.4) estimates q̇_m and (4.5) extrapolates; its
    ellipsoids follow through forward kinematics. Give ``centers`` and ``matrices`` (with
    optional ``rotations``) or ``q``, not both.

    Attributes:
        centers: x_oi(k), the measured agent centres (N_o, m) (with the sensor's noise, if any),
            or None for a master robot.
        matrices: P_i(k), the agent matrices (N_o, m, m), or None for a master robot.
        rotations: R_i(k), the agent ellipsoids' axes (N_o, m, m) (a tracker's bone frames), or
            None when unknown or not asked for (:attr:`Estimator.wants_rotations`).
        q: q_m(k), the master robot's joint positions (n,), or None for free ellipsoids.

    Raises:
        ValueError: neither or both of (``centers``, ``matrices``) and ``q`` given.
    """

    centers: np.ndarray | None = None
    matrices: np.ndarray | None = None
    rotations: np.ndarray | None = None
    q: np.ndarray | None = None

    def __post_init__(self) -> None:
        task = self.centers is not None and self.matrices is not None
        partial = (self.centers is None) != (self.matrices is None)
        if partial or task == (self.q is not None):
            raise ValueError("a measurement holds centers and matrices, or q")

    def task_space(self) -> tuple[np.ndarray, np.ndarray]:
        """(x_oi(k), P_i(k)) of a task-space measurement.

        Returns:
            The centres (N_o, m) and matrices (N_o, m, m).

        Raises:
            ValueError: a joint-space measurement (of a master robot).
        """
        if self.centers is None or self.matrices is None:
            raise ValueError("a joint-space measurement has no centers: use q")
        return self.centers, self.matrices

    def joints(self) -> np.ndarray:
        """q_m(k) of a joint-space measurement.

        Returns:
            The master's joint positions (n,).

        Raises:
            ValueError: a task-space measurement (of free ellipsoids).
        """
        if self.q is None:
            raise ValueError("a task-space measurement has no joint positions: use centers")
        return self.q


@dataclass(frozen=True)
class PredictionSet:
    """The set of agent states a plan is verified against, l = 1..N.

    Attributes:
        matrices: grown ellipsoids E⁺ (N, N_o, m, m) about the prediction's centres.
        center_radius: the true centre lies within this distance of the predicted centre,
            (N, N_o).
        velocity_radius: the true centre velocity lies within this distance of the predicted
            velocity, (N, N_o); with ``velocity_generators``, within it of the zonotope they
            span about the predicted velocity.
        max_speed: v_max of each agent ellipsoid's centre, (N_o,) (inf if not bounded).
        velocity_generators: optional (N, N_o, m, G): the velocity deviation lies in
            {Σ_g G_g w_g : |w_g| ≤ 1} ⊕ ball(velocity_radius), a zonotope (for a master robot,
            one generator J_j(q̂) δq̇_j per joint: the joint box mapped through the Jacobian).
    """

    matrices: np.ndarray
    center_radius: np.ndarray
    velocity_radius: np.ndarray
    max_speed: np.ndarray
    velocity_generators: np.ndarray | None = None

    def first_steps(self, N: int) -> PredictionSet:
        """The set of the first N steps."""
        gens = None if self.velocity_generators is None else self.velocity_generators[:N]
        return PredictionSet(
            self.matrices[:N], self.center_radius[:N], self.velocity_radius[:N], self.max_speed,
            gens,
        )  # fmt: skip

    def of_agents(self, agents: np.ndarray) -> PredictionSet:
        """The set of the agent ellipsoids ``agents`` (indices along N_o), in that order."""
        gens = None if self.velocity_generators is None else self.velocity_generators[:, agents]
        return PredictionSet(
            self.matrices[:, agents], self.center_radius[:, agents],
            self.velocity_radius[:, agents], self.max_speed[agents], gens,
        )  # fmt: skip

    def velocity_bound(self) -> np.ndarray:
        """A radius of a ball about the predicted velocity that holds the whole velocity set,
        (N, N_o): velocity_radius plus the generators' lengths."""
        if self.velocity_generators is None:
            return self.velocity_radius
        return self.velocity_radius + np.linalg.norm(self.velocity_generators, axis=-2).sum(-1)


@dataclass(frozen=True)
class AgentPrediction:
    """Predicted agent ellipsoids at the plan steps l = 1..N.

    Attributes:
        centers: (N, N_o, m).
        matrices: (N, N_o, m, m).
        velocities: (N, N_o, m), the centre velocities ẋ_oi used by the MSI (3.11).
        chance_matrices: optional inflated matrices (N, N_o, m, m) for chance constraints: the
            planner then keeps d² ≥ k_dsi/S_a to these ellipsoids, (6.31)–(6.33).
        momentum_margin: optional (N, N_o) term Φ⁻¹(1 − α) σ_p/M_j added to p_ji in the momentum
            rows, (6.44): p + M_j·margin ≤ c_msi.
        set: optional prediction set (:mod:`planner.agents.prediction_set`): the safety rows then
        use
            its grown ellipsoids and the worst approach speed over its velocities.
    """

    centers: np.ndarray
    matrices: np.ndarray
    velocities: np.ndarray
    chance_matrices: np.ndarray | None = None
    momentum_margin: np.ndarray | None = None
    set: PredictionSet | None = None

    @property
    def planning_matrices(self) -> np.ndarray:
        """The agent matrices the safety rows use: the prediction set's grown ellipsoids, else
        inflated under chance constraints, else the predicted ones."""
        if self.set is not None:
            return self.set.matrices
        return self.matrices if self.chance_matrices is None else self.chance_matrices

    def of_agents(self, agents: np.ndarray) -> AgentPrediction:
        """The prediction of the agent ellipsoids ``agents`` (indices along N_o), in that order."""

        def pick(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[:, agents]

        return AgentPrediction(
            centers=self.centers[:, agents],
            matrices=self.matrices[:, agents],
            velocities=self.velocities[:, agents],
            chance_matrices=pick(self.chance_matrices),
            momentum_margin=pick(self.momentum_margin),
            set=None if self.set is None else self.set.of_agents(agents),
        )


class Estimator(Protocol):
    """The estimation block (section 4.2): a measurement every T_c steps in, the predicted
    agents over the horizon out.

    Attributes:
        wants_rotations: whether :meth:`predict` uses the measured axes
            (:attr:`AgentMeasurement.rotations`); the simulation measures them only then.
    """

    wants_rotations: bool

    def reset(self) -> None:
        """Forget every earlier measurement (the next one starts afresh)."""
        ...

    def predict(self, measurement: AgentMeasurement, N: int) -> AgentPrediction:
        """Take this replan's measurement and predict the agents l = 1..N steps ahead.

        Args:
            measurement: the sensor reading of this replan, x_oi(k) and P_i(k) for free
                ellipsoids (4.1)–(4.3) or q_m(k) for a master robot (4.4)–(4.5).
            N: planning horizon.

        Returns:
            The predicted centres, matrices and velocities at l = 1..N.
        """
        ...


def acceleration_estimate(history: list[np.ndarray], h: float) -> np.ndarray:
    """Second difference (x_(k) − 2 x_(k−T_c) + x_(k−2T_c)) / h², 0 until three measurements."""
    if len(history) < 3:
        return np.zeros_like(history[-1])
    return (history[-1] - 2.0 * history[-2] + history[-3]) / (h * h)


def extrapolate(
    history: list[np.ndarray], dt: float, Tc: int, N: int, mode: str
) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities at l = 1..N steps ahead, (N, ...) each.

    ``cv``: the dissertation's constant velocity (4.1)–(4.2) / (4.4)–(4.5); ``cv2``: constant
    velocity from the lag-free second-order difference; ``ca``: constant acceleration from the
    last three measurements, x + v t + a t²/2 (exact for uniformly accelerating agents, but it
    amplifies measurement noise: use it with exact sensing).
    """
    h = Tc * dt
    t = dt * np.arange(1, N + 1, dtype=float).reshape(N, *([1] * history[-1].ndim))
    v = velocity_estimate(history, h, 1 if mode == "cv" else 2)
    if mode != "ca":
        return history[-1][None] + t * v[None], np.broadcast_to(v, (N, *v.shape)).copy()
    a = acceleration_estimate(history, h)
    return history[-1][None] + t * v[None] + 0.5 * t * t * a[None], v[None] + t * a[None]


def velocity_estimate(history: list[np.ndarray], h: float, order: int) -> np.ndarray:
    """Velocity now from measurements h seconds apart (oldest first).

    order 1 is (4.1)/(4.4): (x_(k) − x_(k−T_c)) / h, the mean velocity over the last interval,
    which lags an accelerating agent by h/2. order 2 is the second-order backward difference
    (3 x_(k) − 4 x_(k−T_c) + x_(k−2T_c)) / (2h), exact for constant acceleration; it falls back
    to order 1 until three measurements exist.
    """
    if len(history) < 2:
        return np.zeros_like(history[-1])
    if order == 1 or len(history) < 3:
        return (history[-1] - history[-2]) / h
    return (3.0 * history[-1] - 4.0 * history[-2] + history[-3]) / (2.0 * h)


class TaskSpaceEstimator:
    """Constant-velocity prediction of agent centres in task space, (4.1)–(4.3).

    Args:
        dt, Tc: control period and measurement interval in steps.
        mode: ``cv`` (the dissertation's (4.1)–(4.2)), ``cv2`` or ``ca`` (:func:`extrapolate`).
    """

    wants_rotations: bool = False

    def __init__(self, dt: float, Tc: int, mode: str = "cv") -> None:
        self.dt, self.Tc, self.mode = dt, Tc, mode
        self._history: list[np.ndarray] = []

    def reset(self) -> None:
        self._history = []

    def predict(self, measurement: AgentMeasurement, N: int) -> AgentPrediction:
        """Take the measurement x_oi(k), P_i(k) of this replan and predict l = 1..N steps ahead."""
        raw, matrices = measurement.task_space()
        centers = np.asarray(raw, dtype=float)
        if self._history and self._history[-1].shape != centers.shape:
            self._history = []
        self._history = [*self._history[-2:], centers.copy()]
        pos, vel = extrapolate(self._history, self.dt, self.Tc, N, self.mode)  # (4.1)–(4.2)
        return AgentPrediction(
            centers=pos,
            matrices=np.broadcast_to(matrices, (N, *matrices.shape)).copy(),  # (4.3)
            velocities=vel,
        )


class JointSpaceEstimator:
    """Constant-velocity prediction of a master robot in joint space, (4.4)–(4.5).

    Args:
        dt, Tc: control period and measurement interval in steps.
        mode: ``cv`` ((4.4)–(4.5)), ``cv2`` or ``ca`` (:func:`extrapolate`).
        ellipsoids: maps master joint positions (..., n) and velocities (..., n) to its ellipsoid
            centres (..., N_o, m), matrices (..., N_o, m, m) and centre velocities (..., N_o, m).
    """

    wants_rotations: bool = False

    def __init__(
        self,
        dt: float,
        Tc: int,
        ellipsoids: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]],
        mode: str = "cv",
    ) -> None:
        self.dt, self.Tc, self.ellipsoids, self.mode = dt, Tc, ellipsoids, mode
        self._history: list[np.ndarray] = []

    def reset(self) -> None:
        self._history = []

    def predict(self, measurement: AgentMeasurement, N: int) -> AgentPrediction:
        """Take the measurement q_m(k) of this replan and predict l = 1..N steps ahead."""
        q_m = np.asarray(measurement.joints(), dtype=float)
        self._history = [*self._history[-2:], q_m.copy()]
        qs, qds = extrapolate(self._history, self.dt, self.Tc, N, self.mode)  # (4.4)–(4.5)
        centers, matrices, vel = self.ellipsoids(qs, qds)
        return AgentPrediction(centers=centers, matrices=matrices, velocities=vel)
