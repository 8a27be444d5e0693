"""Prediction sets (planner.agents.prediction_set): containment checked by dense sampling of motions
that keep the declared bounds, the momentum margin against sampled agent states and central
differences, the master's lever arms against forward kinematics."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.agents.bounds_check import BoundsMonitor
from planner.agents.estimators import AgentMeasurement, AgentPrediction
from planner.agents.prediction_set import (
    MotionBounds,
    joint_space_set,
    lever_arms,
    minkowski_ball,
    task_space_set,
)
from planner.agents.set_estimators import JointSpaceSetEstimator
from planner.agents.set_margin import momentum_set_margin, zonotope_distance
from planner.agents.world import rotation_rpy
from planner.model.robot import load_robot
from planner.run_log import RunLog, StepRecord, violation_counts
from planner.scenario.loader import load_scenario
from planner.simulation import RunOptions, Simulation

RNG = np.random.default_rng(7)


def _sphere(n: int, m: int, rng: np.random.Generator) -> np.ndarray:
    y = rng.normal(size=(n, m))
    return y / np.linalg.norm(y, axis=1, keepdims=True)


def test_minkowski_ball_contains_the_sum_and_is_exact_for_a_sphere() -> None:
    rng = np.random.default_rng(0)
    R = rotation_rpy([0.3, -0.7, 1.1])
    radii = np.array([0.2, 0.05, 0.1])
    P = R @ np.diag(radii**-2) @ R.T
    grown = minkowski_ball(P, np.array(0.03))
    pts = (R * radii) @ _sphere(4000, 3, rng).T  # on E(P)
    pts = pts.T + 0.03 * _sphere(4000, 3, rng)
    assert np.all(np.einsum("pa,ab,pb->p", pts, grown, pts) <= 1 + 1e-9)
    sphere = minkowski_ball(np.eye(3) / 0.1**2, np.array(0.05))
    assert np.allclose(sphere, np.eye(3) / 0.15**2)
    assert np.allclose(minkowski_ball(P, np.array(0.0)), P)


def _rigid_motion(rng: np.random.Generator, a_max: float, v_max: float, m: int = 3):
    """A rotating, accelerating ellipsoid whose every point keeps |v| ≤ v_max, |a| ≤ a_max."""
    radii = rng.uniform(0.03, 0.2, m)
    lam = radii.max()
    w = rng.uniform(0, min(np.sqrt(0.4 * a_max / lam), 0.4 * v_max / lam))  # ω² λ, ω λ
    axis = _sphere(1, 3, rng)[0] if m == 3 else np.array([0.0, 0.0, 1.0])
    a_c = _sphere(1, m, rng)[0] * rng.uniform(0, 0.5 * a_max)
    v0 = _sphere(1, m, rng)[0] * rng.uniform(0, 0.3 * v_max)
    R0 = rotation_rpy(rng.uniform(-np.pi, np.pi, 3))[:m, :m] if m == 3 else np.eye(2)
    c0 = rng.uniform(-1, 1, m)

    def pose(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ang = w * t
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        rot3 = np.eye(3) + np.sin(ang) * k + (1 - np.cos(ang)) * k @ k
        rot = rot3[:m, :m] @ R0
        c = c0 + v0 * t + 0.5 * a_c * t * t
        return c, rot, v0 + a_c * t

    return pose, radii


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_task_space_set_contains_every_motion_within_bounds(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a_max, v_max, dt, Tc, N = 2.5, 2.0, 0.01, 3, 12
    pose, radii = _rigid_motion(rng, a_max, v_max)
    h = Tc * dt
    hist = []
    for t in (-h, 0.0):
        c, rot, _ = pose(t)
        hist.append((c[None], (rot @ np.diag(radii**-2) @ rot.T)[None], rot[None]))
    bounds = MotionBounds(np.array([v_max]), np.array([a_max]))
    for growth in ("horizon", "next_measurement"):
        nominal, pset = task_space_set(hist, bounds, dt, Tc, N, growth=growth)
        for l in range(1, N + 1):
            if growth == "next_measurement" and l > Tc:
                break  # past the next measurement the set is a planning aid only
            c, rot, v = pose(l * dt)
            pts = c[:, None] + (rot * radii) @ _sphere(400, 3, rng).T
            rel = pts.T - nominal.centers[l - 1, 0]
            q = np.einsum("pa,ab,pb->p", rel, pset.matrices[l - 1, 0], rel)
            assert q.max() <= 1 + 1e-6
            assert np.linalg.norm(c - nominal.centers[l - 1, 0]) <= pset.center_radius[l - 1, 0]
            dv = np.linalg.norm(v - nominal.velocities[l - 1, 0])
            assert dv <= pset.velocity_radius[l - 1, 0] + 1e-12


@pytest.mark.parametrize("zonotope", [False, True])
def test_momentum_margin_bounds_sampled_agents_and_matches_central_differences(
    zonotope: bool,
) -> None:
    """The velocity set is a ball, or (a master robot) a zonotope of 7 generators plus a ball:
    sampled at the zonotope's vertices and inside it."""
    robot = load_robot("itri_7dof")
    rng = np.random.default_rng(3)
    N, n_o, n_g = 4, 3, 7
    q = rng.uniform(robot.q_lower, robot.q_upper, (N, robot.n)) * 0.5
    qd = rng.uniform(-1, 1, (N, robot.n))
    state = robot.link_state(q, qd)
    centers = state.center[:, :n_o] + rng.uniform(0.2, 0.4, (N, n_o, 3))
    from planner.agents.estimators import PredictionSet

    pset = PredictionSet(
        matrices=np.broadcast_to(np.eye(3) * 100, (N, n_o, 3, 3)).copy(),
        center_radius=rng.uniform(0.0, 0.05, (N, n_o)),
        velocity_radius=rng.uniform(0.0, 0.3, (N, n_o)),
        max_speed=np.full(n_o, 2.0),
        velocity_generators=rng.normal(0.0, 0.05, (N, n_o, 3, n_g)) if zonotope else None,
    )
    vel = rng.uniform(-0.5, 0.5, (N, n_o, 3))
    pred = AgentPrediction(centers, pset.matrices, vel, set=pset)
    margin, grad = momentum_set_margin(pred, state.center, state.vel, state.jac, state.dvel_dq)
    # worst case over sampled centres and velocities in their balls
    rel = centers[:, None] - state.center[:, :, None]
    u_hat = rel / np.linalg.norm(rel, axis=-1, keepdims=True)
    p_nom = np.einsum("kjim,kjim->kji", state.vel[:, :, None] - vel[:, None], u_hat)
    for _ in range(300):
        dc = _sphere(N * n_o, 3, rng).reshape(N, n_o, 3) * pset.center_radius[..., None]
        dv = _sphere(N * n_o, 3, rng).reshape(N, n_o, 3) * pset.velocity_radius[..., None]
        if pset.velocity_generators is not None:  # a vertex of the zonotope, or a point in it
            w = rng.choice([-1.0, 1.0], (N, n_o, n_g))
            w = w if rng.random() < 0.5 else rng.uniform(-1.0, 1.0, (N, n_o, n_g))
            dv = dv + np.einsum("kimg,kig->kim", pset.velocity_generators, w)
        r2 = (centers + dc)[:, None] - state.center[:, :, None]
        u = r2 / np.linalg.norm(r2, axis=-1, keepdims=True)
        p = np.einsum("kjim,kjim->kji", state.vel[:, :, None] - (vel + dv)[:, None], u)
        assert np.all(p <= p_nom + margin + 1e-12)
    # gradient in z = (q, q̇) by central differences
    eps = 1e-6
    num = np.zeros_like(grad)
    for c in range(2 * robot.n):
        zp, zm = np.concatenate([q, qd], 1), np.concatenate([q, qd], 1)
        zp[:, c] += eps
        zm[:, c] -= eps
        sp = robot.link_state(zp[:, : robot.n], zp[:, robot.n :])
        sm = robot.link_state(zm[:, : robot.n], zm[:, robot.n :])
        mp, _ = momentum_set_margin(pred, sp.center, sp.vel)
        mm, _ = momentum_set_margin(pred, sm.center, sm.vel)
        num[..., c] = (mp - mm) / (2 * eps)
    assert np.allclose(grad, num, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("name", ["itri_7dof", "two_link"])
def test_lever_arms_bound_every_joint_motion(name: str) -> None:
    robot = load_robot(name)
    r_c, _ = lever_arms(robot)
    rng = np.random.default_rng(1)
    for _ in range(200):
        q = rng.uniform(robot.q_lower, robot.q_upper)
        dq = rng.uniform(-0.3, 0.3, robot.n)
        a = robot.link_state(q, np.zeros(robot.n)).center
        b = robot.link_state(q + dq, np.zeros(robot.n)).center
        moved = np.linalg.norm(b - a, axis=-1)
        assert np.all(moved <= np.abs(dq) @ r_c + 1e-9)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_joint_space_set_contains_a_master_within_its_limits(seed: int) -> None:
    sc = load_scenario("itri_rrc")
    agents = sc.agents
    rng = np.random.default_rng(seed)
    n, dt, Tc, N = agents.robot.n, sc.dt, 1, 12
    qd_max, acc = np.full(n, 1.5), np.full(n, 10.0)
    q0 = rng.uniform(agents.robot.q_lower, agents.robot.q_upper) * 0.6
    v0 = rng.uniform(-1, 1, n) * 0.8 * qd_max
    a = rng.uniform(-1, 1, n) * acc

    def q_at(t: float) -> tuple[np.ndarray, np.ndarray]:  # constant acceleration, speed capped
        return q0 + v0 * t + 0.5 * a * t * t, v0 + a * t

    def through_fk(qs: np.ndarray, qds: np.ndarray) -> tuple[np.ndarray, ...]:
        c, P = agents.ellipsoids_from_joints(qs)
        return c, P, agents.ellipsoid_velocities(qs, qds)

    bounds = MotionBounds(qd_max, acc, joint_space=True)
    hist = [q_at(-Tc * dt)[0], q_at(0.0)[0]]
    jac = agents.robot.link_state(
        hist[-1][None] + dt * np.arange(1, N + 1)[:, None] * ((hist[1] - hist[0]) / dt)[None],
        np.zeros((N, n)),
    ).jac
    jac = np.einsum("ab,kebn->kean", agents.base_rot, jac)  # the master's base is turned
    nominal, pset = joint_space_set(
        hist, bounds, lever_arms(agents.robot), through_fk, dt, Tc, N, growth="horizon", jac=jac
    )
    assert pset.velocity_generators is not None
    for l in range(1, N + 1):
        q, qd = q_at(l * dt)
        if np.any(np.abs(qd) > qd_max):
            break
        snap_c, _ = agents.ellipsoids_from_joints(q)
        v = agents.ellipsoid_velocities(q, qd)
        rot = agents.base_rot @ agents.robot.link_state(q, np.zeros(n)).rotation
        radii = agents.radii
        for i in range(len(snap_c)):
            pts = snap_c[i][:, None] + (rot[i] * radii[i]) @ _sphere(200, 3, rng).T
            rel = pts.T - nominal.centers[l - 1, i]
            assert np.einsum("pa,ab,pb->p", rel, pset.matrices[l - 1, i], rel).max() <= 1 + 1e-6
        assert np.all(
            np.linalg.norm(snap_c - nominal.centers[l - 1], axis=-1)
            <= pset.center_radius[l - 1] + 1e-9
        )
        dv = v - nominal.velocities[l - 1]
        gens = pset.velocity_generators[l - 1]
        assert np.all(zonotope_distance(dv, gens) <= pset.velocity_radius[l - 1] + 1e-9)
        # the zonotope is tighter than the ball it replaces, which holds the velocity too
        assert np.all(np.linalg.norm(dv, axis=-1) <= pset.velocity_bound()[l - 1] + 1e-9)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_the_master_estimator_bounds_its_next_step_in_the_world_frame(seed: int) -> None:
    """JointSpaceSetEstimator (as the simulation builds it, the master's base turned by its
    yaw): the master at the next measurement lies in the set of the first step, for random
    motions within its declared bounds (speed capped: then the motion stops accelerating)."""
    sc = load_scenario("itri_rrc")
    agents, bounds = sc.agents, sc.agent_bounds
    rng = np.random.default_rng(seed)
    n, dt, Tc, N = agents.robot.n, sc.dt, sc.Tc, 8
    qd_max, acc = np.asarray(bounds.max_speed), np.asarray(bounds.max_acceleration)
    q0 = rng.uniform(agents.robot.q_lower, agents.robot.q_upper) * 0.6
    v0 = rng.uniform(-1, 1, n) * 0.7 * qd_max
    a = rng.choice([-1.0, 1.0], n) * acc  # the worst: every joint at its bound

    def through_fk(qs: np.ndarray, qds: np.ndarray) -> tuple[np.ndarray, ...]:
        c, P = agents.ellipsoids_from_joints(qs)
        return c, P, agents.ellipsoid_velocities(qs, qds)

    est = JointSpaceSetEstimator(dt, Tc, bounds, agents.robot, through_fk, agents.base_rot)
    h = Tc * dt
    for t in (-h, 0.0):
        pred = est.predict(AgentMeasurement(q=q0 + v0 * t + 0.5 * a * t * t), N)
    assert pred.set is not None
    for l in range(1, Tc + 1):
        t = l * dt
        q, qd = q0 + v0 * t + 0.5 * a * t * t, v0 + a * t
        v = agents.ellipsoid_velocities(q, qd)
        c, _ = agents.ellipsoids_from_joints(q)
        assert np.all(
            np.linalg.norm(c - pred.centers[l - 1], axis=-1) <= pred.set.center_radius[l - 1] + 1e-9
        )
        dv = v - pred.velocities[l - 1]
        gens = pred.set.velocity_generators
        assert gens is not None
        assert np.all(zonotope_distance(dv, gens[l - 1]) <= pred.set.velocity_radius[l - 1] + 1e-9)


def test_bounds_monitor_passes_the_shipped_worker_and_flags_a_jump() -> None:
    sc = load_scenario("itri_hrc")
    mon = BoundsMonitor(sc)
    assert all(mon.observe(k, sc.agents.snapshot(k)) for k in range(0, 300))
    snap = sc.agents.snapshot(300)
    from dataclasses import replace

    jumped = replace(snap, centers=snap.centers + np.array([0.05, 0.0, 0.0]))
    assert not mon.observe(300, jumped)  # 5 cm in 10 ms: 5 m/s


def _record(si: float, governing: int | None, inside: bool | None, within: bool) -> StepRecord:
    z = np.zeros(2)
    return StepRecord(
        0.0, z, z, z, z, si, si, 0.0, z[None], np.eye(2)[None], z[None], None,
        governing, inside, within,
    )  # fmt: skip


def test_violation_counts_say_who_caused_a_violation() -> None:
    log = RunLog(replans=[{"fallback": None}, {"fallback": "brake"}])
    log.steps = [
        _record(1.2, 0, True, True),  # verified plan, agents inside: silent
        _record(1.2, 1, True, True),  # under a brake: agent-caused
        _record(1.2, 0, False, True),  # agent outside the set: agent-caused
        _record(1.2, 0, None, False),  # point prediction, agent beyond its bounds
        _record(1.2, 0, None, True),  # point prediction, within bounds: silent
        _record(1.0005, 0, True, True),  # within the tolerance
    ]
    counts = violation_counts(log, 1.0)
    assert counts == {
        "silent_violations": 2,
        "agent_caused_violations": 3,
        "fallback_violations_inside": 1,  # the brake with the agents inside
        "steps_outside_bounds": 2,
    }


@pytest.mark.slow
def test_a_hand_that_stops_ahead_of_the_robot_is_no_silent_violation() -> None:
    """The shipped itri_hrc with the set: every step safe or agent-caused, goal reached."""
    sc = load_scenario("itri_hrc")
    sim = Simulation(sc, RunOptions(prediction="set"))
    log = sim.run()
    counts = violation_counts(log, sim.config.safety.S_a)
    assert counts["silent_violations"] == 0
    assert log.steps_to_goal is not None
    assert all(s.inside_set for s in log.steps if s.inside_set is not None)


@pytest.mark.parametrize(
    ("scenario", "mode", "expected"),
    [
        ("two_link_hrc", None, "set"),  # exact sensing
        ("two_link_rrc", None, "set"),
        ("two_link_hrc", "kf", "set"),  # the filter's covariance in the set
        ("two_link_hrc", "none", "point"),  # the dissertation's references
        ("two_link_hrc", "chance", "point"),
        ("two_link_hrc", "kf_chance", "point"),
        ("two_link_rrc", "kf", "point"),  # no set with noise on a master robot
    ],
)
def test_a_run_that_names_no_prediction_takes_the_set_where_its_sensing_can(
    scenario: str, mode: str | None, expected: str
) -> None:
    from planner.agents.kalman import KalmanSetEstimator
    from planner.agents.noise import NoisySimulation
    from planner.agents.set_estimators import JointSpaceSetEstimator, TaskSpaceSetEstimator

    sc = load_scenario(scenario)
    sim = NoisySimulation(sc, RunOptions(), mode=mode, sigma=0.005)
    assert sim.options.prediction == sim.prediction_kind == expected
    set_estimators = (TaskSpaceSetEstimator, JointSpaceSetEstimator, KalmanSetEstimator)
    assert isinstance(sim.estimator, set_estimators) == (expected == "set")
    assert (sim.config.jerk_limit is not None) == (expected == "set")
    if mode is None:  # the plain simulation agrees
        assert Simulation(sc).prediction_kind == "set"
    if expected == "point" and mode is not None:  # naming the set is refused, not overridden
        with pytest.raises(ValueError, match="prediction"):
            NoisySimulation(sc, RunOptions(prediction="set"), mode=mode, sigma=0.005)


def test_switching_the_prediction_during_a_run_rebuilds_the_estimator() -> None:
    from planner.agents.noise import NoisySimulation
    from planner.agents.set_estimators import TaskSpaceSetEstimator

    sc = load_scenario("two_link_hrc")
    sim = NoisySimulation(sc, RunOptions(prediction="point"), mode=None, sigma=0.0)
    for _ in range(4):
        sim.step()
    assert sim.prediction is not None and sim.prediction.set is None
    sim.set_options(RunOptions(prediction="set"))
    assert isinstance(sim.estimator, TaskSpaceSetEstimator)
    for _ in range(4):
        sim.step()
    assert sim.prediction.set is not None
    assert sim.log.steps[-1].inside_set is not None
    with pytest.raises(ValueError, match="prediction"):  # a point-only mode with the set
        sim.set_noise("none", 0.005)
    assert sim.noise is None and sim.sensor is None  # nothing changed
    sim.set_options(RunOptions(prediction="point"))
    sim.set_noise("none", 0.005)
    with pytest.raises(ValueError, match="prediction"):
        sim.set_options(RunOptions(prediction="set"))
    assert sim.options.prediction == "point" and sim.noise is not None


def test_the_kalman_filter_set_grows_with_the_noise_and_covers_the_filtered_estimate() -> None:
    from planner.agents.noise import NoisySimulation

    sc = load_scenario("two_link_hrc")
    radii = {}
    for sigma in (0.002, 0.02):
        sim = NoisySimulation(sc, RunOptions(prediction="set"), mode="kf", sigma=sigma, seed=1)
        for _ in range(45):
            sim.step()
        pset = sim.prediction.set
        assert pset is not None and np.all(np.isfinite(pset.velocity_radius))
        k = sc.Tc - 1
        radii[sigma] = (pset.center_radius[k].max(), pset.velocity_radius[k].max())
        truth = sim.log.steps[-1]
        err = np.linalg.norm(sim.prediction.centers[0] - truth.centers, axis=-1)
        assert np.all(err <= pset.center_radius[0] + 0.05)  # the filter tracks the agents
    assert radii[0.02][0] > radii[0.002][0] and radii[0.02][1] > radii[0.002][1]


@pytest.mark.parametrize("m", [2, 3])
def test_spd_inverse_matches_an_exact_inverse_at_every_conditioning(m: int) -> None:
    """spd_inverse against the inverse of the exact spectrum (random rotations, eigenvalues
    spread over 1e-9…1e3: both the closed form and the eigenvalue path), within the condition
    number times a few ulps; an indefinite matrix floors its negative eigenvalue (the eigenvalue
    path); the stack's shape is kept."""
    from planner.agents.prediction_set import SPD_FLOOR, spd_inverse

    rng = np.random.default_rng(7)
    k = 400
    Q = np.linalg.qr(rng.normal(size=(k, m, m)))[0]
    w = 10.0 ** rng.uniform(-9, 3, size=(k, m))
    w[: k // 4] = 10.0 ** rng.uniform(-1, 1, size=(k // 4, m))  # well conditioned
    M = np.einsum("kab,kb,kcb->kac", Q, w, Q)
    exact = np.einsum("kab,kb,kcb->kac", Q, 1.0 / w, Q)
    got = spd_inverse(M.reshape(20, 20, m, m)).reshape(k, m, m)
    cond = w.max(axis=1) / w.min(axis=1)
    err = np.abs(got - exact).max(axis=(1, 2)) / np.abs(exact).max(axis=(1, 2))
    assert np.all(err <= 1e-13 * np.maximum(cond, 1.0))
    assert err[: k // 4].max() < 1e-12
    # positive determinant, not positive definite: the negative eigenvalues are floored
    bad = np.diag([-1.0, -2.0]) if m == 2 else np.diag([2.0, -1.0, -1.0])
    inv = spd_inverse(bad)
    top = np.abs(np.diag(bad)).max()
    expect = np.diag(1.0 / np.maximum(np.diag(bad), SPD_FLOOR * top))
    np.testing.assert_allclose(inv, expect, rtol=1e-12)


def test_the_set_after_a_paused_placement_holds_the_placed_hand() -> None:
    """The demo paused, the worker's hand placed 0.25 m sideways, then Play: the first replan's
    prediction set holds the hand where it truly is over the whole horizon (before, the jump
    between the estimator's two measurements read as 8 m/s and the set moved off the
    hand by centimetres within a step)."""
    from app.web.session import load

    loaded = load("itri_hrc", RunOptions(stop_at_goal=False, formulation="qps"))
    sim, agents = loaded.sim, loaded.agents
    agents.limit_motion = True
    for _ in range(31):
        sim.step()
    agents.limit_motion = False
    name = "left_hand"
    idx = np.asarray(agents.groups[name])
    anchor = agents.anchors()[name]
    agents.grab(name, anchor.position, anchor.rotation)
    agents.drag(name, anchor.position + np.array([0.0, 0.25, 0.0]))
    agents.release(name)
    agents.limit_motion = True
    while sim.step_index % sim.config.Tc:
        sim.step()
    start = sim.step_index
    sim.step()  # the replan after the placement
    pset, centers = sim.prediction.set, sim.prediction.centers
    assert pset is not None
    for ell in range(sim.config.N):
        truth = agents.snapshot(start + 1 + ell).centers[idx]
        off = np.linalg.norm(truth - centers[ell][idx], axis=-1)
        assert np.all(off <= pset.center_radius[ell][idx] + 1e-9), (ell, off)
