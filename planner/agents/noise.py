"""Measurement noise in the agent information (Chapter 6): sensor model, Kalman filters, chance
constraints, and a :class:`~planner.simulation.Simulation` that wires them together.

Sensor model
    Every T_c control steps the sensor reports each agent-ellipsoid centre (humans, task space)
    or the master's joint positions (robot–robot scenarios) with independent zero-mean Gaussian
    noise of standard deviation σ per coordinate: y = x + ω, ω ~ N(0, σ² I), the ω of (6.1b).
    σ is in metres for human agents and in radians per joint for a master robot (at about 1 m
    of lever arm the same number means a comparable task-space error). The ellipsoid axes
    (matrices P_i) are reported exactly. The noise of the measurement at control step k is
    drawn from ``numpy.random.default_rng((seed, k))``, so a run repeats exactly for a seed, and
    runs with the same seed but different noise handling see the same measurements (common
    random numbers for comparisons).

Noise handling (``mode``)
    ``none``
        the raw constant-velocity estimate (4.1)–(4.5) of :mod:`planner.agents.estimators` (``cv``,
        as in Chapter 6, whatever :attr:`RunOptions.estimator` says).
    ``kf``
        a kinematic Kalman filter (6.1) per agent-centre coordinate (per master joint in
        robot–robot scenarios), see :class:`~planner.agents.kalman.KinematicKalmanFilter`: its
        posterior position and velocity replace x_oi(k) and v_oi in (4.2); the
        decision-making block is unchanged (section 6.2).
    ``chance``
        the chance constraints (6.5)–(6.6) with candidate 2 (3.16), made deterministic as
        (6.32) and (6.44) and passed to the decision-making block through
        :attr:`AgentPrediction.chance_matrices` and :attr:`AgentPrediction.momentum_margin`
        (section 6.3), see :func:`~planner.safety.chance.chance_prediction`; the mean prediction is
        the raw (4.1)/(6.3) one and Σ is derived from σ as below.
    ``kf_chance`` (an extension, not in the dissertation)
        both approaches together: the Kalman filter's estimate as the mean and its own
        predicted covariances
        (:meth:`~planner.agents.kalman.KinematicKalmanFilter.predicted_variances`) in place of k Δt²
        Σ and Σ in the chance constraints, the DSI one with the rigid-agent inflation of
        :func:`~planner.safety.chance.inflated_matrices` (conservative where (6.31) is not, see
        :mod:`planner.safety.chance`).

    In the chance modes the candidate is forced to 2. The prediction carries the inflated
    ellipsoids and the momentum margin; every decision maker (QP, QPS, NLP) puts the margin
    into its true rows (QPS selection, verification) and its linearised ones alike
    (``evaluate(..., p_margin=...)``).

Velocity-noise covariance Σ of (6.2), derived from σ
    The constant-velocity estimate (4.1) from two measurements T_c steps apart,
    v̂ = (y_(k) − y_(k−T_c)) / (T_c Δt) = v + (ω_(k) − ω_(k−T_c)) / (T_c Δt), has, per axis,
    the variance (σ² + σ²)/(T_c Δt)² since the two measurement noises are independent:
    Σ = s_v² I with s_v = √2 σ / (T_c Δt) (:func:`velocity_noise_std`). For a master robot
    the joint-velocity noise Σ_q̇ = s_v² I_n is propagated to the ellipsoid centres through the
    master's centre Jacobians J_i (first order): Σ_i = J_i Σ_q̇ J_iᵀ at the predicted joints.

Modules
    :mod:`planner.agents.kalman` (the filter and its estimators, with the derivation of its Q and R)
    and :mod:`planner.safety.chance` (the chance constraints, with the limitation of (6.31)–(6.32)
    for rigid agents); this module holds the sensor, the choice of estimator per mode and the
    simulation that wires them in.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from planner.agents.estimators import Estimator, JointSpaceEstimator, TaskSpaceEstimator
from planner.agents.kalman import (
    JointSpaceKalmanEstimator,
    KalmanSetEstimator,
    TaskSpaceKalmanEstimator,
    kalman_for,
)
from planner.safety.chance import ChanceEstimator
from planner.scenario.loader import Scenario
from planner.scenario.reader import MAX_SIGMA
from planner.simulation import RunOptions, Simulation

MODES: tuple[str, ...] = ("none", "kf", "chance", "kf_chance")
#: Modes that use chance constraints (candidate 2 forced).
CHANCE_MODES: tuple[str, ...] = ("chance", "kf_chance")
DEFAULT_ALPHA = 0.05


# --------------------------------------------------------------------------------------------
# Sensor
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class GaussianSensor:
    """The sensor hook of :class:`~planner.simulation.Simulation`: ground truth plus ω of (6.1b).

    Called as ``sensor(step, snapshot)`` for human agents (returns noisy centres (N_o, m)) or
    ``sensor(step, q_m)`` for a master robot (returns noisy joints (n,)).

    Attributes:
        sigma: standard deviation σ per coordinate (m for centres, rad for joints).
        seed: run seed; the noise of step k comes from ``default_rng((seed, k))``.
    """

    sigma: float
    seed: int

    def __post_init__(self) -> None:
        if not (np.isfinite(self.sigma) and self.sigma >= 0):
            raise ValueError(f"noise sigma must be finite and non-negative, got {self.sigma!r}")
        if self.seed < 0:
            raise ValueError(f"noise seed must be non-negative, got {self.seed!r}")

    def noise(self, step: int, shape: tuple[int, ...]) -> np.ndarray:
        """ω at control step ``step``, N(0, σ² I) of the given shape (the same for a seed)."""
        rng = np.random.default_rng((int(self.seed), int(step)))
        return self.sigma * rng.standard_normal(shape)

    def __call__(self, step: int, truth: Any) -> np.ndarray:
        exact = np.asarray(getattr(truth, "centers", truth), dtype=float)
        return exact + self.noise(step, exact.shape)


def velocity_noise_std(sigma: float, dt: float, Tc: int) -> float:
    """s_v = √2 σ / (T_c Δt): per-axis std of the constant-velocity estimate (4.1)/(4.4).

    v̂ − v = (ω_(k) − ω_(k−T_c)) / (T_c Δt) with independent ω ~ N(0, σ²), so
    Var = 2σ² / (T_c Δt)²; Σ = s_v² I is the velocity-noise covariance of (6.2).
    """
    return float(np.sqrt(2.0) * sigma / (Tc * dt))


# --------------------------------------------------------------------------------------------
# Estimation per mode
# --------------------------------------------------------------------------------------------


class _MasterMap:
    """q_m ↦ the master's world ellipsoids; keeps the world centre Jacobians of the last call."""

    def __init__(self, agents: Any) -> None:
        self.agents = agents
        self.jac: np.ndarray | None = None

    def __call__(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a = self.agents
        state = a.robot.link_state(np.asarray(q, float), np.asarray(qd, float))
        rot = a.base_rot
        self.jac = rot @ state.jac  # (..., N_o, m, n)
        return state.center @ rot.T + a.base_position, rot @ state.Q @ rot.T, state.vel @ rot.T

    def through_jacobian(self, var: np.ndarray) -> np.ndarray:
        """J_i (v I_n) J_iᵀ at the last joints for per-step joint variances v (N,), (N, N_o, m, m).

        First-order propagation of independent, equal joint variances to the centres.
        """
        assert self.jac is not None
        jjt = self.jac @ np.swapaxes(self.jac, -1, -2)
        return np.asarray(var, dtype=float)[:, None, None, None] * jjt


def make_estimator(scenario: Scenario, mode: str, sigma: float, alpha: float) -> Estimator:
    """The estimation block of a noise-handling mode (module docstring)."""
    if mode not in MODES:
        raise ValueError(f"noise mode must be one of {', '.join(MODES)}, got {mode!r}")
    dt, Tc, agents = scenario.dt, scenario.Tc, scenario.agents
    fk = _MasterMap(agents) if agents.kind == "robot" else None
    eye = np.eye(agents.dim)
    if mode in ("kf", "kf_chance"):
        kf = kalman_for(scenario, sigma)
        est: Estimator = (
            JointSpaceKalmanEstimator(dt, kf, fk) if fk else TaskSpaceKalmanEstimator(dt, kf)
        )
        if mode == "kf":
            return est

        def kf_cov(N: int) -> tuple[np.ndarray, np.ndarray]:  # the filter's own uncertainty
            pos, vel = kf.predicted_variances(dt, N)
            if fk is not None:
                return fk.through_jacobian(pos), fk.through_jacobian(vel)
            return pos[:, None, None, None] * eye, vel[:, None, None, None] * eye

        return ChanceEstimator(est, kf_cov, dt, alpha, inflation="rigid")
    base: Estimator = JointSpaceEstimator(dt, Tc, fk) if fk else TaskSpaceEstimator(dt, Tc)
    if mode == "none":
        return base
    s2 = velocity_noise_std(sigma, dt, Tc) ** 2

    def thesis_cov(N: int) -> tuple[None, np.ndarray]:  # Σ = s_v² I (J Σ_q̇ Jᵀ for a master)
        if fk is not None:
            return None, fk.through_jacobian(np.full(N, s2))
        return None, s2 * eye

    return ChanceEstimator(base, thesis_cov, dt, alpha)


#: Noise modes that take a prediction set (``prediction="set"``): the Kalman filter's estimate
#: and covariance (:class:`planner.agents.kalman.KalmanSetEstimator`). none, chance and kf_chance
#: are the dissertation's point-prediction references (``prediction="point"``).
SET_MODES: tuple[str, ...] = ("kf",)


def takes_set(mode: str | None, agents_kind: str) -> bool:
    """Whether the sensing mode (None: exact) can plan against a prediction set."""
    return mode is None or (mode in SET_MODES and agents_kind != "robot")


def set_estimator(scenario: Scenario, mode: str, sigma: float, alpha: float) -> Estimator:
    """The estimation block of a noise mode with ``prediction="set"``."""
    if mode not in SET_MODES:
        raise ValueError(
            f"noise mode {mode!r} plans against one predicted motion: use it with prediction "
            f"'point'; with prediction 'set' the noise mode is {' or '.join(SET_MODES)}"
        )
    if scenario.agents.kind == "robot":
        raise ValueError(
            "the set prediction with sensor noise is implemented for people, not a master robot:"
            " use prediction 'point' with noise on a robot-robot scenario"
        )
    return KalmanSetEstimator(scenario.dt, scenario.Tc, sigma, scenario.agent_bounds, alpha)


# --------------------------------------------------------------------------------------------
# The simulation
# --------------------------------------------------------------------------------------------


class NoisySimulation(Simulation):
    """:class:`~planner.simulation.Simulation` with a noisy sensor and a noise-handling mode.

    The estimator is re-created by :meth:`reset` (the parent's reset builds the exact one). In
    the chance modes (``chance``, ``kf_chance``) the candidate is forced to 2 (section 6.3.1).
    :meth:`set_noise` changes the mode and σ during a run (the browser demo).

    Args:
        scenario: the loaded scenario.
        options: run options (the candidate is overridden in the chance modes).
        mode: one of :data:`MODES` (``none``, ``kf``, ``chance``, ``kf_chance``), or ``None``
            for exact sensing (no sensor noise, the predictor of ``options.estimator``: the
            plain :class:`~planner.simulation.Simulation`).
        sigma: measurement noise std σ (m; rad for a master robot); None: the scenario's.
        seed: noise seed.
        alpha: α of (6.5) (the chance modes only).
    """

    def __init__(
        self,
        scenario: Scenario,
        options: RunOptions | None = None,
        *,
        mode: str | None = "none",
        sigma: float | None = None,
        seed: int = 0,
        alpha: float = DEFAULT_ALPHA,
    ) -> None:
        self.seed = int(seed)
        self.mode, self.sigma, self.alpha = self._checked(
            mode, scenario.noise_sigma if sigma is None else sigma, alpha
        )
        super().__init__(scenario, self._force(options or RunOptions()), sensor=self._sensor())

    @staticmethod
    def _checked(mode: str | None, sigma: float, alpha: float) -> tuple[str | None, float, float]:
        if mode is not None and mode not in MODES:
            raise ValueError(f"noise mode must be one of {', '.join(MODES)}, got {mode!r}")
        if not 0.0 < alpha < 1.0:
            raise ValueError(f"alpha must be within (0, 1), got {alpha!r}")
        sigma = float(sigma)
        if not (np.isfinite(sigma) and 0 <= sigma <= MAX_SIGMA):
            raise ValueError(f"noise sigma must be within [0, {MAX_SIGMA:g}], got {sigma!r}")
        return mode, sigma, float(alpha)

    def _sensor(self) -> GaussianSensor | None:
        return GaussianSensor(self.sigma, self.seed) if self.mode and self.sigma > 0 else None

    @property
    def noise(self) -> dict[str, Any] | None:
        """The ``noise`` object of log.json (None with exact sensing)."""
        if self.mode is None:
            return None
        return {"mode": self.mode, "sigma": self.sigma, "seed": self.seed, "alpha": self.alpha}

    def set_noise(self, mode: str | None, sigma: float, alpha: float | None = None) -> None:
        """Change the noise handling and σ during a run (the browser demo); ``mode=None``:
        exact sensing. The robot's state and log stay; the sensor follows at the next
        measurement. The estimator is rebuilt (its history lost: a Kalman filter initialises
        at the next measurement) only when the mode changes or a value the mode uses does (σ
        in kf and the chance modes, α in the chance modes). The chance modes force candidate 2
        (it stays when they are left)."""
        old = (self.mode, self.sigma, self.alpha)
        self.mode, self.sigma, self.alpha = self._checked(
            mode, sigma, self.alpha if alpha is None else alpha
        )
        uses_sigma = self.mode in ("kf", *CHANCE_MODES)
        if (
            old[0] != self.mode
            or (uses_sigma and old[1] != self.sigma)
            or (self.mode in CHANCE_MODES and old[2] != self.alpha)
        ):
            try:  # a mode the prediction cannot take is refused and changes nothing
                estimator = self._mode_estimator()
            except ValueError:
                self.mode, self.sigma, self.alpha = old
                raise
            self.estimator = estimator
        self.sensor = self._sensor()
        forced = self._force(self.options)
        if forced != self.options:
            super().set_options(forced)

    def _force(self, options: RunOptions) -> RunOptions:
        if self.mode in CHANCE_MODES and options.candidate != 2:
            return dataclasses.replace(options, candidate=2)
        return options

    def default_prediction(self) -> str:
        """The set with exact sensing and with the modes of :data:`SET_MODES` on people; the
        dissertation's point prediction with the other modes, and with noise on a robot."""
        if takes_set(self.mode, self.scenario.agents.kind):
            return super().default_prediction()
        return "point"

    def _mode_estimator(self) -> Estimator:
        if self.mode is None:
            return self.exact_estimator()
        if self.options.prediction == "set":
            return set_estimator(self.scenario, self.mode, self.sigma, self.alpha)
        return make_estimator(self.scenario, self.mode, self.sigma, self.alpha)

    def _make_estimator(self) -> Estimator:
        return self._mode_estimator()

    def set_options(self, options: RunOptions) -> None:
        super().set_options(self._force(options))


def make_noisy_simulation(
    scenario: Scenario,
    options: RunOptions | None = None,
    *,
    mode: str = "none",
    sigma: float | None = None,
    seed: int = 0,
    alpha: float = DEFAULT_ALPHA,
) -> Simulation:
    """A :class:`NoisySimulation` (see there) for the headless run, the sweeps and the app."""
    return NoisySimulation(scenario, options, mode=mode, sigma=sigma, seed=seed, alpha=alpha)
