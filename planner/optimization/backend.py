"""The solver backend of the QP (4.37): OSQP's fast path on the compiled problem data
(:class:`CompiledOSQP`), with Clarabel as its backup (:mod:`planner.optimization.backup`); their
settings and the measurements behind them are in :mod:`planner.optimization.solver_settings`."""

from __future__ import annotations

import signal
import time

import cvxpy as cp
import numpy as np
import osqp
import scipy.sparse as sp
from cvxpy.cvxcore.python import canonInterface

from planner.optimization.backup import ClarabelBackup
from planner.optimization.solver_settings import (
    _NEEDS_BACKUP,
    _USABLE,
    ACTIVE_DUAL,
    BACKUP_COST_ITERS,
    MIN_OSQP_S,
)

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


def _rides(y: np.ndarray, rows: np.ndarray) -> bool:
    """Whether any of ``rows`` is active in the dual y (above ACTIVE_DUAL, relative)."""
    if not len(rows):
        return False
    duals = np.abs(y[rows])
    return bool(np.any(duals > ACTIVE_DUAL * max(1.0, float(np.abs(y).max()))))


class CompiledOSQP(ClarabelBackup):
    """OSQP fed directly from CVXPY's compiled parameter-to-data map.

    CVXPY canonicalises a DPP problem once into a ``ParamQuadProg``: a sparse tensor that maps the
    flattened parameter vector to the values of a fixed-pattern sparse matrix [A | b] (and of q).
    ``Problem.solve`` re-applies it on every call and then rebuilds scipy matrices, OSQP's form
    l ≤ A x ≤ u and the OSQP update through its reduction chain. This class does the same
    arithmetic once per solve with precomputed index maps: one sparse mat-vec for [A | b], one
    for q, a gather into OSQP's CSC layout (equalities A x = b first, then F x ≤ g, exactly as
    CVXPY's OSQP interface orders them), ``OSQP.update`` in place, and OSQP's own warm start
    from the last solution. Variable values are written back into the CVXPY variables. What OSQP
    does not finish goes to the Clarabel backup of its base, :class:`ClarabelBackup`.
    """

    def __init__(self, problem: cp.Problem, settings: dict[str, float | int | bool]) -> None:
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
        ACTIVE_DUAL), or Clarabel last proved the QP infeasible, the next solve goes to
        Clarabel directly. OSQP's accurate infeasibility certificates are trusted; an
        inaccurate one goes to Clarabel.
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
                self._stalled = status == "infeasible" or (
                    status in _USABLE and _rides(y, self._coupled)
                )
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
