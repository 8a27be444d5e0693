"""The nonlinear problem (4.10) solved with SciPy's SLSQP: the reference the QP approximates.

The dissertation solved (4.10) with fmincon's SQP. Here the states are eliminated through the
linear dynamics (4.8), z = Φ z_(0) + Γ U, so SLSQP sees only the inputs U = (u_(0), …, u_(N−1)),
the exact J_p (4.11) through forward kinematics, the jerk term (4.12), the pairwise smooth safety
constraints (4.16)/(4.19) with analytic gradients, and the state bounds (4.10e) as linear rows.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import minimize

from planner.agents.estimators import AgentPrediction
from planner.model.robot import Robot
from planner.optimization.blocks import discrete_model
from planner.optimization.config import Goal, PlannerConfig, ReplanResult
from planner.optimization.fallback import Fallback
from planner.optimization.safety_rows import momentum_margin, rows_from_terms
from planner.optimization.verification import rollout
from planner.safety.index import evaluate


def lifted_dynamics(n: int, N: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Φ (N·2n, 2n) and Γ (N·2n, N·n) with vec(z_(1..N)) = Φ z_(0) + Γ vec(U), from (4.8)."""
    A, B = discrete_model(n, dt)
    Phi = np.zeros((N, 2 * n, 2 * n))
    Gam = np.zeros((N, 2 * n, N, n))
    Ak = np.eye(2 * n)
    for k in range(N):  # N ≤ 16, once per build
        Ak = A @ Ak
        Phi[k] = Ak
        for l in range(k + 1):
            Gam[k, :, l] = np.linalg.matrix_power(A, k - l) @ B
    return Phi.reshape(N * 2 * n, 2 * n), Gam.reshape(N * 2 * n, N * n)


class NLPDecisionMaker(Fallback):
    """(4.10) by SLSQP, a :class:`~planner.optimization.config.Planner`; shares the verification
    and the fallbacks (keep the previous plan or brake) of
    :class:`~planner.optimization.decision.DecisionMaker`, not its QP.

    Args:
        robot: the robot planned for.
        config: the block's parameters (``formulation="nlp"``).
        goal: the goal of J_p (4.11).
        n_agents: agent ellipsoids N_o.
    """

    def __init__(self, robot: Robot, config: PlannerConfig, goal: Goal, n_agents: int) -> None:
        self.robot, self.config, self.goal, self.n_agents = robot, config, goal, n_agents
        self.n_rows = 2 * robot.n_ell * n_agents
        self.z_lo = np.concatenate([robot.q_lower, -robot.qd_limit])
        self.z_hi = np.concatenate([robot.q_upper, robot.qd_limit])
        self.Phi, self.Gam = lifted_dynamics(robot.n, config.N, config.dt)
        self.prev = None
        self.rebuilds = 0

    def reset(self) -> None:
        """Forget the previous plan (the warm start of the next solve)."""
        self.prev = None

    def attract_joint_goal(self, on: bool = True) -> bool:
        """The NLP keeps the dissertation's objective (4.10): it has no joint-space attraction.

        Args:
            on: ignored.

        Returns:
            False, always (a stall of an NLP run is marked ``stuck``).
        """
        return False

    @property
    def n_variables(self) -> int:
        return self.config.N * self.robot.n

    def _evade(self, *args: object, **kwargs: object) -> None:
        """No soft-constrained twin of (4.10): the NLP falls back to its previous plan or brakes."""
        return None

    def _cost(self, U: np.ndarray, z0: np.ndarray, u_prev: np.ndarray) -> tuple[float, np.ndarray]:
        cfg, n, N = self.config, self.robot.n, self.config.N
        w, g = cfg.weights, self.goal
        u = U.reshape(N, n)
        z = (self.Phi @ z0 + self.Gam @ U).reshape(N, 2 * n)
        ee = self.robot.end_effector(z[-1, :n])
        e_p = ee.pos - g.pos
        cost = w.k_p * e_p @ e_p
        dq = 2 * w.k_p * e_p @ ee.jac
        if w.k_pns > 0:
            e_n = (ee.normal_pt - ee.pos) - g.normal
            e_s = (ee.sliding_pt - ee.pos) - g.sliding
            cost += w.k_p * w.k_pns * (e_n @ e_n + e_s @ e_s)
            dq += 2 * w.k_p * w.k_pns * (e_n @ (ee.jac_n - ee.jac) + e_s @ (ee.jac_s - ee.jac))
        if w.k_v > 0:
            qd_N = z[-1, n:]
            cost += w.k_v * qd_N @ qd_N
            G_last = self.Gam.reshape(N, 2 * n, N * n)[-1, n:]
            dv_extra = 2 * w.k_v * qd_N @ G_last
        else:
            dv_extra = 0.0
        du = np.diff(np.vstack([u_prev, u]), axis=0)
        cost += w.k_u * np.sum(du**2)
        grad_u = 2 * w.k_u * du
        grad_u[:-1] -= 2 * w.k_u * du[1:]
        # d q_N / dU: the q rows of the last state block of Γ
        rows = self.Gam.reshape(N, 2 * n, N * n)[-1, :n]
        return float(cost), grad_u.reshape(-1) + dq @ rows + dv_extra

    def _safety(self, U: np.ndarray, z0: np.ndarray, pred: AgentPrediction) -> tuple:
        cfg, n, N = self.config, self.robot.n, self.config.N
        z = (self.Phi @ z0 + self.Gam @ U).reshape(N, 2 * n)
        state = self.robot.link_state(z[:, :n], z[:, n:])
        t = evaluate(
            self.robot, state, pred.centers, pred.planning_matrices, pred.velocities, cfg.safety,
            gradients=True, p_margin=momentum_margin(self.robot, pred, N, state),
        )  # fmt: skip
        g = rows_from_terms(t, N)  # (N, R), g_b with the margin (6.44) in the chance modes
        assert t.grad_a is not None and t.grad_b is not None  # gradients=True
        dg = np.concatenate(
            [t.grad_a.reshape(N, -1, 2 * n), t.grad_b.reshape(N, -1, 2 * n)], axis=1
        )  # (N, R, 2n)
        G = self.Gam.reshape(N, 2 * n, N * n)
        jac = np.einsum("krc,kcu->kru", dg, G).reshape(-1, N * n)
        return cfg.safety.S_a - g.reshape(-1), -jac

    def replan(self, z0: np.ndarray, u_prev: np.ndarray, pred: AgentPrediction) -> ReplanResult:
        t_start = time.perf_counter()
        cfg, n, N = self.config, self.robot.n, self.config.N
        if self.prev is None:
            U0 = np.zeros(N * n)
        else:
            u_old = self.prev[1][cfg.Tc :]
            U0 = np.concatenate([u_old, np.zeros((N - len(u_old), n))]).reshape(-1)
        zb = self.Phi @ z0
        lo = np.tile(self.z_lo, N)
        hi = np.tile(self.z_hi, N)
        cache: dict[bytes, tuple] = {}

        def safety(U: np.ndarray) -> tuple:
            key = U.tobytes()
            if key not in cache:
                cache.clear()
                cache[key] = self._safety(U, z0, pred)
            return cache[key]

        constraints = [
            {"type": "ineq", "fun": lambda U: safety(U)[0], "jac": lambda U: safety(U)[1]},
            {"type": "ineq", "fun": lambda U: zb + self.Gam @ U - lo, "jac": lambda U: self.Gam},
            {"type": "ineq", "fun": lambda U: hi - zb - self.Gam @ U, "jac": lambda U: -self.Gam},
        ]
        bounds = [(-a, a) for a in np.tile(self.robot.acc_limit, N)]
        t0 = time.perf_counter()
        res = minimize(
            self._cost,
            U0,
            args=(z0, u_prev),
            jac=True,
            method="SLSQP",
            bounds=bounds,
            constraints=constraints,
            options={"maxiter": 200, "ftol": 1e-9},
        )
        solve_s = time.perf_counter() - t0
        u = np.clip(res.x.reshape(N, n), -self.robot.acc_limit, self.robot.acc_limit)
        z = rollout(z0, u, cfg.dt)
        g = self.true_rows(z, pred)
        inside = np.all((z >= self.z_lo - 1e-7) & (z <= self.z_hi + 1e-7))
        status = "optimal" if res.success else f"slsqp: {res.message}"
        fallback = None
        max_si = float(g.max())
        if not (inside and max_si <= cfg.safety.S_a + cfg.violation_tol):
            z, u, max_si, fallback, _ = self._fallback(z0, pred, u_prev)
            status = f"{status}->{fallback}"
        self.prev = (z, u)
        return ReplanResult(
            z=z,
            u=u,
            status=status,
            fallback=fallback,
            n_safety_constraints=N * self.n_rows,
            passes=1,
            time_s=time.perf_counter() - t_start,
            linearize_s=0.0,
            solve_s=solve_s,
            max_si=max_si,
        )
