"""The Clarabel backup of OSQP's fast path (:class:`ClarabelBackup`): a QP that OSQP did not
finish is solved by Clarabel, an interior-point solver, on the same problem data, with only the
coupled rows near binding (:data:`planner.optimization.solver_settings.BACKUP_SLACK`) in a few
rounds."""

from __future__ import annotations

import math
import time

import clarabel
import numpy as np
import scipy.sparse as sp

from planner.optimization.solver_settings import (
    _USABLE,
    BACKUP_ROUNDS,
    BACKUP_ROW_TOL,
    BACKUP_SLACK,
    CLARABEL_EQUILIBRATION,
    CLARABEL_REFINEMENT,
    CLARABEL_TOL,
)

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


class ClarabelBackup:
    """The backup of :class:`planner.optimization.backend.CompiledOSQP`, its base: the same QP
    by Clarabel with its coupled rows selected by their slack (BACKUP_SLACK), one Clarabel solve
    per round. CompiledOSQP sets the attributes declared here."""

    _n_rows: int  # rows of OSQP's A (equalities first)
    _n_eq: int  # of them equalities
    _coupled: np.ndarray  # inequality rows on more than one variable
    backup_rounds: int  # Clarabel solves of the backups so far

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
        l = u for the equalities, l = −∞ otherwise, as :meth:`CompiledOSQP.problem_data` builds
        them), with the coupled rows selected by their slack at ``reference`` (see BACKUP_SLACK;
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
