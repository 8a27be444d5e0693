"""The QP (4.37) in CVXPY: dynamics, bounds, padding rows, the fast OSQP path, no recompilation."""

from __future__ import annotations

import signal
import time

import cvxpy as cp
import numpy as np
import pytest
import scipy.sparse as sp

from planner.optimization.backend import CompiledOSQP
from planner.optimization.blocks import discrete_model
from planner.optimization.problem import PAD_RHS, QPProblem, QPWeights

N, n, m, CAP = 6, 3, 3, 5


def _filled(rng: np.random.Generator, *, orientation: bool = True) -> QPProblem:
    qp = QPProblem(
        n=n, m=m, N=N, dt=0.01, capacity=CAP,
        weights=QPWeights(k_p=100.0, k_pns=0.04 if orientation else 0.0, k_u=0.0025),
    )  # fmt: skip
    _randomize(qp, rng)
    return qp


def _randomize(qp: QPProblem, rng: np.random.Generator) -> None:
    p = qp.params
    for key in ("a_pe", "a_pn", "a_ps"):
        if key in p:
            p[key].value = rng.normal(size=m) * 0.1
    for key in ("B_pe", "B_pn", "B_ps"):
        if key in p:
            p[key].value = rng.normal(size=(m, (N - 1) * n))
    p["z0"].value = rng.normal(size=2 * n) * 0.05
    p["u_prev"].value = rng.normal(size=n)
    p["z_lo"].value = -np.ones((N, 2 * n))
    p["z_hi"].value = np.ones((N, 2 * n))
    p["u_lo"].value = -20 * np.ones(n)
    p["u_hi"].value = 20 * np.ones(n)
    G = 0.3 * rng.normal(size=(N, CAP, 2 * n))
    G[:, -1] = 0.0  # a padding row per step
    h = np.abs(rng.normal(size=(N, CAP))) + 0.05
    h[:, -1] = PAD_RHS
    qp.set_safety_rows(G, h)


def test_solution_satisfies_dynamics_bounds_and_rows() -> None:
    qp = _filled(np.random.default_rng(1))
    assert qp.solve() == "optimal"
    z, u = qp.z.value, qp.u.value
    A, B = discrete_model(n, 0.01)
    z_prev = np.vstack([qp.params["z0"].value, z[:-1]])
    np.testing.assert_allclose(z, z_prev @ A.T + u @ B.T, atol=1e-6)
    assert np.all(np.abs(u) <= 20 + 1e-6)
    assert np.all(np.abs(z) <= 1 + 1e-6)
    G = qp.safety_matrix()
    lhs = np.einsum("krc,kc->kr", G, z)
    assert np.all(lhs <= qp.params["h"].value.reshape(N, CAP) + 1e-5)


@pytest.mark.parametrize("soft", [False, True])
def test_a_jerk_bound_holds_from_the_last_input_on(soft: bool) -> None:
    """jerk_bound J: every |u_(k) − u_(k−1)| ≤ J (u_(−1) = u_prev) in the solution, where the
    unbounded problem of the same data breaks it; the same holds after a shifted warm start."""
    J = 200.0
    kwargs = dict(n=n, m=m, N=N, dt=0.01, capacity=CAP, soft_penalty=1e4 if soft else None)
    weights = QPWeights(k_p=1e4, k_pns=0.0, k_u=1e-6)  # the jerk barely costs anything
    free = QPProblem(**kwargs, weights=weights)  # type: ignore[arg-type]
    bounded = QPProblem(**kwargs, weights=weights, jerk_bound=J)  # type: ignore[arg-type]
    for qp in (free, bounded):
        _randomize(qp, np.random.default_rng(5))
        qp.params["u_prev"].value = np.zeros(n)
        qp.params["a_pe"].value = np.array([1.0, -1.0, 0.5])  # far from the goal: full speed

    def jerk(qp: QPProblem) -> float:
        u = np.vstack([qp.params["u_prev"].value, qp.u.value])
        return float(np.abs(np.diff(u, axis=0)).max() / 0.01)

    assert free.solve() in ("optimal", "optimal_inaccurate")
    assert jerk(free) > 2 * J
    for _ in range(2):
        assert bounded.solve() in ("optimal", "optimal_inaccurate")
        assert jerk(bounded) <= J * (1 + 1e-3)
        bounded.shift_warm_start(1)
        bounded.params["u_prev"].value = bounded.u.value[0].copy()


@pytest.mark.parametrize("orientation", [True, False])
def test_fast_path_matches_plain_cvxpy(orientation: bool) -> None:
    rng = np.random.default_rng(2)
    qp = _filled(rng, orientation=orientation)
    solved = 0
    for _ in range(6):
        _randomize(qp, rng)
        status = qp.solve(fast=True)
        fast = None if qp.u.value is None else (qp.u.value.copy(), qp.z.value.copy())
        assert qp.solve(fast=False) == status  # same data, same OSQP: same outcome
        if status == "optimal":
            solved += 1
            np.testing.assert_allclose(fast[0], qp.u.value, atol=1e-4)
            np.testing.assert_allclose(fast[1], qp.z.value, atol=1e-6)
    assert solved >= 4


def test_problem_data_equals_cvxpy_data() -> None:
    """The fast path's (P, q, A, l, u) are CVXPY's own problem data for the same parameters."""
    rng = np.random.default_rng(3)
    qp = _filled(rng)
    qp.solve(fast=True)
    _randomize(qp, rng)
    P, q, A, _lower, upper = qp._compiled.problem_data()
    data, _, _ = qp.problem.get_problem_data(cp.OSQP)
    A_ref = np.vstack([data["A"].toarray(), data["F"].toarray()])
    np.testing.assert_allclose(A.toarray(), A_ref, atol=1e-12)
    np.testing.assert_allclose(q, data["q"], atol=1e-12)
    np.testing.assert_allclose(upper, np.concatenate([data["b"], data["G"]]), atol=1e-12)
    np.testing.assert_allclose(P.toarray(), np.triu(data["P"].toarray()), atol=1e-12)


def test_no_recanonicalization_per_replan(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(4)
    qp = _filled(rng)
    assert qp.solve() == "optimal"  # compiles once
    calls = []
    original = cp.Problem.get_problem_data

    def counting(self, *a, **kw):  # type: ignore[no-untyped-def]
        calls.append(1)
        return original(self, *a, **kw)

    monkeypatch.setattr(cp.Problem, "get_problem_data", counting)
    for _ in range(5):
        _randomize(qp, rng)
        assert qp.solve() == "optimal"
    assert calls == []


def test_padding_rows_never_bind() -> None:
    rng = np.random.default_rng(5)
    qp = _filled(rng)
    G = np.zeros((N, CAP, 2 * n))
    qp.set_safety_rows(G, np.full((N, CAP), PAD_RHS))
    assert qp.solve() == "optimal"
    u_pad = qp.u.value.copy()
    # The same problem with the safety block removed entirely.
    plain = cp.Problem(qp.problem.objective, qp.problem.constraints[:-1])
    plain.solve(solver=cp.OSQP, eps_abs=1e-8, eps_rel=1e-8)
    np.testing.assert_allclose(u_pad, qp.u.value, atol=1e-3)


def test_rows_on_q_alone_give_the_solution_of_the_full_block() -> None:
    """q_only rows drop their (zero) q̇ columns: same problem, same solution; and a non-zero q̇
    coefficient in one of them is refused rather than silently dropped."""
    rng = np.random.default_rng(7)
    weights = QPWeights(k_p=100.0, k_pns=0.04, k_u=0.0025)
    full = QPProblem(n=n, m=m, N=N, dt=0.01, capacity=CAP, weights=weights)
    split = QPProblem(n=n, m=m, N=N, dt=0.01, capacity=CAP, weights=weights, q_only=2)
    _randomize(full, rng)
    G = full.safety_matrix()
    G[:, :2, n:] = 0.0  # distance-like rows: no q̇ coefficients
    h = full.params["h"].value.reshape(N, CAP)
    full.set_safety_rows(G, h)
    for key, param in full.params.items():
        split.params[key].value = param.value
    split.set_safety_rows(G, h)
    np.testing.assert_array_equal(split.safety_matrix(), G)
    assert full.solve() == "optimal" and split.solve() == "optimal"
    np.testing.assert_allclose(split.u.value, full.u.value, atol=1e-3)
    np.testing.assert_allclose(split.z.value, full.z.value, atol=1e-5)
    assert split._compiled is not None and full._compiled is not None
    assert split._compiled._A_indices.size < full._compiled._A_indices.size  # fewer entries
    G[0, 1, n] = 0.5
    with pytest.raises(ValueError, match="q_only"):
        split.set_safety_rows(G, h)


def test_a_ctrl_c_that_osqp_trapped_reaches_python(monkeypatch: pytest.MonkeyPatch) -> None:
    """OSQP catches SIGINT during its iterations and returns status OSQP_SIGINT; the fast path
    re-raises it so that Ctrl+C still stops ``ellipsafe serve`` / ``run``."""
    import osqp

    qp = _filled(np.random.default_rng(8))
    assert qp.solve() == "optimal"
    qp._compiled._stalled = False  # whichever solver finished that QP, the next goes to OSQP
    solver = qp._compiled.solver
    real = solver.solve

    def interrupted(*args, **kwargs):  # type: ignore[no-untyped-def]
        res = real(*args, **kwargs)
        res.info.status_val = osqp.SolverStatus.OSQP_SIGINT
        return res

    monkeypatch.setattr(solver, "solve", interrupted)
    # Python's own Ctrl+C handler, whatever this process inherited (a shell starting a job in
    # the background hands it SIGINT ignored, and then no Ctrl+C can reach it anyway)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            qp.solve()
    finally:
        signal.signal(signal.SIGINT, previous)


def test_an_unconverged_osqp_solve_is_finished_by_clarabel(monkeypatch: pytest.MonkeyPatch) -> None:
    """Out of ADMM iterations, the fast path hands the same data to Clarabel: its answer is the
    problem's optimum (CVXPY's own Clarabel solve as reference), and OSQP, warm-started from it
    (primal and dual), needs only its first termination check on the next solve."""
    import planner.optimization.solver_settings as qp_module

    qp = _filled(np.random.default_rng(4))
    G = qp.safety_matrix()
    qp.set_safety_rows(G, np.full((N, CAP), 50.0))  # no active safety row: no stall follows
    qp.problem.solve(solver=cp.CLARABEL)
    reference = qp.u.value.copy()
    monkeypatch.setitem(qp_module.OSQP_SETTINGS, "max_iter", 3)
    assert qp.solve() == "optimal"
    compiled = qp._compiled
    assert compiled.last_iterations == 3 and compiled.last_solver == "clarabel"
    assert compiled.backup_solves == 1 and not compiled._stalled
    np.testing.assert_allclose(qp.u.value, reference, atol=1e-5)
    compiled.solver.update_settings(max_iter=300)
    assert qp.solve() == "optimal"
    assert compiled.last_solver == "osqp"
    assert compiled.last_iterations <= 25  # OSQP's first check_termination interval
    np.testing.assert_allclose(qp.u.value, reference, atol=1e-3)


def _one_row_problem(
    monkeypatch: pytest.MonkeyPatch,
) -> tuple[cp.Variable, cp.Parameter, cp.Parameter, CompiledOSQP, list[bool]]:
    """min ‖x − c‖² s.t. x₁ + x₂ ≤ b, |x| ≤ 10, on a fast path whose OSQP never finishes (one
    iteration); ``called[-1]`` turns True when a solve tries OSQP."""
    from planner.optimization.solver_settings import OSQP_SETTINGS

    x = cp.Variable(2)
    c, b = cp.Parameter(2), cp.Parameter()
    problem = cp.Problem(cp.Minimize(cp.sum_squares(x - c)), [cp.sum(x) <= b, x >= -10, x <= 10])
    compiled = CompiledOSQP(problem, {**OSQP_SETTINGS, "max_iter": 1})
    called: list[bool] = []
    osqp_solve = compiled._osqp

    def spy(*args: object) -> tuple[str, np.ndarray | None]:
        called[-1] = True
        return osqp_solve(*args)

    monkeypatch.setattr(compiled, "_osqp", spy)
    return x, c, b, compiled, called


def test_a_stall_lasts_while_clarabel_rides_coupled_rows(monkeypatch: pytest.MonkeyPatch) -> None:
    """After OSQP failed, Clarabel keeps solving while its solution has an active coupled row
    (here x₁ + x₂ ≤ b; the bounds do not count); the solve after one without goes to OSQP."""
    x, c, b, compiled, called = _one_row_problem(monkeypatch)
    # (c, b) -> projection of c onto x₁ + x₂ ≤ b, and whether OSQP is tried
    cases = [
        ((1.0, 1.0), 0.0, (0.0, 0.0), True),  # OSQP fails; Clarabel's answer rides the row
        ((2.0, 1.0), 0.0, (0.5, -0.5), False),  # still riding it: Clarabel directly
        ((2.0, 1.0), 5.0, (2.0, 1.0), False),  # Clarabel directly; the row is now inactive
        ((1.5, 1.0), 5.0, (1.5, 1.0), True),  # OSQP is tried again
    ]
    for c_val, b_val, expected, osqp_tried in cases:
        c.value, b.value = np.array(c_val), b_val
        called.append(False)
        assert compiled.solve() == "optimal"
        assert called[-1] == osqp_tried
        assert compiled.last_solver == "clarabel"  # one ADMM iteration never suffices
        np.testing.assert_allclose(x.value, expected, atol=1e-6)
    assert compiled.backup_solves == 4


def test_after_clarabel_proves_infeasibility_the_next_solve_goes_to_clarabel(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """An infeasible QP that OSQP cannot settle within its iterations (itri_rrc's fallback
    replans: 300 iterations, then Clarabel's proof) keeps the next solve on Clarabel, whose
    answer of the infeasible QP again costs no ADMM iterations; once a solution has no active
    coupled row, OSQP is tried again."""
    x, c, b, compiled, called = _one_row_problem(monkeypatch)
    # (c, b) -> status, and whether OSQP is tried; x₁ + x₂ ≤ −30 contradicts x ≥ −10
    cases = [
        ((1.0, 1.0), -30.0, "infeasible", True),  # OSQP fails, Clarabel proves infeasibility
        ((1.0, 1.0), -30.0, "infeasible", False),  # Clarabel directly
        ((2.0, 1.0), 5.0, "optimal", False),  # Clarabel directly; the row is inactive
        ((1.5, 1.0), 5.0, "optimal", True),  # OSQP is tried again
    ]
    for c_val, b_val, status, osqp_tried in cases:
        c.value, b.value = np.array(c_val), b_val
        called.append(False)
        assert compiled.solve() == status
        assert called[-1] == osqp_tried
    np.testing.assert_allclose(x.value, (1.5, 1.0), atol=1e-6)


def test_under_a_time_limit_osqp_leaves_clarabel_the_time_of_a_backup() -> None:
    """With a time limit OSQP stops early enough for a Clarabel backup to finish: before the
    first backup it leaves BACKUP_COST_ITERS of its last time per iteration, afterwards the
    last backup's duration; without a time limit it has none."""
    from planner.optimization.backend import CompiledOSQP
    from planner.optimization.solver_settings import BACKUP_COST_ITERS, OSQP_SETTINGS

    x, c = cp.Variable(2), cp.Parameter(2)
    problem = cp.Problem(cp.Minimize(cp.sum_squares(x - c)), [x >= -10, x <= 10])  # no stall
    compiled = CompiledOSQP(problem, dict(OSQP_SETTINGS))
    limits: list[float] = []
    osqp_solve = compiled._osqp

    def spy(*args: object) -> tuple[str, np.ndarray | None]:
        limits.append(float(args[-1]))  # type: ignore[arg-type]
        return osqp_solve(*args)  # type: ignore[arg-type]

    compiled._osqp = spy  # type: ignore[method-assign]
    c.value = np.array([1.0, 2.0])
    assert compiled.solve() == "optimal" and limits[-1] == 0.0
    per_iteration = compiled._iteration_s
    assert per_iteration > 0
    c.value = np.array([1.5, 2.0])
    assert compiled.solve(time_limit=1.0) == "optimal"
    assert limits[-1] == pytest.approx(1.0 - BACKUP_COST_ITERS * per_iteration, rel=1e-12)
    compiled.solver.update_settings(max_iter=1)  # OSQP cannot finish: a backup
    c.value = np.array([-1.0, 2.0])
    assert compiled.solve(time_limit=1.0) == "optimal" and compiled.last_solver == "clarabel"
    backup = compiled._backup_s
    assert backup is not None and 0 < backup < 1.0
    c.value = np.array([-1.5, 2.0])
    compiled.solve(time_limit=1.0)
    assert limits[-1] == pytest.approx(1.0 - backup, rel=1e-12)


def test_a_stalled_osqp_under_a_time_limit_leaves_clarabel_time_to_finish(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """An OSQP that spends its whole time limit without converging (a stall) still leaves the
    backup its reserve, and Clarabel finishes the QP; a finished backup sets the reserve to its
    own duration, one cut short by its time limit never lowers it."""
    from planner.optimization.backend import CompiledOSQP
    from planner.optimization.solver_settings import OSQP_SETTINGS

    x, c = cp.Variable(2), cp.Parameter(2)
    problem = cp.Problem(cp.Minimize(cp.sum_squares(x - c)), [x >= -10, x <= 10])
    compiled = CompiledOSQP(problem, dict(OSQP_SETTINGS))
    c.value = np.array([1.0, 2.0])
    assert compiled.solve() == "optimal"

    def stall(*args: object) -> tuple[str, None]:
        time.sleep(float(args[-1]))  # type: ignore[arg-type]
        return "user_limit", None

    monkeypatch.setattr(compiled, "_osqp", stall)
    compiled._backup_s = 0.2  # a backup costs 0.2 s
    c.value = np.array([3.0, -1.0])
    assert compiled.solve(time_limit=0.5) == "optimal"
    assert compiled.last_solver == "clarabel"
    np.testing.assert_allclose(x.value, [3.0, -1.0], atol=1e-6)
    assert compiled._backup_s is not None and compiled._backup_s < 0.2  # its own duration
    real = compiled._clarabel

    def cut_short(*args: object) -> tuple[str, np.ndarray, np.ndarray] | None:
        result = real(*args)  # type: ignore[arg-type]
        return None if result is None else ("user_limit", result[1], result[2])

    monkeypatch.setattr(compiled, "_clarabel", cut_short)
    compiled._backup_s = 0.2
    compiled.solve(time_limit=0.5)
    assert compiled._backup_s == 0.2


@pytest.mark.parametrize("seed", range(6))
def test_the_backup_with_selected_rows_solves_the_full_problem(seed: int) -> None:
    """Clarabel on the coupled rows near a reference point, rows added while the solution
    violates any left out: the optimum of the problem with every row (Clarabel on all rows and
    CVXPY's own Clarabel solve), whatever the reference."""
    rng = np.random.default_rng(seed)
    qp = _filled(rng)
    h = np.abs(rng.normal(size=(N, CAP))) * 0.05  # many rows close to binding
    h[:, -1] = PAD_RHS
    qp.set_safety_rows(qp.safety_matrix(), h)
    qp.compile()
    compiled = qp._compiled
    P, q, A, _, upper = compiled.problem_data()
    full = compiled._clarabel(P, q, A, upper, None)
    assert full is not None and compiled.backup_rounds == 1
    qp.problem.solve(solver=cp.CLARABEL)
    if full[0] == "infeasible":  # tight random rows: then so is every relaxation tried
        assert qp.problem.status == "infeasible"
        for reference in (np.zeros(len(full[1])), rng.normal(size=len(full[1]))):
            assert compiled._clarabel(P, q, A, upper, None, reference)[0] == "infeasible"
        return
    assert full[0] == "optimal"
    x_cvxpy = np.concatenate([qp.z.value.ravel(order="F"), qp.w_flat.value])  # CVXPY: column-major
    offsets = {v.name(): compiled.prog.var_id_to_col[v.id] for v in compiled.variables}
    z_cols = offsets["z"] + np.arange(qp.z.size)
    w_cols = offsets["w"] + np.arange(qp.w_flat.size)
    # references: far from the optimum (rows left out that bind) and the optimum itself
    for reference in (np.zeros(len(full[1])), rng.normal(size=len(full[1])), full[1]):
        rounds = compiled.backup_rounds
        status, x, y = compiled._clarabel(P, q, A, upper, None, reference)
        assert status == "optimal"
        np.testing.assert_allclose(x, full[1], atol=1e-5)
        np.testing.assert_allclose(x[np.concatenate([z_cols, w_cols])], x_cvxpy, atol=1e-5)
        assert np.all(A @ x <= upper + 1e-6)
        # its dual is OSQP's: P x + q + Aᵀ y = 0
        Pf = P + sp.triu(P, 1).T
        np.testing.assert_allclose(Pf @ x + q + A.T @ y, 0.0, atol=1e-5)
        assert compiled.backup_rounds > rounds


def _speed_bounded_far_goal() -> CompiledOSQP:
    """The compiled QP of :func:`_filled` (seed 8) with safety rows |q̇_1|, |q̇_2| ≤ 0.3 at every
    step (slack 0.3 at z = 0) and a goal far away, so that the rows bind."""
    qp = _filled(np.random.default_rng(8))
    G = np.zeros((N, CAP, 2 * n))
    for j in range(2):
        G[:, 2 * j, n + j] = 1.0
        G[:, 2 * j + 1, n + j] = -1.0
    h = np.full((N, CAP), PAD_RHS)
    h[:, :4] = 0.3
    qp.set_safety_rows(G, h)
    qp.params["a_pe"].value = np.array([20.0, 0.0, 0.0])
    qp.compile()
    assert qp._compiled is not None
    return qp._compiled


def test_the_backup_needs_more_rounds_when_binding_rows_were_left_out() -> None:
    """With the zero vector as reference every safety row (slack 0.3 > BACKUP_SLACK there) is
    left out; those that bind at the optimum come back in a second round."""
    import planner.optimization.solver_settings as qp_module

    compiled = _speed_bounded_far_goal()
    P, q, A, _, upper = compiled.problem_data()
    full = compiled._clarabel(P, q, A, upper, None)
    reference = np.zeros(len(full[1]))
    assert qp_module.BACKUP_SLACK < 0.3
    rounds = compiled.backup_rounds
    status, x, _ = compiled._clarabel(P, q, A, upper, None, reference)
    assert status == "optimal" and compiled.backup_rounds - rounds >= 2
    # (a cost of order 1e4 here: Clarabel's relative tolerances allow ~1e-5 on x; a wrong
    # active set would be off by tenths)
    np.testing.assert_allclose(x, full[1], atol=1e-4)
    assert np.min(np.abs(A @ x - upper)[compiled._coupled]) < 1e-6  # a safety row binds


def test_a_further_round_adds_every_almost_active_row_left_out(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """When a left-out row is violated, the next round takes every left-out row whose slack at
    that solution is at most BACKUP_SLACK, the violated ones and those about to be (one round
    per violated row otherwise: on itri_hrc at N = 96 QPS, 95 rounds for 38 backups before)."""
    import planner.optimization.solver_settings as qp_module

    compiled = _speed_bounded_far_goal()
    P, q, A, _, upper = compiled.problem_data()
    seen: list[tuple[int, np.ndarray]] = []  # (rows, solution) of each round
    real = compiled._clarabel_rows

    def record(P_: object, q_: object, A_rows: sp.csc_matrix, b: np.ndarray, t: object) -> object:
        result = real(P_, q_, A_rows, b, t)  # type: ignore[arg-type]
        assert result is not None
        seen.append((A_rows.shape[0], result[1]))
        return result

    monkeypatch.setattr(compiled, "_clarabel_rows", record)
    reference = np.zeros(A.shape[1])
    status, x, _ = compiled._clarabel(P, q, A, upper, None, reference)
    assert status == "optimal" and len(seen) >= 2
    coupled = compiled._coupled
    out = coupled[upper[coupled] - A[coupled] @ reference > qp_module.BACKUP_SLACK]  # round 1
    slack = upper[out] - A[out] @ seen[0][1]
    violated = np.sum(slack < -qp_module.BACKUP_ROW_TOL)
    near = np.sum((slack >= -qp_module.BACKUP_ROW_TOL) & (slack <= qp_module.BACKUP_SLACK))
    assert violated and near  # the case this test is about
    assert seen[1][0] - seen[0][0] == violated + near
    np.testing.assert_allclose(x, compiled._clarabel(P, q, A, upper, None)[1], atol=1e-4)


def test_an_infeasible_selection_proves_the_problem_infeasible() -> None:
    """Rows kept by the selection that contradict the bounds: infeasible, no more rounds."""
    qp = _filled(np.random.default_rng(9))
    G = np.zeros((N, CAP, 2 * n))
    G[:, 0, 0] = 1.0  # q_1 ≤ −5 at every step, against |z| ≤ 1: slack < 0 at any reference
    h = np.full((N, CAP), PAD_RHS)
    h[:, 0] = -5.0
    qp.set_safety_rows(G, h)
    qp.compile()
    compiled = qp._compiled
    P, q, A, _, upper = compiled.problem_data()
    result = compiled._clarabel(P, q, A, upper, None, np.zeros(A.shape[1]))
    assert result is not None and result[0] == "infeasible"
    assert compiled.backup_rounds == 1


def test_osqp_infeasibility_is_not_second_guessed() -> None:
    """A certificate of infeasibility from OSQP ends the solve: no Clarabel, no values."""
    qp = _filled(np.random.default_rng(5))
    G = np.zeros((N, CAP, 2 * n))
    G[:, 0, 0] = 1.0  # q_1 ≤ −5 at every step, against |z| ≤ 1
    h = np.full((N, CAP), PAD_RHS)
    h[:, 0] = -5.0
    qp.set_safety_rows(G, h)
    assert qp.solve() == "infeasible"
    assert qp._compiled.backup_solves == 0
    assert qp.u.value is None


def test_a_failed_backup_while_stalled_goes_back_to_osqp(monkeypatch: pytest.MonkeyPatch) -> None:
    """A stall sends the next solve to Clarabel without trying OSQP; if Clarabel then fails
    (an exception, a numerical error) the same solve falls back to OSQP and the stall ends,
    instead of returning no solution and staying stalled."""
    from planner.optimization.backend import CompiledOSQP
    from planner.optimization.solver_settings import OSQP_SETTINGS

    x = cp.Variable(2)
    c, b = cp.Parameter(2), cp.Parameter()
    problem = cp.Problem(cp.Minimize(cp.sum_squares(x - c)), [cp.sum(x) <= b, x >= -10, x <= 10])
    compiled = CompiledOSQP(problem, {**OSQP_SETTINGS, "max_iter": 1})
    c.value, b.value = np.array([1.0, 1.0]), 0.0
    assert compiled.solve() == "optimal" and compiled.last_solver == "clarabel"
    assert compiled._stalled  # Clarabel's answer rides x₁ + x₂ ≤ 0
    compiled.solver.update_settings(max_iter=4000)
    monkeypatch.setattr(compiled, "_clarabel", lambda *args: None)
    c.value = np.array([2.0, 1.0])
    for _ in range(2):
        assert compiled.solve() == "optimal"
        assert compiled.last_solver == "osqp" and not compiled._stalled
        np.testing.assert_allclose(x.value, (0.5, -0.5), atol=1e-4)
