"""Estimation block (4.1)–(4.5): the constant-velocity (cv, cv2) and constant-acceleration
(ca) predictions in task and joint space."""

from __future__ import annotations

import numpy as np
import pytest

from planner.agents.estimators import AgentMeasurement, JointSpaceEstimator, TaskSpaceEstimator


def test_task_space_constant_velocity_is_exact_for_linear_motion() -> None:
    dt, Tc, N = 0.01, 3, 8
    v = np.array([[0.3, -0.1], [0.0, 0.2]])
    x0 = np.array([[0.5, 0.1], [0.2, -0.3]])
    P = np.broadcast_to(np.eye(2) * 4.0, (2, 2, 2))
    est = TaskSpaceEstimator(dt, Tc)
    first = est.predict(AgentMeasurement(x0, P), N)
    np.testing.assert_allclose(first.velocities, 0.0)  # one measurement: no velocity yet
    x1 = x0 + Tc * dt * v
    pred = est.predict(AgentMeasurement(x1, P), N)
    np.testing.assert_allclose(pred.velocities[0], v)  # (4.1)
    for l in range(1, N + 1):  # (4.2)
        np.testing.assert_allclose(pred.centers[l - 1], x1 + l * dt * v)
    np.testing.assert_allclose(pred.matrices, np.broadcast_to(P, (N, 2, 2, 2)))  # (4.3)


def test_joint_space_prediction_goes_through_the_map() -> None:
    dt, Tc, N = 0.01, 1, 5
    seen = []

    def ellipsoids(q: np.ndarray, qd: np.ndarray):  # centres = q itself, unit spheres
        seen.append((q.copy(), qd.copy()))
        return (
            q[..., None, :],
            np.broadcast_to(np.eye(2), (*q.shape[:-1], 1, 2, 2)),
            qd[..., None, :],
        )

    est = JointSpaceEstimator(dt, Tc, ellipsoids)
    est.predict(AgentMeasurement(q=np.array([0.0, 1.0])), N)
    pred = est.predict(AgentMeasurement(q=np.array([0.01, 0.98])), N)
    qd = np.array([1.0, -2.0])  # (4.4)
    np.testing.assert_allclose(seen[-1][1][0], qd)
    for l in range(1, N + 1):  # (4.5)
        np.testing.assert_allclose(pred.centers[l - 1, 0], np.array([0.01, 0.98]) + l * dt * qd)


def test_ca_is_exact_and_cv2_lag_free_for_a_uniformly_accelerating_agent() -> None:
    """x(t) = x0 + v0 t + a t²/2 measured every T_c Δt: from the third measurement on, ``ca``
    predicts the positions and velocities exactly, ``cv2`` has the velocity of now (no lag) and
    ``cv`` (4.1) the mean velocity of the last interval, a·h/2 behind (h = T_c Δt)."""
    dt, Tc, N = 0.01, 3, 16
    h = Tc * dt
    x0 = np.array([[0.5, 0.1], [0.2, -0.3]])
    v0 = np.array([[0.3, -0.1], [0.0, 0.2]])
    a = np.array([[1.5, 0.4], [-2.0, 0.7]])
    P = np.broadcast_to(np.eye(2) * 4.0, (2, 2, 2))

    def x(t: float | np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)[..., None, None]
        return x0 + v0 * t + 0.5 * a * t * t

    est = {mode: TaskSpaceEstimator(dt, Tc, mode) for mode in ("ca", "cv2", "cv")}
    for k in range(4):
        pred = {mode: e.predict(AgentMeasurement(x(k * h), P), N) for mode, e in est.items()}
    now = 3 * h
    ahead = now + dt * np.arange(1, N + 1)
    np.testing.assert_allclose(pred["ca"].centers, x(ahead), atol=1e-12)
    np.testing.assert_allclose(pred["ca"].velocities, v0 + a * ahead[:, None, None], atol=1e-12)
    np.testing.assert_allclose(pred["cv2"].velocities[0], v0 + a * now, atol=1e-12)
    np.testing.assert_allclose(pred["cv"].velocities[0], v0 + a * (now - h / 2), atol=1e-12)
    np.testing.assert_allclose(
        pred["cv2"].centers, x(now) + (v0 + a * now) * (ahead - now)[:, None, None], atol=1e-12
    )


def test_a_measurement_holds_centers_and_matrices_or_joints() -> None:
    x, P, q = np.zeros((1, 2)), np.eye(2)[None], np.zeros(2)
    people, master = AgentMeasurement(x, P), AgentMeasurement(q=q)
    centers, matrices = people.task_space()
    assert centers is x and matrices is P and master.joints() is q
    for bad in ({}, {"centers": x}, {"centers": x, "matrices": P, "q": q}):
        with pytest.raises(ValueError):
            AgentMeasurement(**bad)
    with pytest.raises(ValueError):
        master.task_space()
    with pytest.raises(ValueError):
        people.joints()
