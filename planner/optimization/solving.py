"""Solving the QP (4.37), the base :class:`QPSolving` of
:class:`planner.optimization.problem.QPProblem`: compiled once for OSQP's fast path
(:class:`planner.optimization.backend.CompiledOSQP`) or through CVXPY's own reduction chain, both
with the Clarabel backup, and the solver's warm start shifted in time on a long horizon."""

from __future__ import annotations

import warnings

import cvxpy as cp
import numpy as np

from planner.optimization.backend import CompiledOSQP
from planner.optimization.blocks import Order, _shift_block
from planner.optimization.solver_settings import _NEEDS_BACKUP, CLARABEL_TOL, OSQP_SETTINGS

# Horizons longer than this are warm-started shifted by T_c (QPProblem.shift_warm_start, called
# by planner.optimization.decision): the shipped horizons (12, 16) solve exactly as before.
LONG_HORIZON = 16


class QPSolving:
    """The solver side of :class:`planner.optimization.problem.QPProblem`, which sets the
    attributes declared here: compile, solve, forget, and shift the warm start in time."""

    problem: cp.Problem
    _compiled: CompiledOSQP | None
    _time_layout: dict[int, tuple[int, int, Order]]  # id -> (steps, entries per step, order)
    _shift_index: dict[int, tuple[np.ndarray, np.ndarray]]  # steps -> (ix, iy) of the shift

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
