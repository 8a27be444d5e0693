"""How fast runs close in on their goal: the creep test's threshold (planner.run_log.CREEP_RATIO).

    python scripts/creep_ratio.py [--pairs 50] [--out runs/creep]

Runs the reach benchmark's seeded no-agent pairs (scripts/reach_benchmark.py: QPS, point
prediction, 1500 steps) and the shipped scenarios (QPS, their defaults), and reports per run the
largest ratio d(k) / d(k − CREEP_STEPS) of the end-effector's distance to the goal, over the
steps before the goal is reached or the joint-space attraction comes on, with d(k) above 1 cm.
A run whose largest ratio stays at or below CREEP_RATIO never meets the creep test. Writes
``ratios.json`` (every run's ratio, goal step, attraction step, stuck step) into ``--out`` and
prints the runs sorted by ratio.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from reach_benchmark import ARMS, pairs, scenario_for

from planner.run_log import CREEP_STEPS, GOAL_TOL
from planner.scenario.loader import Scenario, list_scenarios, load_scenario
from planner.simulation import RunOptions, Simulation


def largest_ratio(dist: np.ndarray, end: int) -> float:
    """max d(k)/d(k − CREEP_STEPS) over CREEP_STEPS ≤ k < end with d(k) > GOAL_TOL (nan: none)."""
    if end <= CREEP_STEPS:
        return float("nan")
    ratio = dist[CREEP_STEPS:end] / dist[: end - CREEP_STEPS]
    far = dist[CREEP_STEPS:end] > GOAL_TOL
    return float(ratio[far].max()) if far.any() else float("nan")


def measure(scn: Scenario, options: RunOptions) -> dict[str, float | int | None]:
    sim = Simulation(scn, options)
    log = sim.run()
    dist = np.linalg.norm(np.array([s.ee for s in log.steps]) - scn.goal_pos, axis=1)
    goal, attract = log.steps_to_goal, log.stall.joint_goal_step
    end = min(k for k in (goal, attract, len(dist)) if k is not None)
    return {
        "ratio": largest_ratio(dist, end),
        "steps_to_goal": goal,
        "joint_goal_step": attract,
        "stuck_step": log.stall.stuck_step,
        "final_distance": float(dist[-1]),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pairs", type=int, default=50)
    ap.add_argument("--out", type=Path, default=Path("runs/creep"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    found: dict[str, dict[str, float | int | None]] = {}
    for name in list_scenarios():
        found[name] = measure(load_scenario(name), RunOptions(formulation="qps"))
    for arm in ARMS:
        scn, pp = pairs(arm, args.pairs)
        for k, (qs, qg) in enumerate(pp):
            run_scn = scenario_for(scn, qs, qg, worker=False)
            found[f"{arm}/{k}"] = measure(
                run_scn, RunOptions(formulation="qps", prediction="point")
            )
    (args.out / "ratios.json").write_text(json.dumps(found, indent=1))
    for tag, r in sorted(found.items(), key=lambda kv: -np.nan_to_num(kv[1]["ratio"])):
        print(f"{tag:>16}  ratio {r['ratio']:.3f}  goal {r['steps_to_goal']}  "
              f"attraction {r['joint_goal_step']}  stuck {r['stuck_step']}")  # fmt: skip


if __name__ == "__main__":
    main()
