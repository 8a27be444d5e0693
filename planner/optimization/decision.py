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

import numpy as np

from planner.agents.estimators import AgentPrediction
from planner.model.robot import Robot
from planner.optimization.config import JOINT_GOAL_LEVER, Goal, PlannerConfig, ReplanResult
from planner.optimization.fallback import Fallback
from planner.optimization.linearization import BOUND_INSET
from planner.optimization.problem import QPProblem
from planner.optimization.safety_rows import LOOKAHEAD_AGENTS
from planner.optimization.selection import QPSSelection
from planner.optimization.solving import LONG_HORIZON

DEADLINE_RESERVE_S = 1e-3  # of a replan's deadline: kept for verification and the fallbacks
MIN_SOLVE_S = 2e-4  # the shortest OSQP time limit a pass gets
NO_AGENTS = np.zeros(0, dtype=int)


def _time_left(deadline: float | None) -> float | None:
    """Time limit (s) of a solve starting now (OSQP and its Clarabel backup together, see
    :meth:`planner.optimization.backend.CompiledOSQP.solve`): what is left before the deadline minus
    the reserve, at least MIN_SOLVE_S; ``None`` without a deadline."""
    if deadline is None:
        return None
    return max(deadline - DEADLINE_RESERVE_S - time.perf_counter(), MIN_SOLVE_S)


class DecisionMaker(QPSSelection, Fallback):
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
        ):  # long horizons (planner.optimization.solving):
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
            qps = cfg.formulation == "qps"
            if rows is None:  # (re-)linearise every candidate row around z_lin; QPS: the
                # gradients only of the selected agents' rows, added as the selection grows
                rows = self._safety_rows(z_lin, pred, NO_AGENTS if qps else None)
                with_gradients = np.zeros(self.n_agents, dtype=bool)
            c, grad, bound, g_lin = rows
            if qps and passes == 1:
                # rows almost active at the linearisation point under the *new* prediction join
                # the rows handed on from the last plan (section 4.6): the agents moved since
                # that plan was made, and a row that became active would cost a second pass
                self._select_from(g_lin, union=self.prev is not None)
            if qps:
                need = self._selected_agents()
                missing = need[~with_gradients[need]]
                self._add_gradients(rows, z_lin, pred, missing)
                with_gradients[missing] = True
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
            # the verified steps' violations (a soft tail, hard_steps < N, is not verified)
            violated = (g > S_a) & (np.arange(cfg.N) < self._hard_steps())[:, None]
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
            result_z, result_u, max_si, fallback, g_result = self._fallback(
                z0, pred, u_prev, evade=not late, time_limit=_time_left(deadline)
            )
            solve_s += time.perf_counter() - t0
            status = f"{status}->{fallback}"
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
