"""Measurement noise (Chapter 6): sensor, modes and the noisy simulation
(planner/agents/noise.py)."""

from __future__ import annotations

import numpy as np
import pytest

from planner.agents.estimators import AgentMeasurement, TaskSpaceEstimator
from planner.agents.kalman import (
    TaskSpaceKalmanEstimator,
)
from planner.agents.noise import (
    MODES,
    GaussianSensor,
    NoisySimulation,
    make_estimator,
    make_noisy_simulation,
    velocity_noise_std,
)
from planner.safety.chance import (
    ChanceEstimator,
)
from planner.scenario.loader import load_scenario
from planner.simulation import RunOptions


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
        sim = make_noisy_simulation(
            two_link_hrc, RunOptions(prediction="point"), mode="kf", sigma=0.01, seed=seed
        )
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
    P = np.broadcast_to(np.eye(2), (reps, 2, 2))
    est.predict(AgentMeasurement(sensor(0, truth), P), 1)
    v = est.predict(AgentMeasurement(sensor(Tc, truth), P), 1).velocities
    assert v.std() == pytest.approx(velocity_noise_std(sigma, dt, Tc), rel=0.02)
    assert velocity_noise_std(sigma, dt, Tc) == pytest.approx(np.sqrt(2) * sigma / (Tc * dt))


# -- the simulation -----------------------------------------------------------------------------


@pytest.mark.parametrize("mode", MODES)
def test_noisy_simulation_modes(two_link_hrc, mode: str) -> None:
    sim = make_noisy_simulation(
        two_link_hrc, RunOptions(prediction="point"), mode=mode, sigma=0.005, seed=1
    )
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
    sim.set_options(RunOptions(prediction="point", candidate=1))
    assert sim.config.safety.candidate == (2 if chance else 1)


def test_chance_without_noise_plans_against_the_agents_themselves(two_link_hrc) -> None:
    sim = make_noisy_simulation(
        two_link_hrc, RunOptions(prediction="point"), mode="chance", sigma=0.0
    )
    sim.run(4)
    pred = sim.prediction
    assert pred is not None
    np.testing.assert_allclose(pred.chance_matrices, pred.matrices, rtol=1e-9)
    np.testing.assert_allclose(pred.momentum_margin, 0.0)
    assert sim.sensor is None  # σ = 0: exact sensing


@pytest.mark.parametrize("mode", MODES)
def test_master_robot_noise_is_on_the_joints(mode: str) -> None:
    scenario = load_scenario("two_link_rrc")
    sim = make_noisy_simulation(
        scenario, RunOptions(prediction="point"), mode=mode, sigma=0.005, seed=2
    )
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


def test_noise_can_be_switched_during_a_run(two_link_hrc) -> None:
    """set_noise (the browser's Sensor controls): exact sensing runs like the plain simulation;
    kf / chance / back to exact change sensor, estimator and decision maker from the next
    replan on while the robot's state stays; bad values are refused and change nothing."""
    from planner.optimization.decision import DecisionMaker
    from planner.simulation import Simulation

    sim = NoisySimulation(two_link_hrc, RunOptions(prediction="point"), mode=None)
    plain = Simulation(two_link_hrc, RunOptions(prediction="point"))
    sim.run(24)
    plain.run(24)
    np.testing.assert_array_equal(sim.z, plain.z)
    assert sim.sensor is None and sim.noise is None and type(sim.decision) is DecisionMaker
    assert isinstance(sim.estimator, TaskSpaceEstimator) and sim.estimator.mode == "ca"

    z = sim.z.copy()
    sim.set_noise("kf", 0.01)
    np.testing.assert_array_equal(sim.z, z)
    assert isinstance(sim.estimator, TaskSpaceKalmanEstimator) and sim.sensor.sigma == 0.01
    sim.run(6)
    measured = [s for s in sim.log.steps[-6:] if s.measured_centers is not None]
    error = np.concatenate([s.measured_centers - s.centers for s in measured])
    assert measured and 0 < np.abs(error).max() < 0.06  # noise of σ = 1 cm, 6σ at most

    sim.set_noise("chance", 0.005)
    assert sim.config.safety.candidate == 2
    sim.run(3)
    assert sim.prediction is not None and sim.prediction.momentum_margin is not None

    for bad in (("bogus", 0.01), ("kf", -1.0), ("kf", float("nan"))):
        with pytest.raises(ValueError):
            sim.set_noise(*bad)
        assert sim.mode == "chance" and sim.sigma == 0.005  # unchanged

    sim.set_noise(None, 0.0)
    assert sim.sensor is None and type(sim.decision) is DecisionMaker
    assert isinstance(sim.estimator, TaskSpaceEstimator)
    sim.run(3)
    assert sim.prediction is not None and sim.prediction.momentum_margin is None


def test_the_estimator_is_kept_unless_its_mode_or_values_change(two_link_hrc) -> None:
    """set_noise rebuilds the estimator (losing the agents' history) only when the mode changes
    or a value that mode uses does: σ in kf and the chance modes, α in the chance modes."""
    sim = NoisySimulation(two_link_hrc, RunOptions(prediction="point"), mode=None)
    sim.run(9)

    def rebuilt(mode: str | None, sigma: float, alpha: float | None = None) -> bool:
        before = sim.estimator
        sim.set_noise(mode, sigma, alpha)
        return sim.estimator is not before

    assert not rebuilt(None, 0.02)  # exact sensing uses neither
    assert not rebuilt(None, 0.02, 0.1)
    assert rebuilt("kf", 0.02)
    assert not rebuilt("kf", 0.02, 0.2)  # kf has no α
    assert rebuilt("kf", 0.01)
    assert not rebuilt("kf", 0.01)
    assert rebuilt("none", 0.01)
    assert not rebuilt("none", 0.03, 0.05)  # the raw estimate (4.1) uses neither
    assert rebuilt("chance", 0.03)
    assert rebuilt("chance", 0.03, 0.1)
    assert not rebuilt("chance", 0.03, 0.1)
    assert rebuilt("kf_chance", 0.03)
