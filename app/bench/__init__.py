"""``ellipsafe bench``: problem sizes and computation time of NLP, QP and QPS, against the thesis.

For each scenario (two_link_hrc, two_link_rrc, itri_hrc, itri_rrc) and formulation (NLP, QP,
QPS) one headless run of :class:`planner.simulation.Simulation` gives the problem size (variables,
equality constraints, safety inequality rows; min–max over replans for QPS), the control steps to
the goal and the time of a replan (mean and p99 of ``time_s``, mean ``linearize_s`` and
``solve_s``, the ratio of p99 to the real-time budget T_c·Δt). Beside each row stand the
dissertation's figures of Tables 5.2 and 5.4 (:data:`DISSERTATION`, hard-coded from the text).

Every ``osqp.OSQP.solve`` call during a run is timed, and so is every Clarabel backup solve
(:class:`planner.optimization.backend.CompiledOSQP` hands a QP that OSQP did not converge within its
iteration budget to Clarabel), which gives per replan the time the bare solvers needed; the *floor*
of a scenario/formulation is mean(``linearize_s``) + mean(bare solver time),
and the ratio of the whole mean replan to that floor says how much the rest (CVXPY's parameter
map, the verification passes, fallbacks, bookkeeping) costs.

Two micro-benchmarks run on data captured from a real ITRI human–robot QP replan (the one whose
plan came closest to S_a):

* gradients: values and gradients of every safety row of the horizon by ``link_state`` +
  ``evaluate(gradients=True)`` (analytic) against ``numerical_gradients`` (Algorithm 1);
* solver overhead: ``qp.solve(fast=False)`` (CVXPY's ``Problem.solve``) against
  ``qp.solve(fast=True)`` (:class:`planner.optimization.backend.CompiledOSQP`) against the bare
  ``qp._compiled.solver.solve()`` after the update, all warm-started on the same data.

The first replan of every run (CVXPY canonicalisation and OSQP setup happen there) is left out of
the statistics and reported in its own column.

The modules: :mod:`~app.bench.config` (what a bench covers), :mod:`~app.bench.thesis` (the
dissertation's figures), :mod:`~app.bench.timing` (solver timer, machine), :mod:`~app.bench.cases`
(one run measured), :mod:`~app.bench.micro` (the micro-benchmarks), :mod:`~app.bench.runner` (the
whole bench), :mod:`~app.bench.tables` and :mod:`~app.bench.report` (bench.csv, bench.md);
:mod:`~app.bench.scaling` and :mod:`~app.bench.scaling_report` (``--scaling``). Run from the CLI
(``ellipsafe bench``, :mod:`app.cli.bench`) or as ``python -m app.bench``.
"""
