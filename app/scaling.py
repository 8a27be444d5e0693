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

Per run: mean and p99 replan time, mean linearisation and bare-solver time, OSQP iterations
and Clarabel backup solves per replan, verification passes, the size of the QP (variables, rows
and non-zeros of OSQP's A), the time to build the planner (two CVXPY problems, the QP and its
soft twin, each canonicalised), the peak memory that build and the first replan add (a second
build in a forked child: its peak RSS over its RSS at the fork) and the bench process's peak RSS
after the run (monotone over the whole bench), fallbacks and the largest ground-truth SI.
A log–log plot of the mean replan time against N and against the safety rows, with the
least-squares slopes, goes to the output folder with the table (scaling.md, .csv, .json).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import os
import resource
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.noise_cli import positive_int

SCENARIO = "itri_hrc"
HORIZONS = (12, 24, 48, 96)
AGENT_COUNTS = (20, 40, 80, 160)
FORMULATIONS = ("qp", "qps")
DEFAULT_STEPS = 150
DEFAULT_SEED = 0
MAX_AGENTS = 400  # every ellipsoid adds 2 N_e rows per step: 400 → 67 200 rows at N = 12

# Moving spheres (agent series): centres in a box beside the ITRI arm, on the worker's side,
# keyframed through SPHERE_WAYPOINTS random points (minimum-jerk segments, at rest at each).
SPHERE_BOX = (np.array([0.6, -0.6, -0.2]), np.array([1.1, 0.7, 0.6]))  # m
SPHERE_RADII = (0.04, 0.09)  # m
SPHERE_WAYPOINTS = 4
SPHERE_SEGMENT_S = (1.0, 2.0)  # duration of one segment (s)


@dataclass(frozen=True)
class ScalingConfig:
    """What ``--scaling`` runs.

    Attributes:
        scenario: the base scenario.
        horizons: N of the horizon series (empty: skip it).
        agent_counts: ellipsoids of the agent series (empty: skip it).
        formulations: ``"qp"`` and/or ``"qps"``.
        steps: control steps per run (the run stops earlier at the goal).
        seed: seed of the spheres.
        memory: also measure the build's peak heap (a second, traced build).
    """

    scenario: str = SCENARIO
    horizons: tuple[int, ...] = HORIZONS
    agent_counts: tuple[int, ...] = AGENT_COUNTS
    formulations: tuple[str, ...] = FORMULATIONS
    steps: int = DEFAULT_STEPS
    seed: int = DEFAULT_SEED
    memory: bool = True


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
    from planner.scenario import N_RANGE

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
    rest at every waypoint; at rest after the last).
    """
    from planner.world import FreeEllipsoids, HumanAgents, Keyframes

    if not 1 <= n <= MAX_AGENTS:
        raise ValueError(f"the agent count must lie in [1, {MAX_AGENTS}], got {n}")
    rng = np.random.default_rng(seed)
    lo, hi = SPHERE_BOX
    count = max(n, MAX_AGENTS)  # draw the whole sequence: a smaller n is a prefix of it
    radii = rng.uniform(*SPHERE_RADII, size=count)[:n]
    points = rng.uniform(lo, hi, size=(count, SPHERE_WAYPOINTS, 3))[:n]
    seg = rng.uniform(*SPHERE_SEGMENT_S, size=(count, SPHERE_WAYPOINTS - 1))[:n]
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
    from planner.simulation import Simulation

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
    from app.bench import SolverTimer
    from planner.simulation import RunOptions, Simulation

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
    compiled = sim.decision.qp._compiled
    P, _, A, _, _ = compiled.problem_data()
    robot = scenario.robot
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
        S_a=float(sim.config.safety.S_a),
        budget_ms=1e3 * scenario.Tc * scenario.dt,
    )


def run_scaling(
    config: ScalingConfig, progress: Callable[[str], None] | None = None
) -> ScalingReport:
    """Every run of both series (see the module docstring)."""
    from app.bench import machine_info
    from planner.scenario import load_scenario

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


# -- slopes, table, plot ----------------------------------------------------------------------


def loglog_slope(x: Sequence[float], y: Sequence[float]) -> float:
    """Least-squares slope of log y against log x (nan with fewer than two usable points)."""
    xa, ya = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    ok = (xa > 0) & (ya > 0) & np.isfinite(xa) & np.isfinite(ya)
    if np.count_nonzero(ok) < 2 or np.ptp(xa[ok]) == 0:
        return math.nan
    return float(np.polyfit(np.log(xa[ok]), np.log(ya[ok]), 1)[0])


def _series(report: ScalingReport, series: str, formulation: str) -> list[ScalingCase]:
    cases = [c for c in report.cases if c.series == series and c.formulation == formulation]
    return sorted(cases, key=lambda c: (c.N, c.n_agents))


def slopes(report: ScalingReport) -> dict[str, float]:
    """Fitted log–log slopes: mean replan against N (horizon series) and against the
    candidate rows (agent series), per formulation."""
    out: dict[str, float] = {}
    for f in report.config.formulations:
        h = _series(report, "horizon", f)
        a = _series(report, "agents", f)
        out[f"horizon_{f}"] = loglog_slope([c.N for c in h], [c.mean_ms for c in h])
        out[f"agents_{f}"] = loglog_slope([c.candidate_rows for c in a], [c.mean_ms for c in a])
        out[f"horizon-cpu_{f}"] = loglog_slope([c.N for c in h], [c.cpu_ms for c in h])
        out[f"agents-cpu_{f}"] = loglog_slope([c.candidate_rows for c in a], [c.cpu_ms for c in a])
    return out


def _fmt(x: float | None, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:,.{digits}f}"


HEADER = (
    "series", "form.", "N", "ellipsoids", "safety rows (max)", "OSQP vars / rows / nnz A",
    "build ms", "build peak MB", "RSS MB", "first ms", "mean ms", "×base", "p99 ms",
    "p99 / T_c·Δt", "CPU ms", "linearize ms", "solver ms", "OSQP iters", "Clarabel solves",
    "passes", "steps", "fallbacks", "max SI",
)  # fmt: skip


def table_rows(report: ScalingReport) -> list[list[str]]:
    rows = []
    for series in ("horizon", "agents"):
        for f in report.config.formulations:
            cases = _series(report, series, f)
            base = cases[0].mean_ms if cases else math.nan
            for c in cases:
                rows.append(
                    [
                        series, f.upper(), str(c.N), str(c.n_agents), str(c.rows_max),
                        f"{c.n_variables} / {c.n_constraints} / {c.nnz_A}",
                        _fmt(c.build_ms, 0), _fmt(c.build_peak_mb, 1), _fmt(c.rss_mb, 0),
                        _fmt(c.first_ms, 1), _fmt(c.mean_ms), _fmt(c.mean_ms / base),
                        _fmt(c.p99_ms), _fmt(c.p99_ms / c.budget_ms), _fmt(c.cpu_ms),
                        _fmt(c.linearize_ms),
                        _fmt(c.solver_ms), _fmt(c.osqp_iters, 0), str(c.clarabel_solves),
                        _fmt(c.passes), f"{c.n_steps}" + (" (goal)" if c.reached_goal else ""),
                        str(c.fallbacks), _fmt(c.max_si, 3),
                    ]
                )  # fmt: skip
    return rows


def render_markdown(report: ScalingReport, plot: Path | None = None) -> str:
    from app.bench import machine_line

    cfg = report.config
    lines = [
        "# ellipsafe bench --scaling",
        "",
        machine_line(report.machine),
        "",
        f"Base scenario {cfg.scenario}; every run capped at {cfg.steps} control steps; spheres "
        f"seed {cfg.seed}; whole bench {report.wall_s:.0f} s. Statistics leave out the first "
        "replan (its time is *first ms*); *×base* = mean over the series' first row; *CPU ms* = "
        "this process's CPU time per replan step (less sensitive than wall time to a loaded "
        "machine).",
        "",
        "| " + " | ".join(HEADER) + " |",
        "| " + " | ".join("---" for _ in HEADER) + " |",
    ]
    lines += ["| " + " | ".join(r) + " |" for r in table_rows(report)]
    lines += ["", "Fitted log–log slopes of the mean replan time (wall; CPU):", ""]
    sl = slopes(report)
    for f in cfg.formulations:
        for series, against in (("horizon", "N"), ("agents", "safety rows (2 N_e N_o N)")):
            wall, cpu = sl[f"{series}_{f}"], sl[f"{series}-cpu_{f}"]
            lines.append(
                f"- {series} series, {f.upper()}: {_fmt(wall)}; CPU {_fmt(cpu)} (against {against})"
            )
    if plot is not None:
        lines += ["", f"![scaling]({plot.name})"]
    return "\n".join(lines) + "\n"


def plot_scaling(report: ScalingReport, path: Path) -> Path | None:
    """Log–log plot of the mean (and p99) replan time against N and against the rows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    sl = slopes(report)
    for ax, series, xlabel in (
        (axes[0], "horizon", "horizon N"),
        (axes[1], "agents", "safety rows of the full QP (2 N_e N_o N)"),
    ):
        for f, color in zip(report.config.formulations, ("tab:blue", "tab:orange"), strict=False):
            cases = _series(report, series, f)
            if not cases:
                continue
            x = np.array([c.N if series == "horizon" else c.candidate_rows for c in cases], float)
            mean = np.array([c.mean_ms for c in cases])
            p99 = np.array([c.p99_ms for c in cases])
            ax.loglog(
                x,
                mean,
                "o-",
                color=color,
                label=f"{f.upper()} mean (slope {sl[f'{series}_{f}']:.2f})",
            )
            ax.loglog(x, p99, "x--", color=color, alpha=0.6, label=f"{f.upper()} p99")
            if series == "horizon":  # the horizons themselves as ticks
                ax.set_xticks(x, [f"{v:g}" for v in x])
                ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        if series == "horizon" and report.cases:
            budget = report.cases[0].budget_ms
            ax.axhline(budget, color="gray", lw=0.8, ls=":", label="T_c·Δt")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("replan time (ms)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_title(f"{report.config.scenario}: horizon series")
    axes[1].set_title(f"{report.config.scenario}: agent series (moving spheres)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(report: ScalingReport, out: Path) -> tuple[Path, Path, Path]:
    """scaling.md, scaling.csv, scaling.json and scaling.png in ``out``."""
    from app.output import write_json

    out.mkdir(parents=True, exist_ok=True)
    png = plot_scaling(report, out / "scaling.png")
    md = out / "scaling.md"
    md.write_text(render_markdown(report, png), encoding="utf-8")
    csv_path = out / "scaling.csv"
    rows = [asdict(c) for c in report.cases]
    with csv_path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]) if rows else ["series"])
        writer.writeheader()
        writer.writerows(rows)
    write_json(
        out / "scaling.json",
        {
            "config": asdict(report.config),
            "machine": report.machine,
            "wall_s": report.wall_s,
            "slopes": slopes(report),
            "cases": rows,
        },
        indent=1,
    )
    return md, csv_path, out / "scaling.png"


# -- command line (wired into ``ellipsafe bench``) ----------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``--scaling`` and its options on the ``bench`` parser."""
    p.add_argument(
        "--scaling",
        action="store_true",
        help="the scaling bench instead: itri_hrc with horizons N and with n moving spheres",
    )
    p.add_argument(
        "--steps",
        type=positive_int,
        default=None,
        help=f"--scaling: control steps per run (default {DEFAULT_STEPS})",
    )
    p.add_argument(
        "--horizons",
        nargs="*",
        type=positive_int,
        default=None,
        help=f"--scaling: horizon series (default {' '.join(map(str, HORIZONS))}; none: skip)",
    )
    p.add_argument(
        "--agent-counts",
        nargs="*",
        type=positive_int,
        default=None,
        help=f"--scaling: ellipsoids of the agent series (default "
        f"{' '.join(map(str, AGENT_COUNTS))}; none: skip)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help=f"--scaling: seed of the moving spheres (default {DEFAULT_SEED})",
    )


def refuse_scaling_options(args: argparse.Namespace) -> None:
    """A ``--scaling`` option given to the plain bench: one clear message."""
    from planner.exceptions import EllipsafeError

    for name in ("steps", "horizons", "agent_counts", "seed"):
        if getattr(args, name, None) is not None:
            flag = "--" + name.replace("_", "-")
            raise EllipsafeError(f"{flag} belongs to the scaling bench: add --scaling")


def config_from_args(args: argparse.Namespace) -> ScalingConfig:
    """ScalingConfig of the parsed ``bench --scaling`` arguments (EllipsafeError if invalid)."""
    from planner.exceptions import EllipsafeError
    from planner.scenario import N_RANGE

    cfg = ScalingConfig()
    horizons = cfg.horizons if args.horizons is None else tuple(args.horizons)
    counts = cfg.agent_counts if args.agent_counts is None else tuple(args.agent_counts)
    for N in horizons:
        if not max(N_RANGE[0], 3) <= N <= N_RANGE[1]:
            raise EllipsafeError(
                f"--horizons: {N} must lie in [3, {N_RANGE[1]}] (T_c = 3 on {cfg.scenario})"
            )
    for k in counts:
        if k > MAX_AGENTS:
            raise EllipsafeError(f"--agent-counts: {k} exceeds the largest count, {MAX_AGENTS}")
    if not horizons and not counts:
        raise EllipsafeError("--scaling: both series are empty (give --horizons or --agent-counts)")
    forms = tuple(f for f in (getattr(args, "formulations", None) or FORMULATIONS) if f != "nlp")
    if not forms:
        raise EllipsafeError("--scaling runs QP and QPS only (--formulations nlp)")
    return ScalingConfig(
        horizons=horizons,
        agent_counts=counts,
        formulations=forms,
        steps=args.steps or cfg.steps,
        seed=cfg.seed if args.seed is None else args.seed,
    )


def cmd_scaling(args: argparse.Namespace) -> int:
    """Run the scaling bench and write its report (scaling.md, .csv, .json, .png) to ``--out``
    (the bench's folder, default runs/bench: its files have other names)."""
    from app.output import writable_folder

    cfg = config_from_args(args)
    out = Path(args.out)
    writable_folder(out)

    def say(msg: str) -> None:
        print(f"[scaling] {msg}", file=sys.stderr, flush=True)

    report = run_scaling(cfg, progress=say)
    md, csv_path, png = write_report(report, out)
    print(md.read_text(encoding="utf-8"))
    print(f"wrote {md}, {csv_path} and {png}")
    return 0
