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
        the raw constant-velocity estimate (4.1)–(4.5) of :mod:`planner.agents` (``cv``, as in
        Chapter 6, whatever :attr:`RunOptions.estimator` says).
    ``kf``
        a kinematic Kalman filter (6.1) per agent-centre coordinate (per master joint in
        robot–robot scenarios), see :class:`KinematicKalmanFilter`: its posterior position and
        velocity replace x_oi(k) and v_oi in (4.2); the decision-making block is unchanged
        (section 6.2).
    ``chance``
        the chance constraints (6.5)–(6.6) with candidate 2 (3.16), made deterministic as
        (6.32) and (6.44) and passed to the decision-making block through
        :attr:`AgentPrediction.chance_matrices` and :attr:`AgentPrediction.momentum_margin`
        (section 6.3), see :func:`chance_prediction`; the mean prediction is the raw (4.1)/(6.3)
        one and Σ is derived from σ as below.
    ``kf_chance`` (an extension, not in the dissertation)
        both approaches together: the Kalman filter's estimate as the mean and its own
        predicted covariances (:meth:`KinematicKalmanFilter.predicted_variances`) in place of
        k Δt² Σ and Σ in the chance constraints, the DSI one with the rigid-agent inflation of
        :func:`inflated_matrices` (conservative where (6.31) is not, see below).

    In the chance modes the candidate is forced to 2 and the QP/QPS decision maker is a
    :class:`ChanceDecisionMaker`, whose nonlinear rows (QPS selection, verification) include
    the momentum margin that the linearised rows already carry.

Velocity-noise covariance Σ of (6.2), derived from σ
    The constant-velocity estimate (4.1) from two measurements T_c steps apart,
    v̂ = (y_(k) − y_(k−T_c)) / (T_c Δt) = v + (ω_(k) − ω_(k−T_c)) / (T_c Δt), has, per axis,
    the variance (σ² + σ²)/(T_c Δt)² since the two measurement noises are independent:
    Σ = s_v² I with s_v = √2 σ / (T_c Δt) (:func:`velocity_noise_std`). For a master robot
    the joint-velocity noise Σ_q̇ = s_v² I_n is propagated to the ellipsoid centres through the
    master's centre Jacobians J_i (first order): Σ_i = J_i Σ_q̇ J_iᵀ at the predicted joints.

Limitation of (6.31)–(6.32) (documented in docs/noise_sweep.md)
    The inflated ellipsoid covers a Gaussian *point* spread over the agent (6.15)–(6.19): with
    centre covariance C its radius in a direction n grows from r = √(nᵀP⁻¹n) to √(r² + ρ nᵀCn),
    i.e. by about ρ nᵀCn/(2r) ≪ √(nᵀCn) when the agent is large against the noise. For a rigid
    agent ellipsoid whose centre is uncertain this is not conservative; the guarantee
    P(SI ≤ S_a) ≥ 1 − α holds for the thesis's point model (tested), not for rigid agents.
    ``kf_chance`` uses the rigid-agent inflation instead (tested against sampled centres).

Kalman filter covariances (:func:`kalman_for`)
    R = σ² I (the sensor model above). Q: the piecewise-constant white-acceleration model, i.e.
    B_ν = [T²/2, T]ᵀ per axis in (6.1a) with T = T_c Δt and ν ~ N(0, a²), so that per axis
    Q = a² [[T⁴/4, T³/2], [T³/2, T²]]. The acceleration scale a is derived from the scenario's
    agent motion (:func:`motion_scales`): the largest, over agent ellipsoids (master joints), of
    the root-mean-square per-axis acceleration of the ground-truth motion over its duration (the
    fastest limb sets it; the motion is a known, smooth keyframed or trapezoidal profile). The
    velocity is initialised at 0 with the standard deviation of the largest per-axis speed of
    the motion, the position at the first measurement with standard deviation σ.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.stats import chi2, norm

from planner.agents import AgentPrediction, JointSpaceEstimator, TaskSpaceEstimator
from planner.decision import DecisionMaker
from planner.scenario import Scenario
from planner.simulation import RunOptions, Simulation

MODES: tuple[str, ...] = ("none", "kf", "chance", "kf_chance")
#: Modes that use chance constraints (candidate 2 forced).
CHANCE_MODES: tuple[str, ...] = ("chance", "kf_chance")
DEFAULT_ALPHA = 0.05
#: Floor of the acceleration scale a (per axis, m/s² or rad/s²) so that Q stays positive definite.
ACCEL_FLOOR = 1e-3
#: Floor of the measurement variance, so that σ = 0 keeps the filter well defined (R = 0).
VARIANCE_FLOOR = 1e-18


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
# Kinematic Kalman filter (6.1)
# --------------------------------------------------------------------------------------------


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
        vel = agents.joint_state_at(t)[1]  # (T, n)
    else:
        vel = agents.pose(t)[2].reshape(len(t), -1)  # (T, N_o·m)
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

    Same ``predict`` interface as :class:`~planner.agents.TaskSpaceEstimator`: the filtered
    position and velocity replace the raw ones in (4.2); P_i unchanged (4.3).
    """

    def __init__(self, dt: float, kf: KinematicKalmanFilter) -> None:
        self.dt, self.kf = dt, kf

    def reset(self) -> None:
        self.kf.reset()

    def predict(self, centers: np.ndarray, matrices: np.ndarray, N: int) -> AgentPrediction:
        x, v = self.kf.update(centers)
        return AgentPrediction(
            centers=_constant_velocity(x, v, self.dt, N),
            matrices=np.broadcast_to(matrices, (N, *np.shape(matrices))).copy(),
            velocities=np.broadcast_to(v, (N, *v.shape)).copy(),
        )


class JointSpaceKalmanEstimator:
    """A master robot's joints through :class:`KinematicKalmanFilter` (6.1) in joint space.

    Same ``predict`` interface as :class:`~planner.agents.JointSpaceEstimator`: the filtered
    q̂_m, q̂̇_m replace the raw ones in (4.5), ellipsoids through the forward map.
    """

    def __init__(
        self,
        dt: float,
        kf: KinematicKalmanFilter,
        ellipsoids: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]],
    ) -> None:
        self.dt, self.kf, self.ellipsoids = dt, kf, ellipsoids

    def reset(self) -> None:
        self.kf.reset()

    def predict(self, q_m: np.ndarray, N: int) -> AgentPrediction:
        q, qd = self.kf.update(q_m)
        qs = _constant_velocity(q, qd, self.dt, N)
        centers, matrices, vel = self.ellipsoids(qs, np.broadcast_to(qd, qs.shape))
        return AgentPrediction(centers=centers, matrices=matrices, velocities=vel)


# --------------------------------------------------------------------------------------------
# Chance constraints (6.5)–(6.44)
# --------------------------------------------------------------------------------------------


def chi2_quantile(p: float, m: int) -> float:
    """ρ = F⁻¹_χ²_m(p), (6.16) and (6.30)."""
    return float(chi2.ppf(p, m))


def inflated_matrices(
    P: np.ndarray,
    position_cov: np.ndarray,
    alpha: float,
    p_d: float | None = None,
    *,
    model: str = "point",
) -> np.ndarray:
    """World matrices of the inflated agent ellipsoids of the DSI chance constraint, (..., m, m).

    ``model="point"`` (the dissertation, (6.15)–(6.31)): the agent ellipsoid is read as a
    Gaussian point r_i ~ N(x_oi, (ρ_s P_i)⁻¹) (6.15) with ρ_s = F⁻¹_χ²_m(p_d) (6.16); adding the
    centre's uncertainty C (6.4) gives Σ_ik = C + (ρ_s P_i)⁻¹ (6.18b), and the (1 − α)
    confidence ellipsoid E_ji(k) of that point has the matrix (ρ_ᾱ Σ_ik)⁻¹ (6.30)–(6.31). In
    world coordinates this is the ellipsoid the link must keep d² ≥ k_dsi/S_a from
    (6.32)–(6.33): the ellipsoid coordinate maps it by y = Λ⁻¹ Rᵀ (x − x_c) exactly as it maps
    agents (Q = R diag(λ⁻²) Rᵀ, (6.24)–(6.26)), so the distance of (3.6) to it is
    d²_ji(k),ell. With the default p_d = 1 − α, ρ_s = ρ_ᾱ = ρ and the matrix is (ρ C + P_i⁻¹)⁻¹:
    C = 0 (σ = 0) gives back P_i exactly.

    ``model="rigid"`` (an extension): the agent is the rigid ellipsoid P_i whose centre is
    N(x_oi, C). If the Minkowski sum of the agent and the centre's confidence ellipsoid
    {e | eᵀ C⁻¹ e ≤ z²}, z = Φ⁻¹(1 − α), keeps out of the DSI region, every failing centre lies
    beyond a hyperplane at Mahalanobis distance ≥ z, so P(fail) ≤ α. The sum is covered by the
    ellipsoid with shape (1 + 1/β) P_i⁻¹ + (1 + β) z² C, β = √(tr(P_i⁻¹)/tr(z² C)) (minimum
    trace; exact for spheres: radius r + z s); its matrix is returned (P_i where C = 0).

    Args:
        P: agent matrices P_i (..., m, m).
        position_cov: C, the centre covariance (..., m, m) (broadcast against P).
        alpha: α of (6.5).
        p_d: the probability of (6.15)–(6.16) (point model); default 1 − α.
        model: ``"point"`` or ``"rigid"``.
    """
    P = np.asarray(P, dtype=float)
    C = np.asarray(position_cov, dtype=float)
    m = P.shape[-1]
    if model == "rigid":
        shape = np.linalg.inv(P)
        B = norm.ppf(1.0 - alpha) ** 2 * C
        tr_a = np.trace(shape, axis1=-2, axis2=-1)[..., None, None]
        tr_b = np.trace(B, axis1=-2, axis2=-1)[..., None, None]
        noisy = tr_b > 0
        beta = np.sqrt(tr_a / np.where(noisy, tr_b, 1.0))
        out = np.linalg.inv(np.where(noisy, (1 + 1 / beta) * shape + (1 + beta) * B, shape))
    elif model == "point":
        rho_a = chi2_quantile(1.0 - alpha, m)
        rho_s = rho_a if p_d is None else chi2_quantile(p_d, m)
        sigma_ik = C + np.linalg.inv(rho_s * P)  # (6.18b)
        out = np.linalg.inv(rho_a * sigma_ik)  # (6.31)
    else:
        raise ValueError(f"inflation model must be 'point' or 'rigid', got {model!r}")
    return 0.5 * (out + np.swapaxes(out, -1, -2))


def chance_prediction(
    pred: AgentPrediction,
    velocity_cov: np.ndarray,
    dt: float,
    alpha: float,
    position_cov: np.ndarray | None = None,
    *,
    inflation: str = "point",
) -> AgentPrediction:
    """The prediction with the deterministic forms of the chance constraints (6.6).

    Stochastic agent model (6.2)/(6.4): x_oi(k) ~ N(x̂_oi(k), k Δt² Σ_i), k = 1..N, with Σ_i the
    velocity-noise covariance. Then

    * DSI (6.6a) → (6.32): ``chance_matrices`` = :func:`inflated_matrices` of P_i(k) with
      C = k Δt² Σ_i (or the given ``position_cov``) and the ``inflation`` model;
    * MSI (6.6b) → (6.44): p_ji ≤ c_msi − Φ⁻¹(1 − α) σ_pji with σ²_pji = x_uᵀ Σ_i x_u (6.39b);
      x_u (6.36) depends on the plan, so ``momentum_margin`` uses the bound
      σ_pji ≤ √λ_max(Σ_i) (exact for an isotropic Σ_i = s_v² I, conservative otherwise). It is
      per unit mass; the decision block multiplies it by M_j.

    Args:
        pred: the deterministic prediction (centres, P_i(k), velocities), N steps.
        velocity_cov: Σ_i, broadcastable to (N, N_o, m, m).
        dt: Δt.
        alpha: α of (6.5).
        position_cov: centre covariance C at each step, broadcastable to (N, N_o, m, m);
            default k Δt² Σ_i (6.4).
        inflation: ``"point"`` (the dissertation) or ``"rigid"``, see :func:`inflated_matrices`.
    """
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be within (0, 1), got {alpha!r}")
    N, n_o, m = pred.centers.shape
    sig = np.broadcast_to(np.asarray(velocity_cov, dtype=float), (N, n_o, m, m))
    if position_cov is None:
        k = np.arange(1, N + 1, dtype=float)[:, None, None, None]
        cov = k * dt * dt * sig  # (6.4)
    else:
        cov = np.broadcast_to(np.asarray(position_cov, dtype=float), (N, n_o, m, m))
    chance = inflated_matrices(pred.matrices, cov, alpha, model=inflation)
    lam_max = np.linalg.eigvalsh(0.5 * (sig + np.swapaxes(sig, -1, -2)))[..., -1]
    margin = norm.ppf(1.0 - alpha) * np.sqrt(np.maximum(lam_max, 0.0))  # (6.44)
    return dataclasses.replace(pred, chance_matrices=chance, momentum_margin=margin)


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


#: The covariances a :class:`ChanceEstimator` asks for after each prediction of N steps:
#: (position covariance or None for (6.4), velocity covariance Σ_i), broadcastable to
#: (N, N_o, m, m).
Covariances = Callable[[int], tuple[np.ndarray | None, np.ndarray]]


class ChanceEstimator:
    """Wraps an estimator; its predictions carry the chance-constraint data of (6.32), (6.44).

    Args:
        base: the estimator whose ``predict`` gives the mean prediction (6.18a).
        covariances: see :data:`Covariances`, evaluated right after ``base.predict``.
        dt: Δt.
        alpha: α of (6.5).
        inflation: DSI inflation model of :func:`inflated_matrices`.
    """

    def __init__(
        self,
        base: Any,
        covariances: Covariances,
        dt: float,
        alpha: float,
        inflation: str = "point",
    ) -> None:
        self.base, self.covariances, self.dt, self.alpha = base, covariances, dt, alpha
        self.inflation = inflation

    def reset(self) -> None:
        self.base.reset()

    def predict(self, *args: Any) -> AgentPrediction:
        pred = self.base.predict(*args)
        pos, vel = self.covariances(len(pred.centers))
        return chance_prediction(pred, vel, self.dt, self.alpha, pos, inflation=self.inflation)


def make_estimator(scenario: Scenario, mode: str, sigma: float, alpha: float) -> Any:
    """The estimation block of a noise-handling mode (module docstring)."""
    if mode not in MODES:
        raise ValueError(f"noise mode must be one of {', '.join(MODES)}, got {mode!r}")
    dt, Tc, agents = scenario.dt, scenario.Tc, scenario.agents
    fk = _MasterMap(agents) if agents.kind == "robot" else None
    eye = np.eye(agents.dim)
    if mode in ("kf", "kf_chance"):
        kf = kalman_for(scenario, sigma)
        est: Any = JointSpaceKalmanEstimator(dt, kf, fk) if fk else TaskSpaceKalmanEstimator(dt, kf)
        if mode == "kf":
            return est

        def kf_cov(N: int) -> tuple[np.ndarray, np.ndarray]:  # the filter's own uncertainty
            pos, vel = kf.predicted_variances(dt, N)
            if fk is not None:
                return fk.through_jacobian(pos), fk.through_jacobian(vel)
            return pos[:, None, None, None] * eye, vel[:, None, None, None] * eye

        return ChanceEstimator(est, kf_cov, dt, alpha, inflation="rigid")
    base: Any = JointSpaceEstimator(dt, Tc, fk) if fk else TaskSpaceEstimator(dt, Tc)
    if mode == "none":
        return base
    s2 = velocity_noise_std(sigma, dt, Tc) ** 2

    def thesis_cov(N: int) -> tuple[None, np.ndarray]:  # Σ = s_v² I (J Σ_q̇ Jᵀ for a master)
        if fk is not None:
            return None, fk.through_jacobian(np.full(N, s2))
        return None, s2 * eye

    return ChanceEstimator(base, thesis_cov, dt, alpha)


# --------------------------------------------------------------------------------------------
# Decision making with the momentum margin in the true rows
# --------------------------------------------------------------------------------------------


class ChanceDecisionMaker(DecisionMaker):
    """:class:`~planner.decision.DecisionMaker` whose nonlinear rows include the margin (6.44).

    The linearised momentum rows of the QP already read p + M_j·margin ≤ c_msi, but the true
    rows g (which QPS selects from and the verification checks) are the margin-free (4.19b).
    Here g_b uses s = p + M_j·margin in place of p: k_msi s|s|/d² (candidate 2; candidate 1 adds
    k_dsi/d²), which is ≤ S_a exactly when s ≤ c_msi (6.41)–(6.44). Without a margin the rows
    are the parent's.
    """

    def rows_from_terms(self, terms: Any, pred: AgentPrediction, N: int) -> np.ndarray:
        if pred.momentum_margin is None:
            return super().rows_from_terms(terms, pred, N)
        sp = self.config.safety
        s = terms.p + self.robot.mass[None, :, None] * pred.momentum_margin[:N, None, :]
        g_b = sp.k_msi * s * np.abs(s) / np.maximum(terms.d2, sp.d2_floor)
        if sp.candidate == 1:
            g_b = g_b + terms.g_a
        return np.concatenate([terms.g_a.reshape(N, -1), g_b.reshape(N, -1)], axis=1)


# --------------------------------------------------------------------------------------------
# The simulation
# --------------------------------------------------------------------------------------------


class NoisySimulation(Simulation):
    """:class:`~planner.simulation.Simulation` with a noisy sensor and a noise-handling mode.

    The estimator is re-created by :meth:`reset` (the parent's reset builds the exact one). In
    ``chance`` mode the candidate is forced to 2 (section 6.3.1) and the QP/QPS decision maker is
    a :class:`ChanceDecisionMaker`.

    Args:
        scenario: the loaded scenario.
        options: run options (the candidate is overridden in ``chance`` mode).
        mode: ``none``, ``kf`` or ``chance``.
        sigma: measurement noise std σ (m; rad for a master robot); None: the scenario's.
        seed: noise seed.
        alpha: α of (6.5) (``chance`` only).
    """

    def __init__(
        self,
        scenario: Scenario,
        options: RunOptions | None = None,
        *,
        mode: str = "none",
        sigma: float | None = None,
        seed: int = 0,
        alpha: float = DEFAULT_ALPHA,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"noise mode must be one of {', '.join(MODES)}, got {mode!r}")
        if not 0.0 < alpha < 1.0:
            raise ValueError(f"alpha must be within (0, 1), got {alpha!r}")
        self.mode = mode
        self.sigma = float(scenario.noise_sigma if sigma is None else sigma)
        self.seed = int(seed)
        self.alpha = float(alpha)
        sensor = GaussianSensor(self.sigma, self.seed) if self.sigma > 0 else None
        super().__init__(scenario, self._force(options or RunOptions()), sensor=sensor)
        self._wrap_decision()

    @property
    def noise(self) -> dict[str, Any]:
        """The ``noise`` object of log.json."""
        return {"mode": self.mode, "sigma": self.sigma, "seed": self.seed, "alpha": self.alpha}

    def _force(self, options: RunOptions) -> RunOptions:
        if self.mode in CHANCE_MODES and options.candidate != 2:
            return dataclasses.replace(options, candidate=2)
        return options

    def _wrap_decision(self) -> None:
        if self.mode in CHANCE_MODES and type(self.decision) is DecisionMaker:
            d = self.decision
            self.decision = ChanceDecisionMaker(d.robot, d.config, d.goal, d.n_agents)

    def reset(self) -> None:
        super().reset()
        self.estimator = make_estimator(self.scenario, self.mode, self.sigma, self.alpha)

    def set_options(self, options: RunOptions) -> None:
        super().set_options(self._force(options))
        self._wrap_decision()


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
