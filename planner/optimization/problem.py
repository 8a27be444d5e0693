"""The quadratic approximation (4.37) of problem (4.10), written once in CVXPY with Parameters.

Variables are the stacked states s_z = [z_(1), …, z_(N)] (4.27), z = (q, q̇), and the inputs
u_(0), …, u_(N−1) (joint accelerations). Everything that changes between replans is a
``cvxpy.Parameter`` so the problem is DPP: CVXPY canonicalises it once and every replan only
re-applies parameters before OSQP is called again, warm-started.

Safety rows are stored per horizon step: step k has ``capacity`` rows G_k z_(k) ≤ h_k, the
linearised (4.20a)/(4.20b) written as m_kjiᵀ z_(k) ≤ S_a − c_kji + m_kjiᵀ z_k^0. The full QP has
capacity = 2 N_e N_o (every pair, both inequalities); QPS (section 4.6) keeps a smaller capacity and
fills unused rows with an inactive padding row (0 ≤ 1), so a varying selection keeps one shape.

A solve that OSQP does not converge within its iteration budget is finished by Clarabel, an
interior-point solver, on the same problem data (the base :class:`QPSolving`, through
:class:`planner.optimization.backend.CompiledOSQP`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from planner.optimization.blocks import _difference_gram, _running_sum, _soft_tail, discrete_model
from planner.optimization.solving import QPSolving

PAD_RHS = 1.0  # padding rows read 0·z ≤ 1: always satisfied, never active
RELAX_PENALTY = 1e3  # price of giving up a whole step's back-off
RELAX_SCALE = float(np.sqrt(RELAX_PENALTY))  # the solver's variable is RELAX_SCALE·ρ_k
# price per unit of violated look-ahead row (rows normalised by their gradient: ≈ rad of q_(N))
LOOKAHEAD_PENALTY = 1e3


@dataclass(frozen=True)
class QPWeights:
    """Objective weights of (4.10a)/(4.11): k_p, k_pns (orientation), k_u (jerk).

    ``k_v`` weights an extra terminal term k_v‖q̇_(N)‖² that is not in (4.10a): without it
    nothing asks a redundant arm (7 joints, 6 task coordinates) to stop moving in the null
    space once the end-effector is at its goal. 0 gives the dissertation's objective.
    """

    k_p: float
    k_pns: float
    k_u: float
    k_v: float = 0.0
    #: k_q‖q_(N) − q_goal‖², the joint-space attraction to the scenario's goal configuration
    #: (not in (4.10a)): 0 (absent) unless the planner finds the task-space error stalled
    #: (:meth:`planner.optimization.decision.DecisionMaker.attract_joint_goal`).
    k_q: float = 0.0


def _objective(
    p: dict[str, cp.Parameter],
    z: cp.Variable,
    w: cp.Expression,
    w_flat: cp.Variable,
    weights: QPWeights,
    dt: float,
    band: list[tuple[cp.Constraint, cp.Constraint, cp.Variable]] | None,
) -> cp.Expression:
    """The objective of (4.37) on the states z (N, 2n) and the velocity increments w (N, n),
    w_flat = vec(w): the position error (4.28), with k_pns > 0 the orientation errors
    (4.31)/(4.32), the jerk (4.12) and the terms k_v, k_q of :class:`QPWeights` (k_q adds the
    parameter ``q_goal`` to ``p``).

    ``band``: the sums Σ_k J_k q̇_(k) of (4.24), (4.31), (4.32) as running sums whose rows are
    appended to it (:func:`_running_sum`); None: one dense row each over the whole horizon.
    """
    N, n = w.shape
    orientation = weights.k_pns > 0
    if band is not None:  # the same sums as running sums, one step per row (_running_sum)
        e_p = _running_sum(p["a_pe"], p["B_pe"], z, n, dt, band)
    else:
        qd_mid = cp.reshape(z[: N - 1, n:], ((N - 1) * n,), order="C")  # q̇_(1) … q̇_(N−1)
        e_p = p["a_pe"] + dt * (p["B_pe"] @ qd_mid)  # (4.24)
    cost = weights.k_p * cp.sum_squares(e_p)  # (4.28)
    if orientation:
        a_n, B_n = p["a_pn"] - p["a_pe"], p["B_pn"] - p["B_pe"]
        a_s, B_s = p["a_ps"] - p["a_pe"], p["B_ps"] - p["B_pe"]
        if band is not None:
            e_n = _running_sum(a_n, B_n, z, n, dt, band)
            e_s = _running_sum(a_s, B_s, z, n, dt, band)
        else:
            e_n = a_n + dt * (B_n @ qd_mid)  # (4.31)
            e_s = a_s + dt * (B_s @ qd_mid)  # (4.32)
        cost += weights.k_p * weights.k_pns * (cp.sum_squares(e_n) + cp.sum_squares(e_s))
    # (4.12) with u = w / Δt: Σ_k ‖w_(k) − w_(k−1)‖², w_(−1) = Δt u_(−1). Written as one
    # constant quadratic form on vec(w) (plus the u_(−1) cross term, linear in w and in the
    # parameter) so that CVXPY puts it straight into OSQP's P: as sum_squares of the
    # differences it adds an auxiliary variable and an equality row per entry (84 of each
    # on the ITRI arm), every ADMM iteration and every interior-point factorisation larger.
    jerk = cp.quad_form(w_flat, _difference_gram(N, n)) - 2 * dt * (p["u_prev"] @ w[0])
    cost += (weights.k_u / dt**2) * jerk  # + the constant ‖Δt u_(−1)‖², left out
    if weights.k_v > 0:
        cost += weights.k_v * cp.sum_squares(z[N - 1, n:])
    if weights.k_q > 0:
        p["q_goal"] = cp.Parameter(n, name="q_goal")
        cost += weights.k_q * cp.sum_squares(z[N - 1, :n] - p["q_goal"])
    return cost


class QPProblem(QPSolving):
    """Problem (4.37) for a robot with n joints in an m-dimensional task space, solved through
    its base :class:`QPSolving`.

    Args:
        n: number of joints N_j.
        m: task-space dimension.
        N: planning horizon.
        dt: control period Δt.
        capacity: safety rows per horizon step.
        q_only: how many of them (the first ones of each step) act on q alone: the distance
            rows, whose q̇ coefficients are zero. They are given no q̇ columns at all, which
            keeps their exact zeros out of OSQP's matrix (a fifth of its entries on the ITRI
            arm's full QP, and as much of every ADMM iteration).
        weights: objective weights (fixed at build time: changing them rebuilds the problem).
        soft_penalty: if given, the safety rows become G z ≤ h + σ, σ ≥ 0 with the exact L1
            penalty ``soft_penalty``·Σσ: the problem is always feasible and its solution
            violates the rows as little as it can (the evasive fallback when (4.37) has none).
        lookahead_rows: rows G_T q_(N) ≤ h_T + σ_T on the last planned position, soft with the
            L1 price LOOKAHEAD_PENALTY·Σσ_T (planner.optimization.decision: the distance the robot,
            parked there, would keep from the agents extrapolated past the horizon). 0: none.
        hard_steps: the safety rows of the first ``hard_steps`` steps are hard; those of every
            later step k read G_k z_(k) ≤ h_k + τ_k with one slack τ_k ≥ 0 per step at the L1
            price TAIL_PENALTY·τ_k (:data:`TAIL_PENALTY`). ``None`` (or ≥ N): all hard, the
            problem of (4.37) itself.
        banded: write the sums Σ_k J_k q̇_(k) of (4.24), (4.31), (4.32) as running sums, one
            equality row per step (:func:`_running_sum`), instead of one dense row over the
            whole horizon: the same problem, its KKT matrix banded in time. Off by default:
            on itri_hrc at N = 48 its extra variables and rows made the Clarabel backups
            slower (89 against 47 ms CPU per replan) and at N = 24 OSQP needed fewer iterations
            (206 against 267) for the same CPU time (docs/scaling.md).
        jerk_bound: |u_(k) − u_(k−1)| ≤ jerk_bound·Δt for every joint and step, u_(−1) the
            input applied last (rad/s³); None: no bound (the dissertation's problem, which only
            penalises jerk). The evasive soft QP takes it: its L1 violation penalty outweighs the
            jerk cost, and unbounded its solutions switch between the acceleration limits.
    """

    def __init__(
        self,
        *,
        n: int,
        m: int,
        N: int,
        dt: float,
        capacity: int,
        weights: QPWeights,
        soft_penalty: float | None = None,
        q_only: int = 0,
        lookahead_rows: int = 0,
        hard_steps: int | None = None,
        banded: bool = False,
        jerk_bound: float | None = None,
    ) -> None:
        if not 0 <= q_only <= capacity:
            raise ValueError(f"q_only = {q_only} must lie in [0, capacity = {capacity}]")
        self.n, self.m, self.N, self.dt, self.capacity = n, m, N, dt, capacity
        self.q_only = q_only
        self.hard_steps = N if hard_steps is None else max(0, min(int(hard_steps), N))
        self.weights = weights
        A, B = discrete_model(n, dt)
        Bw = B / dt  # z_(k+1) = A_d z_(k) + (B_d / Δt) w_(k)
        self.z = cp.Variable((N, 2 * n), name="z")
        # The inputs are carried as velocity increments w_(k) = Δt u_(k) (rad/s, the scale of
        # q̇): the same problem, far better conditioned for OSQP than accelerations whose
        # dynamics coefficients are Δt²/2 = 5e-5. ``u`` is the expression w / Δt.
        # one flat variable (row-major: w_(0), w_(1), …) so that the jerk term is a quadratic
        # form on a variable itself, which CVXPY hands to OSQP's P without auxiliary rows
        self.w_flat = cp.Variable(N * n, name="w")
        self.w = cp.reshape(self.w_flat, (N, n), order="C")
        self.u = self.w / dt
        p = {
            "z0": cp.Parameter(2 * n, name="z0"),
            "u_prev": cp.Parameter(n, name="u_prev"),
            "a_pe": cp.Parameter(m, name="a_pe"),
            "B_pe": cp.Parameter((m, (N - 1) * n), name="B_pe"),
            "z_lo": cp.Parameter((N, 2 * n), name="z_lo"),
            "z_hi": cp.Parameter((N, 2 * n), name="z_hi"),
            "u_lo": cp.Parameter(n, name="u_lo"),
            "u_hi": cp.Parameter(n, name="u_hi"),
            "h": cp.Parameter(N * capacity, name="h"),
        }
        orientation = weights.k_pns > 0
        if orientation:
            for key in ("a_pn", "a_ps"):
                p[key] = cp.Parameter(m, name=key)
            for key in ("B_pn", "B_ps"):
                p[key] = cp.Parameter((m, (N - 1) * n), name=key)
        self.params = p

        z, w = self.z, self.w
        self.banded = bool(banded)
        band: list[tuple[cp.Constraint, cp.Constraint, cp.Variable]] = []
        cost = _objective(p, z, w, self.w_flat, weights, dt, band if self.banded else None)

        # Parameter blocks per step (fast to canonicalise): G_k z_(k) = [Gq_k q_(k); Gz_k z_(k)]
        # with Gq_k (q_only × n) for the rows on q alone and Gz_k ((capacity − q_only) × 2n).
        self.Gq = [cp.Parameter((q_only, n), name=f"Gq{k}") for k in range(N)] if q_only else []
        rest = capacity - q_only
        self.Gz = [cp.Parameter((rest, 2 * n), name=f"Gz{k}") for k in range(N)] if rest else []
        blocks = []
        for k in range(N):
            if q_only:
                blocks.append(self.Gq[k] @ z[k, :n])
            if rest:
                blocks.append(self.Gz[k] @ z[k])
        g_z: cp.Expression = cp.hstack(blocks)
        # Relaxable back-off: row r of step k may give up ρ_k ∈ [0, 1] of its back-off
        # b_kr (a parameter, 0 on rows without one) at the price RELAX_PENALTY·ρ_k: the rows
        # themselves stay hard, only the safety margin inside them is soft.
        self.backoff = [cp.Parameter(capacity, name=f"b{k}") for k in range(N)]
        # The solver's variable is π_k = RELAX_SCALE·ρ_k ∈ [0, RELAX_SCALE] at the price
        # RELAX_PENALTY/RELAX_SCALE (= RELAX_SCALE): the same problem, but cost and variable of
        # the scale of the rest instead of a cost of 1e3, by which OSQP's cost scaling would
        # divide the whole objective (measured on ITRI HRC QP replans: about 180 instead of 494
        # ADMM iterations per solve on average).
        self.relax_cost = cp.Variable(N, name="relax_cost")
        self.relax = self.relax_cost / RELAX_SCALE
        g_z = g_z - cp.hstack([self.backoff[k] * self.relax[k] for k in range(N)])
        self.tail_cost: cp.Variable | None = None
        if self.hard_steps < N:
            g_z, tail_cost = _soft_tail(g_z, N, capacity, self.hard_steps)
            self.tail_cost = tail_cost
            cost += cp.sum(tail_cost)
        cost += (RELAX_PENALTY / RELAX_SCALE) * cp.sum(self.relax_cost)
        constraints = [
            z[0] == A @ p["z0"] + Bw @ w[0],  # (4.10b), k = 0
            z[1:] == z[:-1] @ A.T + w[1:] @ Bw.T,  # (4.10b), k = 1 … N−1
            z >= p["z_lo"],  # (4.39)
            z <= p["z_hi"],  # (4.40)
            w >= dt * (np.ones((N, 1)) @ cp.reshape(p["u_lo"], (1, n), order="C")),  # (4.10d)
            w <= dt * (np.ones((N, 1)) @ cp.reshape(p["u_hi"], (1, n), order="C")),
            self.relax_cost >= 0,
            self.relax_cost <= RELAX_SCALE,
        ]
        for band_first, band_rest, _ in band:
            constraints += [band_first, band_rest]
        jerk_rows: list[cp.Constraint] = []
        if jerk_bound is not None:  # |w_(k) − w_(k−1)| ≤ Δt²·J, w_(−1) = Δt u_(−1)
            step = dt * dt * float(jerk_bound)
            w_last = cp.reshape(dt * p["u_prev"], (1, n), order="C")
            w_before = cp.vstack([w_last, w[:-1]]) if N > 1 else w_last
            dw = w - w_before  # (N, n): Δt² times the jerk of each step
            jerk_rows = [dw <= step, dw >= -step]
            constraints += jerk_rows
        if self.tail_cost is not None:
            constraints.append(self.tail_cost >= 0)
        if lookahead_rows:
            p["G_T"] = cp.Parameter((lookahead_rows, n), name="G_T")
            p["h_T"] = cp.Parameter(lookahead_rows, name="h_T")
            # σ_T = σ_T,cost / LOOKAHEAD_PENALTY, its cost at unit price (as for ρ above)
            sigma_t = cp.Variable(lookahead_rows, name="lookahead_cost")
            constraints += [
                p["G_T"] @ z[N - 1, :n] <= p["h_T"] + sigma_t / LOOKAHEAD_PENALTY,
                sigma_t >= 0,
            ]
            cost += cp.sum(sigma_t)
        if soft_penalty is None:
            constraints.append(g_z <= p["h"])  # (4.20)
        else:
            # violation σ = σ_cost / soft_penalty, its cost at unit price (as for ρ above)
            sigma_cost = cp.Variable(N * capacity, name="sigma_cost")
            constraints += [g_z <= p["h"] + sigma_cost / soft_penalty, sigma_cost >= 0]
            cost += cp.sum(sigma_cost)
        self.problem = cp.Problem(cp.Minimize(cost), constraints)
        self._compiled = None
        self.safety_constraint = constraints[-1]
        assert self.problem.is_dpp()
        # How each variable and constraint is laid out in time (:meth:`shift_warm_start`): id ->
        # (steps, entries per step, flattening order); ids not listed do not move.
        self._time_layout = {
            self.z.id: (N, 2 * n, "F"),  # CVXPY flattens matrices column-major
            self.w_flat.id: (N, n, "C"),
            self.relax_cost.id: (N, 1, "C"),
            constraints[1].id: (N - 1, 2 * n, "F"),  # dynamics k = 1 … N−1
            **{c.id: (N, c.shape[1], "F") for c in constraints[2:6]},  # state / input bounds
            **{c.id: (N, 1, "C") for c in constraints[6:8]},  # 0 ≤ ρ ≤ 1
        }
        for con in jerk_rows:  # row k bounds u_(k) − u_(k−1)
            self._time_layout[con.id] = (N, n, "F")
        for _, band_rest, running in band:  # running sums: S_(k) on rows k = 1 … N−2
            self._time_layout[band_rest.id] = (N - 2, band_rest.shape[1], "F")
            self._time_layout[running.id] = (N - 1, running.shape[1], "F")
        for con in constraints[8 + 2 * len(band) + len(jerk_rows) :]:  # tail, look-ahead, σ
            if con.size == N * capacity:
                self._time_layout[con.id] = (N, capacity, "C")
            elif self.tail_cost is not None and con.size == N - self.hard_steps:
                self._time_layout[con.id] = (N - self.hard_steps, 1, "C")
        if self.tail_cost is not None:
            self._time_layout[self.tail_cost.id] = (N - self.hard_steps, 1, "C")
        if soft_penalty is not None:
            self._time_layout[sigma_cost.id] = (N, capacity, "C")
        self._shift_index = {}

    @property
    def safety_params(self) -> list[cp.Parameter]:
        """Every parameter of the safety block (G and back-off), in a fixed order."""
        return self.Gq + self.Gz + self.backoff

    def safety_matrix(self) -> np.ndarray:
        """G (N, capacity, 2n) as last written (zero q̇ columns for the q-only rows)."""
        n, nq = self.n, self.q_only
        G = np.zeros((self.N, self.capacity, 2 * n))
        for k in range(self.N):
            if nq:
                G[k, :nq, :n] = self.Gq[k].value
            if self.Gz:
                G[k, nq:] = self.Gz[k].value
        return G

    @property
    def n_variables(self) -> int:
        """3 N N_j (Table 4.1)."""
        return 3 * self.N * self.n

    @property
    def n_equalities(self) -> int:
        """2 N N_j (Table 4.1)."""
        return 2 * self.N * self.n

    def set_lookahead_rows(self, G: np.ndarray, h: np.ndarray) -> None:
        """Write the look-ahead block G_T (lookahead_rows, n), h_T (lookahead_rows,)."""
        self.params["G_T"].save_value(np.ascontiguousarray(G, dtype=float))
        self.params["h_T"].save_value(np.ascontiguousarray(h, dtype=float))

    def set_safety_rows(
        self, G: np.ndarray, h: np.ndarray, backoff: np.ndarray | None = None
    ) -> None:
        """Write the safety block: G (N, capacity, 2n), h (N, capacity) and the relaxable
        back-off already subtracted from h, (N, capacity) (default 0)."""
        # save_value skips CVXPY's per-assignment validation (shapes are fixed by construction).
        n, nq = self.n, self.q_only
        if nq and np.any(G[:, :nq, n:]):
            raise ValueError("the first q_only rows of each step must have zero q̇ coefficients")
        for k, param in enumerate(self.Gq):
            param.save_value(np.ascontiguousarray(G[k, :nq, :n], dtype=float))
        for k, param in enumerate(self.Gz):
            param.save_value(np.ascontiguousarray(G[k, nq:], dtype=float))
        self.params["h"].save_value(np.asarray(h, dtype=float).reshape(-1))
        b = np.zeros(h.shape) if backoff is None else backoff
        for k, param in enumerate(self.backoff):
            param.save_value(np.asarray(b[k], dtype=float))
