"""The kinematic Kalman filter (6.1) and its estimators (planner/agents/kalman.py)."""

from __future__ import annotations

import numpy as np
import pytest

from planner.agents.estimators import AgentMeasurement
from planner.agents.kalman import (
    JointSpaceKalmanEstimator,
    KinematicKalmanFilter,
    TaskSpaceKalmanEstimator,
)
from planner.agents.noise import (
    GaussianSensor,
)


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
        pred = est.predict(AgentMeasurement(sensor(n, x0 + n * Tc * dt * v), P), N)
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
        pred = est.predict(AgentMeasurement(q=np.array([0.0, 1.0]) + n * 0.01 * qd), 5)
    np.testing.assert_allclose(pred.velocities[0, 0], qd, atol=1e-3)
    assert pred.centers.shape == (5, 1, 2)
