"""The decision-making block: linearise around the previous plan, solve, verify, fall back.

One replan (section 4.5):

1. the linearisation point z^0 is the previous plan shifted by T_c steps (its tail extended at
   constant velocity);
2. J_p is linearised (4.23)–(4.36) and every safety inequality (4.16)/(4.19) is replaced by its
   first-order expansion (4.20) with analytic gradients;
3. the QP (4.37) is solved by OSQP (QPS: only the rows selected in section 4.6);
4. what the dissertation lacked: the true, nonlinear SI is evaluated along the new plan against
   the predicted agents; violated rows are added (QPS) and the problem re-linearised around the
   new plan and solved again, for a bounded number of passes;
5. a plan that stays unsafe, or a failed solve, never ends the run: the previous plan is kept if it
   is still safe, otherwise the robot brakes at the largest deceleration the limits allow.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from planner.agents.estimators import AgentPrediction
from planner.agents.prediction_set import momentum_set_margin
from planner.model.robot import LinkState, Robot
from planner.optimization.problem import LONG_HORIZON, PAD_RHS, QPProblem, QPWeights
from planner.safety.index import SafetyParams, SafetyTerms, evaluate


@dataclass(frozen=True)
class Goal:
    """Goal of J_p (4.11): position x_g and the unit normal / sliding axes of the goal frame;
    ``q`` the goal configuration the scenario stores (its IK solution), for the joint-space
    attraction that takes over when the task-space error stalls."""

    pos: np.ndarray
    normal: np.ndarray
    sliding: np.ndarray
    q: np.ndarray | None = None


#: k_q = k_p · JOINT_GOAL_LEVER² of the joint-space attraction k_q‖q_(N) − q_goal‖²: a radian
#: of joint error costs as much as this many metres of end-effector error (a typical lever arm)
JOINT_GOAL_LEVER = 0.3


@dataclass(frozen=True)
class PlannerConfig:
    """Parameters of the decision-making block (Tables 5.1 and 5.3).

    Attributes:
        dt: control period Δt.
        N: planning horizon.
        Tc: replan interval in control steps.
        weights: k_p, k_pns, k_u of (4.10a)/(4.11).
        epsilon: trust bound ε of (4.39)–(4.40).
        safety: k_dsi, k_msi, S_a, candidate.
        formulation: ``"qp"``, ``"qps"`` or ``"nlp"``.
        qps_threshold: slack below which a row counts as almost active (0.1, section 4.6).
        backoff: with the scaled rows, the linearised rows are kept this far inside their
            bound (d² ≥ k_dsi/S_a + backoff, p ≤ c_msi − backoff·√(S_a/k_msi)) so that the
            curvature the linearisation ignores rarely carries the true SI above S_a; the
            verification still checks the true SI against S_a itself.
        rows: how each safety inequality is expanded (4.20): ``"thesis"`` linearises
            g_a = k_dsi·DSI and g_b of (4.16)/(4.19) as (4.21)/(4.22) do; ``"scaled"`` linearises
            the same feasible set written as k_dsi/S_a − d² ≤ 0 and p − c_msi(d²) ≤ 0 (the
            form of (6.41)–(6.42)), which is exact in q̇ and avoids the vanishing gradient of
            p|p| at p = 0 (a robot at rest would otherwise see no momentum constraint).
        max_passes: verification passes (solve, check the true SI, re-linearise).
        violation_tol: how far above S_a the true SI of an accepted plan may be.
        lookahead_steps: how far past the horizon (control steps) the last planned position is
            checked against the agents extrapolated at their predicted velocity at step N, as
            if the robot stopped there (soft rows, :meth:`DecisionMaker._lookahead_rows`).
            0: the dissertation's horizon only.
        lookahead_samples: times at which that extrapolation is sampled (evenly, ending at
            N + lookahead_steps).
        deadline_s: real-time budget of one replan (T_c·Δt in the browser demo), or ``None``
            (no limit: deterministic runs). Each solve gets what is left of it (OSQP leaves
            a Clarabel backup its time, :data:`planner.optimization.problem.BACKUP_COST_ITERS`);
            once it is spent no further pass starts and the evasive solve is skipped, so a late
            replan ends with the best verified plan or a fallback instead of overrunning.
        hard_steps: a horizon longer than this keeps its safety rows hard on the first
            ``hard_steps`` steps only: later steps are soft
            (:data:`planner.optimization.problem.TAIL_PENALTY`) and a plan is verified on the hard
            steps (docs/scaling.md). The default, 16, is the longest shipped horizon (0.16 s): N ≤
            16 plans exactly as before.
        jerk_limit: bound on every joint's jerk (rad/s³), |u_(k) − u_(k−1)| ≤ jerk_limit·Δt, in
            the QP, its evasive twin and the brake; None: unbounded (the dissertation's
            problem, which penalises jerk through J_u (4.12) but does not bound it). The
            default, 1500, is the envelope of the dissertation's own trajectories ("within
            −1500 to 1500 rad/s³", section 5.2.1, Figure 5.7). Without it the fallbacks, whose
            violation penalty outweighs J_u, switch between the acceleration limits (12000
            rad/s³ on itri_rrc with the prediction set; docs/prediction_set.md).
    """

    dt: float
    N: int
    Tc: int
    weights: QPWeights
    epsilon: float
    safety: SafetyParams
    formulation: str = "qp"
    qps_threshold: float = 0.1
    max_passes: int = 4
    violation_tol: float = 1e-4
    rows: str = "scaled"
    backoff: float = 0.02
    lookahead_steps: int = 0
    lookahead_samples: int = 4
    deadline_s: float | None = None
    hard_steps: int = 16
    jerk_limit: float | None = 1500.0


@dataclass(frozen=True)
class ReplanResult:
    """What one replan produced and how long it took.

    Attributes:
        z: planned states z_(1..N), (N, 2n).
        u: planned inputs u_(0..N−1), (N, n).
        status: solver status of the last pass, or the fallback taken.
        fallback: ``None``, ``"kept_previous"`` or ``"brake"``.
        n_safety_constraints: safety rows in the (last) QP.
        passes: solves performed.
        time_s, linearize_s, solve_s: wall-clock time of the whole replan, of building the
            linearisation and of the solver calls.
        max_si: largest true SI of the returned plan against the prediction.
        deadline_hit: the replan ran out of its real-time budget (``deadline_s``).
        binding: the safety row of the returned plan nearest to S_a: (``"distance"`` or
            ``"momentum"``, link ellipsoid j, agent ellipsoid i, its value g) — what the robot
            is slowing or turning for; None without agents.
    """

    z: np.ndarray
    u: np.ndarray
    status: str
    fallback: str | None
    n_safety_constraints: int
    passes: int
    time_s: float
    linearize_s: float
    solve_s: float
    max_si: float
    deadline_hit: bool = False
    binding: tuple[str, int, int, float] | None = None


def rollout(z0: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """States z_(1..N) of (4.8) from z_(0) and inputs u_(0..N−1)."""
    n = u.shape[-1]
    # the double integrator in closed form: q̇_(k+1) = q̇_(k) + Δt u_(k) and
    # q_(k+1) = q_(k) + Δt q̇_(k) + Δt²/2 u_(k), summed over the horizon at once
    qd = z0[n:] + dt * np.cumsum(u, axis=0)
    qd_before = np.concatenate([z0[None, n:], qd[:-1]])
    q = z0[:n] + np.cumsum(dt * qd_before + 0.5 * dt**2 * u, axis=0)
    return np.concatenate([q, qd], axis=1)


def saturate_inputs(
    z0: np.ndarray,
    u: np.ndarray,
    dt: float,
    qd_limit: np.ndarray,
    acc_limit: np.ndarray,
    q_bounds: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Inputs u (N, n) changed as little as possible so that every q̇_(k+1) = q̇_(k) + Δt u_(k)
    stays within ±qd_limit, u within ±acc_limit and, with ``q_bounds`` = (q_lo, q_hi), every
    q_(k+1) = q_(k) + Δt q̇_(k) + Δt²/2 u_(k) within them, one step at a time.

    A QP solution that rides a velocity or position limit (a robot fleeing at full speed, an
    arm parked against a joint stop) overshoots it by the solver's tolerance; without this the
    exact rollout would leave the bounds and the whole plan be thrown away. Where a limit cannot
    be kept within the acceleration bounds the state stays outside and the caller rejects the
    plan.
    """
    n = u.shape[-1]
    out = np.clip(u, -acc_limit, acc_limit)
    q, qd = np.array(z0[:n], dtype=float), np.array(z0[n:], dtype=float)
    # the usual case first, vectorised: a rollout that stays within every limit is left alone
    qd_next = qd + dt * np.cumsum(out, axis=0)
    qd_prev = np.vstack([qd, qd_next[:-1]])
    q_next = q + np.cumsum(dt * qd_prev + 0.5 * dt**2 * out, axis=0)
    inside = np.all(np.abs(qd_next) <= qd_limit)
    if q_bounds is not None:
        inside = inside and np.all((q_next >= q_bounds[0]) & (q_next <= q_bounds[1]))
    if inside:
        return out
    for k in range(len(out)):  # N ≤ 16 steps, each depending on the last
        lo, hi = (-qd_limit - qd) / dt, (qd_limit - qd) / dt
        if q_bounds is not None:
            lo = np.maximum(lo, 2.0 * (q_bounds[0] - q - dt * qd) / dt**2)
            hi = np.minimum(hi, 2.0 * (q_bounds[1] - q - dt * qd) / dt**2)
        hi = np.clip(hi, -acc_limit, acc_limit)
        lo = np.minimum(np.clip(lo, -acc_limit, acc_limit), hi)
        out[k] = np.clip(out[k], lo, hi)
        q = q + dt * qd + 0.5 * dt**2 * out[k]
        qd = qd + dt * out[k]
    return out


def brake_inputs(
    qd: np.ndarray,
    acc_limit: np.ndarray,
    dt: float,
    N: int,
    u_prev: np.ndarray | None = None,
    jerk: float | None = None,
) -> np.ndarray:
    """Largest deceleration the limits allow, ending exactly at rest, (N, n): the speed falls by
    acc_limit·Δt per step, |q̇_(k)| = max(|q̇_(0)| − k Δt a, 0), and the last step takes what is
    left.

    With a jerk bound J and the input applied last, u_prev: the jerk-limited stop. Each step
    moves the input at most J Δt towards −sign(q̇) min(a, √(2 J |q̇|)), the deceleration from
    which ramping down at J ends at rest, and never past the input that stops the joint within
    the step."""
    if jerk is None or u_prev is None:
        steps = np.arange(N + 1, dtype=float)[:, None]
        v = np.sign(qd) * np.maximum(np.abs(qd) - steps * (dt * acc_limit), 0.0)  # q̇_(0..N)
        return np.clip(np.diff(v, axis=0) / dt, -acc_limit, acc_limit)
    out = np.zeros((N, len(qd)))
    v, u = (
        np.array(qd, dtype=float),
        np.clip(np.asarray(u_prev, dtype=float), -acc_limit, acc_limit),
    )
    dj = jerk * dt
    for k in range(N):  # each step depends on the last (N ≤ the horizon)
        target = -np.sign(v) * np.minimum(acc_limit, np.sqrt(2.0 * jerk * np.abs(v)))
        lo, hi = u - dj, u + dj
        u = np.clip(target, lo, hi)
        crosses = np.sign(v + dt * u) != np.sign(v)  # would pass through rest: stop there
        u = np.where(crosses, np.clip(-v / dt, lo, hi), u)
        u = np.clip(u, -acc_limit, acc_limit)
        out[k] = u
        v = v + dt * u
    return out


# rad, rad/s: the QP's state bounds lie this far inside the limits, so that OSQP's tolerance
# (measured up to ~3e-5 rad on plans that ride a joint limit) never carries a plan outside them
BOUND_INSET = 1e-3
JERK_INSET = 1e-3  # relative: the QPs bound the jerk to (1 − JERK_INSET)·jerk_limit
ROUNDING_MARGIN = 1e-9  # rad: how far inside a joint stop the saturated rollout stays
DEADLINE_RESERVE_S = 1e-3  # of a replan's deadline: kept for verification and the fallbacks
MIN_SOLVE_S = 2e-4  # the shortest OSQP time limit a pass gets
ROW_NORM_FLOOR = 1e-9
SOFT_PENALTY = 1e4  # exact L1 penalty of the evasive soft QP
C_MSI_MIN = 1e-3  # m/s: floor of c_msi in the derivative of its square root
LOOKAHEAD_AGENTS = 3  # look-ahead rows per link and sample: the nearest agent ellipsoids


def _time_left(deadline: float | None) -> float | None:
    """Time limit (s) of a solve starting now (OSQP and its Clarabel backup together, see
    :meth:`planner.optimization.problem.CompiledOSQP.solve`): what is left before the deadline minus
    the reserve, at least MIN_SOLVE_S; ``None`` without a deadline."""
    if deadline is None:
        return None
    return max(deadline - DEADLINE_RESERVE_S - time.perf_counter(), MIN_SOLVE_S)


def _momentum_bound(d2: np.ndarray, sp: SafetyParams) -> tuple[np.ndarray, np.ndarray]:
    """c_msi of (6.42) and dc_msi/dd².

    With p > 0 the momentum rows are equivalent to p ≤ c_msi: candidate 1 (4.16b)
    k_dsi/d² + k_msi p²/d² ≤ S_a ⇔ p ≤ √((S_a d² − k_dsi)/k_msi) (given (4.16a));
    candidate 2 (4.19b) k_msi p²/d² ≤ S_a ⇔ p ≤ √(S_a d²/k_msi).
    """
    inner = sp.S_a * d2 - (sp.k_dsi if sp.candidate == 1 else 0.0)
    c = np.sqrt(np.maximum(inner, 0.0) / sp.k_msi)
    dc = sp.S_a / (2.0 * sp.k_msi * np.maximum(c, C_MSI_MIN))
    return c, dc


def _scaled_rows(
    terms: Any, sp: SafetyParams, margin: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The scaled rows of (4.20a)/(4.20b) from terms evaluated with gradients: values
    c_a = −d², c_b = p + margin − c_msi(d²) and their gradients with respect to z."""
    # ∂d² from ∂(k_dsi/d²_e) = −k_dsi ∂d²/d²_e² (exact, also where d² is floored).
    d2e = np.maximum(terms.d2, sp.d2_floor)
    grad_d2 = -terms.grad_a * (d2e**2 / sp.k_dsi)[..., None]
    c_msi, dc_dd2 = _momentum_bound(terms.d2, sp)
    # terms.grad_p = momentum_gradient(...), from the same per-link rows
    return -terms.d2, -grad_d2, terms.p - c_msi + margin, terms.grad_p - dc_dd2[..., None] * grad_d2


def _normalised_rows(
    grad: np.ndarray, rhs: np.ndarray, relaxable: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows mᵀz ≤ rhs (and their relaxable back-off) divided by ‖m‖: the same half-spaces, far
    better conditioned for OSQP (gradients span many orders of magnitude near the agents)."""
    scale = 1.0 / np.maximum(np.linalg.norm(grad, axis=-1), ROW_NORM_FLOOR)
    return grad * scale[..., None], rhs * scale, relaxable * scale


def momentum_margin(
    robot: Robot, pred: AgentPrediction, N: int, state: LinkState | None = None
) -> np.ndarray | float:
    """What the momentum rows add to p_ji per (k, j, i): M_j Φ⁻¹(1 − α) σ_p of (6.44) under
    chance constraints, plus, with a prediction set, M_j times the worst extra approach speed
    over the set at the links' state (:func:`planner.agents.prediction_set.momentum_set_margin`);
    0 with neither."""
    return _margin_and_gradient(robot, pred, N, state, gradients=False)[0]


def _margin_and_gradient(
    robot: Robot,
    pred: AgentPrediction,
    N: int,
    state: LinkState | None,
    *,
    gradients: bool,
) -> tuple[np.ndarray | float, np.ndarray | None]:
    """:func:`momentum_margin` and, with ``gradients``, its gradient in z (N, N_e, N_o, 2n)
    (None when it does not depend on z)."""
    margin: np.ndarray | float = 0.0
    if pred.momentum_margin is not None:
        margin = robot.mass[None, :, None] * pred.momentum_margin[:N, None, :]
    if pred.set is None:
        return margin, None
    if state is None:
        raise ValueError("a prediction set's momentum margin depends on the links' state")
    sub = _first_steps(pred, N)
    unit, grad = momentum_set_margin(
        sub,
        state.center,
        state.vel,
        state.jac if gradients else None,
        state.dvel_dq if gradients else None,
    )
    mass = robot.mass[None, :, None]
    return margin + mass * unit, None if grad is None else mass[..., None] * grad


def _first_steps(pred: AgentPrediction, N: int) -> AgentPrediction:
    """The prediction (and its set) cut to its first N steps."""
    if len(pred.centers) == N:
        return pred
    s = pred.set
    assert s is not None
    cut = s.first_steps(N)
    return dataclasses.replace(
        pred, centers=pred.centers[:N], velocities=pred.velocities[:N], set=cut
    )


def rows_from_terms(terms: SafetyTerms, N: int) -> np.ndarray:
    """g (N, R) = [g_a of (4.16a)/(4.19a), g_b of (4.16b)/(4.19b)] from evaluated terms (g_b
    with the momentum margin of (6.44) when ``evaluate`` was given one)."""
    return np.concatenate([terms.g_a.reshape(N, -1), terms.g_b.reshape(N, -1)], axis=1)


class DecisionMaker:
    """Receding-horizon planner for one robot (QP / QPS; NLP lives in
    :mod:`planner.optimization.nlp`)."""

    def __init__(self, robot: Robot, config: PlannerConfig, goal: Goal, n_agents: int) -> None:
        if config.formulation not in ("qp", "qps"):
            raise ValueError(f"DecisionMaker handles qp and qps, not {config.formulation!r}")
        self.robot, self.config, self.goal, self.n_agents = robot, config, goal, n_agents
        N = config.N
        self.n_rows = 2 * robot.n_ell * n_agents  # candidate rows per step
        self.n_pairs = self.n_rows // 2  # rows [0, n_pairs): distance; [n_pairs, …): momentum
        # Safety-block capacity per step: (distance rows on q alone, momentum rows); the QPS
        # block starts small and doubles when a selection outgrows it.
        cap = self.n_pairs if config.formulation == "qp" else min(self.n_pairs, 8)
        self._capacity = self._initial_capacity = (cap, cap)
        self.n_lookahead = (
            2 * config.lookahead_samples * robot.n_ell * min(n_agents, LOOKAHEAD_AGENTS)
            if config.lookahead_steps > 0
            else 0
        )
        self.qp = self._build(*self._capacity)
        self.z_lo = np.concatenate([robot.q_lower, -robot.qd_limit])
        self.z_hi = np.concatenate([robot.q_upper, robot.qd_limit])
        self.prev: tuple[np.ndarray, np.ndarray] | None = None  # (z, u) of the last plan
        self._selected: list[np.ndarray] = [np.zeros(0, int) for _ in range(N)]
        self._margin = np.zeros((N, self.n_rows))
        self._soft: QPProblem | None = self._build_soft(*self._capacity)
        # Trust bound ε (4.39)–(4.40) per state entry: on q always; on q̇ only for the thesis
        # rows, since the scaled rows and J_p (4.24) are exactly linear in q̇.
        n = robot.n
        self._trust = np.concatenate(
            [np.ones(n), np.ones(n) if config.rows == "thesis" else np.full(n, np.inf)]
        )
        self.rebuilds = 0

    # -- construction -------------------------------------------------------------------------

    def _build(self, cap_d: int, cap_m: int) -> QPProblem:
        """The QP with cap_d distance rows (on q alone) and cap_m momentum rows per step,
        compiled."""
        r, c = self.robot, self.config
        qp = QPProblem(
            n=r.n, m=r.task_dim, N=c.N, dt=c.dt, capacity=cap_d + cap_m, weights=c.weights,
            q_only=cap_d, lookahead_rows=self.n_lookahead, hard_steps=self._hard_steps(),
            jerk_bound=self._jerk_bound(),
        )  # fmt: skip
        qp.params["u_lo"].value = -r.acc_limit
        qp.params["u_hi"].value = r.acc_limit
        qp.compile()  # canonicalised here, not inside the first replan
        return qp

    def _jerk_bound(self) -> float | None:
        """The QPs' jerk bound: jerk_limit a hair inside (JERK_INSET), so that the solver's
        tolerance never carries a plan past it."""
        J = self.config.jerk_limit
        return None if J is None else J * (1.0 - JERK_INSET)

    def _hard_steps(self) -> int:
        """Steps whose safety rows are hard and verified: min(N, hard_steps)."""
        return max(1, min(self.config.N, self.config.hard_steps))

    def _build_soft(self, cap_d: int, cap_m: int) -> QPProblem:
        """The soft-constrained twin of the QP (the evasive fallback), compiled up front: its
        canonicalisation (30–40 ms) would otherwise land inside the first replan that needs it."""
        r, c = self.robot, self.config
        soft = QPProblem(
            n=r.n, m=r.task_dim, N=c.N, dt=c.dt, capacity=cap_d + cap_m, weights=c.weights,
            soft_penalty=SOFT_PENALTY, q_only=cap_d, lookahead_rows=self.n_lookahead,
            hard_steps=self._hard_steps(), jerk_bound=self._jerk_bound(),
        )  # fmt: skip
        soft.params["u_lo"].value = -r.acc_limit
        soft.params["u_hi"].value = r.acc_limit
        soft.compile()
        return soft

    def attract_joint_goal(self, on: bool = True) -> bool:
        """Add (or remove) the joint-space attraction k_q‖q_(N) − q_goal‖² to the objective.

        The task-space cost (4.11) has local minima, e.g. with joints on their limits; the goal
        configuration then leads out of them (both terms vanish there). The QP is rebuilt with
        the term, so runs that never stall keep the dissertation's objective exactly. Returns
        False when the goal has no configuration.
        """
        if self.goal.q is None:
            return False
        w = self.config.weights
        k_q = w.k_p * JOINT_GOAL_LEVER**2 if on else 0.0
        if w.k_q == k_q:
            return True
        self.config = dataclasses.replace(self.config, weights=dataclasses.replace(w, k_q=k_q))
        self.qp = self._build(*self._capacity)
        self._soft = self._build_soft(*self._capacity)
        return True

    def reset(self) -> None:
        """Forget the previous plan, the QPS selection and the solvers' history: the next run
        repeats the one a new DecisionMaker would make (a grown QPS block is rebuilt at its
        initial size)."""
        self.attract_joint_goal(False)
        if self._capacity != self._initial_capacity:
            self._capacity = self._initial_capacity
            self.qp = self._build(*self._capacity)
            self._soft = self._build_soft(*self._capacity)
        self.qp.reset()
        if self._soft is not None:
            self._soft.reset()
        self.rebuilds = 0
        self.prev = None
        self._selected = [np.zeros(0, int) for _ in range(self.config.N)]
        self._margin = np.zeros((self.config.N, self.n_rows))

    # -- one replan ---------------------------------------------------------------------------

    def linearization_point(self, z0: np.ndarray) -> np.ndarray:
        """z_k^0: the previous plan shifted by T_c, its tail extended at constant velocity."""
        n, N, Tc, dt = self.robot.n, self.config.N, self.config.Tc, self.config.dt
        if self.prev is None:
            base = z0[None].repeat(N, 0)
            base[:, :n] += dt * np.arange(1, N + 1)[:, None] * z0[None, n:]
        else:
            z_prev = self.prev[0]
            keep = z_prev[Tc:]
            tail = keep[-1:] if len(keep) else z0[None]
            ext = np.repeat(tail, N - len(keep), 0)
            ext[:, :n] += dt * np.arange(1, N - len(keep) + 1)[:, None] * tail[:, n:]
            base = np.concatenate([keep, ext])
        return np.clip(base, self.z_lo, self.z_hi)

    def _objective_params(self, z0: np.ndarray, z_lin: np.ndarray) -> None:
        """a_pe, B_pe (4.25)–(4.26) and, for 3-D robots, a_pn, a_ps, B_pn, B_ps (4.33)–(4.36)."""
        n, dt, g = self.robot.n, self.config.dt, self.goal
        qs = np.concatenate([z0[None, :n], z_lin[: self.config.N - 1, :n]])
        ee = self.robot.end_effector(qs)
        qd0 = z0[n:]
        p = self.qp.params

        def blocks(jac: np.ndarray) -> np.ndarray:  # [J(q_1^0), …, J(q_{N−1}^0)], (m, (N−1) n)
            return np.concatenate(list(jac[1:]), axis=1)

        p["a_pe"].save_value(np.asarray(ee.pos[0] + dt * ee.jac[0] @ qd0 - g.pos, dtype=float))
        if "q_goal" in p:  # the joint-space attraction, while it is on
            p["q_goal"].save_value(np.asarray(g.q, dtype=float))
        p["B_pe"].save_value(np.asarray(blocks(ee.jac), dtype=float))
        if "a_pn" in p:
            p["a_pn"].save_value(
                np.asarray(
                    ee.normal_pt[0] + dt * ee.jac_n[0] @ qd0 - (g.pos + g.normal), dtype=float
                )
            )
            p["a_ps"].save_value(
                np.asarray(
                    ee.sliding_pt[0] + dt * ee.jac_s[0] @ qd0 - (g.pos + g.sliding), dtype=float
                )
            )
            p["B_pn"].save_value(np.asarray(blocks(ee.jac_n), dtype=float))
            p["B_ps"].save_value(np.asarray(blocks(ee.jac_s), dtype=float))

    def _safety_rows(
        self, z_lin: np.ndarray, pred: AgentPrediction
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Values c (N, R), gradients m (N, R, 2n) and bounds (N, R) of every candidate row,
        and the true rows g (N, R) at z_lin (:func:`rows_from_terms`, for the QPS selection).

        Row r of step k reads c_kr + m_krᵀ (z_(k) − z_k^0) ≤ bound_kr: (4.20) with (4.21)/(4.22)
        (``rows="thesis"``, bound S_a) or the scaled form (bound 0 or −k_dsi/S_a).
        """
        n, N, sp = self.robot.n, self.config.N, self.config.safety
        state = self.robot.link_state(z_lin[:, :n], z_lin[:, n:])
        margin, grad_margin = _margin_and_gradient(self.robot, pred, N, state, gradients=True)
        terms = evaluate(
            self.robot,
            state,
            pred.centers,
            pred.planning_matrices,
            pred.velocities,
            sp,
            gradients=True,
            p_margin=margin,
        )
        g = rows_from_terms(terms, N)
        if self.config.rows == "thesis":
            c = g  # (4.21)/(4.22) linearise the true rows themselves
            assert terms.grad_a is not None and terms.grad_b is not None  # gradients=True
            grad = np.concatenate(
                [terms.grad_a.reshape(N, -1, 2 * n), terms.grad_b.reshape(N, -1, 2 * n)], axis=1
            )
            return c, grad, np.full_like(c, sp.S_a), g
        c_a, g_a, c_b, g_b = _scaled_rows(terms, sp, margin)
        if grad_margin is not None:  # the set's margin moves with the links
            g_b = g_b + grad_margin
        c = np.concatenate([c_a.reshape(N, -1), c_b.reshape(N, -1)], axis=1)
        grad = np.concatenate([g_a.reshape(N, -1, 2 * n), g_b.reshape(N, -1, 2 * n)], axis=1)
        return c, grad, self._scaled_bounds(N, c_a[0].size), g

    def _safety_rows_values(
        self, z: np.ndarray, pred: AgentPrediction
    ) -> tuple[np.ndarray, None, np.ndarray]:
        """Row values and bounds (as in :meth:`_safety_rows`) without gradients."""
        n, N, sp = self.robot.n, len(z), self.config.safety
        state = self.robot.link_state(z[:, :n], z[:, n:])
        P = pred.planning_matrices[:N]
        margin = momentum_margin(self.robot, pred, N, state)
        t = evaluate(
            self.robot, state, pred.centers[:N], P, pred.velocities[:N], sp, p_margin=margin
        )
        if self.config.rows == "thesis":
            c = rows_from_terms(t, N)
            return c, None, np.full_like(c, sp.S_a)
        c_msi, _ = _momentum_bound(t.d2, sp)
        c_b = t.p - c_msi + margin
        c_a, c_b = -t.d2.reshape(N, -1), c_b.reshape(N, -1)
        return np.concatenate([c_a, c_b], axis=1), None, self._scaled_bounds(N, c_a.shape[1])

    def _lookahead_rows(
        self, z_lin: np.ndarray, pred: AgentPrediction
    ) -> tuple[np.ndarray, np.ndarray]:
        """Soft rows on the last planned position q_(N): parked there, the robot would keep
        both safety inequalities against the agents extrapolated past the horizon.

        The receding horizon (N Δt: 0.12–0.16 s) is shorter than the time a robot needs to get
        out of the way of an agent sweeping towards it: a plan may end where the agent will be
        a moment later, or where its approach speed exceeds what the MSI allows at that
        distance, and the next replans find no feasible plan at all (a master robot chasing
        the arm). These rows carry the scaled rows of (4.20a) and (4.20b) (the same ones as
        :meth:`_safety_rows`, with the back-off) to the agents at
        t_s = (N + s·lookahead_steps/S) Δt, s = 1 … S: centres c_N + (t_s − N Δt) ċ_N, velocity
        ċ_N and ellipsoid of the prediction's step N, the robot at rest at q_N, linearised
        around q_N^0. Per link and sample only the LOOKAHEAD_AGENTS nearest agents enter.
        The rows are soft (price LOOKAHEAD_PENALTY per unit): they steer the plan but never
        make the QP infeasible, and the verification of a plan does not check them.

        Returns G_T (R_T, n) and h_T (R_T,), rows normalised by their gradient.
        """
        cfg, sp, n = self.config, self.config.safety, self.robot.n
        S, N = cfg.lookahead_samples, cfg.N
        ahead = cfg.dt * cfg.lookahead_steps * np.arange(1, S + 1) / S  # (S,) s past step N
        vel = np.broadcast_to(pred.velocities[N - 1], (S, *pred.velocities.shape[1:]))
        centers = pred.centers[N - 1] + ahead[:, None, None] * vel
        P = np.broadcast_to(pred.planning_matrices[N - 1], (S, *pred.planning_matrices.shape[1:]))
        q_end = np.broadcast_to(z_lin[N - 1, :n], (S, n))
        state = self.robot.link_state(q_end, np.zeros_like(q_end))
        terms = evaluate(self.robot, state, centers, P, vel, sp, gradients=True)
        margin: np.ndarray | float = 0.0
        if pred.momentum_margin is not None:
            margin = self.robot.mass[:, None] * pred.momentum_margin[N - 1][None, :]
        if pred.set is not None:  # soft rows: the set's velocity ball at step N, parked robot
            margin = margin + self.robot.mass[:, None] * pred.set.velocity_bound()[N - 1][None, :]
        c_a, g_a, c_b, g_b = _scaled_rows(terms, sp, margin)
        b = self._scaled_bounds(1, 1)[0]  # (distance, momentum) bounds with the back-off
        c = np.stack([c_a, c_b])  # (2, S, N_e, N_o)
        grad = np.stack([g_a, g_b])[..., :n]
        k = min(self.n_agents, LOOKAHEAD_AGENTS)
        near = np.argsort(terms.d2, axis=-1)[..., :k]  # (S, N_e, k)
        c = np.take_along_axis(c, near[None], axis=-1).reshape(2, -1)
        grad = np.take_along_axis(grad, near[None, ..., None], axis=-2).reshape(2, -1, n)
        # c + ∇ᵀ(q − q^0) ≤ b  ⇔  ∇ᵀ q ≤ b − c + ∇ᵀ q^0
        rhs = b[:, None] - c + grad @ z_lin[N - 1, :n]
        grad, rhs = grad.reshape(-1, n), rhs.reshape(-1)
        scale = 1.0 / np.maximum(np.linalg.norm(grad, axis=-1), ROW_NORM_FLOOR)
        return grad * scale[:, None], rhs * scale

    def _relaxable(self, N: int) -> np.ndarray:
        """The part of each row's bound the QP may give up (the back-off), (N, R)."""
        if self.config.rows == "thesis":
            return np.zeros((N, self.n_rows))
        tight = self._scaled_bounds(N, self.n_rows // 2)
        sp = self.config.safety
        exact = np.concatenate(
            [np.full((N, self.n_rows // 2), -sp.k_dsi / sp.S_a), np.zeros((N, self.n_rows // 2))],
            axis=1,
        )
        return exact - tight

    def _scaled_bounds(self, N: int, n_pairs: int) -> np.ndarray:
        """Bounds of the scaled rows, (N, 2·n_pairs): −k_dsi/S_a − b and −b·√(S_a/k_msi)."""
        sp, b = self.config.safety, self.config.backoff
        return np.concatenate(
            [
                np.full((N, n_pairs), -sp.k_dsi / sp.S_a - b),
                np.full((N, n_pairs), -b * np.sqrt(sp.S_a / sp.k_msi)),
            ],
            axis=1,
        )

    def true_rows(self, z: np.ndarray, pred: AgentPrediction) -> np.ndarray:
        """Nonlinear constraint values g (N, R) of every candidate row along a plan."""
        n, N = self.robot.n, len(z)
        state = self.robot.link_state(z[:, :n], z[:, n:])
        terms = evaluate(
            self.robot, state, pred.centers[:N], pred.planning_matrices[:N], pred.velocities[:N],
            self.config.safety, p_margin=momentum_margin(self.robot, pred, N, state),
        )  # fmt: skip
        return rows_from_terms(terms, N)

    def _fill_safety(
        self, c: np.ndarray, grad: np.ndarray, bound: np.ndarray, z_lin: np.ndarray
    ) -> int:
        """Write the selected rows into G, h; returns the number of real (non-padding) rows.

        Row (k, r) reads m_krᵀ z_(k) ≤ bound − b_kr − c_kr + m_krᵀ z_k^0: (4.20) with a back-off
        b_kr ≥ 0 that is zero until the true SI of a solution exceeded S_a in that row.
        """
        N = self.config.N
        if self.config.formulation == "qp":
            grad, rhs, relaxable = _normalised_rows(
                grad, bound - self._margin - c + np.einsum("krc,kc->kr", grad, z_lin),
                self._relaxable(N) + self._margin,
            )  # fmt: skip
            self.qp.set_safety_rows(grad, rhs, relaxable)
            return N * self.n_rows
        P = self.n_pairs
        counts = [len(rows) for rows in self._selected]
        ks = np.repeat(np.arange(N), counts)
        rs = np.concatenate(self._selected).astype(int) if ks.size else np.zeros(0, int)
        order = np.lexsort((rs, ks))  # by step, then row: distance rows before momentum rows
        ks, rs = ks[order], rs[order]
        momentum = rs >= P
        need = tuple(int(np.bincount(ks[momentum == m], minlength=1).max()) for m in (0, 1))
        cap = list(self._capacity)
        if need[0] > cap[0] or need[1] > cap[1]:  # grow once (one new canonicalisation)
            for i in (0, 1):
                while cap[i] < need[i]:
                    cap[i] = min(P, 2 * cap[i])
            self._capacity = (cap[0], cap[1])
            self.qp = self._build(*self._capacity)
            self._soft = self._build_soft(*self._capacity)
            self.rebuilds += 1
        # only the selected rows: (4.20) with the back-off, normalised (as for the full QP)
        g_sel = grad[ks, rs]
        g_sel, rhs_sel, relax_sel = _normalised_rows(
            g_sel,
            bound[ks, rs] - self._margin[ks, rs] - c[ks, rs]
            + np.einsum("mc,mc->m", g_sel, z_lin[ks]),
            self._relaxable(N)[ks, rs] + self._margin[ks, rs],
        )  # fmt: skip
        # slot of each row in its step's block: distance rows from 0, momentum rows from cap[0]
        group = 2 * ks + momentum
        first = np.searchsorted(group, group)  # group is non-decreasing
        slots = np.arange(len(ks)) - first + np.where(momentum, cap[0], 0)
        G = np.zeros((N, cap[0] + cap[1], grad.shape[-1]))
        h = np.full((N, cap[0] + cap[1]), PAD_RHS)
        b = np.zeros((N, cap[0] + cap[1]))
        G[ks, slots], h[ks, slots], b[ks, slots] = g_sel, rhs_sel, relax_sel
        self.qp.set_safety_rows(G, h, b)
        return len(ks)

    def _shift_selection(self) -> None:
        """Move the almost-active rows T_c steps earlier; new tail steps inherit the last one."""
        Tc, N = self.config.Tc, self.config.N
        sel = self._selected[Tc:] or [np.zeros(0, int)]
        self._selected = sel + [sel[-1]] * (N - len(sel))

    def _shift_margin(self) -> None:
        """Carry the back-offs T_c steps earlier (the tail inherits the last step), halved."""
        Tc = self.config.Tc
        keep = self._margin[Tc:] if Tc < len(self._margin) else self._margin[-1:]
        tail = np.repeat(keep[-1:], len(self._margin) - len(keep), 0)
        self._margin = 0.5 * np.concatenate([keep, tail])

    def _selection_mask(self) -> np.ndarray:
        """(N, R) True for the rows now selected into the QPS block."""
        mask = np.zeros((self.config.N, self.n_rows), dtype=bool)
        steps = np.repeat(np.arange(self.config.N), [len(sel) for sel in self._selected])
        mask[steps, np.concatenate(self._selected).astype(int)] = True
        return mask

    def _select_from(self, g: np.ndarray, *, union: bool = False) -> None:
        """Section 4.6: keep rows whose slack S_a − g is at most the threshold.

        With ``union`` the rows already selected stay (verification passes only ever add rows).
        """
        slack = self.config.safety.S_a - g
        new = [np.flatnonzero(s <= self.config.qps_threshold) for s in slack]
        if union:
            new = [np.union1d(a, b) for a, b in zip(self._selected, new, strict=True)]
        self._selected = new

    def replan(self, z0: np.ndarray, u_prev: np.ndarray, pred: AgentPrediction) -> ReplanResult:
        """One replan from the current state z_(0) and the last applied input u_(−1)."""
        t_start = time.perf_counter()
        cfg = self.config
        S_a = cfg.safety.S_a
        lin_s = solve_s = 0.0
        if cfg.formulation == "qps":
            self._shift_selection()
        self._shift_margin()
        if (
            self.prev is not None and cfg.N > LONG_HORIZON
        ):  # long horizons (planner.optimization.problem):
            self.qp.shift_warm_start(cfg.Tc)  # the solver's warm start moves with the plan
        z_lin = self.linearization_point(z0)
        eps = cfg.epsilon
        p = self.qp.params
        status, n_rows, passes = "not_solved", 0, 0
        best: tuple[np.ndarray, np.ndarray, float, np.ndarray] | None = None
        deadline = None if cfg.deadline_s is None else t_start + cfg.deadline_s
        late = False
        rows: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        for passes in range(1, cfg.max_passes + 1):
            t0 = time.perf_counter()
            if deadline is not None and passes > 1 and t0 >= deadline - DEADLINE_RESERVE_S:
                late, passes = True, passes - 1
                break
            if rows is None:  # (re-)linearise every candidate row around z_lin
                rows = self._safety_rows(z_lin, pred)
            c, grad, bound, g_lin = rows
            if cfg.formulation == "qps" and passes == 1:
                # rows almost active at the linearisation point under the *new* prediction join
                # the rows handed on from the last plan (section 4.6): the agents moved since
                # that plan was made, and a row that became active would cost a second pass
                self._select_from(g_lin, union=self.prev is not None)
            qp_before = self.qp
            n_rows = self._fill_safety(c, grad, bound, z_lin)  # may grow (rebuild) the QPS block
            rebuilt = self.qp is not qp_before
            if self.n_lookahead and (passes == 1 or rebuilt):
                # soft guidance: linearised once per replan (later passes re-linearise only the
                # hard rows, which the verification checks)
                self.qp.set_lookahead_rows(*self._lookahead_rows(z_lin, pred))
            self._objective_params(z0, z_lin)
            p = self.qp.params
            p["z0"].save_value(np.asarray(z0, dtype=float))
            p["u_prev"].save_value(np.asarray(u_prev, dtype=float))
            # State bounds pulled in by BOUND_INSET so that solver tolerance never lands a plan
            # outside the robot's limits (a candidate must satisfy them exactly, see _candidate).
            p["z_lo"].save_value(
                np.asarray(
                    np.maximum(self.z_lo + BOUND_INSET, z_lin - eps * self._trust), dtype=float
                )
            )
            p["z_hi"].save_value(
                np.asarray(
                    np.minimum(self.z_hi - BOUND_INSET, z_lin + eps * self._trust), dtype=float
                )
            )
            t1 = time.perf_counter()
            status = self.qp.solve(time_limit=_time_left(deadline))
            t2 = time.perf_counter()
            late = late or (deadline is not None and t2 >= deadline - DEADLINE_RESERVE_S)
            lin_s += t1 - t0
            solve_s += t2 - t1
            if self.qp.u.value is None:
                break
            z, u, worst, g = self._candidate(z0, np.asarray(self.qp.u.value), pred)
            if best is None or worst < best[2]:
                best = (z, u, worst, g)
            if worst <= S_a + cfg.violation_tol:
                break
            violated = g > S_a
            if cfg.formulation == "qps":
                left_out_only = not np.any(violated & self._selection_mask())
                self._select_from(g, union=True)  # the violated and almost active rows join
                if left_out_only:
                    # only rows left out of the QP are violated, none of its own: solve again
                    # with them around the same point (every row's linearisation at z_lin is
                    # still valid and is reused)
                    if late:
                        break
                    continue
            # Verification failed: back off the violated rows by their excess, re-linearise
            # around the new plan and halve the trust region (a trust-region SQP step).
            c_new, _, bound_new = self._safety_rows_values(z, pred)
            excess = np.maximum(c_new - bound_new, 0.0)
            self._margin = np.where(violated, self._margin + 1.5 * excess, self._margin)
            z_lin = z
            eps *= 0.5
            rows = None
            if late:
                break
        result_z: np.ndarray
        fallback = None
        if best is not None and best[2] <= S_a + cfg.violation_tol:
            result_z, result_u, max_si, g_result = best
        else:
            t0 = time.perf_counter()
            result_z, result_u, max_si, fallback = self._fallback(
                z0, pred, u_prev, evade=not late, time_limit=_time_left(deadline)
            )
            solve_s += time.perf_counter() - t0
            status = f"{status}->{fallback}"
        if fallback is not None:
            g_result = self.true_rows(result_z, pred)
        if cfg.formulation == "qps":  # section 4.6: near-active rows of the plan handed on
            self._select_from(g_result)
        self.prev = (result_z, result_u)
        return ReplanResult(
            z=result_z,
            u=result_u,
            status=status,
            fallback=fallback,
            n_safety_constraints=n_rows,
            passes=passes,
            time_s=time.perf_counter() - t_start,
            linearize_s=lin_s,
            solve_s=solve_s,
            max_si=max_si,
            deadline_hit=late,
            binding=self._binding(g_result),
        )

    def _binding(self, g: np.ndarray) -> tuple[str, int, int, float] | None:
        """The row of g (N, R) nearest to S_a, as (term, link ellipsoid, agent ellipsoid, g)."""
        if g.size == 0:
            return None
        k, r = np.unravel_index(int(np.argmax(g)), g.shape)
        pair = int(r) % self.n_pairs
        term = "distance" if r < self.n_pairs else "momentum"
        return term, pair // self.n_agents, pair % self.n_agents, float(g[k, r])

    def _candidate(
        self, z0: np.ndarray, u: np.ndarray, pred: AgentPrediction
    ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
        """Exact states of inputs u (kept within the acceleration, velocity and position limits
        by :func:`saturate_inputs`), the worst true SI row and g.

        A plan leaving the state bounds counts as infinitely unsafe.
        """
        r = self.robot
        qd_limit = r.qd_limit - BOUND_INSET  # the limits the QP itself was given
        # the joint stops themselves (a hair inside, for rounding): the QP's inset bounds keep
        # its plans BOUND_INSET inside, this only takes back a solver's overshoot past the stop
        q_bounds = (r.q_lower + ROUNDING_MARGIN, r.q_upper - ROUNDING_MARGIN)
        u = saturate_inputs(z0, u, self.config.dt, qd_limit, r.acc_limit, q_bounds)
        z = rollout(z0, u, self.config.dt)  # exact states of the inputs (no solver tolerance)
        g = self.true_rows(z, pred)
        inside = np.all((z >= self.z_lo) & (z <= self.z_hi)) and np.all(np.isfinite(g))
        hard = g[: self._hard_steps()]  # a soft tail (hard_steps < N) is not verified
        worst = (float(hard.max()) if hard.size else 0.0) if inside else float("inf")
        return z, u, worst, g

    def _fallback(
        self,
        z0: np.ndarray,
        pred: AgentPrediction,
        u_prev: np.ndarray,
        *,
        evade: bool = True,
        time_limit: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray, float, str]:
        """No verified plan: keep the previous plan if it is still safe; otherwise take the
        safer (by the predicted SI) of braking at the largest deceleration the limits allow
        and the evasive plan of the soft-constrained QP (least violation of the same rows;
        not tried when ``evade`` is False: the replan's time is up). Both keep the jerk within
        ``jerk_limit`` from u_prev, the input applied last."""
        cfg, n, acc = self.config, self.robot.n, self.robot.acc_limit
        S_a, J = cfg.safety.S_a, self._jerk_bound()
        if self.prev is not None:
            z_prev, u_planned = self.prev
            u = u_planned[cfg.Tc :]
            last = u[-1] if len(u) else u_prev
            tail = brake_inputs(z_prev[-1, n:], acc, cfg.dt, cfg.N - len(u), last, J)
            z, u, worst, _ = self._candidate(z0, np.concatenate([u, tail]), pred)
            if worst <= S_a + cfg.violation_tol:
                return z, u, worst, "kept_previous"
        z_b, u_b, worst_b, _ = self._candidate(
            z0, brake_inputs(z0[n:], acc, cfg.dt, cfg.N, u_prev, J), pred
        )
        soft = self._evade(z0, pred, time_limit) if evade else None
        if soft is not None and soft[2] < worst_b:
            return soft[0], soft[1], soft[2], "evade"
        return z_b, u_b, worst_b, "brake"

    def _evade(
        self, z0: np.ndarray, pred: AgentPrediction, time_limit: float | None = None
    ) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Solve the soft-constrained twin of the last QP (same parameter values), within
        ``time_limit`` seconds if given."""
        if self._soft is None or (self._soft.capacity, self._soft.q_only) != (
            self.qp.capacity,
            self.qp.q_only,
        ):
            self._soft = self._build_soft(self.qp.q_only, self.qp.capacity - self.qp.q_only)
        for key, param in self.qp.params.items():
            self._soft.params[key].save_value(np.asarray(param.value, dtype=float))
        for mine, theirs in zip(self._soft.safety_params, self.qp.safety_params, strict=True):
            mine.save_value(np.asarray(theirs.value, dtype=float))
        self._soft.solve(time_limit=time_limit)
        if self._soft.u.value is None:
            return None
        z, u, worst, _ = self._candidate(z0, np.asarray(self._soft.u.value), pred)
        return z, u, worst
