"""Kinematic Kalman filter (6.1) of agent positions and velocities, and the estimators that
feed its estimate to the decision-making block (the ``kf`` and ``kf_chance`` modes of
:mod:`planner.agents.noise`).

Covariances (:func:`kalman_for`)
    R = σ² I (the sensor model of :mod:`planner.agents.noise`). Q: the piecewise-constant
    white-acceleration model, i.e. B_ν = [T²/2, T]ᵀ per axis in (6.1a) with T = T_c Δt and
    ν ~ N(0, a²), so that per axis Q = a² [[T⁴/4, T³/2], [T³/2, T²]]. The acceleration scale a
    is derived from the scenario's agent motion (:func:`motion_scales`): the largest, over agent
    ellipsoids (master joints), of the root-mean-square per-axis acceleration of the
    ground-truth motion over its duration (the fastest limb sets it; the motion is a known,
    smooth keyframed or trapezoidal profile). The velocity is initialised at 0 with the standard
    deviation of the largest per-axis speed of the motion, the position at the first
    measurement with standard deviation σ.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, cast

import numpy as np
from scipy.stats import chi2

from planner.agents.estimators import AgentMeasurement, AgentPrediction, PredictionSet
from planner.agents.prediction_set import MotionBounds, extrapolated_matrices, minkowski_ball
from planner.agents.world import as_master
from planner.scenario.loader import Scenario

#: Floor of the acceleration scale a (per axis, m/s² or rad/s²) so that Q stays positive definite.
ACCEL_FLOOR = 1e-3
#: Floor of the measurement variance, so that σ = 0 keeps the filter well defined (R = 0).
VARIANCE_FLOOR = 1e-18


def white_acceleration_q(T: float, accel_std: float) -> np.ndarray:
    """Q = B_ν a² B_νᵀ with B_ν = [T²/2, T]ᵀ (piecewise-constant white acceleration), (2, 2)."""
    b = np.array([0.5 * T * T, T])
    return accel_std**2 * np.outer(b, b)


class KinematicKalmanFilter:
    """Kalman filter of the kinematic model (6.1), one measurement every T = T_c Δt.

    Per coordinate (agent-centre axis or master joint) the state is (position, velocity) with
    F = [[1, T], [0, 1]] (6.1a) and H = [1, 0] (6.1b). Every coordinate has the same F, H, Q and
    R and is updated at the same instants, so one 2×2 covariance serves them all and the states
    are arrays of any shape.

    Args:
        T: time between measurements, T_c Δt (s).
        meas_std: σ, measurement noise std (R = σ²).
        accel_std: a, the white-acceleration scale of Q (:func:`white_acceleration_q`).
        vel_prior_std: std of the initial velocity (initialised at 0).
    """

    def __init__(self, T: float, meas_std: float, accel_std: float, vel_prior_std: float) -> None:
        self.T = float(T)
        self.accel_std = max(float(accel_std), ACCEL_FLOOR)
        self.F = np.array([[1.0, self.T], [0.0, 1.0]])
        self.Q = white_acceleration_q(self.T, self.accel_std)
        self.R = max(float(meas_std) ** 2, VARIANCE_FLOOR)
        self.vel_prior_var = float(vel_prior_std) ** 2
        self.reset()

    def reset(self) -> None:
        """Forget the state (the next measurement initialises it)."""
        self.x: np.ndarray | None = None
        self.v: np.ndarray | None = None
        self.P = np.zeros((2, 2))

    @property
    def initialized(self) -> bool:
        return self.x is not None

    def update(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Time update by T (6.1a) then measurement update with y (6.1b); returns (x̂, v̂).

        The first measurement initialises x̂ = y, v̂ = 0, P = diag(R, vel_prior_std²).
        """
        y = np.asarray(y, dtype=float)
        if self.x is None or self.v is None or self.x.shape != y.shape:
            self.x, self.v = y.copy(), np.zeros_like(y)
            self.P = np.diag([self.R, self.vel_prior_var])
            return self.x.copy(), self.v.copy()
        # time update: x⁻ = F x, P⁻ = F P Fᵀ + Q
        x = self.x + self.T * self.v
        v = self.v
        P = self.F @ self.P @ self.F.T + self.Q
        # measurement update with H = [1, 0]
        S = P[0, 0] + self.R
        K = P[:, 0] / S
        innov = y - x
        self.x = x + K[0] * innov
        self.v = v + K[1] * innov
        IKH = np.eye(2) - np.outer(K, [1.0, 0.0])
        self.P = IKH @ P @ IKH.T + self.R * np.outer(K, K)  # Joseph form
        return self.x.copy(), self.v.copy()

    def predicted_variances(self, dt: float, N: int) -> tuple[np.ndarray, np.ndarray]:
        """Per-coordinate position and velocity variances of the prediction l Δt ahead, l = 1..N.

        P_l = G_l P G_lᵀ + Q(l Δt) with G_l = [[1, l Δt], [0, 1]] (the model (6.1a) over l Δt);
        returns (P_l[0, 0], P_l[1, 1]) for l = 1..N, each (N,).
        """
        h = dt * np.arange(1, N + 1, dtype=float)
        p, c, v = self.P[0, 0], self.P[0, 1], self.P[1, 1]
        a2 = self.accel_std**2
        pos = p + 2.0 * h * c + h * h * v + a2 * h**4 / 4.0
        vel = v + a2 * h * h
        return pos, vel


class _Posed(Protocol):
    """A person's agent model: centres, axes and centre velocities at times t."""

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


def _rms_and_peak(values: np.ndarray, dt: float) -> tuple[float, float]:
    """Largest per-coordinate RMS of the derivative and largest |value| of samples (T, C)."""
    if len(values) < 3:
        return 0.0, float(np.abs(values).max(initial=0.0))
    acc = np.gradient(values, dt, axis=0)
    rms = np.sqrt(np.mean(acc**2, axis=0))
    return float(rms.max(initial=0.0)), float(np.abs(values).max(initial=0.0))


def motion_scales(scenario: Scenario) -> tuple[float, float]:
    """(a, v_max) of the scenario's agents: largest per-coordinate RMS acceleration and speed.

    Sampled every Δt over the ground-truth motion's duration: agent-centre axes for humans
    (m/s², m/s), master joints for a robot (rad/s², rad/s).
    """
    agents, dt = scenario.agents, scenario.dt
    duration = float(getattr(agents, "duration", 0.0))
    t = np.arange(0.0, max(duration, 2 * dt) + dt / 2, dt)
    if agents.kind == "robot":
        vel = as_master(agents).joint_state_at(t)[1]  # (T, n)
    else:
        vel = cast(_Posed, agents).pose(t)[2].reshape(len(t), -1)  # (T, N_o·m)
    return _rms_and_peak(vel, dt)


def kalman_for(scenario: Scenario, sigma: float) -> KinematicKalmanFilter:
    """The filter of the module docstring: R = σ², Q from a = :func:`motion_scales`."""
    accel, vmax = motion_scales(scenario)
    return KinematicKalmanFilter(scenario.Tc * scenario.dt, sigma, accel, max(vmax, 1e-3))


def _constant_velocity(x: np.ndarray, v: np.ndarray, dt: float, N: int) -> np.ndarray:
    """x_(k+l) = x + l Δt v, l = 1..N (4.2)/(4.5), shape (N, *x.shape)."""
    l = np.arange(1, N + 1, dtype=float).reshape(N, *([1] * x.ndim))
    return x[None] + l * dt * v[None]


class TaskSpaceKalmanEstimator:
    """Agent centres in task space through :class:`KinematicKalmanFilter` (6.1).

    An :class:`~planner.agents.estimators.Estimator` like
    :class:`~planner.agents.estimators.TaskSpaceEstimator`: the filtered position and velocity
    replace the raw ones in (4.2); P_i unchanged (4.3).
    """

    wants_rotations: bool = False

    def __init__(self, dt: float, kf: KinematicKalmanFilter) -> None:
        self.dt, self.kf = dt, kf

    def reset(self) -> None:
        self.kf.reset()

    def predict(self, measurement: AgentMeasurement, N: int) -> AgentPrediction:
        """Filter this replan's centres x_oi(k) and predict l = 1..N steps ahead."""
        centers, matrices = measurement.task_space()
        x, v = self.kf.update(centers)
        return AgentPrediction(
            centers=_constant_velocity(x, v, self.dt, N),
            matrices=np.broadcast_to(matrices, (N, *np.shape(matrices))).copy(),
            velocities=np.broadcast_to(v, (N, *v.shape)).copy(),
        )


class JointSpaceKalmanEstimator:
    """A master robot's joints through :class:`KinematicKalmanFilter` (6.1) in joint space.

    An :class:`~planner.agents.estimators.Estimator` like
    :class:`~planner.agents.estimators.JointSpaceEstimator`: the filtered q̂_m, q̂̇_m replace the
    raw ones in (4.5), ellipsoids through the forward map.
    """

    wants_rotations: bool = False

    def __init__(
        self,
        dt: float,
        kf: KinematicKalmanFilter,
        ellipsoids: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]],
    ) -> None:
        self.dt, self.kf, self.ellipsoids = dt, kf, ellipsoids

    def reset(self) -> None:
        self.kf.reset()

    def predict(self, measurement: AgentMeasurement, N: int) -> AgentPrediction:
        """Filter this replan's joints q_m(k) and predict l = 1..N steps ahead."""
        q, qd = self.kf.update(measurement.joints())
        qs = _constant_velocity(q, qd, self.dt, N)
        centers, matrices, vel = self.ellipsoids(qs, np.broadcast_to(qd, qs.shape))
        return AgentPrediction(centers=centers, matrices=matrices, velocities=vel)


class KalmanSetEstimator:
    """Prediction sets (:mod:`planner.agents.prediction_set`) around the Kalman filter's estimate,
    for noisy sensing of people (``prediction="set"`` with the ``kf`` mode).

    The filter runs with the declared bound as its acceleration scale (Q of (6.1a) with
    a = max a_max; no ground truth enters) and v_max as the velocity prior. At step l the centre
    lies within z σ_x(l) + a_max t_g²/2 of the filtered prediction and its velocity within
    z σ_v(l) + a_max t_g of the filtered velocity (z = √F⁻¹_χ²_m(1 − α), σ² the per-axis
    variances of the filter's prediction, t_g = min(t_l, T_c Δt) as in
    :func:`planner.agents.prediction_set.task_space_set`); the ellipsoid is turned as its measured
    axes turn and grown by that radius.
    """

    wants_rotations: bool = True

    def __init__(
        self, dt: float, Tc: int, sigma: float, bounds: MotionBounds, alpha: float
    ) -> None:
        self.dt, self.Tc, self.bounds, self.alpha = dt, Tc, bounds, alpha
        a = float(np.max(bounds.max_acceleration))
        self.kf = KinematicKalmanFilter(Tc * dt, sigma, a, float(np.max(bounds.max_speed)))
        self._rot: list[np.ndarray] = []

    def reset(self) -> None:
        self.kf.reset()
        self._rot = []

    def predict(self, measurement: AgentMeasurement, N: int) -> AgentPrediction:
        """Filter this replan's centres, turn the ellipsoids with their measured axes and
        predict the set l = 1..N steps ahead."""
        centers, matrices = measurement.task_space()
        rotations = measurement.rotations
        dt, h = self.dt, self.Tc * self.dt
        x, v = self.kf.update(centers)
        m = x.shape[-1]
        t = dt * np.arange(1, N + 1, dtype=float)[:, None]
        tg = np.minimum(t, h)
        P0 = np.asarray(matrices, dtype=float)
        if rotations is not None:
            self._rot = [*self._rot[-1:], np.asarray(rotations, dtype=float)]
        turned = len(self._rot) == 2 and self.kf.initialized
        R1, R0 = self._rot if turned else (None, None)
        P_nom = extrapolated_matrices(P0, R1, R0, t, h)
        pos_var, vel_var = self.kf.predicted_variances(dt, N)
        grow = np.minimum(np.arange(N), self.Tc - 1)  # the filter's spread until t_g, too
        pos_var, vel_var = pos_var[grow], vel_var[grow]
        z = float(np.sqrt(chi2.ppf(1.0 - self.alpha, m)))
        a_max = np.asarray(self.bounds.max_acceleration, dtype=float)[None]
        v_max = np.asarray(self.bounds.max_speed, dtype=float)
        radius = z * np.sqrt(pos_var)[:, None] + 0.5 * a_max * tg * tg
        vel_radius = np.minimum(
            z * np.sqrt(vel_var)[:, None] + a_max * tg, v_max[None] + np.linalg.norm(v, axis=-1)
        )
        pset = PredictionSet(
            matrices=minkowski_ball(P_nom, radius),
            center_radius=radius,
            velocity_radius=vel_radius,
            max_speed=v_max.copy(),
        )
        return AgentPrediction(
            centers=_constant_velocity(x, v, dt, N),
            matrices=P_nom,
            velocities=np.broadcast_to(v, (N, *v.shape)).copy(),
            set=pset,
        )
