"""One scenario × formulation of the bench, run headless and measured (see :mod:`app.bench`)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.bench.thesis import DISSERTATION, ThesisRow
from app.bench.timing import SolverTimer
from planner import RunOptions, Simulation, load_scenario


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
    prediction: str | None = None,
) -> CaseResult:
    """Run one scenario with one formulation and measure it (see :mod:`app.bench`).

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
                    assert sim.plan is not None  # a replan has just run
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
