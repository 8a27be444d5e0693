"""The safety rows of one replan's QP (section 4.5, step 2): every safety inequality
(4.16)/(4.19) at the linearisation point z^0 as the value and analytic gradient of its
first-order expansion (4.20), in the thesis form (4.21)/(4.22) or the scaled form, with the
momentum margin of (6.44) and of a prediction set; their bounds and back-offs, their true values
along a plan, and the soft look-ahead rows on the last planned position."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from planner.agents.estimators import AgentPrediction
from planner.agents.set_margin import momentum_set_margin
from planner.model.robot import LinkState, Robot
from planner.optimization.config import PlannerConfig
from planner.safety.index import SafetyParams, SafetyTerms, evaluate

ROW_NORM_FLOOR = 1e-9
C_MSI_MIN = 1e-3  # m/s: floor of c_msi in the derivative of its square root
LOOKAHEAD_AGENTS = 3  # look-ahead rows per link and sample: the nearest agent ellipsoids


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
    over the set at the links' state (:func:`planner.agents.set_margin.momentum_set_margin`);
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


class SafetyRows:
    """The safety and look-ahead rows (4.20) of one robot's QP at a linearisation point, with
    their bounds and back-offs, and the true rows along a plan. The base of
    :class:`planner.optimization.linearization.LinearizedQP`; :class:`DecisionMaker` sets the
    attributes declared here."""

    robot: Robot
    config: PlannerConfig
    n_agents: int
    n_rows: int  # candidate rows per step
    n_pairs: int  # rows [0, n_pairs): distance; [n_pairs, …): momentum

    def _safety_rows(
        self, z_lin: np.ndarray, pred: AgentPrediction, agents: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Values c (N, R), gradients m (N, R, 2n) and bounds (N, R) of every candidate row,
        and the true rows g (N, R) at z_lin (:func:`rows_from_terms`, for the QPS selection).

        Row r of step k reads c_kr + m_krᵀ (z_(k) − z_k^0) ≤ bound_kr: (4.20) with (4.21)/(4.22)
        (``rows="thesis"``, bound S_a) or the scaled form (bound 0 or −k_dsi/S_a).

        Args:
            z_lin: the linearisation point z^0 (N, 2n).
            pred: the agents' prediction.
            agents: compute the gradients of these agent ellipsoids' rows only (indices); the
                others stay 0 until :meth:`_add_gradients` (QPS: the QP holds only the rows it
                selected, and the gradients cost about three times the values). None: all.
        """
        state = self.robot.link_state(z_lin[:, : self.robot.n], z_lin[:, self.robot.n :])
        if agents is None:
            c, grad, bound, g = self._rows(state, pred, gradients=True)
            assert grad is not None
            return c, grad, bound, g
        c, _, bound, g = self._rows(state, pred, gradients=False)
        rows = (c, np.zeros((*c.shape, 2 * self.robot.n)), bound, g)
        self._add_gradients(rows, z_lin, pred, agents, state)
        return rows

    def _add_gradients(
        self,
        rows: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        z_lin: np.ndarray,
        pred: AgentPrediction,
        agents: np.ndarray,
        state: LinkState | None = None,
    ) -> None:
        """Write the gradients of the rows of ``agents`` (indices) at z_lin into ``rows``."""
        agents = np.asarray(agents, dtype=int)
        if not agents.size:
            return
        n, n_o = self.robot.n, self.n_agents
        if state is None:
            state = self.robot.link_state(z_lin[:, :n], z_lin[:, n:])
        _, grad, _, _ = self._rows(state, pred.of_agents(agents), gradients=True)
        assert grad is not None
        pairs = (np.arange(self.robot.n_ell)[:, None] * n_o + agents[None, :]).ravel()
        rows[1][:, np.concatenate([pairs, self.n_pairs + pairs])] = grad

    def _rows(
        self, state: LinkState, pred: AgentPrediction, *, gradients: bool
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray]:
        """(c, m or None, bounds, g) of :meth:`_safety_rows` for the agents of ``pred``."""
        n, N, sp = self.robot.n, self.config.N, self.config.safety
        margin, grad_margin = _margin_and_gradient(self.robot, pred, N, state, gradients=gradients)
        terms = evaluate(
            self.robot,
            state,
            pred.centers,
            pred.planning_matrices,
            pred.velocities,
            sp,
            gradients=gradients,
            p_margin=margin,
        )
        g = rows_from_terms(terms, N)
        if self.config.rows == "thesis":
            c = g  # (4.21)/(4.22) linearise the true rows themselves
            grad = None
            if gradients:
                assert terms.grad_a is not None and terms.grad_b is not None
                grad = np.concatenate(
                    [terms.grad_a.reshape(N, -1, 2 * n), terms.grad_b.reshape(N, -1, 2 * n)],
                    axis=1,
                )
            return c, grad, np.full_like(c, sp.S_a), g
        if not gradients:
            c_msi, _ = _momentum_bound(terms.d2, sp)
            c_a, c_b = -terms.d2, terms.p - c_msi + margin
            c = np.concatenate([c_a.reshape(N, -1), c_b.reshape(N, -1)], axis=1)
            return c, None, self._scaled_bounds(N, c_a[0].size), g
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
