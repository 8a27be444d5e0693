"""The quadratic approximation (4.37) of problem (4.10), written once in CVXPY with Parameters.

Variables are the stacked states s_z = [z_(1), …, z_(N)] (4.27), z = (q, q̇), and the inputs
u_(0), …, u_(N−1) (joint accelerations). Everything that changes between replans is a
``cvxpy.Parameter`` so the problem is DPP: CVXPY canonicalises it once and every replan only
re-applies parameters before OSQP is called again, warm-started.

Safety rows are stored per horizon step: step k has ``capacity`` rows G_k z_(k) ≤ h_k, the
linearised (4.20a)/(4.20b) written as m_kjiᵀ z_(k) ≤ S_a − c_kji + m_kjiᵀ z_k^0. The full QP has
capacity = 2 N_e N_o (every pair, both inequalities); QPS (section 4.6) keeps a smaller capacity and
fills unused rows with an inactive padding row (0 ≤ 1), so a varying selection keeps one shape.
"""

from __future__ import annotations

from dataclasses import dataclass

import cvxpy as cp
import numpy as np

PAD_RHS = 1.0  # padding rows read 0·z ≤ 1: always satisfied, never active


def discrete_model(n: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """A_d and B_d of the discretised double integrator (4.7)–(4.9)."""
    eye = np.eye(n)
    A = np.block([[eye, dt * eye], [np.zeros((n, n)), eye]])
    B = np.vstack([0.5 * dt**2 * eye, dt * eye])
    return A, B


@dataclass(frozen=True)
class QPWeights:
    """Objective weights of (4.10a)/(4.11): k_p, k_pns (orientation), k_u (jerk)."""

    k_p: float
    k_pns: float
    k_u: float


class QPProblem:
    """Problem (4.37) for a robot with n joints in an m-dimensional task space.

    Args:
        n: number of joints N_j.
        m: task-space dimension.
        N: planning horizon.
        dt: control period Δt.
        capacity: safety rows per horizon step.
        weights: objective weights (fixed at build time: changing them rebuilds the problem).
    """

    def __init__(
        self, *, n: int, m: int, N: int, dt: float, capacity: int, weights: QPWeights
    ) -> None:
        self.n, self.m, self.N, self.dt, self.capacity = n, m, N, dt, capacity
        self.weights = weights
        A, B = discrete_model(n, dt)
        self.z = cp.Variable((N, 2 * n), name="z")
        self.u = cp.Variable((N, n), name="u")
        p = {
            "z0": cp.Parameter(2 * n, name="z0"),
            "u_prev": cp.Parameter(n, name="u_prev"),
            "a_pe": cp.Parameter(m, name="a_pe"),
            "B_pe": cp.Parameter((m, (N - 1) * n), name="B_pe"),
            "z_lo": cp.Parameter((N, 2 * n), name="z_lo"),
            "z_hi": cp.Parameter((N, 2 * n), name="z_hi"),
            "u_lo": cp.Parameter(n, name="u_lo"),
            "u_hi": cp.Parameter(n, name="u_hi"),
            "G": cp.Parameter((N * capacity, 2 * n), name="G"),
            "h": cp.Parameter(N * capacity, name="h"),
        }
        orientation = weights.k_pns > 0
        if orientation:
            for key in ("a_pn", "a_ps"):
                p[key] = cp.Parameter(m, name=key)
            for key in ("B_pn", "B_ps"):
                p[key] = cp.Parameter((m, (N - 1) * n), name=key)
        self.params = p

        z, u = self.z, self.u
        qd_mid = cp.reshape(z[: N - 1, n:], ((N - 1) * n,), order="C")  # q̇_(1) … q̇_(N−1)
        e_p = p["a_pe"] + dt * (p["B_pe"] @ qd_mid)  # (4.24)
        cost = weights.k_p * cp.sum_squares(e_p)  # (4.28)
        if orientation:
            e_n = p["a_pn"] - p["a_pe"] + dt * ((p["B_pn"] - p["B_pe"]) @ qd_mid)  # (4.31)
            e_s = p["a_ps"] - p["a_pe"] + dt * ((p["B_ps"] - p["B_pe"]) @ qd_mid)  # (4.32)
            cost += weights.k_p * weights.k_pns * (cp.sum_squares(e_n) + cp.sum_squares(e_s))
        jerk = cp.sum_squares(u[0] - p["u_prev"]) + cp.sum_squares(u[1:] - u[:-1])  # (4.12)
        cost += weights.k_u * jerk

        # Row r of the stacked safety block belongs to step r // capacity.
        step_of_row = np.repeat(np.arange(N), capacity)
        select = np.zeros((N * capacity, N))
        select[np.arange(N * capacity), step_of_row] = 1.0
        # (G ∘ (S z)) summed over columns = row-wise m_kjiᵀ z_(k): DPP (parameter ∘ affine).
        g_z = cp.sum(cp.multiply(p["G"], select @ z), axis=1)
        constraints = [
            z[0] == A @ p["z0"] + B @ u[0],  # (4.10b), k = 0
            z[1:] == z[:-1] @ A.T + u[1:] @ B.T,  # (4.10b), k = 1 … N−1
            z >= p["z_lo"],  # (4.39)
            z <= p["z_hi"],  # (4.40)
            u >= np.ones((N, 1)) @ cp.reshape(p["u_lo"], (1, n), order="C"),  # (4.10d)
            u <= np.ones((N, 1)) @ cp.reshape(p["u_hi"], (1, n), order="C"),
            g_z <= p["h"],  # (4.20)
        ]
        self.problem = cp.Problem(cp.Minimize(cost), constraints)
        self.safety_constraint = constraints[-1]
        assert self.problem.is_dpp()

    @property
    def n_variables(self) -> int:
        """3 N N_j (Table 4.1)."""
        return 3 * self.N * self.n

    @property
    def n_equalities(self) -> int:
        """2 N N_j (Table 4.1)."""
        return 2 * self.N * self.n

    def solve(self, **osqp_options: float | int | bool) -> str:
        """Solve with OSQP, warm-started from the previous solution; returns CVXPY's status."""
        opts = {"eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 20000, "polish": True}
        opts.update(osqp_options)
        try:
            self.problem.solve(solver=cp.OSQP, warm_start=True, ignore_dpp=False, **opts)
        except cp.error.SolverError:
            return "solver_error"
        return str(self.problem.status)

    def slacks(self) -> np.ndarray:
        """Slack y_h = h − G z of every safety row (4.41), shape (N, capacity)."""
        g = self.params["G"].value
        z = self.z.value
        rows = np.einsum("nrc,nc->nr", g.reshape(self.N, self.capacity, -1), z)
        return self.params["h"].value.reshape(self.N, self.capacity) - rows
