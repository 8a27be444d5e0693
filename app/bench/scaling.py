"""``ellipsafe bench --scaling``: how a replan's cost and safety grow with the horizon N and the
number of agent ellipsoids.

Two series, each run with QP and QPS, every run capped at ``--steps`` control steps (the
first replan, CVXPY's canonicalisation and OSQP's setup, is left out of the statistics as in
``ellipsafe bench``):

* **horizon**: ``itri_hrc`` with its horizon N replaced (default 12, 24, 48, 96; k_p follows
  the scenario's rule k_p = k_p_factor·N/k_po);
* **agents**: ``itri_hrc`` with its worker replaced by n moving spheres (default 20, 40, 80,
  160 ellipsoids) generated from ``--seed`` (:func:`sphere_agents`; the spheres of a smaller
  count are the first ones of a larger count).

Per run: mean and p99 replan time, mean linearisation and bare-solver time, the mean time of
the agents' prediction before each replan (not part of the replan time), OSQP iterations
and Clarabel backup solves per replan, verification passes, the size of the QP (variables, rows
and non-zeros of OSQP's A), the time to build the planner (two CVXPY problems, the QP and its
soft twin, each canonicalised), the peak memory that build and the first replan add (a second
build in a forked child: its peak RSS over its RSS at the fork) and the bench process's peak RSS
after the run (monotone over the whole bench), fallbacks, the largest ground-truth SI and the
steps over S_a, silent and agent-caused (:func:`planner.run_log.summarize`).
A log–log plot of the mean replan time against N and against the safety rows, with the
least-squares slopes, goes to the output folder with the table (scaling.md, .csv, .json).
"""

from __future__ import annotations

import dataclasses
import math
import os
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.bench.config import MAX_AGENTS, ScalingConfig
from app.bench.timing import SolverTimer, machine_info
from planner import DecisionMaker, RunOptions, Simulation, load_scenario
from planner.agents.human import FreeEllipsoids, HumanAgents
from planner.agents.prediction_set import PERSON_MAX_ACCELERATION, PERSON_MAX_SPEED
from planner.agents.world import Keyframes
from planner.exceptions import EllipsafeError
from planner.run_log import summarize
from planner.scenario.reader import N_RANGE

# Moving spheres (agent series): centres in a box beside the ITRI arm, on the worker's side,
# keyframed through SPHERE_WAYPOINTS random points (minimum-jerk segments, at rest at each).
SPHERE_BOX = (np.array([0.6, -0.6, -0.2]), np.array([1.1, 0.7, 0.6]))  # m
SPHERE_RADII = (0.04, 0.09)  # m
SPHERE_WAYPOINTS = 4
SPHERE_SEGMENT_S = (1.0, 2.0)  # duration of one segment (s), at least what the bounds allow
SPHERE_BOUND_SHARE = 0.98  # of the declared bounds the spheres' peaks use (sampling: a hair in)


@dataclass
class ScalingCase:
    """One run of a series (see the module docstring for the columns)."""

    series: str
    formulation: str
    N: int
    n_agents: int
    candidate_rows: int  # 2 N_e N_o N: every safety row of the full QP
    rows_max: int  # safety rows of the (last-pass) QP, max over replans
    n_variables: int  # OSQP's x
    n_constraints: int  # OSQP's rows (equalities, bounds, safety, ...)
    nnz_A: int
    nnz_P: int
    build_ms: float
    build_peak_mb: float | None
    rss_mb: float
    first_ms: float
    mean_ms: float
    p99_ms: float
    cpu_ms: float  # mean CPU time (this process) of a control step with a replan
    linearize_ms: float
    predict_ms: float  # the agents' measurement and prediction before each replan (not in mean)
    solver_ms: float
    osqp_iters: float
    clarabel_solves: int
    passes: float
    n_steps: int
    n_replans: int
    reached_goal: bool
    fallbacks: int
    errors: int
    max_si: float
    silent_steps: int  # ground-truth SI over S_a that the planner did not see coming
    agent_caused_steps: int  # ... that an agent caused (planner.run_log.summarize)
    S_a: float
    budget_ms: float


@dataclass
class ScalingReport:
    config: ScalingConfig
    cases: list[ScalingCase]
    machine: dict[str, str]
    wall_s: float


# -- the scenarios ----------------------------------------------------------------------------


def with_horizon(scenario: Any, N: int) -> Any:
    """``scenario`` with horizon N (k_p = k_p_factor·N/k_po, the loader's rule)."""
    if not max(N_RANGE[0], scenario.Tc) <= N <= N_RANGE[1]:
        raise ValueError(
            f"horizon N = {N} must lie in [{max(N_RANGE[0], scenario.Tc)}, {N_RANGE[1]}]"
        )
    params = dict(scenario.params)
    params["k_p"] = params["k_p_factor"] * N / params["k_po"]
    return dataclasses.replace(scenario, N=N, params=params)


def sphere_agents(n: int, seed: int, dt: float) -> Any:
    """n moving spheres (HumanAgents of free ellipsoids): the first n of the seed's sequence.

    Each sphere has a radius in SPHERE_RADII and visits SPHERE_WAYPOINTS points drawn uniformly
    in SPHERE_BOX, each segment lasting a time drawn from SPHERE_SEGMENT_S (minimum jerk, at
    rest at every waypoint; at rest after the last), lengthened where needed so that the
    sphere keeps within a person's declared bounds (PERSON_MAX_SPEED, PERSON_MAX_ACCELERATION,
    the scenario's defaults): a minimum-jerk segment of length d and duration T peaks at
    1.875 d/T and 5.774 d/T² (10/√3). Otherwise the bench's own agents would move faster than
    the prediction set allows, and their violations would be the bench's, not the planner's.
    """
    if not 1 <= n <= MAX_AGENTS:
        raise ValueError(f"the agent count must lie in [1, {MAX_AGENTS}], got {n}")
    rng = np.random.default_rng(seed)
    lo, hi = SPHERE_BOX
    count = max(n, MAX_AGENTS)  # draw the whole sequence: a smaller n is a prefix of it
    radii = rng.uniform(*SPHERE_RADII, size=count)[:n]
    points = rng.uniform(lo, hi, size=(count, SPHERE_WAYPOINTS, 3))[:n]
    seg = rng.uniform(*SPHERE_SEGMENT_S, size=(count, SPHERE_WAYPOINTS - 1))[:n]
    d = np.linalg.norm(np.diff(points, axis=1), axis=-1)  # (n, waypoints − 1)
    v_max, a_max = (
        SPHERE_BOUND_SHARE * PERSON_MAX_SPEED,
        SPHERE_BOUND_SHARE * PERSON_MAX_ACCELERATION,
    )
    seg = np.maximum(seg, np.maximum(1.875 * d / v_max, np.sqrt(10 / np.sqrt(3) * d / a_max)))
    times = np.concatenate([np.zeros((n, 1)), np.cumsum(seg, axis=1)], axis=1)
    paths = tuple(Keyframes(times[i], points[i]) for i in range(n))
    motion = FreeEllipsoids(
        names=tuple(f"sphere{i}" for i in range(n)),
        radii=np.repeat(radii[:, None], 3, axis=1),
        axes=np.broadcast_to(np.eye(3), (n, 3, 3)).copy(),
        paths=paths,
    )
    return HumanAgents(motion, dt=dt, groups={})


def with_spheres(scenario: Any, n: int, seed: int) -> Any:
    """``scenario`` with its agents replaced by :func:`sphere_agents`."""
    return dataclasses.replace(scenario, agents=sphere_agents(n, seed, scenario.dt))


# -- one run ----------------------------------------------------------------------------------


def _rss_kb() -> float:
    """Resident set size of this process now (KB, Linux /proc), nan elsewhere."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, IndexError, ValueError):
        return math.nan
    return pages * os.sysconf("SC_PAGE_SIZE") / 1024.0


def _build_peak_mb(scenario: Any, options: Any) -> float | None:
    """Peak memory (MB) a Simulation's build adds (the planner's CVXPY problems, canonicalised,
    and OSQP's setup on the first replan): measured in a forked child, its peak RSS minus its RSS
    at the fork, so the solvers' C allocations count and the bench's process is untouched.
    ``None`` where fork or /proc is missing."""
    if not hasattr(os, "fork") or not math.isfinite(_rss_kb()):
        return None
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: build, replan once, report, leave without cleanup
        try:
            os.close(read_end)
            start = _rss_kb()
            Simulation(scenario, options).step()
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            os.write(write_end, f"{(peak - start) / 1024.0:.3f}".encode())
        finally:
            os._exit(0)
    os.close(write_end)
    with os.fdopen(read_end, "rb") as fh:
        text = fh.read().decode()
    os.waitpid(pid, 0)
    try:
        return max(float(text), 0.0)
    except ValueError:  # the child failed
        return None


def run_scaling_case(
    scenario: Any,
    formulation: str,
    *,
    series: str,
    steps: int,
    memory: bool = True,
) -> ScalingCase:
    """Build and run one scenario variant for ``steps`` control steps (or to the goal)."""
    options = RunOptions(formulation=formulation)
    t0 = time.perf_counter()
    sim = Simulation(scenario, options)
    build_ms = 1e3 * (time.perf_counter() - t0)
    peak = _build_peak_mb(scenario, options) if memory else None
    timer = SolverTimer()
    solver_s: list[float] = []
    iters: list[int] = []
    cpu_s: list[float] = []
    with timer.active():
        for _ in range(steps):
            before, n_iter, n_rep = timer.total, len(timer.iterations), len(sim.log.replans)
            cpu0 = time.process_time()
            sim.step()
            if len(sim.log.replans) > n_rep:
                cpu_s.append(time.process_time() - cpu0)
                solver_s.append(timer.total - before)
                iters.append(sum(timer.iterations[n_iter:]))
            if sim.log.steps_to_goal is not None:
                break
    replans = sim.log.replans
    timed = slice(1, None) if len(replans) > 1 else slice(None)
    times = 1e3 * np.array([r["time_s"] for r in replans[timed]])
    lin = 1e3 * np.array([r["linearize_s"] for r in replans[timed]])
    predict = 1e3 * np.array([r["predict_s"] for r in replans[timed]])
    decision = sim.decision
    assert isinstance(decision, DecisionMaker)  # the scaling bench runs QP and QPS only
    compiled = decision.qp._compiled
    assert compiled is not None  # compiled at build time
    P, _, A, _, _ = compiled.problem_data()
    robot = scenario.robot
    summary = summarize(sim.log, scenario.dt, float(sim.config.safety.S_a))
    return ScalingCase(
        series=series,
        formulation=formulation,
        N=scenario.N,
        n_agents=scenario.agents.n_agents,
        candidate_rows=2 * robot.n_ell * scenario.agents.n_agents * scenario.N,
        rows_max=max((r["n_safety_constraints"] for r in replans), default=0),
        n_variables=int(A.shape[1]),
        n_constraints=int(A.shape[0]),
        nnz_A=int(A.nnz),
        nnz_P=int(P.nnz),
        build_ms=build_ms,
        build_peak_mb=peak,
        rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        first_ms=1e3 * float(replans[0]["time_s"]) if replans else math.nan,
        mean_ms=float(times.mean()) if times.size else math.nan,
        p99_ms=float(np.percentile(times, 99)) if times.size else math.nan,
        cpu_ms=1e3 * float(np.mean(cpu_s[timed])) if cpu_s else math.nan,
        linearize_ms=float(lin.mean()) if lin.size else math.nan,
        predict_ms=float(predict.mean()) if predict.size else math.nan,
        solver_ms=1e3 * float(np.mean(solver_s[timed])) if solver_s else math.nan,
        osqp_iters=float(np.mean(iters[timed])) if iters else math.nan,
        clarabel_solves=int(timer.backups),
        passes=float(np.mean([r["passes"] for r in replans[timed]])) if replans else math.nan,
        n_steps=len(sim.log.steps),
        n_replans=len(replans),
        reached_goal=sim.log.steps_to_goal is not None,
        fallbacks=int(sum(r["fallback"] is not None for r in replans)),
        errors=int(sum(str(r["status"]).startswith("error") for r in replans)),
        max_si=float(max((s.si for s in sim.log.steps), default=0.0)),
        silent_steps=int(summary["silent_violations"]),
        agent_caused_steps=int(summary["agent_caused_violations"]),
        S_a=float(sim.config.safety.S_a),
        budget_ms=1e3 * scenario.Tc * scenario.dt,
    )


def run_scaling(
    config: ScalingConfig, progress: Callable[[str], None] | None = None
) -> ScalingReport:
    """Every run of both series (see the module docstring)."""
    t0 = time.perf_counter()
    base = load_scenario(config.scenario)
    variants: list[tuple[str, Any]] = [("horizon", with_horizon(base, N)) for N in config.horizons]
    variants += [("agents", with_spheres(base, k, config.seed)) for k in config.agent_counts]
    cases = []
    for series, scenario in variants:
        for formulation in config.formulations:
            case = run_scaling_case(
                scenario, formulation, series=series, steps=config.steps, memory=config.memory
            )
            cases.append(case)
            if progress is not None:
                progress(
                    f"{series} N={case.N} agents={case.n_agents} {formulation}: "
                    f"mean {case.mean_ms:.1f} ms, p99 {case.p99_ms:.1f} ms, "
                    f"fallbacks {case.fallbacks}, max SI {case.max_si:.3f}"
                )
    return ScalingReport(config, cases, machine_info(), time.perf_counter() - t0)


def check_config(cfg: ScalingConfig) -> None:
    """Refuse a configuration the series cannot run (EllipsafeError, naming the option)."""
    for N in cfg.horizons:
        if not max(N_RANGE[0], 3) <= N <= N_RANGE[1]:
            raise EllipsafeError(
                f"--horizons: {N} must lie in [3, {N_RANGE[1]}] (T_c = 3 on {cfg.scenario})"
            )
    for k in cfg.agent_counts:
        if k > MAX_AGENTS:
            raise EllipsafeError(f"--agent-counts: {k} exceeds the largest count, {MAX_AGENTS}")
    if not cfg.horizons and not cfg.agent_counts:
        raise EllipsafeError("--scaling: both series are empty (give --horizons or --agent-counts)")
    if not cfg.formulations:
        raise EllipsafeError("--scaling runs QP and QPS only (--formulations nlp)")
