"""Measurement noise (Chapter 6): sensor, Kalman filter (6.1), chance constraints (6.32)/(6.44)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.stats import norm

from planner.agents import AgentPrediction, TaskSpaceEstimator
from planner.geometry import ellipsoid_distance_sq
from planner.noise import (
    MODES,
    ChanceDecisionMaker,
    ChanceEstimator,
    GaussianSensor,
    JointSpaceKalmanEstimator,
    KinematicKalmanFilter,
    NoisySimulation,
    TaskSpaceKalmanEstimator,
    chance_prediction,
    chi2_quantile,
    inflated_matrices,
    make_estimator,
    make_noisy_simulation,
    velocity_noise_std,
)
from planner.scenario import load_scenario
from planner.simulation import RunOptions


def _rotation(rng: np.random.Generator, m: int) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((m, m)))
    return q * np.sign(np.diag(r))


def _spd(rng: np.random.Generator, m: int, lo: float, hi: float) -> np.ndarray:
    """R diag(s²) Rᵀ with s uniform in [lo, hi] (a covariance-form ellipsoid)."""
    rot = _rotation(rng, m)
    return rot @ np.diag(rng.uniform(lo, hi, m) ** 2) @ rot.T


@pytest.fixture(scope="module")
def two_link_hrc():
    return load_scenario("two_link_hrc")


# -- sensor -----------------------------------------------------------------------------------


def test_seeded_sensor_repeats_and_has_the_stated_std(two_link_hrc) -> None:
    snap = two_link_hrc.agents.snapshot(30)
    a, b = GaussianSensor(0.01, 7), GaussianSensor(0.01, 7)
    np.testing.assert_array_equal(a(30, snap), b(30, snap))  # same seed, same step
    assert not np.array_equal(a(30, snap), GaussianSensor(0.01, 8)(30, snap))
    assert not np.array_equal(a(30, snap), a(33, snap))
    q = np.array([0.3, -0.2])
    np.testing.assert_array_equal(a(5, q), b(5, q))  # joints of a master robot
    noise = np.stack([a.noise(k, (4, 3)) for k in range(2000)])
    assert abs(noise.mean()) < 1e-3
    assert noise.std() == pytest.approx(0.01, rel=0.03)
    np.testing.assert_array_equal(GaussianSensor(0.0, 1)(3, snap), snap.centers)
    with pytest.raises(ValueError):
        GaussianSensor(-1.0, 0)


def test_noisy_simulation_repeats_for_a_seed(two_link_hrc) -> None:
    def run(seed: int):
        sim = make_noisy_simulation(two_link_hrc, RunOptions(), mode="kf", sigma=0.01, seed=seed)
        sim.run(10)
        return sim

    s1, s2, s3 = run(3), run(3), run(4)
    for r1, r2 in zip(s1.log.steps, s2.log.steps, strict=True):
        np.testing.assert_array_equal(r1.q, r2.q)
        np.testing.assert_array_equal(r1.measured_centers, r2.measured_centers)
    m1 = s1.log.steps[0].measured_centers
    assert not np.array_equal(m1, s3.log.steps[0].measured_centers)
    np.testing.assert_array_equal(s1.log.steps[0].centers, s3.log.steps[0].centers)  # truth
    assert s1.noise == {"mode": "kf", "sigma": 0.01, "seed": 3, "alpha": 0.05}


def test_constant_velocity_estimate_has_the_derived_velocity_noise() -> None:
    """v̂ of (4.1) from noisy measurements of a static agent: per-axis std √2 σ/(T_c Δt)."""
    dt, Tc, sigma, reps = 0.01, 3, 0.005, 20000
    sensor = GaussianSensor(sigma, 0)
    est = TaskSpaceEstimator(dt, Tc)
    truth = np.zeros((reps, 2))
    est.predict(sensor(0, truth), np.broadcast_to(np.eye(2), (reps, 2, 2)), 1)
    v = est.predict(sensor(Tc, truth), np.broadcast_to(np.eye(2), (reps, 2, 2)), 1).velocities
    assert v.std() == pytest.approx(velocity_noise_std(sigma, dt, Tc), rel=0.02)
    assert velocity_noise_std(sigma, dt, Tc) == pytest.approx(np.sqrt(2) * sigma / (Tc * dt))


# -- Kalman filter (6.1) ----------------------------------------------------------------------


@pytest.mark.parametrize("accel", [0.0, 0.5])
def test_kalman_filter_covariance_matches_the_empirical_error(accel: float) -> None:
    """Many independent runs at once (the state arrays hold one run per entry): the posterior
    covariance agrees with the empirical error covariance, and with constant-velocity data
    (accel = 0) the estimate converges."""
    T, sigma, v_prior, reps, steps = 0.03, 0.01, 0.3, 20000, 80
    rng = np.random.default_rng(11)
    kf = KinematicKalmanFilter(T, sigma, accel, v_prior)
    a_model = kf.accel_std  # the floor keeps Q > 0 for accel = 0
    x = rng.standard_normal(reps)
    v = rng.normal(0.0, v_prior, reps)
    first_err = None
    for k in range(steps):
        if k:
            acc = rng.normal(0.0, accel, reps)
            x, v = x + T * v + 0.5 * T * T * acc, v + T * acc
        xh, vh = kf.update(x + rng.normal(0.0, sigma, reps))
        if k == 1:
            first_err = np.sqrt(np.mean((vh - v) ** 2))
        ex, ev = xh - x, vh - v
        emp = np.cov(np.stack([ex, ev]))
        if k in (1, 10, steps - 1) and (accel == 0.0 or a_model == accel):
            np.testing.assert_allclose(np.diag(emp), np.diag(kf.P), rtol=0.06)
            assert emp[0, 1] == pytest.approx(kf.P[0, 1], rel=0.1, abs=1e-9)
    rms_v = np.sqrt(np.mean(ev**2))
    if accel == 0.0:
        assert first_err is not None and rms_v < 0.1 * first_err  # converges
        assert np.sqrt(kf.P[0, 0]) < 0.5 * sigma  # better than one measurement
    # predicted variances over the horizon agree with the propagated error as well
    pos, vel = kf.predicted_variances(0.01, 3)
    assert pos[0] == pytest.approx(kf.P[0, 0] + 0.02 * kf.P[0, 1] + 1e-4 * kf.P[1, 1], rel=0.01)
    assert np.all(np.diff(vel) >= 0)


def test_task_space_kalman_estimator_predicts_linear_motion() -> None:
    dt, Tc, N, sigma = 0.01, 3, 8, 0.002
    v = np.array([[0.3, -0.1], [0.0, 0.2]])
    x0 = np.array([[0.5, 0.1], [0.2, -0.3]])
    P = np.broadcast_to(4.0 * np.eye(2), (2, 2, 2))
    est = TaskSpaceKalmanEstimator(dt, KinematicKalmanFilter(Tc * dt, sigma, 0.0, 1.0))
    sensor = GaussianSensor(sigma, 5)
    for n in range(200):
        pred = est.predict(sensor(n, x0 + n * Tc * dt * v), P, N)
    x_now = x0 + 199 * Tc * dt * v
    np.testing.assert_allclose(pred.velocities[0], v, atol=0.01)
    np.testing.assert_allclose(pred.centers[-1], x_now + N * dt * v, atol=3e-3)
    np.testing.assert_allclose(pred.matrices, np.broadcast_to(P, (N, 2, 2, 2)))
    est.reset()
    assert not est.kf.initialized


def test_joint_space_kalman_estimator_goes_through_the_map() -> None:
    def ellipsoids(q: np.ndarray, qd: np.ndarray):
        return (
            q[..., None, :],
            np.broadcast_to(np.eye(2), (*q.shape[:-1], 1, 2, 2)),
            qd[..., None, :],
        )

    est = JointSpaceKalmanEstimator(0.01, KinematicKalmanFilter(0.01, 1e-4, 0.0, 1.0), ellipsoids)
    qd = np.array([1.0, -2.0])
    for n in range(100):
        pred = est.predict(np.array([0.0, 1.0]) + n * 0.01 * qd, 5)
    np.testing.assert_allclose(pred.velocities[0, 0], qd, atol=1e-3)
    assert pred.centers.shape == (5, 1, 2)


# -- chance constraints -------------------------------------------------------------------------


def test_inflation_gives_back_the_agent_without_noise() -> None:
    rng = np.random.default_rng(0)
    for m in (2, 3):
        P = np.linalg.inv(_spd(rng, m, 0.05, 0.3))
        np.testing.assert_allclose(inflated_matrices(P, np.zeros((m, m)), 0.05), P, rtol=1e-10)
        big = inflated_matrices(P, 1e-3 * np.eye(m), 0.05)
        assert np.all(np.linalg.eigvalsh(np.linalg.inv(big) - np.linalg.inv(P)) > 0)  # larger


def _mean_on_boundary(
    Q: np.ndarray, P_ell: np.ndarray, direction: np.ndarray, bound: float
) -> np.ndarray:
    """A centre along ``direction`` where d² (3.6) to the ellipsoid P_ell equals ``bound``."""
    lo, hi = 0.0, 10.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        d2 = ellipsoid_distance_sq(np.zeros(len(Q)), Q, mid * direction, P_ell)
        lo, hi = (mid, hi) if d2 < bound else (lo, mid)
    return hi * direction


@pytest.mark.parametrize("m", [2, 3])
def test_dsi_chance_constraint_holds_on_sampled_agents(m: int) -> None:
    """(6.32) with equality ⇒ P(k_dsi DSI ≤ S_a) ≥ 1 − α for the Gaussian agent point of
    (6.17)–(6.18): x ~ N(μ, C + (ρ_s P)⁻¹), d² = (x − c)ᵀ Q (x − c) of (6.20) (the thesis's
    model; for a rigid agent with an uncertain centre this inflation is not conservative)."""
    rng = np.random.default_rng(m)
    alpha, k_dsi, S_a, samples = 0.05, 1.0, 1.0, 40000
    rho = chi2_quantile(1 - alpha, m)
    worst = 1.0
    for _ in range(12):
        Q = np.linalg.inv(_spd(rng, m, 0.1, 0.4))  # link: radii λ in [0.1, 0.4]
        P = np.linalg.inv(_spd(rng, m, 0.05, 0.3))  # agent
        C = _spd(rng, m, 0.005, 0.08)  # centre covariance k Δt² Σ
        d = rng.standard_normal(m)
        mu = _mean_on_boundary(
            Q, inflated_matrices(P, C, alpha), d / np.linalg.norm(d), k_dsi / S_a
        )
        cov = C + np.linalg.inv(rho * P)  # (6.18b)
        x = rng.multivariate_normal(mu, cov, samples)
        d2 = np.einsum("si,ij,sj->s", x, Q, x)
        safe = np.mean(k_dsi / d2 <= S_a)
        worst = min(worst, safe)
    assert worst >= 1 - alpha - 3 * np.sqrt(alpha * (1 - alpha) / samples)


@pytest.mark.parametrize("m", [2, 3])
def test_rigid_dsi_chance_constraint_holds_on_sampled_agent_centres(m: int) -> None:
    """The rigid-agent inflation (kf_chance) with equality in (6.32) ⇒ P(k_dsi DSI ≤ S_a) ≥ 1 − α
    for the rigid agent ellipsoid P whose centre is sampled from N(μ, C); d² by (3.6)."""
    rng = np.random.default_rng(10 + m)
    alpha, samples = 0.05, 20000
    c = np.zeros(m)
    for _ in range(10):
        Q = np.linalg.inv(_spd(rng, m, 0.1, 0.4))
        P = np.linalg.inv(_spd(rng, m, 0.05, 0.3))
        C = _spd(rng, m, 0.003, 0.05)
        d = rng.standard_normal(m)
        d /= np.linalg.norm(d)
        mu = _mean_on_boundary(Q, inflated_matrices(P, C, alpha, model="rigid"), d, 1.0)
        centres = rng.multivariate_normal(mu, C, samples)
        d2 = ellipsoid_distance_sq(c, Q, centres, np.broadcast_to(P, (samples, m, m)))
        assert np.mean(d2 >= 1.0) >= 1 - alpha - 3 * np.sqrt(alpha * (1 - alpha) / samples)
    # spheres: the covering ellipsoid is exact, radius r + z s
    r, s2 = 0.06, 1e-5
    out = inflated_matrices(np.eye(m) / r**2, s2 * np.eye(m), alpha, model="rigid")
    np.testing.assert_allclose(out, np.eye(m) / (r + norm.ppf(1 - alpha) * np.sqrt(s2)) ** 2)
    np.testing.assert_allclose(inflated_matrices(P, 0 * C, alpha, model="rigid"), P)


@pytest.mark.parametrize("isotropic", [True, False])
def test_msi_chance_constraint_holds_on_sampled_velocities(isotropic: bool) -> None:
    """(6.44) with equality ⇒ P(p ≤ c_msi) ≥ 1 − α for ẋ_oi ~ N(v̂, Σ) (6.37)–(6.43); exact
    (= 1 − α) for an isotropic Σ, conservative for the λ_max bound otherwise."""
    rng = np.random.default_rng(21 + isotropic)
    alpha, samples, m, N, n_o = 0.05, 200000, 3, 4, 2
    se = 3 * np.sqrt(alpha * (1 - alpha) / samples)
    for _ in range(8):
        sig = (rng.uniform(0.05, 0.3) ** 2) * np.eye(m) if isotropic else _spd(rng, m, 0.02, 0.3)
        centers = rng.standard_normal((N, n_o, m))
        pred = AgentPrediction(
            centers=centers,
            matrices=np.broadcast_to(np.eye(m) * 25.0, (N, n_o, m, m)).copy(),
            velocities=rng.normal(0, 0.2, (N, n_o, m)),
        )
        out = chance_prediction(pred, sig, 0.01, alpha)
        assert out.momentum_margin.shape == (N, n_o)
        u = rng.standard_normal(m)
        u /= np.linalg.norm(u)
        xc_dot = rng.normal(0, 0.3, m)
        v_hat = pred.velocities[1, 0]
        c_msi = (xc_dot - v_hat) @ u + out.momentum_margin[1, 0]  # (6.44) with equality, M = 1
        v = rng.multivariate_normal(v_hat, sig, samples)
        safe = np.mean((xc_dot - v) @ u <= c_msi)
        assert safe >= 1 - alpha - se
        if isotropic:
            assert safe == pytest.approx(1 - alpha, abs=se)
    assert out.momentum_margin[0, 0] == pytest.approx(
        norm.ppf(1 - alpha) * np.sqrt(np.linalg.eigvalsh(sig)[-1])
    )


def test_chance_prediction_follows_the_thesis_model() -> None:
    """C_k = k Δt² Σ (6.4) in (6.18b); σ = 0 leaves the agents as they are."""
    m, N, dt, alpha = 2, 5, 0.01, 0.1
    P = np.broadcast_to(np.diag([50.0, 10.0]), (N, 1, m, m)).copy()
    pred = AgentPrediction(np.zeros((N, 1, m)), P, np.zeros((N, 1, m)))
    sig = 0.04 * np.eye(m)
    out = chance_prediction(pred, sig, dt, alpha)
    rho = chi2_quantile(1 - alpha, m)
    for k in range(1, N + 1):
        expect = np.linalg.inv(rho * (k * dt * dt * sig + np.linalg.inv(rho * P[0, 0])))
        np.testing.assert_allclose(out.chance_matrices[k - 1, 0], expect, rtol=1e-10)
    zero = chance_prediction(pred, np.zeros((m, m)), dt, alpha)
    np.testing.assert_allclose(zero.chance_matrices, P, rtol=1e-10)
    np.testing.assert_allclose(zero.momentum_margin, 0.0)
    with pytest.raises(ValueError):
        chance_prediction(pred, sig, dt, 1.5)


def test_chance_true_rows_include_the_momentum_margin(two_link_hrc) -> None:
    """g_b ≤ S_a of ChanceDecisionMaker ⇔ p + M·margin ≤ c_msi (6.41)–(6.44)."""
    sim = make_noisy_simulation(two_link_hrc, RunOptions(), mode="chance", sigma=0.005)
    assert isinstance(sim.decision, ChanceDecisionMaker)
    assert sim.config.safety.candidate == 2
    sim.run(4)
    pred, dec = sim.prediction, sim.decision
    assert pred is not None and pred.momentum_margin is not None
    rng = np.random.default_rng(2)
    n, N = sim.robot.n, sim.config.N
    z = np.concatenate([sim.z[:n] + rng.normal(0, 0.3, (N, n)), rng.normal(0, 1.0, (N, n))], 1)
    g = dec.true_rows(z, pred)
    dec.config = dataclasses.replace(dec.config, backoff=0.0)  # the equivalence is without it
    c, _, bound = dec._safety_rows_values(z, pred)
    rows_b = slice(g.shape[1] // 2, None)
    S_a = sim.config.safety.S_a
    np.testing.assert_array_equal(g[:, rows_b] <= S_a, c[:, rows_b] <= bound[:, rows_b])


# -- the simulation -----------------------------------------------------------------------------


@pytest.mark.parametrize("mode", MODES)
def test_noisy_simulation_modes(two_link_hrc, mode: str) -> None:
    sim = make_noisy_simulation(two_link_hrc, RunOptions(), mode=mode, sigma=0.005, seed=1)
    assert isinstance(sim, NoisySimulation)
    sim.run(7)
    pred = sim.prediction
    assert pred is not None
    chance = mode in ("chance", "kf_chance")
    assert (pred.chance_matrices is not None) == chance
    assert (pred.momentum_margin is not None) == chance
    assert sim.config.safety.candidate == (2 if chance else two_link_hrc.candidate)
    assert isinstance(sim.estimator, TaskSpaceKalmanEstimator | ChanceEstimator) or mode == "none"
    estimator = sim.estimator
    sim.reset()  # a fresh estimator of the same kind
    assert type(sim.estimator) is type(estimator) and sim.estimator is not estimator
    assert sim.log.steps == []
    sim.set_options(RunOptions(candidate=1))
    assert sim.config.safety.candidate == (2 if chance else 1)
    if chance:
        assert isinstance(sim.decision, ChanceDecisionMaker)


def test_chance_without_noise_plans_against_the_agents_themselves(two_link_hrc) -> None:
    sim = make_noisy_simulation(two_link_hrc, RunOptions(), mode="chance", sigma=0.0)
    sim.run(4)
    pred = sim.prediction
    assert pred is not None
    np.testing.assert_allclose(pred.chance_matrices, pred.matrices, rtol=1e-9)
    np.testing.assert_allclose(pred.momentum_margin, 0.0)
    assert sim.sensor is None  # σ = 0: exact sensing


@pytest.mark.parametrize("mode", MODES)
def test_master_robot_noise_is_on_the_joints(mode: str) -> None:
    scenario = load_scenario("two_link_rrc")
    sim = make_noisy_simulation(scenario, RunOptions(), mode=mode, sigma=0.005, seed=2)
    seen = []
    sensor = sim.sensor
    sim.sensor = lambda k, q: seen.append((k, q.copy())) or sensor(k, q)
    sim.run(3)
    assert len(seen) == 3 and seen[0][1].shape == (scenario.robot.n,)
    pred = sim.prediction
    assert pred is not None
    n_o = scenario.agents.n_agents
    assert pred.centers.shape == (scenario.N, n_o, 2)
    if mode in ("chance", "kf_chance"):
        assert pred.momentum_margin.shape == (scenario.N, n_o)
        assert np.all(pred.momentum_margin > 0)
        assert pred.chance_matrices.shape == pred.matrices.shape


def test_bad_arguments_raise(two_link_hrc) -> None:
    with pytest.raises(ValueError):
        make_estimator(two_link_hrc, "kalman", 0.01, 0.05)
    with pytest.raises(ValueError):
        make_noisy_simulation(two_link_hrc, mode="chance", alpha=0.0)
    with pytest.raises(ValueError):
        make_noisy_simulation(two_link_hrc, mode="bogus")
