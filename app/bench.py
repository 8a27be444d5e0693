"""``ellipsafe bench``: problem sizes and computation time of NLP, QP and QPS, against the thesis.

For each scenario (two_link_hrc, two_link_rrc, itri_hrc, itri_rrc) and formulation (NLP, QP,
QPS) one headless run of :class:`planner.simulation.Simulation` gives the problem size (variables,
equality constraints, safety inequality rows; min–max over replans for QPS), the control steps to
the goal and the time of a replan (mean and p99 of ``time_s``, mean ``linearize_s`` and
``solve_s``, the ratio of p99 to the real-time budget T_c·Δt). Beside each row stand the
dissertation's figures of Tables 5.2 and 5.4 (:data:`DISSERTATION`, hard-coded from the text).

Every ``osqp.OSQP.solve`` call during a run is timed, and so is every Clarabel backup solve
(:class:`planner.qp.CompiledOSQP` hands a QP that OSQP did not converge within its iteration
budget to Clarabel), which gives per replan the time the bare solvers needed; the *floor* of a
scenario/formulation is mean(``linearize_s``) + mean(bare solver time),
and the ratio of the whole mean replan to that floor says how much the rest (CVXPY's parameter
map, the verification passes, fallbacks, bookkeeping) costs.

Two micro-benchmarks run on data captured from a real ITRI human–robot QP replan (the one whose
plan came closest to S_a):

* gradients: values and gradients of every safety row of the horizon by ``link_state`` +
  ``evaluate(gradients=True)`` (analytic) against ``numerical_gradients`` (Algorithm 1);
* solver overhead: ``qp.solve(fast=False)`` (CVXPY's ``Problem.solve``) against
  ``qp.solve(fast=True)`` (:class:`planner.qp.CompiledOSQP`) against the bare
  ``qp._compiled.solver.solve()`` after the update, all warm-started on the same data.

The first replan of every run (CVXPY canonicalisation and OSQP setup happen there) is left out of
the statistics and reported in its own column. Run from the CLI (``ellipsafe bench``) or as
``python -m app.bench``.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.noise_cli import positive_int
from app.output import add_prediction_argument

SCENARIOS = ("two_link_hrc", "two_link_rrc", "itri_hrc", "itri_rrc")
FORMULATIONS = ("nlp", "qp", "qps")
MICRO_SCENARIO = "itri_hrc"


# -- the dissertation's figures ---------------------------------------------------------------


@dataclass(frozen=True)
class ThesisRow:
    """One column of Table 5.2 / 5.4 of the dissertation (Tsai 2014), as published.

    Attributes:
        variables, equalities: "# of variables" / "# of equality constraints" (one merged cell
            per table, the same figure for NLP, QP and QPS).
        inequalities: "# of inequality constraints" ("10~28": varied over iterations, QPS).
        iterations: "# of iterations" (control steps to reach the goal).
        mean_s: "Average solving time (sec)" per iteration.
        taylor_s: "Average time of Taylor series expansion (sec)" (numerical gradients);
            ``None`` where the table has "-" (NLP).
    """

    variables: int
    equalities: int
    inequalities: str
    iterations: int
    mean_s: float
    taylor_s: float | None


def _thesis_table(
    variables: int, equalities: int, cols: dict[str, tuple[str, int, float, float | None]]
) -> dict[str, ThesisRow]:
    return {f: ThesisRow(variables, equalities, *vals) for f, vals in cols.items()}


# The DISSERTATION's published numbers (Tables 5.2 and 5.4, dissertation.txt lines ~1054/1128):
# (inequalities, iterations, average solving time s, average Taylor expansion time s).
DISSERTATION: dict[str, dict[str, ThesisRow]] = {
    "two_link_hrc": _thesis_table(
        96,
        64,
        {
            "nlp": ("16", 334, 6.2853, None),
            "qp": ("512", 337, 0.0096, 0.0036),
            "qps": ("10~28", 334, 0.0069, 0.0013),
        },
    ),
    "two_link_rrc": _thesis_table(
        96,
        64,
        {
            "nlp": ("16", 238, 5.2604, None),
            "qp": ("128", 236, 0.0082, 0.0010),
            "qps": ("20~26", 236, 0.0080, 0.0011),
        },
    ),
    "itri_hrc": _thesis_table(
        252,
        168,
        {
            "nlp": ("12", 258, 44.9334, None),
            "qp": ("1440", 228, 0.0938, 0.0718),
            "qps": ("0~58", 219, 0.0298, 0.0209),
        },
    ),
    "itri_rrc": _thesis_table(
        252,
        168,
        {
            "nlp": ("12", 360, 19.912, None),
            "qp": ("216", 306, 0.0318, 0.0171),
            "qps": ("10~60", 306, 0.0282, 0.0125),
        },
    ),
}


# -- configuration ----------------------------------------------------------------------------


@dataclass(frozen=True)
class BenchConfig:
    """What one bench run covers.

    Attributes:
        scenarios, formulations: the grid.
        max_steps: cap on the control steps of a QP/QPS run (``None``: until the goal or the
            scenario's ``max_steps``).
        nlp_replans: NLP runs stop after this many replans (K) ...
        nlp_budget_s: ... or once their replans took this long (at least one replan).
        reps: repetitions of the micro-benchmarks (the numerical gradient and CVXPY's
            ``Problem.solve`` get a tenth, at least 3).
        micro_scenario: scenario whose QP replan feeds the micro-benchmarks (``None``: skip
            them); it is taken from that scenario's QP run (the scenario must be in the grid
            with ``qp``, otherwise a short extra run provides it).
        quick: label only (shown in the report).
        realtime: also run every QP/QPS case with the real-time deadline T_c·Δt per replan
            (``RunOptions(realtime=True)``, rows "QP rt" / "QPS rt").
        prediction: ``RunOptions.prediction`` of every run ("set" or "point").
        repeats: runs of every QP/QPS case (without deadline); the table shows the run with
            the median mean replan time and lists every run's mean and p99 (the machine is
            shared: a run can be slowed as a whole, e.g. 1.5× at the same iteration counts).
    """

    scenarios: tuple[str, ...] = SCENARIOS
    formulations: tuple[str, ...] = FORMULATIONS
    max_steps: int | None = None
    nlp_replans: int = 10
    nlp_budget_s: float = 60.0
    reps: int = 200
    micro_scenario: str | None = MICRO_SCENARIO
    quick: bool = False
    realtime: bool = True
    repeats: int = 3
    prediction: str = "point"

    @classmethod
    def quick_mode(cls) -> BenchConfig:
        """About a minute: QP/QPS capped at 45 steps, NLP at 3 replans or 4 s per scenario."""
        return cls(max_steps=45, nlp_replans=3, nlp_budget_s=4.0, reps=30, quick=True, repeats=1)


# -- measuring one run ------------------------------------------------------------------------


class SolverTimer:
    """Times every bare solver call while active: ``osqp.OSQP.solve`` and the Clarabel backup
    (:meth:`planner.qp.CompiledOSQP._clarabel`), class-level patches restored on exit.

    ``total`` is the accumulated wall-clock time of those calls and ``calls`` the number of OSQP
    solves; OSQP's own iteration counts are kept in ``iterations``, the Clarabel solves counted in
    ``backups``.
    """

    def __init__(self) -> None:
        self.total = 0.0
        self.calls = 0
        self.backups = 0
        self.iterations: list[int] = []

    @contextlib.contextmanager
    def active(self) -> Iterator[SolverTimer]:
        import osqp

        from planner.qp import CompiledOSQP

        original = osqp.OSQP.solve
        original_backup = CompiledOSQP._clarabel
        timer = self

        def timed(solver: Any, *args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            result = original(solver, *args, **kwargs)
            timer.total += time.perf_counter() - t0
            timer.calls += 1
            with contextlib.suppress(AttributeError):
                timer.iterations.append(int(result.info.iter))
            return result

        def timed_backup(compiled: Any, *args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            result = original_backup(compiled, *args, **kwargs)
            timer.total += time.perf_counter() - t0
            timer.backups += 1
            return result

        osqp.OSQP.solve = timed  # type: ignore[method-assign]
        CompiledOSQP._clarabel = timed_backup  # type: ignore[method-assign]
        try:
            yield self
        finally:
            osqp.OSQP.solve = original  # type: ignore[method-assign]
            CompiledOSQP._clarabel = original_backup  # type: ignore[method-assign]


@dataclass
class Capture:
    """A QP replan frozen for the micro-benchmarks: the plan, the prediction, the QP's data."""

    scenario: str
    replan_index: int
    max_si: float
    z: np.ndarray
    centers: np.ndarray
    matrices: np.ndarray
    velocities: np.ndarray
    values: dict[str, np.ndarray]  # every CVXPY parameter of the QP, by name
    formulation: str
    capacity: int
    q_only: int = 0


@dataclass
class CaseResult:
    """One scenario × formulation: sizes, steps to goal, timing, coverage, the thesis's row."""

    scenario: str
    formulation: str
    n_variables: int
    n_equalities: int
    ineq_min: int
    ineq_max: int
    steps_to_goal: int | None
    n_steps: int
    n_replans: int
    timed_replans: int
    coverage: str
    budget_ms: float
    first_ms: float
    mean_ms: float
    p99_ms: float
    linearize_ms: float
    solve_ms: float
    solver_ms: float | None
    osqp_iters: float | None
    backup_solves: int
    floor_ms: float | None
    fallbacks: int
    errors: int
    max_si: float
    realtime: bool = False
    deadline_hits: int = 0
    S_a: float = 1.0
    thesis: ThesisRow | None = None
    capture: Capture | None = field(default=None, repr=False)
    runs_mean_ms: tuple[float, ...] = ()  # every repetition's mean (this row: the median one)
    runs_p99_ms: tuple[float, ...] = ()  # ... and p99, in the same order
    runs_agree: bool = True  # every repetition had the same steps to goal and max SI

    @property
    def p99_budget(self) -> float:
        """p99 replan time over the real-time budget T_c·Δt."""
        return self.p99_ms / self.budget_ms

    @property
    def floor_ratio(self) -> float | None:
        """Whole mean replan over the floor (mean linearisation + mean bare solver time)."""
        if self.floor_ms is None or self.floor_ms <= 0:
            return None
        return self.mean_ms / self.floor_ms


def _capture(name: str, index: int, sim: Any) -> Capture:
    qp = sim.decision.qp
    pred = sim.prediction
    return Capture(
        scenario=name,
        replan_index=index,
        max_si=float(sim.plan.max_si),
        z=np.array(sim.plan.z),
        centers=np.array(pred.centers),
        matrices=np.array(pred.planning_matrices),
        velocities=np.array(pred.velocities),
        values={
            p.name(): np.array(p.value) for p in qp.problem.parameters() if p.value is not None
        },
        formulation=sim.options.formulation,
        capacity=qp.capacity,
        q_only=qp.q_only,
    )


def run_case(
    name: str,
    formulation: str,
    *,
    max_steps: int | None = None,
    max_replans: int | None = None,
    time_budget_s: float | None = None,
    capture: bool = False,
    progress: Callable[[str], None] | None = None,
    realtime: bool = False,
    prediction: str = "point",
) -> CaseResult:
    """Run one scenario with one formulation and measure it (see the module docstring).

    Args:
        name: scenario name or path.
        formulation: ``"nlp"``, ``"qp"`` or ``"qps"``.
        max_steps: stop after this many control steps (``None``: the scenario's ``max_steps``);
            the run stops at the goal in any case.
        max_replans: stop after this many replans.
        time_budget_s: stop once the replans took this long in total.
        capture: keep the replan whose plan came closest to S_a (QP/QPS) as a :class:`Capture`.
        progress: called with a short status line now and then.
        realtime: each replan ends within T_c·Δt (``RunOptions.realtime``).
    """
    from planner.scenario import load_scenario
    from planner.simulation import RunOptions, Simulation

    scenario = load_scenario(name)
    sim = Simulation(
        scenario, RunOptions(formulation=formulation, realtime=realtime, prediction=prediction)
    )
    total = max_steps or scenario.max_steps
    osqp_per_replan: list[float] = []
    iters_per_replan: list[int] = []
    timer = SolverTimer()
    best: Capture | None = None
    stop = "goal"
    spent = 0.0
    with timer.active():
        for _ in range(total):
            before, n_iter = timer.total, len(timer.iterations)
            n_rep = len(sim.log.replans)
            sim.step()
            if len(sim.log.replans) > n_rep:
                osqp_per_replan.append(timer.total - before)
                iters_per_replan.append(sum(timer.iterations[n_iter:]))
                spent += sim.log.replans[-1]["time_s"]
                if capture and formulation != "nlp" and len(sim.log.replans) > 1:
                    si = sim.plan.max_si
                    if np.isfinite(si) and (best is None or si > best.max_si):
                        best = _capture(scenario.name, len(sim.log.replans) - 1, sim)
                if progress is not None and len(sim.log.replans) % 25 == 0:
                    progress(f"{name} {formulation}: {len(sim.log.replans)} replans")
            if sim.log.steps_to_goal is not None:
                stop = "goal"
                break
            if max_replans is not None and len(sim.log.replans) >= max_replans:
                stop = "replans"
                break
            if time_budget_s is not None and spent >= time_budget_s:
                stop = "budget"
                break
        else:
            stop = "steps"
    return _result(
        sim, scenario, formulation, osqp_per_replan, iters_per_replan, stop, best, timer.backups
    )


def _plural(k: int, word: str) -> str:
    return f"{k} {word}" if k == 1 else f"{k} {word}s"


def _result(
    sim: Any,
    scenario: Any,
    formulation: str,
    osqp_per_replan: list[float],
    iters_per_replan: list[int],
    stop: str,
    capture: Capture | None,
    backups: int = 0,
) -> CaseResult:
    log = sim.log
    replans = log.replans
    timed = replans[1:] if len(replans) > 1 else replans
    osqp_t = osqp_per_replan[1:] if len(osqp_per_replan) > 1 else osqp_per_replan
    iters = iters_per_replan[1:] if len(iters_per_replan) > 1 else iters_per_replan

    def ms(key: str, rows: list[dict[str, Any]]) -> np.ndarray:
        return 1e3 * np.array([r[key] for r in rows], dtype=float)

    times = ms("time_s", timed)
    lin = ms("linearize_s", timed)
    rows = [r["n_safety_constraints"] for r in replans if r["passes"] > 0] or [0]
    decision = sim.decision
    if formulation == "nlp":
        n_var, n_eq = int(decision.n_variables), 0
    else:
        n_var, n_eq = int(decision.qp.n_variables), int(decision.qp.n_equalities)
    uses_osqp = formulation != "nlp"
    solver_ms = 1e3 * float(np.mean(osqp_t)) if uses_osqp and osqp_t else None
    n_steps = len(log.steps)
    coverage = {
        "goal": f"all {len(replans)} replans, to the goal",
        "steps": f"capped at {n_steps} steps ({len(replans)} replans), goal not reached",
        "replans": f"first {_plural(len(replans), 'replan')} only ({_plural(n_steps, 'step')})",
        "budget": f"first {_plural(len(replans), 'replan')} only "
        f"({_plural(n_steps, 'step')}, time budget)",
    }[stop]
    if stop == "steps" and n_steps >= scenario.max_steps:
        coverage = f"all {len(replans)} replans, goal NOT reached in {n_steps} steps"
    return CaseResult(
        scenario=scenario.name,
        formulation=formulation,
        n_variables=n_var,
        n_equalities=n_eq,
        ineq_min=int(min(rows)),
        ineq_max=int(max(rows)),
        steps_to_goal=log.steps_to_goal,
        n_steps=n_steps,
        n_replans=len(replans),
        timed_replans=len(timed),
        coverage=coverage,
        budget_ms=1e3 * scenario.Tc * scenario.dt,
        first_ms=1e3 * float(replans[0]["time_s"]) if replans else math.nan,
        mean_ms=float(times.mean()) if times.size else math.nan,
        p99_ms=float(np.percentile(times, 99)) if times.size else math.nan,
        linearize_ms=float(lin.mean()) if lin.size else math.nan,
        solve_ms=float(ms("solve_s", timed).mean()) if timed else math.nan,
        solver_ms=solver_ms,
        osqp_iters=float(np.mean(iters)) if uses_osqp and iters else None,
        backup_solves=backups,
        floor_ms=(float(lin.mean()) + solver_ms) if solver_ms is not None else None,
        fallbacks=int(sum(r["fallback"] is not None for r in replans)),
        errors=int(sum(str(r["status"]).startswith("error") for r in replans)),
        max_si=float(max((s.si for s in log.steps), default=0.0)),
        realtime=bool(sim.options.realtime),
        deadline_hits=int(sum(bool(r.get("deadline_hit")) for r in replans)),
        S_a=float(sim.config.safety.S_a),
        thesis=DISSERTATION.get(scenario.name, {}).get(formulation),
        capture=capture,
    )


# -- micro-benchmarks -------------------------------------------------------------------------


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
    from planner.safety import SafetyParams, evaluate, numerical_gradients
    from planner.scenario import load_scenario
    from planner.simulation import RunOptions, planner_config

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
    from planner.scenario import load_scenario
    from planner.simulation import RunOptions, make_decision_maker, planner_config

    scenario = load_scenario(cap.scenario)
    cfg = planner_config(scenario, RunOptions(formulation=cap.formulation))
    decision = make_decision_maker(scenario, cfg)  # a fresh QP, built as the planner builds it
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
    t_plain = _median_ms(lambda: qp.solve(fast=False), max(reps // 10, 3), warmup=1)
    # after those warm-started repetitions CVXPY's own OSQP has converged too (a cold solve may
    # stop at the iteration budget, where the fast path hands over to Clarabel)
    u_plain = None if qp.u.value is None else np.array(qp.u.value)
    t_fast = _median_ms(lambda: qp.solve(fast=True), reps)
    t_bare = _median_ms(lambda: compiled.solver.solve(raise_error=False), reps)
    warm = compiled.solver.solve(raise_error=False)
    t_data = _median_ms(compiled.problem_data, reps)
    _, q, A, lower, upper = compiled.problem_data()
    t_update = _median_ms(
        lambda: compiled.solver.update(q=q, l=lower, u=upper, Ax=A.data), max(reps // 2, 3)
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


# -- the whole bench --------------------------------------------------------------------------


@dataclass
class BenchReport:
    """All results of one bench run."""

    config: BenchConfig
    cases: list[CaseResult]
    gradients: dict[str, Any] | None
    overhead: dict[str, Any] | None
    machine: dict[str, str]
    elapsed_s: float


def machine_info() -> dict[str, str]:
    """Platform, CPU model, cores and the versions of the numerical stack."""
    import cvxpy
    import osqp
    import scipy

    cpu = platform.processor() or "unknown"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        usable = os.cpu_count() or 0
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu": cpu,
        "cores": f"{os.cpu_count()} ({usable} usable)",
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "cvxpy": cvxpy.__version__,
        "osqp": getattr(osqp, "__version__", "?"),
        "load": " ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "?",
    }


def machine_line(info: dict[str, str]) -> str:
    """The machine in one line."""
    return (
        f"{info['platform']}, Python {info['python']}, CPU {info['cpu']}, {info['cores']} cores; "
        f"numpy {info['numpy']}, scipy {info['scipy']}, cvxpy {info['cvxpy']}, "
        f"osqp {info['osqp']}; load average {info.get('load', '?')} (1/5/15 min, at the end)"
    )


def median_run(runs: Sequence[CaseResult]) -> CaseResult:
    """The run with the median mean replan time (the lower middle one of an even number), with
    every run's mean and p99 attached in run order."""
    order = sorted(range(len(runs)), key=lambda i: runs[i].mean_ms)
    chosen = runs[order[(len(runs) - 1) // 2]]
    chosen.runs_mean_ms = tuple(r.mean_ms for r in runs)
    chosen.runs_p99_ms = tuple(r.p99_ms for r in runs)
    chosen.runs_agree = len({(r.steps_to_goal, round(r.max_si, 9)) for r in runs}) == 1
    return chosen


def run_bench(config: BenchConfig, progress: Callable[[str], None] | None = None) -> BenchReport:
    """Every case of the grid, then the micro-benchmarks on the captured QP replan."""
    t0 = time.perf_counter()
    say = progress or (lambda _msg: None)
    cases: list[CaseResult] = []
    capture: Capture | None = None
    for name in config.scenarios:
        for form in config.formulations:
            say(f"{name} {form} ...")
            nlp = form == "nlp"
            runs = [
                run_case(
                    name,
                    form,
                    max_steps=config.max_steps,
                    max_replans=config.nlp_replans if nlp else None,
                    time_budget_s=config.nlp_budget_s if nlp else None,
                    capture=form == "qp" and name == config.micro_scenario and i == 0,
                    progress=progress,
                    prediction=config.prediction,
                )
                for i in range(1 if nlp else max(config.repeats, 1))
            ]
            case = median_run(runs)
            say(f"{name} {form}: {case.coverage}, mean {case.mean_ms:.2f} ms")
            cases.append(case)
            capture = next((r.capture for r in runs if r.capture is not None), capture)
            if config.realtime and not nlp:
                say(f"{name} {form} real time ...")
                case = run_case(
                    name,
                    form,
                    max_steps=config.max_steps,
                    progress=progress,
                    realtime=True,
                    prediction=config.prediction,
                )
                say(f"{name} {form} rt: {case.coverage}, {case.deadline_hits} deadline hits")
                cases.append(case)
    gradients = overhead = None
    if config.micro_scenario is not None:
        if capture is None:
            say(f"capturing a {config.micro_scenario} QP replan ...")
            steps = min(config.max_steps or 60, 60)
            capture = run_case(
                config.micro_scenario,
                "qp",
                max_steps=steps,
                capture=True,
                prediction=config.prediction,
            ).capture
        if capture is not None:
            say("micro-benchmarks: gradients ...")
            gradients = bench_gradients(capture, config.reps)
            say("micro-benchmarks: solver overhead ...")
            overhead = bench_overhead(capture, config.reps)
    for case in cases:
        case.capture = None
    return BenchReport(
        config=config,
        cases=cases,
        gradients=gradients,
        overhead=overhead,
        machine=machine_info(),
        elapsed_s=time.perf_counter() - t0,
    )


# -- output -----------------------------------------------------------------------------------

CSV_COLUMNS = (
    "scenario",
    "formulation",
    "n_variables",
    "n_equalities",
    "ineq_min",
    "ineq_max",
    "steps_to_goal",
    "n_steps",
    "n_replans",
    "timed_replans",
    "coverage",
    "budget_ms",
    "first_ms",
    "mean_ms",
    "p99_ms",
    "p99_budget",
    "linearize_ms",
    "solve_ms",
    "solver_ms",
    "osqp_iters",
    "backup_solves",
    "floor_ms",
    "floor_ratio",
    "fallbacks",
    "errors",
    "max_si",
    "realtime",
    "deadline_hits",
    "thesis_variables",
    "thesis_equalities",
    "thesis_inequalities",
    "thesis_iterations",
    "thesis_mean_ms",
    "thesis_taylor_ms",
    "runs_mean_ms",
    "runs_p99_ms",
)

TABLE_COLUMNS = (
    "scenario",
    "form.",
    "variables (thesis)",
    "equalities (thesis)",
    "inequalities (thesis)",
    "steps to goal (thesis)",
    "mean ms (thesis)",
    "p99 ms",
    "p99 / T_c·Δt",
    "linearize ms (thesis Taylor)",
    "solve ms",
    "solver ms",
    "OSQP iters",
    "Clarabel solves",
    "floor ms",
    "mean / floor",
    "first ms",
    "fallbacks",
    "deadline hits",
    "max SI",
    "coverage",
)


def csv_rows(report: BenchReport) -> list[dict[str, Any]]:
    """One flat dict per case, keys :data:`CSV_COLUMNS`."""
    rows = []
    for c in report.cases:
        t = c.thesis
        row = {k: v for k, v in asdict(c).items() if k in CSV_COLUMNS}
        row.update(
            p99_budget=c.p99_budget,
            floor_ratio=c.floor_ratio,
            thesis_variables=t.variables if t else None,
            thesis_equalities=t.equalities if t else None,
            thesis_inequalities=t.inequalities if t else None,
            thesis_iterations=t.iterations if t else None,
            thesis_mean_ms=1e3 * t.mean_s if t else None,
            thesis_taylor_ms=1e3 * t.taylor_s if t and t.taylor_s is not None else None,
            runs_mean_ms=";".join(f"{x:.3f}" for x in c.runs_mean_ms) or None,
            runs_p99_ms=";".join(f"{x:.3f}" for x in c.runs_p99_ms) or None,
        )
        rows.append({k: row.get(k) for k in CSV_COLUMNS})
    return rows


def _num(x: float | None, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if abs(x) >= 1000:
        return f"{x:,.0f}"
    return f"{x:.{digits}f}"


def _beside(ours: str, thesis: str | None) -> str:
    return ours if thesis is None else f"{ours} ({thesis})"


def table_rows(report: BenchReport) -> list[list[str]]:
    """The cells of the main table, columns :data:`TABLE_COLUMNS`."""
    out = []
    for c in report.cases:
        t = c.thesis
        ineq = str(c.ineq_min) if c.ineq_min == c.ineq_max else f"{c.ineq_min}–{c.ineq_max}"
        goal = str(c.steps_to_goal) if c.steps_to_goal is not None else "–"
        out.append(
            [
                c.scenario,
                c.formulation.upper() + (" rt" if c.realtime else ""),
                _beside(str(c.n_variables), str(t.variables) if t else None),
                _beside(str(c.n_equalities), str(t.equalities) if t else None),
                _beside(ineq, t.inequalities if t else None),
                _beside(goal, str(t.iterations) if t else None),
                _beside(_num(c.mean_ms), _num(1e3 * t.mean_s, 1) if t else None),
                _num(c.p99_ms),
                _num(c.p99_budget),
                _beside(
                    _num(c.linearize_ms, 3) if c.formulation != "nlp" else "–",
                    _num(1e3 * t.taylor_s, 1) if t and t.taylor_s is not None else "–",
                ),
                _num(c.solve_ms),
                _num(c.solver_ms),
                _num(c.osqp_iters, 0),
                str(c.backup_solves) if c.formulation != "nlp" else "–",
                _num(c.floor_ms),
                _num(c.floor_ratio),
                _num(c.first_ms, 0),
                f"{c.fallbacks}" + (f" ({c.errors} errors)" if c.errors else ""),
                f"{c.deadline_hits}" if c.realtime else "–",
                _num(c.max_si, 4),
                c.coverage,
            ]
        )
    return out


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def targets(report: BenchReport) -> list[tuple[str, bool | None, str]]:
    """The issue's targets: (what, met? (None: not measured), the measured figure)."""
    by = {(c.scenario, c.formulation): c for c in report.cases if not c.realtime}
    out: list[tuple[str, bool | None, str]] = []
    for form, limit in (("qp", 10.0), ("qps", 5.0)):
        c = by.get(("itri_hrc", form))
        what = f"ITRI human–robot {form.upper()} mean replan ≤ {limit:g} ms"
        if c is None:
            out.append((what, None, "not run"))
        else:
            runs = (
                f"; runs {', '.join(f'{x:.2f}' for x in c.runs_mean_ms)}"
                if len(c.runs_mean_ms) > 1
                else ""
            )
            out.append((what, c.mean_ms <= limit, f"{c.mean_ms:.2f} ms{runs}"))
    qp_cases = [c for c in report.cases if c.formulation != "nlp" and not c.realtime]
    rt_cases = [c for c in report.cases if c.realtime]
    for group, label in ((qp_cases, ""), (rt_cases, " with the real-time deadline")):
        if not group:
            continue
        over = [f"{c.scenario} {c.formulation.upper()}" for c in group if c.p99_budget > 1]
        worst = max(group, key=lambda c: c.p99_budget)
        unsafe = [f"{c.scenario} {c.formulation.upper()}" for c in group if c.max_si > c.S_a + 1e-3]
        single = max(
            ((p / c.budget_ms, c) for c in group for p in c.runs_p99_ms if len(c.runs_p99_ms) > 1),
            key=lambda pc: pc[0],
            default=None,
        )
        out.append(
            (
                f"every QP/QPS p99 replan ≤ T_c·Δt{label}",
                not over,
                f"worst {worst.scenario} {worst.formulation.upper()} {worst.p99_budget:.2f}×"
                + (f"; over: {', '.join(over)}" if over else "")
                + (
                    f"; worst single run {single[1].scenario} {single[1].formulation.upper()} "
                    f"{single[0]:.2f}×"
                    if single is not None
                    else ""
                )
                + (f"; SI above S_a + 1e-3 in {', '.join(unsafe)}" if unsafe else ""),
            )
        )
    ratios = [(c.floor_ratio, c) for c in qp_cases if c.floor_ratio is not None]
    if ratios:
        over = [f"{c.scenario} {c.formulation.upper()}" for r, c in ratios if r > 2]
        r, c = max(ratios, key=lambda rc: rc[0])
        out.append(
            (
                "whole mean replan ≤ 2× floor (mean linearize + bare OSQP/Clarabel)",
                not over,
                f"worst {c.scenario} {c.formulation.upper()} {r:.2f}×"
                + (f"; over: {', '.join(over)}" if over else ""),
            )
        )
    return out


def render_markdown(report: BenchReport) -> str:
    """The whole report as markdown."""
    cfg = report.config
    mode = "quick" if cfg.quick else "normal"
    cap = f"capped at {cfg.max_steps} control steps" if cfg.max_steps else "run to the goal"
    parts = [
        f"# ellipsafe bench ({mode} mode)",
        "",
        f"Machine: {machine_line(report.machine)}.",
        "",
        f"QP/QPS runs: {cap} (or the scenario's max_steps). NLP runs: only the first "
        f"{cfg.nlp_replans} replans, or fewer once they took {cfg.nlp_budget_s:g} s "
        "(see *coverage*). Statistics leave out the first replan of each run (CVXPY "
        "canonicalisation, OSQP setup; its time is *first ms*). In brackets: the "
        "dissertation's figures (Tsai 2014, Tables 5.2 and 5.4; its times are means per "
        "iteration, its linearisation column is the numerical Taylor expansion).",
        "",
        _md_table(TABLE_COLUMNS, table_rows(report)),
        "",
        "*Columns*: inequalities = safety rows of the (last-pass) QP, min–max over replans "
        "(NLP: its nonlinear safety constraints, besides linear state bounds); NLP has no "
        "equalities (states eliminated through the dynamics) and N·N_j variables. "
        "T_c·Δt = the real-time budget (30 ms with a human, 10 ms with a master robot). "
        "*solver ms* = time inside `osqp.OSQP.solve` and the Clarabel backup solves per replan, "
        "*OSQP iters* = ADMM iterations per replan (all passes and fallbacks), *Clarabel "
        "solves* = backup solves in the whole run (OSQP out of its iteration budget, and "
        "every QP after that while the plan rides the rows it could not finish on); "
        "*floor* = mean linearize + solver ms; *mean / floor* = whole mean replan over it. "
        "*rt* rows: the same run with the real-time deadline T_c·Δt per replan (what is left "
        "of it bounds each solve, OSQP leaving its Clarabel backup the time a backup takes; "
        "once it is spent no further verification pass or evasive solve starts, the best "
        "verified plan or a fallback is taken); *deadline hits* "
        "= replans that ran out of it. *max SI* = the largest ground-truth SI of the run.",
    ]
    g = report.gradients
    if g is not None:
        parts += [
            "",
            f"## Analytic vs numerical gradients ({g['scenario']}, replan {g['replan']})",
            "",
            f"Values and gradients of all {g['rows']} safety rows ({g['pairs']} pairs) of "
            "one horizon; median of repetitions.",
            "",
            _md_table(
                ("method", "median ms"),
                [
                    ["analytic: link_state + evaluate(gradients=True)", _num(g["analytic_ms"], 3)],
                    ["numerical: numerical_gradients (Algorithm 1)", _num(g["numerical_ms"], 3)],
                    ["speed-up", f"{g['speedup']:.1f}×"],
                ],
            ),
            "",
            f"max |analytic − numerical| = {g['rel_diff']:.1e} of the largest entry.",
        ]
    o = report.overhead
    if o is not None:
        parts += [
            "",
            f"## CVXPY overhead vs OSQP alone ({o['scenario']}, replan {o['replan']})",
            "",
            f"The captured QP ({o['variables']} variables, {o['rows']} rows, status "
            f"{o['status']}; {o['cold_iters']} OSQP iterations cold, {o['warm_iters']} when "
            "re-solved warm): median time per solve, all warm-started on the same data.",
            "",
            _md_table(
                ("path", "median ms"),
                [
                    ["qp.solve(fast=False): CVXPY Problem.solve", _num(o["plain_ms"], 3)],
                    ["qp.solve(fast=True): compiled parameter map + OSQP", _num(o["fast_ms"], 3)],
                    ["bare qp._compiled.solver.solve()", _num(o["bare_ms"], 3)],
                    ["(fast path's problem_data() alone)", _num(o["data_ms"], 3)],
                    [
                        "(OSQP update(q, l, u, Ax) alone: new A, KKT refactorisation)",
                        _num(o["update_ms"], 3),
                    ],
                ],
            ),
            "",
            f"max |u_fast − u_plain| = {o['max_du']:.1e} rad/s² (the fast path's first solve "
            "against CVXPY's own, warm-started).",
        ]
    repeated = [c for c in report.cases if len(c.runs_mean_ms) > 1]
    if repeated:
        parts += [
            "",
            f"## Repetitions ({len(repeated[0].runs_mean_ms)} runs of every QP/QPS case)",
            "",
            "The table shows the run with the median mean replan time; every run, in order. "
            + (
                "Every run of a case had the same steps to goal and max SI: only the clock differs."
                if all(c.runs_agree for c in repeated)
                else "Steps to goal or max SI differed between runs of: "
                + ", ".join(
                    f"{c.scenario} {c.formulation.upper()}" for c in repeated if not c.runs_agree
                )
                + "."
            ),
            "",
            _md_table(
                ("scenario", "form.", "mean ms of the runs", "p99 / T_c·Δt of the runs"),
                [
                    [
                        c.scenario,
                        c.formulation.upper(),
                        ", ".join(_num(x) for x in c.runs_mean_ms),
                        ", ".join(_num(x / c.budget_ms) for x in c.runs_p99_ms),
                    ]
                    for c in repeated
                ],
            ),
        ]
    parts += ["", "## Targets", ""]
    for what, met, figure in targets(report):
        verdict = "not measured" if met is None else ("met" if met else "NOT met")
        parts.append(f"- {what}: **{verdict}** ({figure})")
    parts += ["", f"Bench took {report.elapsed_s:.0f} s.", ""]
    return "\n".join(parts)


def write_report(report: BenchReport, out: Path) -> tuple[Path, Path]:
    """Write bench.md and bench.csv into ``out``; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    md, csv_path = out / "bench.md", out / "bench.csv"
    md.write_text(render_markdown(report), encoding="utf-8")
    with csv_path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for row in csv_rows(report):
            writer.writerow(
                {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()}
            )
    return md, csv_path


# -- command line -----------------------------------------------------------------------------


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="about a minute: capped runs")
    p.add_argument("--out", type=Path, default=Path("runs/bench"), help="output folder")
    p.add_argument(
        "--scenarios", nargs="+", choices=SCENARIOS, default=None, help="subset of scenarios"
    )
    p.add_argument("--formulations", nargs="+", choices=FORMULATIONS, default=None, help="subset")
    p.add_argument(
        "--repeats",
        type=positive_int,
        default=None,
        help="runs of every QP/QPS case; the table shows the median one (default 3, --quick 1)",
    )
    add_prediction_argument(p)
    p.add_argument(
        "--no-realtime",
        action="store_true",
        help="skip the QP/QPS runs with the real-time deadline (rows 'rt')",
    )
    from app.scaling import add_arguments as add_scaling_arguments

    add_scaling_arguments(p)  # --scaling and its options (app/scaling.py)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``bench`` sub-command to the ``ellipsafe`` parser."""
    p = sub.add_parser("bench", help="problem sizes and replan times of NLP/QP/QPS vs the thesis")
    _add_arguments(p)
    p.set_defaults(func=cmd_bench)


def config_from_args(args: argparse.Namespace) -> BenchConfig:
    """BenchConfig of the parsed arguments."""
    cfg = BenchConfig.quick_mode() if args.quick else BenchConfig()
    changes: dict[str, Any] = {}
    if args.scenarios:
        changes["scenarios"] = tuple(args.scenarios)
    if args.formulations:
        changes["formulations"] = tuple(args.formulations)
    if args.no_realtime:
        changes["realtime"] = False
    if args.repeats is not None:
        changes["repeats"] = args.repeats
    changes["prediction"] = args.prediction
    return BenchConfig(**{**asdict(cfg), **changes})


def cmd_bench(args: argparse.Namespace) -> int:
    """Run the bench, write bench.md / bench.csv, print the table and the machine."""
    from app.output import writable_folder
    from app.scaling import cmd_scaling, refuse_scaling_options

    if args.scaling:
        return cmd_scaling(args)
    refuse_scaling_options(args)
    cfg = config_from_args(args)
    writable_folder(args.out)  # before the bench, not after it

    def say(msg: str) -> None:
        print(f"[bench] {msg}", file=sys.stderr, flush=True)

    report = run_bench(cfg, progress=say)
    md, csv_path = write_report(report, args.out)
    print(render_markdown(report))
    print(f"wrote {md} and {csv_path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m app.bench [--quick] [--out DIR]``: the same as ``ellipsafe bench`` (same
    messages and exit codes)."""
    from app.cli import main as cli_main

    return cli_main(["bench", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
