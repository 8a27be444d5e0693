"""Linearisation of one replan (section 4.5, steps 1–2): the QP (4.37) of one robot and its soft
twin, the linearisation point z^0 and J_p linearised (4.23)–(4.36) into the objective's
parameters; every safety inequality (4.16)/(4.19), replaced by its first-order expansion (4.20)
with analytic gradients, comes from the base :class:`SafetyRows`
(:mod:`planner.optimization.safety_rows`)."""

from __future__ import annotations

import numpy as np

from planner.optimization.config import Goal
from planner.optimization.problem import QPProblem
from planner.optimization.safety_rows import SafetyRows

# rad, rad/s: the QP's state bounds lie this far inside the limits, so that OSQP's tolerance
# (measured up to ~3e-5 rad on plans that ride a joint limit) never carries a plan outside them
BOUND_INSET = 1e-3
JERK_INSET = 1e-3  # relative: the QPs bound the jerk to (1 − JERK_INSET)·jerk_limit
SOFT_PENALTY = 1e4  # exact L1 penalty of the evasive soft QP


class LinearizedQP(SafetyRows):
    """The QP of one robot and the first-order expansion (4.20) of every safety row into it: the
    construction of the QP and its soft twin, the linearisation point, the objective's parameters
    (4.25)–(4.36); the safety and look-ahead rows of its base :class:`SafetyRows`. The base of
    :class:`DecisionMaker`, which sets the attributes declared here."""

    goal: Goal
    n_lookahead: int
    qp: QPProblem
    z_lo: np.ndarray
    z_hi: np.ndarray
    prev: tuple[np.ndarray, np.ndarray] | None  # (z, u) of the last plan
    rebuilds: int
    _capacity: tuple[int, int]
    _initial_capacity: tuple[int, int]
    _selected: list[np.ndarray]
    _margin: np.ndarray
    _soft: QPProblem | None
    _trust: np.ndarray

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
        """The soft-constrained twin of the QP (the evasive fallback), compiled up front at
        construction: its canonicalisation (30–40 ms on the shipped horizons) would otherwise
        land inside the first replan that needs it. After the QPS block grew, the fallback
        builds it on demand instead (``Fallback._evade``)."""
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
