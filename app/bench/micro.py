"""The micro-benchmarks on a captured QP replan: analytic vs numerical gradients, and CVXPY's
``Problem.solve`` vs the compiled fast path vs bare OSQP."""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from app.bench.cases import Capture
from app.bench.timing import SolverTimer
from planner import DecisionMaker, RunOptions, SafetyParams, evaluate, load_scenario
from planner.safety.numerical import numerical_gradients
from planner.simulation import make_decision_maker, planner_config


def _median_ms(fn: Callable[[], Any], reps: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(max(reps, 1)):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def bench_gradients(cap: Capture, reps: int) -> dict[str, Any]:
    """Analytic vs numerical values+gradients of every safety row of the captured horizon."""
    scenario = load_scenario(cap.scenario)
    robot = scenario.robot
    params: SafetyParams = planner_config(scenario, RunOptions(formulation="qp")).safety
    n = robot.n
    q, qd = cap.z[:, :n], cap.z[:, n:]
    agents = (cap.centers, cap.matrices, cap.velocities)

    def analytic() -> Any:
        return evaluate(robot, robot.link_state(q, qd), *agents, params, gradients=True)

    def numerical() -> Any:
        return numerical_gradients(robot, q, qd, *agents, params)

    terms = analytic()
    num_a, num_b = numerical()
    ok = ~terms.overlap
    scale = max(float(np.abs(num_a).max()), float(np.abs(num_b).max()), 1e-300)
    diff = max(
        float(np.abs(terms.grad_a - num_a)[ok].max(initial=0.0)),
        float(np.abs(terms.grad_b - num_b)[ok].max(initial=0.0)),
    )
    t_an = _median_ms(analytic, reps)
    t_num = _median_ms(numerical, max(reps // 10, 3), warmup=1)
    return {
        "scenario": cap.scenario,
        "replan": cap.replan_index,
        "rows": int(terms.g_a.size + terms.g_b.size),
        "pairs": int(terms.g_a.size),
        "analytic_ms": t_an,
        "numerical_ms": t_num,
        "speedup": t_num / t_an,
        "rel_diff": diff / scale,
    }


def bench_overhead(cap: Capture, reps: int) -> dict[str, Any]:
    """CVXPY's ``Problem.solve`` vs the compiled fast path vs bare OSQP on the captured data."""
    scenario = load_scenario(cap.scenario)
    cfg = planner_config(scenario, RunOptions(formulation=cap.formulation))
    decision = make_decision_maker(scenario, cfg)  # a fresh QP, built as the planner builds it
    assert isinstance(decision, DecisionMaker)  # captures are of the QP formulations
    same_shape = (decision.qp.capacity, decision.qp.q_only) == (cap.capacity, cap.q_only)
    qp = decision.qp if same_shape else decision._build(cap.q_only, cap.capacity - cap.q_only)
    by_name = {p.name(): p for p in qp.problem.parameters()}
    for name, value in cap.values.items():
        by_name[name].value = value
    timer = SolverTimer()
    with timer.active():
        status = qp.solve(fast=True)  # compile + OSQP setup + a cold solve
    cold_iters = timer.iterations[-1] if timer.iterations else None
    u_fast = None if qp.u.value is None else np.array(qp.u.value)
    qp.solve(fast=False)  # CVXPY's own compile, not timed
    compiled = qp._compiled
    assert compiled is not None and compiled.solver is not None
    solver = compiled.solver  # set up once, never replaced
    t_plain = _median_ms(lambda: qp.solve(fast=False), max(reps // 10, 3), warmup=1)
    # after those warm-started repetitions CVXPY's own OSQP has converged too (a cold solve may
    # stop at the iteration budget, where the fast path hands over to Clarabel)
    u_plain = None if qp.u.value is None else np.array(qp.u.value)
    t_fast = _median_ms(lambda: qp.solve(fast=True), reps)
    t_bare = _median_ms(lambda: solver.solve(raise_error=False), reps)
    warm = solver.solve(raise_error=False)
    t_data = _median_ms(compiled.problem_data, reps)
    _, q, A, lower, upper = compiled.problem_data()
    t_update = _median_ms(
        lambda: solver.update(q=q, l=lower, u=upper, Ax=A.data), max(reps // 2, 3)
    )
    same = (
        float(np.abs(u_fast - u_plain).max())
        if u_fast is not None and u_plain is not None
        else math.nan
    )
    n_rows = compiled._A_shape[0]
    return {
        "scenario": cap.scenario,
        "replan": cap.replan_index,
        "status": status,
        "variables": compiled._A_shape[1],
        "rows": n_rows,
        "cold_iters": cold_iters,
        "warm_iters": int(warm.info.iter),
        "plain_ms": t_plain,
        "fast_ms": t_fast,
        "bare_ms": t_bare,
        "data_ms": t_data,
        "update_ms": t_update,
        "max_du": same,
    }
