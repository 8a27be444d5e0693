"""Long-horizon forms of the QP (planner.optimization.problem): the banded running sums, the soft
tail and the time-shifted warm start, each against the plain problem or a brute-force index."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from planner.optimization.blocks import TAIL_PENALTY, _shift_block
from planner.optimization.problem import QPProblem, QPWeights

W = QPWeights(k_p=40.0, k_pns=0.04, k_u=0.0025, k_v=0.5)
N, n, m, CAP, Q_ONLY = 10, 3, 3, 4, 2


def _problem(seed: int = 0, **kwargs: object) -> QPProblem:
    """A small QP with random (seeded) objective data, loose bounds and random safety rows."""
    rng = np.random.default_rng(seed)
    qp = QPProblem(n=n, m=m, N=N, dt=0.01, capacity=CAP, weights=W, q_only=Q_ONLY, **kwargs)
    for param in qp.params.values():
        param.value = 0.3 * rng.normal(size=param.shape)
    qp.params["z0"].value = np.zeros(2 * n)  # z = 0 satisfies every row: feasible
    qp.params["z_lo"].value = -np.ones((N, 2 * n))
    qp.params["z_hi"].value = np.ones((N, 2 * n))
    qp.params["u_lo"].value = -30.0 * np.ones(n)
    qp.params["u_hi"].value = 30.0 * np.ones(n)
    G = rng.normal(size=(N, CAP, 2 * n))
    G[:, :Q_ONLY, n:] = 0.0
    G /= np.linalg.norm(G, axis=-1, keepdims=True)
    qp.set_safety_rows(G, np.full((N, CAP), 0.05), np.zeros((N, CAP)))
    return qp


def _solve(qp: QPProblem) -> str:
    qp.problem.solve(solver=cp.CLARABEL, tol_feas=1e-10, tol_gap_abs=1e-10, tol_gap_rel=1e-10)
    return str(qp.problem.status)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_banded_running_sums_are_the_same_problem(seed: int) -> None:
    dense, banded = _problem(seed, banded=False), _problem(seed, banded=True)
    assert not dense.banded and banded.banded
    assert _solve(dense) == _solve(banded) == "optimal"
    np.testing.assert_allclose(banded.u.value, dense.u.value, atol=1e-5)
    np.testing.assert_allclose(banded.z.value, dense.z.value, atol=1e-7)
    assert banded.problem.value == pytest.approx(dense.problem.value, rel=1e-7, abs=1e-7)
    # no row of the banded problem spans the horizon (the dense one has J_p's rows)
    for qp, widest in ((dense, (N - 1) * n), (banded, 2 * n + 2)):
        qp.compile()
        _, _, A, _, _ = qp._compiled.problem_data()
        row_nnz = np.diff(A.tocsr().indptr)
        assert (row_nnz.max() >= widest) if qp is dense else (row_nnz.max() <= 4 * n + 2)


def test_soft_tail_keeps_a_feasible_tail_and_survives_an_infeasible_one() -> None:
    hard = _problem(5)
    soft = _problem(5, hard_steps=6)
    assert soft.hard_steps == 6 and soft.tail_cost is not None and hard.tail_cost is None
    # a feasible tail: the exact penalty leaves the optimum of the all-hard problem
    assert _solve(hard) == _solve(soft) == "optimal"
    np.testing.assert_allclose(soft.u.value, hard.u.value, atol=1e-5)
    np.testing.assert_allclose(soft.tail_cost.value, 0.0, atol=1e-6)
    # an infeasible row at step 8 (0·z ≤ −0.2): the all-hard QP has no solution, the soft tail
    # pays exactly for the violation on that step alone and keeps every hard row
    G = soft.safety_matrix()
    h = np.full((N, CAP), 0.05)
    G[8, 0] = 0.0
    h[8, 0] = -0.2
    for qp in (hard, soft):
        qp.set_safety_rows(G, h, np.zeros((N, CAP)))
    assert _solve(hard) == "infeasible"
    assert _solve(soft) == "optimal"
    tau = soft.tail_cost.value / TAIL_PENALTY  # τ_k for k = 6 … N−1
    assert tau[8 - 6] == pytest.approx(0.2, abs=1e-6)
    np.testing.assert_allclose(np.delete(tau, 8 - 6), 0.0, atol=1e-6)
    z = soft.z.value
    Gz = np.einsum("krc,kc->kr", G, z)
    assert np.all(Gz[:6] <= h[:6] + 1e-7)  # the hard steps hold exactly
    all_hard = QPProblem(n=n, m=m, N=N, dt=0.01, capacity=CAP, weights=W, hard_steps=99)
    assert all_hard.hard_steps == N and all_hard.tail_cost is None  # ≥ N: all hard


@pytest.mark.parametrize("order", ["C", "F"])
def test_shift_block_against_brute_force(order: str) -> None:
    steps, inner, shift = 7, 3, 2
    values = np.arange(steps * inner, dtype=float).reshape((steps, inner)) * 10.0
    flat = values.reshape(-1, order=order)
    moved = flat[_shift_block(steps, inner, order, shift)].reshape((steps, inner), order=order)
    for k in range(steps):
        np.testing.assert_array_equal(moved[k], values[min(k + shift, steps - 1)])


def test_shift_warm_start_moves_primal_and_duals_by_steps() -> None:
    qp = _problem(3, hard_steps=6)
    h = np.full((N, CAP), 0.05)
    G = qp.safety_matrix()
    h[6:] -= 0.3  # the soft tail's rows violated: active, with non-zero duals
    qp.set_safety_rows(G, h, np.zeros((N, CAP)))
    assert qp.solve() in ("optimal", "optimal_inaccurate")
    c = qp._compiled
    x, y = c._x_last.copy(), c._y_last.copy()
    qp.shift_warm_start(3)
    x2, y2 = c._x_last, c._y_last
    old, new = c.prog.split_solution(x), c.prog.split_solution(x2)
    k = np.minimum(np.arange(N) + 3, N - 1)
    np.testing.assert_array_equal(new[qp.z.id], old[qp.z.id][k])
    w_old, w_new = old[qp.w_flat.id].reshape(N, n), new[qp.w_flat.id].reshape(N, n)
    np.testing.assert_array_equal(w_new, w_old[k])
    np.testing.assert_array_equal(new[qp.relax_cost.id], old[qp.relax_cost.id][k])
    # the safety rows are OSQP's last rows, step-major: their duals move with their step
    Y, Y2 = y[-N * CAP :].reshape(N, CAP), y2[-N * CAP :].reshape(N, CAP)
    assert np.abs(Y).max() > 0
    np.testing.assert_array_equal(Y2, Y[k])
    assert c._pending is not None  # the next OSQP solve starts from it
    assert qp.solve() in ("optimal", "optimal_inaccurate")


def test_an_inaccurate_infeasibility_certificate_goes_to_the_backup(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """OSQP's "primal infeasible inaccurate" is checked by Clarabel (a feasible QP: solved);
    an accurate certificate is still trusted."""
    from planner.optimization.backend import CompiledOSQP

    qp = _problem(4)
    qp.compile()
    reference = _problem(4)
    assert _solve(reference) == "optimal"
    for osqp_status, expected in (
        ("infeasible_inaccurate", "optimal"),
        ("infeasible", "infeasible"),
    ):
        qp.reset()
        monkeypatch.setattr(CompiledOSQP, "_osqp", lambda self, *a, s=osqp_status: (s, None))
        assert qp.solve() == expected
        if expected == "optimal":
            assert qp._compiled.backup_solves == 1
            np.testing.assert_allclose(qp.z.value, reference.z.value, atol=1e-5)  # u = w/Δt: ×100
        else:
            assert qp._compiled.backup_solves == 0 and qp.u.value is None
