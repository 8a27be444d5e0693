"""``ellipsafe sweep``: Monte-Carlo runs over seeds × σ × noise handling, in parallel on Dask.

    ellipsafe sweep SCENARIO --seeds R --noise-sigma S[,S2…] --handling none,kf,chance
        [--formulation qps] [--candidate 1|2] [--alpha A] [--out DIR]
        [--scheduler tcp://host:port] [--workers W] [--steps N]

Every run is one :func:`planner.noise.make_noisy_simulation` of the scenario, seeds 0..R−1 (the
same seed gives every handling the same measurements). As with ``ellipsafe run``, a run ends
at the goal or after the scenario's ``max_steps``; with ``--steps N`` every run lasts exactly N
steps (equal denominators for the fraction of violating steps). The runs go to a Dask
``LocalCluster`` on this machine (``--workers`` processes, one thread each) or, with
``--scheduler``, to an existing cluster whose workers can import ellipsafe and read the
scenario file.

Outputs in ``--out`` (default ``runs/sweep_<scenario>``): ``runs.csv`` (one row per run),
``sweep.csv`` and ``sweep.md`` (one row per σ and handling) and ``sweep.png``. The columns:

* ``runs_with_violation``: fraction of runs with any ground-truth violation, SI > S_a + 1e-3
  where SI is recomputed from the logged robot state against the ground-truth agents (with the
  run's candidate: 2 under chance constraints);
* ``violating_steps``: violating steps / all steps, pooled over the runs;
* ``reached_goal``, ``steps_to_goal_mean``, ``steps_to_goal_p95`` (over the runs that reached it);
* ``max_jerk_mean``, ``max_jerk_max``: each run's max |jerk| (rad/s³), averaged and maximum;
  ``rms_jerk_mean``: each run's root-mean-square joint jerk, averaged (a single braking step
  saturates the max, the RMS shows the smoothness of the whole run);
* ``max_si_max``: the largest ground-truth SI of any run;
* ``replan_ms_mean``: mean wall-clock time of a replan; ``fallbacks_mean``: per run.
"""

from __future__ import annotations

import argparse
import csv
import functools
import math
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from app.noise_cli import (
    DEFAULT_ALPHA,
    NOISE_MODES,
    noise_sigma,
    positive_int,
    probability,
)
from app.output import add_prediction_argument
from planner.exceptions import EllipsafeError

VIOLATION_TOL = 1e-3

#: Columns of ``sweep.csv`` / ``sweep.md`` (key, markdown header).
TABLE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("sigma", "σ"),
    ("handling", "handling"),
    ("runs", "runs"),
    ("runs_with_violation", "runs with violation"),
    ("violating_steps", "violating steps"),
    ("reached_goal", "reached goal"),
    ("steps_to_goal_mean", "steps to goal (mean)"),
    ("steps_to_goal_p95", "steps to goal (p95)"),
    ("max_jerk_mean", "max abs jerk (mean, rad/s³)"),
    ("max_jerk_max", "max abs jerk (max, rad/s³)"),
    ("rms_jerk_mean", "RMS jerk (mean, rad/s³)"),
    ("max_si_max", "max SI (max)"),
    ("replan_ms_mean", "replan (mean, ms)"),
    ("fallbacks_mean", "fallbacks/run"),
)

RUN_COLUMNS: tuple[str, ...] = (
    "scenario",
    "handling",
    "sigma",
    "seed",
    "candidate",
    "n_steps",
    "violating_steps",
    "max_si",
    "reached_goal",
    "steps_to_goal",
    "max_abs_jerk",
    "rms_jerk",
    "replan_ms_mean",
    "fallbacks",
    "wall_s",
    "error",
)


# --------------------------------------------------------------------------------------------
# The worker (top level, so that Dask can pickle it by reference)
# --------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _scenario(name_or_path: str) -> Any:
    from planner.scenario import load_scenario

    return load_scenario(name_or_path)


def ground_truth_si(sim: Any) -> np.ndarray:
    """SI of every logged step, recomputed from the logged state and ground-truth agents."""
    from planner.safety import evaluate

    steps = sim.log.steps
    if not steps:
        return np.zeros(0)
    q = np.array([s.q for s in steps])
    qd = np.array([s.qd for s in steps])
    state = sim.robot.link_state(q, qd)
    terms = evaluate(
        sim.robot,
        state,
        np.array([s.centers for s in steps]),
        np.array([s.matrices for s in steps]),
        np.array([s.velocities for s in steps]),
        sim.config.safety,
    )
    return np.asarray(terms.si, dtype=float)


def run_one(spec: dict[str, Any]) -> dict[str, Any]:
    """One Monte-Carlo run; ``spec`` holds scenario, handling, sigma, seed, formulation,
    candidate, alpha and steps. Returns one row of ``runs.csv`` (never raises)."""
    from planner.noise import make_noisy_simulation
    from planner.simulation import RunOptions, summarize

    row: dict[str, Any] = {k: spec.get(k) for k in ("scenario", "handling", "sigma", "seed")}
    t0 = time.perf_counter()
    try:
        scenario = _scenario(spec["scenario"])
        options = RunOptions(
            formulation=spec.get("formulation", "qps"),
            candidate=spec.get("candidate"),
            stop_at_goal=spec.get("steps") is None,
            prediction=spec.get("prediction", "point"),
        )
        sim = make_noisy_simulation(
            scenario,
            options,
            mode=spec["handling"],
            sigma=float(spec["sigma"]),
            seed=int(spec["seed"]),
            alpha=float(spec.get("alpha", DEFAULT_ALPHA)),
        )
        sim.run(spec.get("steps") or scenario.max_steps)
        si = ground_truth_si(sim)
        s_a = sim.config.safety.S_a
        summary = summarize(sim.log, scenario.dt, sim.config.safety.S_a)
        times = [r["time_s"] for r in sim.log.replans]
        qdd = np.array([st.qdd for st in sim.log.steps])
        jerk = np.diff(qdd, axis=0) / scenario.dt if len(qdd) > 1 else np.zeros((0, 1))
        row.update(
            candidate=sim.config.safety.candidate,
            n_steps=len(si),
            violating_steps=int(np.sum(si > s_a + VIOLATION_TOL)),
            max_si=float(np.max(si, initial=0.0)),
            reached_goal=summary["reached_goal"],
            steps_to_goal=summary["steps_to_goal"],
            max_abs_jerk=summary["max_abs_jerk"],
            rms_jerk=float(np.sqrt(np.mean(jerk**2))) if jerk.size else 0.0,
            replan_ms_mean=1e3 * float(np.mean(times)) if times else 0.0,
            fallbacks=summary["fallbacks"],
            error=None,
        )
    except Exception as exc:  # one broken run must not end a long sweep
        row.update(error=f"{type(exc).__name__}: {exc}")
    row["wall_s"] = time.perf_counter() - t0
    return row


# --------------------------------------------------------------------------------------------
# Aggregation and outputs
# --------------------------------------------------------------------------------------------


def make_specs(
    scenario: str,
    *,
    seeds: int,
    sigmas: Sequence[float],
    handling: Sequence[str],
    formulation: str = "qps",
    candidate: int | None = None,
    alpha: float = DEFAULT_ALPHA,
    steps: int | None = None,
    prediction: str = "point",
) -> list[dict[str, Any]]:
    """Every run of a sweep, seeds outermost (partial results stay balanced)."""
    return [
        {
            "scenario": scenario,
            "handling": mode,
            "sigma": float(sigma),
            "seed": seed,
            "formulation": formulation,
            "candidate": candidate,
            "alpha": alpha,
            "steps": steps,
            "prediction": prediction,
        }
        for seed in range(seeds)
        for sigma in sigmas
        for mode in handling
    ]


def _nan_stat(values: list[float], fn: Any) -> float:
    return float(fn(values)) if values else math.nan


def aggregate(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """One table row per (σ, handling), by σ then by the order of NOISE_MODES (runs with an
    error counted out of every statistic but counted in the "errors" column)."""
    groups: dict[tuple[float, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((float(r["sigma"]), str(r["handling"])), []).append(r)
    table = []
    for (sigma, mode), group in sorted(
        groups.items(), key=lambda kv: (kv[0][0], NOISE_MODES.index(kv[0][1]))
    ):
        ok = [r for r in group if not r.get("error")]
        total_steps = sum(int(r["n_steps"]) for r in ok)
        goal = [int(r["steps_to_goal"]) for r in ok if r["reached_goal"]]
        jerk = [float(r["max_abs_jerk"]) for r in ok]
        table.append(
            {
                "sigma": sigma,
                "handling": mode,
                "runs": len(ok),
                "errors": len(group) - len(ok),
                "runs_with_violation": _nan_stat(
                    [float(int(r["violating_steps"]) > 0) for r in ok], np.mean
                ),
                "violating_steps": (
                    sum(int(r["violating_steps"]) for r in ok) / total_steps
                    if total_steps
                    else math.nan
                ),
                "reached_goal": _nan_stat([float(bool(r["reached_goal"])) for r in ok], np.mean),
                "steps_to_goal_mean": _nan_stat(goal, np.mean),
                "steps_to_goal_p95": _nan_stat(goal, lambda v: np.percentile(v, 95)),
                "max_jerk_mean": _nan_stat(jerk, np.mean),
                "max_jerk_max": _nan_stat(jerk, np.max),
                "rms_jerk_mean": _nan_stat([float(r["rms_jerk"]) for r in ok], np.mean),
                "max_si_max": _nan_stat([float(r["max_si"]) for r in ok], np.max),
                "replan_ms_mean": _nan_stat([float(r["replan_ms_mean"]) for r in ok], np.mean),
                "fallbacks_mean": _nan_stat([float(r["fallbacks"]) for r in ok], np.mean),
            }
        )
    return table


def _fmt(key: str, value: Any) -> str:
    if isinstance(value, str):
        return value
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    if key == "sigma":
        return f"{value:g}"
    if key in ("runs", "errors"):
        return str(int(value))
    if key in ("runs_with_violation", "reached_goal"):
        return f"{value:.2f}"
    if key == "violating_steps":
        return f"{value:.4f}"
    if key in ("replan_ms_mean", "fallbacks_mean"):
        return f"{value:.1f}"
    if key == "max_si_max":
        return f"{value:.3f}"
    return f"{value:.0f}"


def markdown_table(table: list[dict[str, Any]]) -> str:
    """The sweep table as GitHub markdown."""
    cols = list(TABLE_COLUMNS)
    if any(r.get("errors") for r in table):
        cols.insert(3, ("errors", "errors"))
    lines = [
        "| " + " | ".join(h for _, h in cols) + " |",
        "| " + " | ".join("---" for _ in cols) + " |",
    ]
    lines += ["| " + " | ".join(_fmt(k, r.get(k)) for k, _ in cols) + " |" for r in table]
    return "\n".join(lines) + "\n"


def _write_csv(path: Path, rows: list[dict[str, Any]], columns: Sequence[str]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k) for k in columns})


def write_plot(table: list[dict[str, Any]], path: Path, *, alpha: float | None = None) -> None:
    """Grouped bars per σ and handling: violations, goal, jerk, replan time (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sigmas = sorted({r["sigma"] for r in table})
    modes = [m for m in NOISE_MODES if any(r["handling"] == m for r in table)]
    panels = (
        ("violating_steps", "violating steps (fraction)"),
        ("runs_with_violation", "runs with a violation (fraction)"),
        ("reached_goal", "runs reaching the goal (fraction)"),
        ("steps_to_goal_mean", "steps to goal (mean of those)"),
        ("rms_jerk_mean", "RMS jerk per run (mean, rad/s³)"),
        ("max_jerk_mean", "max |jerk| per run (mean, rad/s³)"),
    )
    fig, axes = plt.subplots(2, 3, figsize=(14, 7))
    width = 0.8 / max(len(modes), 1)
    x = np.arange(len(sigmas))
    for ax, (key, title) in zip(axes.flat, panels, strict=True):
        for j, mode in enumerate(modes):
            vals = []
            for s in sigmas:
                hit = [r[key] for r in table if r["sigma"] == s and r["handling"] == mode]
                vals.append(hit[0] if hit else math.nan)
            ax.bar(x + (j - (len(modes) - 1) / 2) * width, vals, width, label=mode)
        if key == "violating_steps" and alpha is not None:
            ax.axhline(alpha, color="k", ls="--", lw=1, label=f"α = {alpha:g}")
        ax.set_xticks(x, [f"σ = {s:g}" for s in sigmas])
        ax.set_title(title, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes.flat[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(
    out: Path,
    rows: list[dict[str, Any]],
    *,
    command: str | None = None,
    alpha: float | None = None,
    title: str | None = None,
) -> list[dict[str, Any]]:
    """runs.csv, sweep.csv, sweep.md and sweep.png in ``out``; returns the table."""
    out.mkdir(parents=True, exist_ok=True)
    table = aggregate(rows)
    _write_csv(out / "runs.csv", rows, RUN_COLUMNS)
    _write_csv(out / "sweep.csv", table, [k for k, _ in TABLE_COLUMNS] + ["errors"])
    md = []
    if title:
        md.append(f"# {title}\n")
    if command:
        md.append(f"```\n{command}\n```\n")
    md.append(markdown_table(table))
    (out / "sweep.md").write_text("\n".join(md))
    write_plot(table, out / "sweep.png", alpha=alpha)
    return table


def read_runs(path: Path) -> list[dict[str, Any]]:
    """Rows of a ``runs.csv`` (for re-aggregating partial or merged sweeps)."""

    def conv(key: str, v: str) -> Any:
        if v == "":
            return None
        if key in ("scenario", "handling", "error"):
            return v
        if key == "reached_goal":
            return v == "True"
        return float(v)

    with path.open() as fh:
        return [{k: conv(k, v) for k, v in r.items()} for r in csv.DictReader(fh)]


# --------------------------------------------------------------------------------------------
# Running on Dask
# --------------------------------------------------------------------------------------------


#: Seconds to wait for the scheduler given by ``--scheduler``.
SCHEDULER_TIMEOUT_S = 10.0


def scheduler_address(text: str) -> str:
    """argparse type: a Dask scheduler address, e.g. tcp://host:8786 (a port is required)."""
    from distributed.comm import parse_address, parse_host_port

    try:
        scheme, location = parse_address(text)
        if scheme in ("tcp", "tls"):
            _, port = parse_host_port(location)  # raises without a port
            if not 0 < int(port) < 65536:
                raise ValueError(port)
    except (ValueError, TypeError):
        raise argparse.ArgumentTypeError(
            f"expected a Dask scheduler address such as tcp://host:8786, got {text!r}"
        ) from None
    return text


def run_specs(
    specs: list[dict[str, Any]],
    *,
    scheduler: str | None = None,
    workers: int = 2,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run every spec through :func:`run_one` on Dask distributed; results in spec order."""
    import logging

    from dask.distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler:
        try:
            client = Client(scheduler, timeout=SCHEDULER_TIMEOUT_S)
        except OSError as exc:  # refused, unknown host, timed out
            raise EllipsafeError(
                f"--scheduler {scheduler}: no Dask scheduler answered within "
                f"{SCHEDULER_TIMEOUT_S:g} s ({exc})"
            ) from None
    else:
        cluster = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",  # any free port (never clash with a running cluster)
            silence_logs=logging.ERROR,
        )
        client = Client(cluster)
    try:
        futures = client.map(run_one, specs, pure=False)
        index = {f.key: k for k, f in enumerate(futures)}
        results: list[dict[str, Any] | None] = [None] * len(specs)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(specs), desc="sweep", unit="run")
        for fut in as_completed(futures):
            results[index[fut.key]] = fut.result()
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return [r for r in results if r is not None]


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


#: Largest --seeds: the runs are listed up front (99999999999999999999 filled 23 GB).
MAX_SEEDS = 100_000


def seed_count(text: str) -> int:
    """argparse type of --seeds: 1 … MAX_SEEDS."""
    value = positive_int(text)
    if value > MAX_SEEDS:
        raise argparse.ArgumentTypeError(f"expected at most {MAX_SEEDS} seeds, got {value}")
    return value


def _sigma_list(text: str) -> list[float]:
    try:
        values = [noise_sigma(t.strip()) for t in text.split(",") if t.strip()]
    except argparse.ArgumentTypeError as exc:
        raise argparse.ArgumentTypeError(f"--noise-sigma: {exc}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one sigma, e.g. 0.005,0.02")
    return values


def _mode_list(text: str) -> list[str]:
    modes = [t.strip() for t in text.split(",") if t.strip()]
    bad = [m for m in modes if m not in NOISE_MODES]
    if bad or not modes:
        raise argparse.ArgumentTypeError(
            f"expected a comma-separated list of {', '.join(NOISE_MODES)}, got {text!r}"
        )
    return list(dict.fromkeys(modes))


def add_sweep_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``ellipsafe sweep``."""
    p.add_argument("scenario", help="scenario name (static_scenarios/) or path to a .toml file")
    p.add_argument(
        "--seeds", type=seed_count, required=True, help=f"R: seeds 0..R-1 (at most {MAX_SEEDS})"
    )
    p.add_argument(
        "--noise-sigma",
        type=_sigma_list,
        required=True,
        metavar="S[,S2...]",
        help="sensor noise std values (m; rad for a master robot)",
    )
    p.add_argument(
        "--handling",
        type=_mode_list,
        default=["none", "kf", "chance"],
        metavar="MODES",
        help=f"comma-separated noise handling, of {', '.join(NOISE_MODES)} "
        "(default none,kf,chance)",
    )
    p.add_argument("--formulation", choices=("qp", "qps", "nlp"), default="qps")
    add_prediction_argument(p, note="; with set, the noise mode is kf")
    p.add_argument(
        "--candidate",
        type=int,
        choices=(1, 2),
        default=None,
        help="SI candidate of the none/kf runs (default: the scenario's; chance modes use 2)",
    )
    p.add_argument("--alpha", type=probability, default=DEFAULT_ALPHA, help="α of (6.5)")
    p.add_argument("--out", type=Path, default=None, help="output folder (runs/sweep_<scenario>)")
    p.add_argument(
        "--scheduler",
        type=scheduler_address,
        default=None,
        metavar="ADDRESS",
        help="existing Dask scheduler address (tcp://host:port)",
    )
    p.add_argument(
        "--workers", type=positive_int, default=2, help="LocalCluster worker processes (2)"
    )
    p.add_argument(
        "--steps",
        type=positive_int,
        default=None,
        help="run exactly N steps (default: until the goal or the scenario's max_steps)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def sweep_command(args: argparse.Namespace) -> str:
    """The canonical command line of a parsed sweep (for the table's header)."""
    parts = [
        "ellipsafe sweep",
        str(args.scenario),
        f"--seeds {args.seeds}",
        "--noise-sigma " + ",".join(f"{s:g}" for s in args.noise_sigma),
        "--handling " + ",".join(args.handling),
        f"--formulation {args.formulation}",
    ]
    if args.candidate is not None:
        parts.append(f"--candidate {args.candidate}")
    if args.alpha != DEFAULT_ALPHA:
        parts.append(f"--alpha {args.alpha:g}")
    if args.steps is not None:
        parts.append(f"--steps {args.steps}")
    if args.out is not None:
        parts.append(f"--out {args.out}")
    if args.scheduler:
        parts.append(f"--scheduler {args.scheduler}")
    elif args.workers != 2:
        parts.append(f"--workers {args.workers}")
    return " ".join(parts)


def cmd_sweep(args: argparse.Namespace) -> int:
    """Run the sweep, write the outputs and print the markdown table."""
    from app.output import new_folders, remove_if_empty, writable_folder
    from planner.scenario import load_scenario

    scenario = load_scenario(args.scenario)  # a bad name fails here, with one line
    target = args.out or Path("runs") / f"sweep_{scenario.name}"
    created = new_folders(target)
    out = writable_folder(target)
    try:
        return _sweep(args, scenario, out)
    except BaseException:  # no empty output folder left by a sweep that never ran
        remove_if_empty(created)
        raise


def _sweep(args: argparse.Namespace, scenario: Any, out: Path) -> int:
    from planner.paths import SCENARIOS_DIR

    # a shipped scenario by its name (a remote worker has its own copy), any other by its path
    shipped = Path(args.scenario).suffix != ".toml" and scenario.path.parent == SCENARIOS_DIR
    name = str(args.scenario) if shipped else str(scenario.path.resolve())
    specs = make_specs(
        name,
        seeds=args.seeds,
        sigmas=args.noise_sigma,
        handling=args.handling,
        formulation=args.formulation,
        candidate=args.candidate,
        alpha=args.alpha,
        steps=args.steps,
        prediction=args.prediction,
    )
    rows = run_specs(
        specs, scheduler=args.scheduler, workers=args.workers, progress=not args.no_progress
    )
    for r in rows:
        r["scenario"] = scenario.name
    table = write_outputs(
        out, rows, command=sweep_command(args), alpha=args.alpha, title=f"{scenario.name} sweep"
    )
    print(markdown_table(table), end="")
    errors = [r for r in rows if r.get("error")]
    if errors:
        print(f"{len(errors)} run(s) failed, e.g. {errors[0]['error']} (see {out / 'runs.csv'})")
    print(f"→ {out}")
    return 1 if errors else 0  # a table with failed runs in it is not a clean result


def main(argv: list[str] | None = None) -> int:
    """``python -m app.sweep …``: the same as ``ellipsafe sweep …`` (same messages and exit
    codes; the sweep runs from the imported :mod:`app.sweep`, so that Dask pickles its
    ``run_one`` by reference, not from ``__main__``)."""
    import sys

    from app.cli import main as cli_main

    return cli_main(["sweep", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    import sys

    sys.exit(main())
