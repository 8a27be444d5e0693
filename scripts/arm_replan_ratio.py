"""Replan time of the Panda human-robot scenario against the ITRI one, in one process (issue 16).

    python scripts/arm_replan_ratio.py [--scenarios panda_hrc,itri_hrc] [--formulation qps]
        [--repeats 3] [--prediction point] [--out runs/arm_replan_ratio.json]

Runs each scenario headless (no real-time deadline, the scenario's own start, goal and worker)
``--repeats`` times, alternating (panda, itri, panda, itri, ...) so that a change in the machine's
load hits both alike, and reports the mean and median of the run logs' replan ``time_s`` per run
and pooled over the repeats, and the ratio of the first scenario's pooled mean and median to the
second's. The issue's target: Panda mean ≤ 1.5 × ITRI mean, in the same bench run.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from planner.run_log import summarize
from planner.scenario.loader import load_scenario
from planner.simulation import RunOptions, Simulation

TARGET = 1.5


def run_times(name: str, formulation: str, prediction: str) -> dict[str, Any]:
    """One headless run of scenario ``name``: its replan times and summary figures."""
    scn = load_scenario(name)
    t0 = time.perf_counter()
    sim = Simulation(scn, RunOptions(formulation=formulation, prediction=prediction))
    log = sim.run()
    s = summarize(log, scn.dt, scn.params["S_a"])
    return {
        "scenario": name,
        "times_s": [float(r["time_s"]) for r in log.replans],
        "status": s["status"],
        "n_steps": s["n_steps"],
        "max_si": s["max_si"],
        "fallbacks": s["fallbacks"],
        "wall_s": time.perf_counter() - t0,
    }


def stats(times: list[float]) -> dict[str, float]:
    a = np.asarray(times, dtype=float)
    return {
        "n": int(a.size),
        "mean_ms": float(1e3 * a.mean()),
        "median_ms": float(1e3 * np.median(a)),
        "p99_ms": float(1e3 * np.percentile(a, 99)),
    }


def ratio_report(runs: list[dict[str, Any]], first: str, second: str) -> dict[str, Any]:
    """Pooled statistics per scenario and the first / second ratios of mean and median."""
    pooled = {
        name: stats([t for r in runs if r["scenario"] == name for t in r["times_s"]])
        for name in (first, second)
    }
    return {
        "pooled": pooled,
        "ratio_mean": pooled[first]["mean_ms"] / pooled[second]["mean_ms"],
        "ratio_median": pooled[first]["median_ms"] / pooled[second]["median_ms"],
        "target": TARGET,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="panda_hrc,itri_hrc")
    ap.add_argument("--formulation", default="qps")
    ap.add_argument("--prediction", choices=("point", "set"), default="point")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="runs/arm_replan_ratio.json")
    args = ap.parse_args()
    first, second = args.scenarios.split(",")
    runs = []
    for rep in range(args.repeats):
        for name in (first, second):
            r = run_times(name, args.formulation, args.prediction)
            runs.append(r)
            st = stats(r["times_s"])
            print(
                f"repeat {rep + 1} {name}: {st['n']} replans, mean {st['mean_ms']:.2f} ms, "
                f"median {st['median_ms']:.2f} ms, p99 {st['p99_ms']:.2f} ms; {r['status']} "
                f"after {r['n_steps']} steps, max SI {r['max_si']:.4f}, "
                f"{r['fallbacks']} fallbacks, load {os.getloadavg()[0]:.2f}",
                flush=True,
            )
    rep = ratio_report(runs, first, second)
    for name, st in rep["pooled"].items():
        print(f"{name} pooled: mean {st['mean_ms']:.2f} ms, median {st['median_ms']:.2f} ms")
    verdict = "meets" if rep["ratio_mean"] <= TARGET else "misses"
    print(
        f"{first}/{second}: mean {rep['ratio_mean']:.3f}, median {rep['ratio_median']:.3f} "
        f"({verdict} the target mean ratio ≤ {TARGET})"
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"args": vars(args), "runs": runs, **rep}, indent=1))


if __name__ == "__main__":
    main()
