"""The settings of the QP's solvers, OSQP and its Clarabel backup, with the measurements behind
them, and which solver statuses hand a solution on or call the backup
(:class:`planner.optimization.backend.CompiledOSQP`)."""

from __future__ import annotations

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

_USABLE = ("optimal", "optimal_inaccurate", "user_limit")  # statuses whose x is handed on
# OSQP did not converge, or its infeasibility certificate is inaccurate: on long horizons (N = 100
# on two_link_hrc) the ill-conditioned QPs gave "primal infeasible inaccurate" for QPs that
# Clarabel solves, and every replan fell back; no shipped run ever returned it (none fell back)
_NEEDS_BACKUP = ("optimal_inaccurate", "user_limit", "solver_error", "infeasible_inaccurate")
