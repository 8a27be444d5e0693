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
interior-point solver, on the same problem data (:class:`CompiledOSQP`).
"""

from __future__ import annotations

import math
import signal
import time
import warnings
from dataclasses import dataclass
from typing import Literal

import clarabel
import cvxpy as cp
import numpy as np
import osqp
import scipy.sparse as sp

Order = Literal["C", "F"]  # how a block of steps × entries is flattened

PAD_RHS = 1.0  # padding rows read 0·z ≤ 1: always satisfied, never active
RELAX_PENALTY = 1e3  # price of giving up a whole step's back-off
RELAX_SCALE = float(np.sqrt(RELAX_PENALTY))  # the solver's variable is RELAX_SCALE·ρ_k
# price per unit of violated look-ahead row (rows normalised by their gradient: ≈ rad of q_(N))
LOOKAHEAD_PENALTY = 1e3
# Soft tail of a long horizon (QPProblem(hard_steps=K) with K < N): every safety row of a step
# k ≥ K may be violated by that step's τ_k ≥ 0 at the L1 price TAIL_PENALTY·τ_k (rows normalised:
# τ ≈ rad). The price is that of the look-ahead rows: large against the objective, so an
# optimum keeps the tail whenever the hard steps allow it (an exact penalty), but a prediction
# that makes the far end infeasible no longer makes the whole QP infeasible (docs/scaling.md).
TAIL_PENALTY = 1e3
# Horizons longer than this are warm-started shifted by T_c (QPProblem.shift_warm_start, called
# by planner.optimization.decision): the shipped horizons (12, 16) solve exactly as before.
LONG_HORIZON = 16
# ADMM tolerances with polishing (which recovers the exact active-set solution when it succeeds);
# every plan is verified on the true SI and the bounds afterwards anyway
# (planner.optimization.decision). Measured over the 16 runs of the scenario matrix (4 scenarios x
# QP/QPS x candidates 1/2), with the relax variable at unit cost scale: 1e-5 and 1e-4 gave the same
# outcomes at about half the ADMM iterations for 1e-4 (ITRI HRC QP: 106 instead of 202 per solve on
# average).
#
# ``max_iter`` is an iteration budget, not a convergence criterion: OSQP either converges within
# a few hundred warm-started iterations or stalls for thousands on problems whose active rows are
# nearly parallel (a master robot sweeping across the arm). Those stalls used to run to 10 000
# iterations (~0.1 s on the two-link robot), return an unconverged iterate and send the robot
# into its brake fallback although the QP was feasible. Past the budget the same problem data go
# to Clarabel (an interior-point solver, shipped with CVXPY), whose 10-20 iterations do not
# depend on the conditioning of the active set: see :meth:`CompiledOSQP.solve`. One Clarabel
# solve (without iterative refinement, CLARABEL_REFINEMENT) costs about 130-210 ADMM iterations
# (medians on captured QPs: 126 two_link_rrc, 136 two_link_hrc, 209 itri_rrc), so a solve that
# runs out of the budget of 300 costs about two to three interior-point solves; it happens about
# once per contact phase, which Clarabel then solves to its end (ACTIVE_DUAL). Over the 16 runs
# of the scenario matrix budgets of 200, 300 and 1000 gave the same goals and max SI.
OSQP_SETTINGS: dict[str, float | int | bool] = {
    "eps_abs": 1e-4,
    "eps_rel": 1e-4,
    "max_iter": 300,
    "polishing": True,
    # OSQP 1.x also waits for a small duality gap before it stops (check_dualgap, on by
    # default). Polishing and the verification of every plan make that test redundant; without
    # it the median ADMM iterations per replan about halve (two_link_hrc QP 412 -> 188, itri_hrc
    # QP 100 -> 50) with the same goals and max SI on the 8 candidate-1 runs of the matrix.
    "check_dualgap": False,
    # OSQP's default (0) derives the interval of its rho updates from its measured setup time
    # (adaptive_rho_fraction), so its iterates, and which QPs Clarabel gets, could depend on the
    # machine and its load. A fixed interval, one update per termination check, makes a solve
    # depend on its data alone; over the 16 runs of the scenario matrix the outcomes are the same.
    "adaptive_rho_interval": 25,
}
# Clarabel's own tolerances are 1e-8; 1e-7 on feasibility and gap is ample for a plan that is
# verified on the true SI and rolled out exactly afterwards, and saves a few IPM iterations.
CLARABEL_TOL = 1e-7
# Clarabel refines every KKT solve iteratively by default. On the QPs captured from the scenario
# runs (itri_rrc, two_link_rrc, two_link_hrc) the refinement took a third to two thirds of each
# Clarabel solve, with the same interior-point iterations and status without it and plans that
# differ by at most 7e-5 (rad, rad/s): its regularised KKT solves are accurate enough here.
CLARABEL_REFINEMENT = False
# Clarabel's Ruiz equilibration off: the rows are normalised already (planner.optimization.decision)
# and OSQP scales its own copy. Without refinement, on the same captured QPs (3 repetitions,
# interleaved) the interior-point iterations drop from 12 to 10 (median) and the solve time by 10-12
# % (itri_rrc 4.15 -> 3.66 ms, two_link_hrc 1.64 -> 1.45 ms), every solve still "Solved".
CLARABEL_EQUILIBRATION = False
# A stall lasts as long as the plan rides coupled rows (rows on more than one variable: the
# safety and look-ahead rows, not the bounds): while Clarabel's last solution has any of them
# active, the next solve goes straight to Clarabel; once none is active OSQP takes over again,
# warm-started from that solution. Measured on itri_rrc QP (588 solves, OSQP given its full
# budget every time): all 35 solves OSQP did not finish had 7 to 12 active coupled rows, while
# 400 of the 553 it finished had none; probing OSQP with 50 iterations during a stall instead
# failed 122 times in 123, each costing an update with refactorisation and the iterations.
ACTIVE_DUAL = 1e-6  # a row is active when its dual exceeds this (relative to the largest, ≥ 1)
# Clarabel's work grows with every coupled row (on itri_rrc QP the 216 safety rows are three
# quarters of each interior-point iteration) while a plan rides only a few of them. The backup
# therefore solves with the coupled rows whose slack at a reference point (OSQP's last iterate
# of this solve, else the last solution) is at most BACKUP_SLACK (rows are normalised by their
# gradient, so this is ≈ rad), checks every row it left out on the solution and, if any is
# violated by more than BACKUP_ROW_TOL, adds those and solves again; after BACKUP_ROUNDS
# selections it solves with all rows. A relaxation whose optimum satisfies all rows is optimal
# for the full problem, and an infeasible relaxation proves the full problem infeasible.
# Measured on 199 consecutive Clarabel QPs of itri_rrc QP (slack at the previous solution):
# 17 of 216 rows kept (median), one round each, 1.8 ms per backup with its setup against 4.6 ms
# for all rows, solutions within 1.1e-4 of the full problem's.
BACKUP_SLACK = 0.1
# Under a time limit (real-time replans) OSQP stops early enough to leave Clarabel the time of a
# backup: on itri_rrc a stalled OSQP spent its 300 iterations in about 7.5 of the 10 ms budget,
# and Clarabel then had no time left to finish the QP. The time kept is the last finished
# backup's duration (one cut short by its time limit can only raise it), before the first backup
# BACKUP_COST_ITERS times OSQP's last time per iteration (one Clarabel solve costs about 130-210
# ADMM iterations, see max_iter above). Every time-limited OSQP solve gives up that reserve, so
# more QPs go to Clarabel (itri_rrc QPS rt in the bench: 186 Clarabel solves against 107).
BACKUP_COST_ITERS = 200
MIN_OSQP_S = 1e-4  # OSQP's time limit is at least this, unless the solve's own is smaller
BACKUP_ROW_TOL = 1e-6
BACKUP_ROUNDS = 3


def _difference_gram(N: int, n: int) -> sp.csc_matrix:
    """DᵀD for the first differences of N stacked n-vectors with w_(−1) = 0: vec(w)ᵀ DᵀD vec(w)
    = ‖w_(0)‖² + Σ_(k≥1) ‖w_(k) − w_(k−1)‖² (row-major vec)."""
    D = sp.eye(N * n, format="csr") - sp.eye(N * n, k=-n, format="csr")
    return sp.csc_matrix(D.T @ D)


def discrete_model(n: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """A_d and B_d of the discretised double integrator (4.7)–(4.9)."""
    eye = np.eye(n)
    A = np.block([[eye, dt * eye], [np.zeros((n, n)), eye]])
    B = np.vstack([0.5 * dt**2 * eye, dt * eye])
    return A, B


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


def _soft_tail(
    g_z: cp.Expression, N: int, capacity: int, hard_steps: int
) -> tuple[cp.Expression, cp.Variable]:
    """g_z − τ on every row of the steps k ≥ hard_steps (one τ_k per step, shared by its rows):
    the soft tail of :class:`QPProblem`. The solver's variable is τ_cost = TAIL_PENALTY·τ at unit
    price (as for ρ and σ_T), entered through one constant sparse matrix (one entry per row)."""
    tail = N - hard_steps
    tail_cost = cp.Variable(tail, name="tail_cost")
    rows = np.arange(hard_steps * capacity, N * capacity)
    cols = np.repeat(np.arange(tail), capacity)
    E = sp.csc_matrix(
        (np.full(len(rows), 1.0 / TAIL_PENALTY), (rows, cols)), shape=(N * capacity, tail)
    )
    return g_z - E @ tail_cost, tail_cost


def _running_sum(
    a: cp.Expression,
    B: cp.Expression,
    z: cp.Variable,
    n: int,
    dt: float,
    band: list[tuple[cp.Constraint, cp.Constraint, cp.Variable]],
) -> cp.Expression:
    """a + Δt Σ_(k=1)^(N−1) B_k q̇_(k) (B = [B_1, …, B_(N−1)], (m, (N−1) n)) as the last entry
    of a running sum S_(k) = S_(k−1) + Δt B_k q̇_(k), S_(0) = a: a variable S (N−1, m) and
    equality rows that each touch one step. Appends (first row, other rows, S) to ``band``."""
    N = z.shape[0]
    m = a.shape[0]
    S = cp.Variable((N - 1, m), name="running_sum")
    terms = cp.vstack([B[:, k * n : (k + 1) * n] @ z[k, n:] for k in range(N - 1)])
    first = S[0] == a + dt * terms[0]
    rest = S[1:] == S[:-1] + dt * terms[1:]
    band.append((first, rest, S))
    return S[N - 2]


def _shift_block(steps: int, inner: int, order: Order, shift: int) -> np.ndarray:
    """For a block of ``steps`` × ``inner`` entries flattened in ``order`` ("C": step-major,
    "F": column-major), the old position of each new entry when step k takes the old step
    min(k + shift, steps − 1)."""
    k = np.minimum(np.arange(steps) + shift, steps - 1)
    old = np.arange(steps * inner).reshape((steps, inner), order=order)  # old[k, j]: position
    return old[k].reshape(-1, order=order)


class QPProblem:
    """Problem (4.37) for a robot with n joints in an m-dimensional task space.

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
        if self.banded:  # the same sums as running sums, one step per row (_running_sum)
            e_p = _running_sum(p["a_pe"], p["B_pe"], z, n, dt, band)
        else:
            qd_mid = cp.reshape(z[: N - 1, n:], ((N - 1) * n,), order="C")  # q̇_(1) … q̇_(N−1)
            e_p = p["a_pe"] + dt * (p["B_pe"] @ qd_mid)  # (4.24)
        cost = weights.k_p * cp.sum_squares(e_p)  # (4.28)
        if orientation:
            a_n, B_n = p["a_pn"] - p["a_pe"], p["B_pn"] - p["B_pe"]
            a_s, B_s = p["a_ps"] - p["a_pe"], p["B_ps"] - p["B_pe"]
            if self.banded:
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
        jerk = cp.quad_form(self.w_flat, _difference_gram(N, n)) - 2 * dt * (p["u_prev"] @ w[0])
        cost += (weights.k_u / dt**2) * jerk  # + the constant ‖Δt u_(−1)‖², left out
        if weights.k_v > 0:
            cost += weights.k_v * cp.sum_squares(z[N - 1, n:])
        if weights.k_q > 0:
            p["q_goal"] = cp.Parameter(n, name="q_goal")
            cost += weights.k_q * cp.sum_squares(z[N - 1, :n] - p["q_goal"])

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
        self._compiled: CompiledOSQP | None = None
        self.safety_constraint = constraints[-1]
        assert self.problem.is_dpp()
        # How each variable and constraint is laid out in time (:meth:`shift_warm_start`): id ->
        # (steps, entries per step, flattening order); ids not listed do not move.
        self._time_layout: dict[int, tuple[int, int, Order]] = {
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
        self._shift_index: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def shift_warm_start(self, steps: int) -> None:
        """Move the solver's warm start (its last primal and dual solution) ``steps`` steps
        earlier in time, the last step repeated: the next solve starts a new replan, T_c steps
        later, whose step k is the last one's step k + T_c (as for the linearisation point).

        A warm start from the unshifted solution is off by T_c steps everywhere; on a long
        horizon ADMM then needs many more iterations (docs/scaling.md).
        """
        if self._compiled is None or steps <= 0:
            return
        if steps not in self._shift_index:
            prog = self._compiled.prog
            ix = np.arange(prog.x.size)
            for var in self._compiled.variables:
                layout = self._time_layout.get(var.id)
                if layout is not None:
                    start = prog.var_id_to_col[var.id]
                    ix[start : start + var.size] = start + _shift_block(*layout, steps)
            iy = np.arange(self._compiled.n_rows)
            start = 0
            for con in prog.constraints:
                layout = self._time_layout.get(con.id)
                if layout is not None:
                    iy[start : start + con.size] = start + _shift_block(*layout, steps)
                start += con.size
            if start != self._compiled.n_rows:  # not OSQP's row order: leave the duals
                iy = np.arange(self._compiled.n_rows)
            self._shift_index[steps] = (ix, iy)
        self._compiled.shift(*self._shift_index[steps])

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

    def compile(self) -> None:
        """Canonicalise now (CVXPY, tens of ms) rather than inside the first solve."""
        if self._compiled is None:
            self._compiled = CompiledOSQP(self.problem, OSQP_SETTINGS)

    def reset(self) -> None:
        """Forget the solver's history (warm start and the rest, :meth:`CompiledOSQP.reset`);
        the compiled problem is kept."""
        if self._compiled is not None:
            self._compiled.reset()
        for var in self.problem.variables():  # CVXPY's own warm start (``fast=False``)
            var.save_value(None)

    def solve(self, *, fast: bool = True, time_limit: float | None = None) -> str:
        """Solve with OSQP, warm-started from the previous solution; returns a CVXPY status.

        ``fast`` (default) re-applies the parameters through the map CVXPY compiled once and
        updates OSQP in place (:class:`CompiledOSQP`); ``fast=False`` goes through
        ``Problem.solve`` (same problem data, CVXPY's own reduction chain each time), with the
        same Clarabel backup when OSQP does not converge within its budget.
        ``time_limit`` (s, fast path only) stops OSQP's iterations after that long (status
        ``user_limit``, the last iterate kept for the caller to verify).
        """
        if fast:
            self.compile()
            assert self._compiled is not None
            return self._compiled.solve(time_limit)
        try:  # the same two steps through CVXPY's own reduction chain: OSQP, then Clarabel
            with warnings.catch_warnings():  # an inaccurate OSQP answer is handled right below
                warnings.filterwarnings("ignore", "Solution may be inaccurate", UserWarning)
                self.problem.solve(solver=cp.OSQP, warm_start=True, **OSQP_SETTINGS)
            status = str(self.problem.status)
        except cp.error.SolverError:
            status = "solver_error"
        if status in _NEEDS_BACKUP:
            tol = {
                "tol_feas": CLARABEL_TOL,
                "tol_gap_abs": CLARABEL_TOL,
                "tol_gap_rel": CLARABEL_TOL,
            }
            try:
                self.problem.solve(solver=cp.CLARABEL, **tol)
                status = str(self.problem.status)
            except cp.error.SolverError:
                return "solver_error"
        return status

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


_STATUS = {
    "solved": "optimal",
    "solved inaccurate": "optimal_inaccurate",
    "primal infeasible": "infeasible",
    "primal infeasible inaccurate": "infeasible_inaccurate",
    "dual infeasible": "unbounded",
    "dual infeasible inaccurate": "unbounded_inaccurate",
    "maximum iterations reached": "user_limit",
    "run time limit reached": "user_limit",
}


_USABLE = ("optimal", "optimal_inaccurate", "user_limit")  # statuses whose x is handed on
# OSQP did not converge, or its infeasibility certificate is inaccurate: on long horizons (N = 100
# on two_link_hrc) the ill-conditioned QPs gave "primal infeasible inaccurate" for QPs that
# Clarabel solves, and every replan fell back; no shipped run ever returned it (none fell back)
_NEEDS_BACKUP = ("optimal_inaccurate", "user_limit", "solver_error", "infeasible_inaccurate")
_CLARABEL_STATUS = {
    "Solved": "optimal",
    "AlmostSolved": "optimal_inaccurate",
    "PrimalInfeasible": "infeasible",
    "AlmostPrimalInfeasible": "infeasible_inaccurate",
    "MaxIterations": "user_limit",
    "MaxTime": "user_limit",
}


def _clarabel_settings(time_limit: float) -> clarabel.DefaultSettings:
    """Clarabel's settings for the backup solve (time_limit in s, inf: none)."""
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_feas = settings.tol_gap_abs = settings.tol_gap_rel = CLARABEL_TOL
    settings.iterative_refinement_enable = CLARABEL_REFINEMENT
    settings.equilibrate_enable = CLARABEL_EQUILIBRATION
    settings.time_limit = time_limit
    return settings


def _rides(y: np.ndarray, rows: np.ndarray) -> bool:
    """Whether any of ``rows`` is active in the dual y (above ACTIVE_DUAL, relative)."""
    if not len(rows):
        return False
    duals = np.abs(y[rows])
    return bool(np.any(duals > ACTIVE_DUAL * max(1.0, float(np.abs(y).max()))))


class CompiledOSQP:
    """OSQP fed directly from CVXPY's compiled parameter-to-data map.

    CVXPY canonicalises a DPP problem once into a ``ParamQuadProg``: a sparse tensor that maps the
    flattened parameter vector to the values of a fixed-pattern sparse matrix [A | b] (and of q).
    ``Problem.solve`` re-applies it on every call and then rebuilds scipy matrices, OSQP's form
    l ≤ A x ≤ u and the OSQP update through its reduction chain. This class does the same
    arithmetic once per solve with precomputed index maps: one sparse mat-vec for [A | b], one
    for q, a gather into OSQP's CSC layout (equalities A x = b first, then F x ≤ g, exactly as
    CVXPY's OSQP interface orders them), ``OSQP.update`` in place, and OSQP's own warm start
    from the last solution. Variable values are written back into the CVXPY variables.
    """

    def __init__(self, problem: cp.Problem, settings: dict[str, float | int | bool]) -> None:
        from cvxpy.cvxcore.python import canonInterface

        self._param_vector = canonInterface.get_parameter_vector
        data, _, _ = problem.get_problem_data(cp.OSQP)
        prog = data[cp.settings.PARAM_PROB]
        self.prog = prog
        self.variables = problem.variables()
        n_eq, n_var = int(data["n_eq"]), prog.x.size
        red = prog.reduced_A
        red.cache(keep_zeros=False)
        self._A_map = red.reduced_mat  # param vector -> values of [A | b] in CSC order
        indices, indptr, shape = red.problem_data_index
        n_rows = shape[0]
        col = np.repeat(np.arange(shape[1]), np.diff(indptr))
        row = np.asarray(indices)
        in_A = col < n_var
        order = np.lexsort((row[in_A], col[in_A]))
        self._a_src = np.flatnonzero(in_A)[order]
        a_rows, a_cols = row[self._a_src], col[self._a_src]
        self._a_sign = np.where(a_rows < n_eq, 1.0, -1.0)
        self._b_src = np.flatnonzero(~in_A)
        self._b_rows = row[self._b_src]
        self._n_rows, self._n_eq = n_rows, n_eq
        counts = np.bincount(a_cols, minlength=n_var)
        self._A_indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._A_indices = a_rows.astype(np.int64)
        self._A_shape = (n_rows, n_var)
        self._q_map = prog.q  # param vector -> [q; d]
        P, *_ = prog.apply_parameters(quad_obj=True)
        self._P = sp.csc_matrix(sp.triu(sp.csc_array(P), format="csc"))
        self._P.sort_indices()
        self.settings = settings
        nnz_per_row = np.bincount(a_rows, minlength=n_rows)
        self._coupled = np.flatnonzero(nnz_per_row[n_eq:] > 1) + n_eq  # inequality rows
        self.reset()

    def reset(self) -> None:
        """Forget every solve so far (warm start, stall, costs, counters): the next solve is
        the one a freshly compiled problem would make, so a reset run repeats a fresh one."""
        self.solver: osqp.OSQP | None = None
        self.last_iterations = 0
        self.last_solver = "osqp"  # or "clarabel": which solver produced the last answer
        self.backup_solves = 0  # Clarabel solves so far
        self._time_limit = 0.0  # OSQP's time_limit setting now in force (0: none)
        self._stalled = False  # Clarabel's last solution rides coupled rows: Clarabel again
        self._x_last: np.ndarray | None = None  # the last usable solution (any solver)
        self._y_last: np.ndarray | None = None  # ... and its dual (OSQP's sign convention)
        self._pending: tuple[np.ndarray, np.ndarray] | None = None  # OSQP's next warm start
        self.backup_rounds = 0  # Clarabel solves of the backups so far (≥ backup_solves)
        self._backup_s: float | None = None  # what a backup costs (s), see BACKUP_COST_ITERS
        self._iteration_s = 0.0  # OSQP's last solve time per iteration (s)

    @property
    def n_rows(self) -> int:
        """Rows of OSQP's A (equalities first)."""
        return self._n_rows

    def shift(self, ix: np.ndarray, iy: np.ndarray) -> None:
        """Permute the last solution (x ← x[ix], y ← y[iy]): the next OSQP solve is
        warm-started from it, the backup's row selection refers to it."""
        if self._x_last is None:
            return
        self._x_last = self._x_last[ix]
        if self._y_last is not None and self.solver is not None:
            self._y_last = self._y_last[iy]
            self._pending = (self._x_last, self._y_last)

    def _vector(self) -> np.ndarray:
        prog = self.prog
        return self._param_vector(
            prog.total_param_size,
            prog.param_id_to_col,
            prog.param_id_to_size,
            lambda pid: np.asarray(prog.id_to_param[pid].value, dtype=float),
        )

    def problem_data(
        self,
    ) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray, np.ndarray]:
        """(P upper triangle, q, A, l, u) in OSQP's form for the current parameter values."""
        pv = self._vector()
        vals = self._A_map @ pv
        A = sp.csc_matrix(
            (self._a_sign * vals[self._a_src], self._A_indices, self._A_indptr), shape=self._A_shape
        )
        b = np.zeros(self._n_rows)
        b[self._b_rows] = vals[self._b_src]
        e = self._n_eq
        lower = np.concatenate([-b[:e], np.full(self._n_rows - e, -np.inf)])
        upper = np.concatenate([-b[:e], b[e:]])
        q = np.asarray(self._q_map @ pv).ravel()[:-1]
        return self._P, q, A, lower, upper

    def solve(self, time_limit: float | None = None) -> str:
        """Update OSQP with the current parameter values and solve (``time_limit`` in s; None
        or 0: none).

        When OSQP ends without converging (its iteration budget spent, or "solved inaccurate")
        and time is left, the same data are solved by Clarabel, and OSQP is warm-started from
        that solution. While Clarabel's last solution has active coupled rows (see
        ACTIVE_DUAL) the next solve goes to Clarabel directly. OSQP's accurate infeasibility
        certificates are trusted; an inaccurate one goes to Clarabel.
        """
        t_start = time.perf_counter()
        P, q, A, lower, upper = self.problem_data()
        finite = np.isfinite(q).all() and np.isfinite(A.data).all()
        if not finite or np.isnan(lower).any() or np.isnan(upper).any():
            self._write(None)
            return "solver_error"  # never hand non-finite data to OSQP
        limit = max(float(time_limit), 1e-6) if time_limit else 0.0
        osqp_skipped = self._stalled
        if self._stalled:  # still riding the rows OSQP could not finish on: Clarabel
            status, x = "user_limit", None
            self.last_iterations = 0
        else:
            # under a time limit OSQP leaves Clarabel the time of a backup (BACKUP_COST_ITERS)
            floor = min(MIN_OSQP_S, limit)
            osqp_limit = max(limit - self._backup_reserve(), floor) if limit else 0.0
            status, x = self._osqp(P, q, A, lower, upper, osqp_limit)
        left = None if not limit else limit - (time.perf_counter() - t_start)
        if status in _NEEDS_BACKUP and (left is None or left > 0):
            t_backup = time.perf_counter()
            backup = self._clarabel(P, q, A, upper, left, x if x is not None else self._x_last)
            spent = time.perf_counter() - t_backup
            if backup is not None and backup[0] != "user_limit":
                self._backup_s = spent  # what a finished backup costs
            else:  # cut short (or failed): it costs at least this much
                self._backup_s = max(self._backup_s or 0.0, spent)
            if backup is None:  # Clarabel failed: OSQP again, now if it was skipped
                self._stalled = False
                left = None if not limit else limit - (time.perf_counter() - t_start)
                if osqp_skipped and (left is None or left > 0):
                    status, x = self._osqp(P, q, A, lower, upper, max(left or 0.0, 0.0))
            else:
                status, x, y = backup
                self.last_solver = "clarabel"
                self.backup_solves += 1
                self._stalled = status in _USABLE and _rides(y, self._coupled)
                if status in _USABLE and self.solver is not None:
                    self.solver.warm_start(x=x, y=y)
                    self._pending = None
                if status in _USABLE:
                    self._y_last = y
        # An unconverged iterate is still returned: the caller verifies every candidate plan
        # on the true SI and the bounds, so a usable iterate is not thrown away.
        if status in _USABLE and x is not None:
            self._x_last = x
        self._write(x if status in _USABLE else None)
        return status

    def _osqp(
        self,
        P: sp.csc_matrix,
        q: np.ndarray,
        A: sp.csc_matrix,
        lower: np.ndarray,
        upper: np.ndarray,
        limit: float,
    ) -> tuple[str, np.ndarray | None]:
        """OSQP on the current data, warm-started from its last solution: (status, x)."""
        if self.solver is None:
            solver = osqp.OSQP()
            solver.setup(P, q, A, lower, upper, verbose=False, **self.settings)
            self.solver = solver  # only once setup succeeded
        else:
            self.solver.update(q=q, l=lower, u=upper, Ax=A.data)
            if self._pending is not None:
                self.solver.warm_start(x=self._pending[0], y=self._pending[1])
        self._pending = None
        if limit != self._time_limit:
            self.solver.update_settings(time_limit=limit)
            self._time_limit = limit
        res = self.solver.solve(raise_error=False)
        if res.info.status_val == osqp.SolverStatus.OSQP_SIGINT:
            # OSQP traps SIGINT while it iterates and only stops itself: hand the user's Ctrl+C
            # back to Python (KeyboardInterrupt in the main thread), whichever thread solved
            signal.raise_signal(signal.SIGINT)
        self.last_iterations = int(res.info.iter)
        self._iteration_s = float(res.info.solve_time) / max(self.last_iterations, 1)
        self.last_solver = "osqp"
        x = res.x if np.all(np.isfinite(res.x)) else None
        status = _STATUS.get(res.info.status, "solver_error")
        if x is not None and status in _USABLE and np.all(np.isfinite(res.y)):
            self._y_last = res.y
        return status, x

    def _backup_reserve(self) -> float:
        """Time (s) OSQP leaves to a Clarabel backup under a time limit: what the last finished
        backup took, before the first one BACKUP_COST_ITERS of OSQP's iterations."""
        if self._backup_s is not None:
            return self._backup_s
        return BACKUP_COST_ITERS * self._iteration_s

    def _write(self, x: np.ndarray | None) -> None:
        """Variable values from the solver's x (``None``: clear them)."""
        values = None if x is None else self.prog.split_solution(x)
        for var in self.variables:  # save_value: the solver's own shapes, no re-validation
            var.save_value(None if values is None else values[var.id])

    def _clarabel(
        self,
        P: sp.csc_matrix,
        q: np.ndarray,
        A: sp.csc_matrix,
        upper: np.ndarray,
        time_limit: float | None,
        reference: np.ndarray | None = None,
    ) -> tuple[str, np.ndarray, np.ndarray] | None:
        """The same QP by Clarabel: A x + s = u with s in {0}^n_eq × R₊^rest (OSQP's rows
        l = u for the equalities, l = −∞ otherwise, as :meth:`problem_data` builds them),
        with the coupled rows selected by their slack at ``reference`` (see BACKUP_SLACK;
        ``None``: all rows).

        Returns (status, x, y) with y OSQP's dual (Clarabel's z, 0 on rows left out: both
        satisfy P x + q + Aᵀy = 0), or ``None`` if Clarabel itself failed.
        """
        t_end = None if time_limit is None else time.perf_counter() + time_limit
        A_rows = A.tocsr()
        keep = np.ones(self._n_rows, dtype=bool)
        if reference is not None and len(self._coupled):
            slack = upper[self._coupled] - A_rows[self._coupled] @ reference
            keep[self._coupled] = slack <= BACKUP_SLACK
        for round_ in range(1, BACKUP_ROUNDS + 2):
            if round_ > BACKUP_ROUNDS:
                keep[:] = True  # the selections did not settle: every row
            rows = np.flatnonzero(keep)
            left = None if t_end is None else max(t_end - time.perf_counter(), 1e-4)
            result = self._clarabel_rows(P, q, A_rows[rows].tocsc(), upper[rows], left)
            self.backup_rounds += 1
            if result is None:
                return None
            status, x, z = result
            if keep.all() or status not in _USABLE:
                break  # the full problem, or infeasible / out of time with fewer rows
            out = self._coupled[~keep[self._coupled]]
            violated = out[A_rows[out] @ x - upper[out] > BACKUP_ROW_TOL]
            if not len(violated):
                break
            keep[violated] = True
        y = np.zeros(self._n_rows)
        y[rows] = z
        return status, x, y

    def _clarabel_rows(
        self,
        P: sp.csc_matrix,
        q: np.ndarray,
        A: sp.csc_matrix,
        b: np.ndarray,
        time_limit: float | None,
    ) -> tuple[str, np.ndarray, np.ndarray] | None:
        """One Clarabel solve of P, q with rows A x + s = b, the first n_eq of them equalities:
        (status, x, z), or ``None`` if Clarabel failed."""
        settings = _clarabel_settings(math.inf if time_limit is None else time_limit)
        cones = [
            clarabel.ZeroConeT(self._n_eq),
            clarabel.NonnegativeConeT(A.shape[0] - self._n_eq),
        ]
        try:  # a new solver each time: the selected rows, so the sparsity pattern, change
            sol = clarabel.DefaultSolver(P, q, A, b, cones, settings).solve()
        except Exception:  # a failed backup leaves OSQP's answer in place
            return None
        status = _CLARABEL_STATUS.get(str(sol.status), "solver_error")
        x, z = np.asarray(sol.x, dtype=float), np.asarray(sol.z, dtype=float)
        if status == "solver_error" or not np.all(np.isfinite(x)):
            return None
        return status, x, z
