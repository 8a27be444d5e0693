"""The solver backend of the QP (4.37): OSQP's fast path on the compiled problem data, Clarabel
as its backup (:class:`CompiledOSQP`), and their settings with the measurements behind them."""

from __future__ import annotations

import math
import signal
import time

import clarabel
import cvxpy as cp
import numpy as np
import osqp
import scipy.sparse as sp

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
# violated by more than BACKUP_ROW_TOL, adds every left-out row within BACKUP_SLACK of binding
# there (the violated ones among them) and solves again (adding the violated rows alone took
# 95 rounds for 38 backups on itri_hrc at N = 96 QPS, this 73 for 34); after BACKUP_ROUNDS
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
            slack_out = upper[out] - A_rows[out] @ x
            if not np.any(slack_out < -BACKUP_ROW_TOL):
                break
            # a violated row joins with every left-out row almost active at this solution
            # (slack ≤ BACKUP_SLACK, as the first selection): fewer rounds than the violated alone
            keep[out[slack_out <= BACKUP_SLACK]] = True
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
