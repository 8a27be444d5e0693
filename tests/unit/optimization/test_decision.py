"""Decision-making block: compile once, QPS selection by brute force, equivalent row forms,
momentum gradients, fallbacks."""

from __future__ import annotations

from dataclasses import replace

import cvxpy as cp
import numpy as np
import pytest

from planner.agents.estimators import AgentPrediction
from planner.optimization.blocks import discrete_model
from planner.optimization.decision import DecisionMaker
from planner.optimization.fallback import brake_inputs
from planner.optimization.linearization import BOUND_INSET
from planner.optimization.verification import rollout, saturate_inputs
from planner.safety.index import SafetyParams, evaluate
from planner.scenario.loader import load_scenario
from planner.simulation import RunOptions, Simulation, planner_config
from tests.reference import momentum_gradient


def _sim(name: str, formulation: str) -> Simulation:
    return Simulation(load_scenario(name), RunOptions(prediction="point", formulation=formulation))


def test_no_recanonicalization_across_replans(monkeypatch: pytest.MonkeyPatch) -> None:
    sim = _sim("itri_hrc", "qp")
    sim.step()  # first replan compiles the problem
    calls: list[int] = []
    original = cp.Problem.get_problem_data

    def counting(self, *a, **kw):  # type: ignore[no-untyped-def]
        calls.append(1)
        return original(self, *a, **kw)

    monkeypatch.setattr(cp.Problem, "get_problem_data", counting)
    for _ in range(5 * sim.config.Tc):
        sim.step()
    assert len(sim.log.replans) == 6
    assert calls == []


def test_qps_selection_is_the_brute_force_set_of_almost_active_rows() -> None:
    sim = _sim("two_link_hrc", "qps")
    for _ in range(60):  # into the part of the run where rows are active
        sim.step()
    dm: DecisionMaker = sim.decision
    z = sim.plan.z
    pred = sim.prediction
    sp = dm.config.safety
    robot = dm.robot
    n = robot.n
    expected = []
    for k in range(dm.config.N):  # brute force: one pair at a time
        rows_a, rows_b = [], []
        for j in range(robot.n_ell):
            for i in range(pred.centers.shape[1]):
                state = robot.link_state(z[k, :n], z[k, n:])
                t = evaluate(
                    robot,
                    state,
                    pred.centers[k, i : i + 1],
                    pred.matrices[k, i : i + 1],
                    pred.velocities[k, i : i + 1],
                    sp,
                )
                rows_a.append(float(t.g_a[j, 0]))
                rows_b.append(float(t.g_b[j, 0]))
        g = np.array(rows_a + rows_b)
        expected.append(set(np.flatnonzero(sp.S_a - g <= dm.config.qps_threshold).tolist()))
    got = [set(r.tolist()) for r in dm._selected]
    assert got == expected


@pytest.mark.parametrize("candidate", [1, 2])
def test_scaled_rows_have_the_feasible_set_of_the_thesis_rows(candidate: int) -> None:
    scenario = load_scenario("two_link_hrc")
    base = planner_config(
        scenario, RunOptions(prediction="point", formulation="qp", candidate=candidate)
    )
    cfg_t = replace(base, rows="thesis")
    cfg_s = replace(base, rows="scaled", backoff=0.0)
    goal = None
    dm_t = DecisionMaker(scenario.robot, cfg_t, goal, scenario.agents.n_agents)  # type: ignore[arg-type]
    dm_s = DecisionMaker(scenario.robot, cfg_s, goal, scenario.agents.n_agents)  # type: ignore[arg-type]
    rng = np.random.default_rng(0)
    N, n = base.N, scenario.robot.n
    snap = scenario.agents.snapshot(0)
    for _ in range(20):
        z = np.concatenate([rng.uniform(-2.5, 2.5, (N, n)), rng.uniform(-1.2, 1.2, (N, n))], axis=1)
        vel = rng.normal(scale=0.3, size=snap.velocities.shape)
        pred = AgentPrediction(
            centers=np.broadcast_to(snap.centers, (N, *snap.centers.shape)),
            matrices=np.broadcast_to(snap.matrices, (N, *snap.matrices.shape)),
            velocities=np.broadcast_to(vel, (N, *vel.shape)),
        )
        c_t, _, b_t = dm_t._safety_rows_values(z, pred)
        c_s, _, b_s = dm_s._safety_rows_values(z, pred)
        R = c_t.shape[1] // 2
        ok_t = (c_t[:, :R] <= b_t[:, :R]) & (c_t[:, R:] <= b_t[:, R:])
        ok_s = (c_s[:, :R] <= b_s[:, :R]) & (c_s[:, R:] <= b_s[:, R:])
        margin = np.minimum(np.abs(c_t - b_t)[:, :R], np.abs(c_t - b_t)[:, R:])
        clear = margin > 1e-9  # ignore pairs exactly on the boundary
        assert np.array_equal(ok_t[clear], ok_s[clear])


def test_momentum_gradient_matches_central_differences() -> None:
    scenario = load_scenario("itri_hrc")
    robot = scenario.robot
    rng = np.random.default_rng(3)
    snap = scenario.agents.snapshot(50)
    vel = rng.normal(scale=0.2, size=snap.velocities.shape)
    z = np.concatenate([rng.uniform(-0.8, 0.8, robot.n), rng.uniform(-1, 1, robot.n)])
    n = robot.n

    def p_of(zz: np.ndarray) -> np.ndarray:
        state = robot.link_state(zz[:n], zz[n:])
        sp = SafetyParams()
        return evaluate(robot, state, snap.centers, snap.matrices, vel, sp).p

    state = robot.link_state(z[:n], z[n:])
    analytic = momentum_gradient(robot, state, snap.centers, vel)
    h = 1e-6
    for c in range(2 * n):
        e = np.zeros(2 * n)
        e[c] = h
        numeric = (p_of(z + e) - p_of(z - e)) / (2 * h)
        np.testing.assert_allclose(analytic[..., c], numeric, atol=1e-6, rtol=1e-5)


def test_unavoidable_violation_brakes_within_limits() -> None:
    sim = _sim("two_link_hrc", "qps")
    for _ in range(30):
        sim.step()
    robot = sim.robot
    n = robot.n
    # Put every agent onto the robot's second link ellipsoid: no plan can satisfy SI <= S_a.
    center = robot.link_state(sim.z[:n], sim.z[n:]).center[1]
    base = sim.scenario.agents

    class OnTheRobot:
        kind, n_agents, dim, groups, radii = "human", base.n_agents, base.dim, {}, base.radii

        def snapshot(self, step: int):  # type: ignore[no-untyped-def]
            s = base.snapshot(step)
            return type(s)(
                centers=np.broadcast_to(center, s.centers.shape).copy(),
                matrices=s.matrices,
                velocities=np.zeros_like(s.velocities),
            )

        def rotations(self, step: int) -> np.ndarray:
            return base.rotations(step)

    sim.scenario = replace(sim.scenario, agents=OnTheRobot())
    speeds = []
    for _ in range(30):
        rec = sim.step()
        speeds.append(np.abs(rec.qd).max())
        assert np.all(np.isfinite(rec.q))
        assert np.all(np.abs(rec.qdd) <= robot.acc_limit + 1e-9)
        assert np.all(np.abs(rec.qd) <= robot.qd_limit + 1e-9)
    fallbacks = {r["fallback"] for r in sim.log.replans[-10:]}
    assert fallbacks & {"brake", "evade", "kept_previous"}
    assert speeds[-1] <= speeds[0] + 1e-9  # it slows down instead of pressing on


def test_brake_inputs_are_the_stepwise_largest_deceleration() -> None:
    """brake_inputs against its definition applied step by step (u_(k) = clip(−q̇_(k)/Δt, ±a)):
    the same inputs, at rest once the speed allows, never past the limits."""
    rng = np.random.default_rng(3)
    dt, N = 0.01, 16
    for _ in range(20):
        n = int(rng.integers(1, 8))
        acc = rng.uniform(1.0, 20.0, n)
        qd = rng.normal(0.0, 1.5, n) * (rng.random(n) > 0.2)  # some joints at rest already
        v, reference = qd.copy(), np.zeros((N, n))
        for k in range(N):
            reference[k] = np.clip(-v / dt, -acc, acc)
            v = v + dt * reference[k]
        u = brake_inputs(qd, acc, dt, N)
        np.testing.assert_allclose(u, reference, rtol=1e-12, atol=1e-9)
        assert np.all(np.abs(u) <= acc)
        final = qd + dt * u.sum(axis=0)
        stoppable = np.abs(qd) <= N * dt * acc
        np.testing.assert_allclose(final[stoppable], 0.0, atol=1e-12)
        assert np.all(np.abs(final[~stoppable]) > 0)


def test_the_jerk_limited_brake_keeps_its_jerk_and_comes_to_rest() -> None:
    """brake_inputs with a jerk bound J from the last input: every step changes the input by at
    most J Δt (the first one from u_prev), never past the acceleration limits, and the joints
    come to rest (within the speed one step of J leaves) where the horizon allows; a joint that
    was accelerating away is turned round at J."""
    rng = np.random.default_rng(4)
    dt, N, J = 0.01, 60, 1500.0
    for _ in range(50):
        n = int(rng.integers(1, 8))
        acc = rng.uniform(5.0, 60.0, n)
        qd = rng.normal(0.0, 1.0, n)
        u_prev = rng.uniform(-1.0, 1.0, n) * acc
        u = brake_inputs(qd, acc, dt, N, u_prev, J)
        steps = np.diff(np.vstack([u_prev, u]), axis=0)
        assert np.all(np.abs(steps) <= J * dt * (1 + 1e-12))
        assert np.all(np.abs(u) <= acc + 1e-12)
        v = qd + dt * np.cumsum(u, axis=0)
        assert np.all(np.abs(v[-1]) <= J * dt * dt + 1e-9)  # at rest by the end of 0.6 s
        # no faster than the speed it had plus what the last input could still add
        assert np.all(np.abs(v).max(axis=0) <= np.abs(qd) + u_prev**2 / (2 * J) + 1e-9)


def test_saturate_inputs_keeps_limits_and_changes_only_what_it_must() -> None:
    rng = np.random.default_rng(3)
    n, N, dt = 3, 12, 0.01
    qd_limit, acc_limit = np.array([1.0, 0.5, 2.0]), np.array([60.0, 30.0, 24.0])
    for _ in range(200):
        z0 = np.concatenate([np.zeros(n), rng.uniform(-1.0, 1.0, n) * qd_limit])
        u = rng.normal(0.0, 40.0, (N, n))
        out = saturate_inputs(z0, u, dt, qd_limit, acc_limit)
        assert np.all(np.abs(out) <= acc_limit + 1e-12)
        # brute force: integrate step by step, compare with the clipped reference
        qd = z0[n:].copy()
        for k in range(N):
            ref = np.clip(u[k], -acc_limit, acc_limit)
            lo = np.clip((-qd_limit - qd) / dt, -acc_limit, acc_limit)
            hi = np.clip((qd_limit - qd) / dt, -acc_limit, acc_limit)
            inside = (ref >= lo) & (ref <= hi)
            assert np.allclose(out[k][inside], ref[inside])  # untouched where allowed
            qd = qd + dt * out[k]
            assert np.all(np.abs(qd) <= qd_limit + 1e-12)
    # a start beyond the limit (cannot happen in a run) comes back to it as fast as allowed
    z0 = np.concatenate([np.zeros(n), 3.0 * qd_limit])
    out = saturate_inputs(z0, np.zeros((N, n)), dt, qd_limit, acc_limit)
    qd1 = z0[n:] + dt * out[0]
    assert np.allclose(qd1, np.maximum(qd_limit, z0[n:] - dt * acc_limit))


def test_a_plan_riding_a_joint_limit_is_not_thrown_away() -> None:
    """Inputs that push q̇ a hair past its limit are saturated, not rejected (regression: a robot
    fleeing a master robot at full speed braked into it when its plans were rejected)."""
    sim = _sim("itri_rrc", "qp")
    sim.step()
    dm = sim.decision
    n, dt = sim.robot.n, sim.config.dt
    z0 = np.concatenate([sim.z[:n], sim.robot.qd_limit - 2 * BOUND_INSET])
    u = np.full((sim.config.N, n), 1e-1)  # drives every joint 1e-3 rad/s past its limit
    z, u_ok, worst, _ = dm._candidate(z0, u, sim.prediction)
    assert np.isfinite(worst)
    assert np.all(z[:, n:] <= sim.robot.qd_limit)
    assert np.all(u_ok <= u + 1e-15)
    assert np.any(rollout(z0, u, dt)[:, n:] > sim.robot.qd_limit)  # u itself overshoots


def test_a_spent_deadline_ends_the_replan_with_a_verified_plan_or_a_fallback() -> None:
    """With a 1 µs budget every replan is late: one pass, no evasive solve, no exception, a plan
    within the limits; without a deadline the same run hits none."""
    scenario = load_scenario("two_link_rrc")
    sim = Simulation(scenario, RunOptions(prediction="point", formulation="qp", realtime=True))
    sim.decision.config = replace(sim.decision.config, deadline_s=1e-6)
    evasive: list[int] = []
    original = sim.decision._evade
    sim.decision._evade = lambda *a, **k: evasive.append(1) or original(*a, **k)  # type: ignore[method-assign]
    sim.run(60)
    reps = sim.log.replans
    assert reps and all(r["deadline_hit"] for r in reps)
    assert all(r["passes"] == 1 for r in reps)
    assert evasive == []
    robot = sim.robot
    q = np.array([s.q for s in sim.log.steps])
    qd = np.array([s.qd for s in sim.log.steps])
    assert np.all((q >= robot.q_lower) & (q <= robot.q_upper))
    assert np.all(np.abs(qd) <= robot.qd_limit)
    plain = Simulation(scenario, RunOptions(prediction="point", formulation="qp"))
    plain.run(20)
    assert not any(r["deadline_hit"] for r in plain.log.replans)


@pytest.mark.parametrize("candidate", [1, 2])
def test_lookahead_rows_linearise_the_parked_robot_against_the_nearest_agents(
    candidate: int,
) -> None:
    """Each look-ahead row is (4.20a)/(4.20b) in the scaled form for the robot at rest at
    q_N^0 against one agent moved on at its step-N velocity: gradient by central differences of
    the nonlinear rows, constant term from their value, and the agents kept per (sample, link)
    are the nearest ones, by brute force over all of them."""
    from planner.optimization.safety_rows import LOOKAHEAD_AGENTS, _momentum_bound

    scenario = load_scenario("two_link_hrc")  # 8 agent ellipsoids: the selection matters
    sim = Simulation(
        scenario,
        RunOptions(prediction="point", formulation="qp", candidate=candidate, lookahead=16),
    )
    for _ in range(90):  # the left hand is on its way towards the robot
        sim.step()
    dm: DecisionMaker = sim.decision
    cfg, sp, robot, pred = dm.config, dm.config.safety, sim.robot, sim.prediction
    n, N, S = robot.n, cfg.N, cfg.lookahead_samples
    z_lin = dm.linearization_point(sim.z)
    G, h = dm._lookahead_rows(z_lin, pred)
    q0 = z_lin[N - 1, :n]
    b_d, b_m = dm._scaled_bounds(1, 1)[0]

    def rows(q: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(−d², p − c_msi, d²) of every (link, agent) pair, robot at rest at q."""
        t_s = cfg.dt * cfg.lookahead_steps * (s + 1) / S
        centers = pred.centers[N - 1] + t_s * pred.velocities[N - 1]
        state = robot.link_state(q, np.zeros(n))
        terms = evaluate(
            robot, state, centers, pred.matrices[N - 1], pred.velocities[N - 1], sp
        )  # fmt: skip
        return -terms.d2, terms.p - _momentum_bound(terms.d2, sp)[0], terms.d2

    k = min(LOOKAHEAD_AGENTS, pred.centers.shape[1])
    expected: list[list[tuple[np.ndarray, float]]] = [[], []]  # distance rows, momentum rows
    eps = 1e-6
    for s in range(S):
        values = rows(q0, s)
        for j in range(robot.n_ell):
            nearest = sorted(range(pred.centers.shape[1]), key=lambda i: values[2][j, i])[:k]
            for i in nearest:
                for kind, bound in ((0, b_d), (1, b_m)):
                    grad = np.array(
                        [
                            (rows(q0 + eps * e, s)[kind][j, i] - rows(q0 - eps * e, s)[kind][j, i])
                            / (2 * eps)
                            for e in np.eye(n)
                        ]
                    )
                    norm = np.linalg.norm(grad)
                    rhs = (bound - values[kind][j, i] + grad @ q0) / norm
                    expected[kind].append((grad / norm, rhs))
    G_ref = np.array([g for part in expected for g, _ in part])
    h_ref = np.array([r for part in expected for _, r in part])
    assert G.shape == (dm.n_lookahead, n) == G_ref.shape
    np.testing.assert_allclose(G, G_ref, atol=1e-5)
    np.testing.assert_allclose(h, h_ref, atol=1e-5)


def test_the_nlp_falls_back_without_a_soft_twin() -> None:
    """(4.10) has no soft-constrained twin: its fallback keeps the previous plan or brakes
    (regression: the inherited evade step looked for the QP's soft twin and raised)."""
    sim = _sim("two_link_hrc", "nlp")
    sim.step()
    dm = sim.decision
    z, _u, worst, kind, _g = dm._fallback(sim.z, sim.prediction, sim.u_prev)
    assert kind in ("kept_previous", "brake")
    assert z.shape == (sim.config.N, 2 * sim.robot.n) and np.isfinite(worst)
    dm.prev = None  # nothing to keep: it brakes
    z, _u, worst, kind, _g = dm._fallback(sim.z, sim.prediction, sim.u_prev)
    assert kind == "brake"


def test_the_nlp_is_a_planner_without_the_joint_goal_attraction() -> None:
    """NLPDecisionMaker shares the fallbacks, not the QP planner: it keeps the objective (4.10),
    so attracting to the goal configuration is refused and its configuration stays."""
    from planner.optimization.nlp import NLPDecisionMaker

    sim = _sim("two_link_hrc", "nlp")
    dm = sim.decision
    assert isinstance(dm, NLPDecisionMaker) and not isinstance(dm, DecisionMaker)
    weights = dm.config.weights
    assert dm.attract_joint_goal(True) is False
    assert dm.config.weights == weights and dm.rebuilds == 0


def test_qps_adds_rows_it_left_out_without_relinearising(monkeypatch: pytest.MonkeyPatch) -> None:
    """A QPS plan that violates only rows outside its QP gets them added and is solved again
    around the same linearisation: one linearisation for both passes, no back-off added."""
    sim = Simulation(
        load_scenario("two_link_rrc"),
        RunOptions(prediction="point", formulation="qps", candidate=1),
    )
    dm: DecisionMaker = sim.decision
    calls = {"rows": 0, "passes": []}
    real_rows, real_candidate = dm._safety_rows, dm._candidate

    def rows(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls["rows"] += 1
        return real_rows(*args, **kwargs)

    def candidate(z0, u, pred):  # type: ignore[no-untyped-def]
        z, u_ok, worst, g = real_candidate(z0, u, pred)
        violated, in_qp = g > dm.config.safety.S_a, dm._selection_mask()
        calls["passes"].append((bool(np.any(violated & ~in_qp)), bool(np.any(violated & in_qp))))
        return z, u_ok, worst, g

    monkeypatch.setattr(dm, "_safety_rows", rows)
    monkeypatch.setattr(dm, "_candidate", candidate)
    seen = 0
    for _ in range(400):
        calls.update(rows=0, passes=[])
        margin_before = dm._margin.copy()
        sim.step()
        result = sim.log.replans[-1]
        outside_only = bool(calls["passes"]) and calls["passes"][0] == (True, False)
        if result["passes"] == 2 and outside_only and result["fallback"] is None:
            seen += 1
            assert calls["rows"] == 1  # the pass-1 linearisation served pass 2
            shifted = 0.5 * np.concatenate([margin_before[1:], margin_before[-1:]])
            np.testing.assert_allclose(dm._margin, shifted)  # no back-off for left-out rows
    assert seen >= 1


def test_rollout_is_the_discretised_double_integrator() -> None:
    """The closed-form rollout equals N steps of z_(k+1) = A_d z_(k) + B_d u_(k) (4.8)."""
    rng = np.random.default_rng(11)
    n, N, dt = 6, 16, 0.01
    z0, u = rng.normal(size=2 * n), rng.normal(scale=5.0, size=(N, n))
    A, B = discrete_model(n, dt)
    expected, cur = [], z0
    for k in range(N):
        cur = A @ cur + B @ u[k]
        expected.append(cur)
    np.testing.assert_allclose(rollout(z0, u, dt), np.array(expected), rtol=0, atol=1e-12)


@pytest.mark.parametrize(("name", "formulation"), [("two_link_hrc", "qps"), ("itri_rrc", "qp")])
def test_a_reset_run_repeats_a_fresh_run(name: str, formulation: str) -> None:
    """Simulation.reset (the browser's Reset, the robustness tests' reuse) forgets the solvers'
    history too (warm start, stall, a grown QPS block): the rerun is bit-identical to a fresh
    Simulation's run. (It differed from step 3 on itri_rrc QP, by up to 7e-4 rad.)"""
    scenario = load_scenario(name)
    options = RunOptions(prediction="point", formulation=formulation, stop_at_goal=False)

    def states(sim: Simulation) -> np.ndarray:
        return np.array([s.q for s in sim.run(max_steps=150).steps])

    sim = Simulation(scenario, options)
    states(sim)
    sim.reset()
    np.testing.assert_array_equal(states(sim), states(Simulation(scenario, options)))


def test_a_soft_tail_keeps_its_rows_nearest_to_binding_within_the_block() -> None:
    """With a soft tail (hard_steps < N) a tail step selected beyond the QPS block's capacity
    keeps, of each kind, the capacity's rows of smallest slack at z_lin (brute force) and does
    not grow the block; every selected row of a verified step stays."""
    from app.bench.scaling import with_horizon
    from planner.optimization.problem import PAD_RHS

    scenario = with_horizon(load_scenario("two_link_hrc"), 24)
    sim = Simulation(scenario, RunOptions(prediction="point", formulation="qps"))
    dm: DecisionMaker = sim.decision
    N, hard, P, n = dm.config.N, dm._hard_steps(), dm.n_pairs, dm.robot.n
    cap_d, cap_m = dm._capacity
    assert hard < N and max(cap_d, cap_m) + 2 < P
    rng = np.random.default_rng(3)
    c = rng.uniform(0.0, 1.0, size=(N, 2 * P))  # distinct values: distinct slacks 1 − c
    grad = rng.normal(size=(N, 2 * P, 2 * n))
    grad[:, :P, n:] = 0.0  # distance rows act on q alone
    grad /= np.linalg.norm(grad, axis=-1, keepdims=True)  # unit rows: h = the slack at z = 0
    z_lin = np.zeros((N, 2 * n))
    few = min(cap_d, cap_m) - 1  # rows per kind selected at a verified step; a tail step: all
    verified = np.concatenate([np.arange(few), P + np.arange(few)])
    dm._selected = [np.arange(2 * P) if k >= hard else verified for k in range(N)]
    captured: dict[str, np.ndarray] = {}
    real = dm.qp.set_safety_rows

    def capture(G: np.ndarray, h: np.ndarray, b: np.ndarray | None = None) -> None:
        captured["h"] = h
        real(G, h, b)

    dm.qp.set_safety_rows = capture  # type: ignore[method-assign]
    n_rows = dm._fill_safety(c, grad, np.ones((N, 2 * P)), z_lin)
    assert dm.rebuilds == 0 and dm._capacity == (cap_d, cap_m)
    assert n_rows == hard * 2 * few + (N - hard) * (cap_d + cap_m)
    h, slack = captured["h"], 1.0 - c
    for k in range(N):
        kinds = ((h[k, :cap_d], slice(0, P), cap_d), (h[k, cap_d:], slice(P, 2 * P), cap_m))
        for block, rows, size in kinds:
            written = np.sort(block[block != PAD_RHS])
            expected = slack[k, rows][:few] if k < hard else np.sort(slack[k, rows])[:size]
            np.testing.assert_allclose(written, np.sort(expected), atol=1e-12)


def test_a_soft_tail_gets_no_back_off_from_the_verification(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Only the verified steps are backed off when a plan fails its verification: a violated
    row of the soft tail (hard_steps < N, guidance only) keeps its zero back-off, a violated
    row of a verified step gets one."""
    from app.bench.scaling import with_horizon

    scenario = with_horizon(load_scenario("two_link_hrc"), 24)
    sim = Simulation(scenario, RunOptions(prediction="point", formulation="qp"))
    dm: DecisionMaker = sim.decision
    hard, S_a = dm._hard_steps(), dm.config.safety.S_a
    real_candidate = dm._candidate

    def candidate(z0, u, pred):  # type: ignore[no-untyped-def]
        z, u_ok, _, g = real_candidate(z0, u, pred)
        g = g.copy()
        g[hard - 1, 0] = g[hard, 0] = g[-1, 1] = S_a + 0.5  # one verified, two tail rows
        return z, u_ok, S_a + 0.5, g

    monkeypatch.setattr(dm, "_candidate", candidate)
    margins: list[np.ndarray] = []
    real_values = dm._safety_rows_values

    def values(z, pred):  # type: ignore[no-untyped-def]
        out = real_values(z, pred)
        c, grad, bound = (np.array(a, copy=True) for a in out)
        c[hard - 1, 0] = c[hard, 0] = c[-1, 1] = bound[hard - 1, 0] + 0.5  # their excess
        margins.append(dm._margin.copy())
        return c, grad, bound

    monkeypatch.setattr(dm, "_safety_rows_values", values)
    for _ in range(dm.config.Tc):
        sim.step()
    assert margins  # the verification failed and backed off
    assert dm._margin[hard - 1, 0] > 0.0
    assert dm._margin[hard, 0] == 0.0 and dm._margin[-1, 1] == 0.0


@pytest.mark.parametrize("name", ["itri_hrc", "itri_rrc"])
def test_rows_with_the_gradients_of_some_agents_only(name: str) -> None:
    """``_safety_rows(..., agents)`` (QPS): every value, bound and true row as with all
    gradients, bit for bit; the gradients of the given agents' rows as the full ones (to
    rounding: a smaller batch), every other gradient 0; adding the rest gives the full rows."""
    sim = Simulation(load_scenario(name), RunOptions(prediction="set", formulation="qps"))
    for _ in range(60):
        sim.step()
    dm: DecisionMaker = sim.decision
    pred, z = sim.prediction, dm.linearization_point(sim.z)
    full = dm._safety_rows(z, pred)
    agents = np.array([0, dm.n_agents - 1])
    part = dm._safety_rows(z, pred, agents)
    for a, b in ((full[0], part[0]), (full[2], part[2]), (full[3], part[3])):
        np.testing.assert_array_equal(a, b)
    P, n_o = dm.n_pairs, dm.n_agents
    pairs = (np.arange(dm.robot.n_ell)[:, None] * n_o + agents[None, :]).ravel()
    cols = np.concatenate([pairs, P + pairs])
    scale = np.abs(full[1]).max()
    np.testing.assert_allclose(part[1][:, cols], full[1][:, cols], rtol=0, atol=1e-12 * scale)
    others = np.setdiff1d(np.arange(2 * P), cols)
    assert not part[1][:, others].any() and full[1][:, others].any()
    dm._add_gradients(part, z, pred, np.setdiff1d(np.arange(n_o), agents))
    np.testing.assert_allclose(part[1], full[1], rtol=0, atol=1e-12 * scale)


def test_qps_gives_every_row_it_selects_its_gradient(monkeypatch: pytest.MonkeyPatch) -> None:
    """Whatever the QPS selection holds when the QP is filled (pass 1, rows added by the
    verification), the gradients of those rows have been computed: the rows written equal the
    full linearisation's."""
    sim = Simulation(load_scenario("itri_hrc"), RunOptions(prediction="set", formulation="qps"))
    dm: DecisionMaker = sim.decision
    real_fill = dm._fill_safety
    checked = []

    def fill(c, grad, bound, z_lin):  # type: ignore[no-untyped-def]
        full = dm._safety_rows(z_lin, sim.prediction)[1]
        for k, rows in enumerate(dm._selected):
            rows = rows.astype(int)
            np.testing.assert_allclose(grad[k, rows], full[k, rows], rtol=0, atol=1e-9)
            checked.append(len(rows))
        return real_fill(c, grad, bound, z_lin)

    monkeypatch.setattr(dm, "_fill_safety", fill)
    for _ in range(120):
        sim.step()
    assert sum(checked) > 0


def test_a_grown_qps_block_builds_its_soft_twin_only_when_the_fallback_needs_it() -> None:
    """A selection that outgrows the QPS block rebuilds the QP at once, and the evasive
    fallback's soft twin on its first use, at the new capacity: the same QP as the twin an
    eager rebuild would have made (same solution)."""
    sim = _sim("itri_hrc", "qps")
    sim.step()
    dm: DecisionMaker = sim.decision
    cap = dm._capacity
    P, N = dm.n_pairs, dm.config.N
    z0 = np.asarray(sim.z, dtype=float)
    z_lin = dm.linearization_point(z0)
    pred = sim.prediction
    assert pred is not None
    c, grad, bound, _ = dm._safety_rows(z_lin, pred)
    dm._selected = [np.arange(2 * P) for _ in range(N)]  # every row: more than the block holds
    dm._fill_safety(c, grad, bound, z_lin)
    assert dm.rebuilds == 1 and dm._capacity != cap and dm._soft is None
    dm._objective_params(z0, z_lin)
    dm.qp.params["z0"].save_value(z0)
    dm.qp.params["u_prev"].save_value(np.zeros(dm.robot.n))
    dm.qp.params["z_lo"].save_value(np.broadcast_to(dm.z_lo, (N, dm.z_lo.size)).copy())
    dm.qp.params["z_hi"].save_value(np.broadcast_to(dm.z_hi, (N, dm.z_hi.size)).copy())
    lazy = dm._evade(z0, pred)
    assert dm._soft is not None
    assert (dm._soft.capacity, dm._soft.q_only) == (dm.qp.capacity, dm.qp.q_only)
    dm._soft = dm._build_soft(*dm._capacity)  # what the eager rebuild made
    eager = dm._evade(z0, pred)
    assert lazy is not None and eager is not None
    np.testing.assert_array_equal(lazy[1], eager[1])
