"""Reachable-goal benchmark: seeded random start/goal pairs per arm, QP and QPS, headless.

    python scripts/reach_benchmark.py [--pairs 50] [--arms panda,ur5,xarm7,itri_7dof]
        [--formulations qp,qps] [--agents none,worker] [--workers 2] [--out runs/reach]

For each arm the base scenario is its human-robot scenario (``<arm>_hrc``, ``itri_hrc`` for the
ITRI arm): its dt, horizon, parameters and keyframed worker. Pairs are drawn per arm with
``numpy.random.default_rng(SEED + arm index)``: start and goal configurations uniform within the
inner 90 % of the joint limits (at most ±π), so the goal pose has an IK solution within the limits
(the goal configuration itself, stored as the scenario's goal ``q``); a pair is kept when the two
end-effector positions are at least 0.2 m apart, both at least 0.05 m above the base, and both
configurations keep d² ≥ 1 from the worker at rest (t = 0 and after its motion), so that the goal
is reachable with and without the worker. "No agents" leaves one of the worker's ellipsoids at rest,
100 m away.

A run ends at the goal (1 cm, at rest) or after MAX_STEPS; its summary status is ``reached``,
``stuck`` (stalled short of the goal with nothing blocking it) or ``not_reached``. Writes
``results.json`` and ``reach.md`` (the tables of docs/reach_benchmark.md) into ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from planner.scenario import Scenario, load_scenario
from planner.simulation import RunOptions, Simulation, summarize

SEED = 20141
MAX_STEPS = 1500
BASE = {"panda": "panda_hrc", "ur5": "ur5_hrc", "xarm7": "xarm7_hrc", "itri_7dof": "itri_hrc"}
ARMS = tuple(BASE)
FAR = np.array([100.0, 0.0, 0.0])


class FarAway:
    """No agents near: one of the worker's ellipsoids, at rest, 100 m away (a QP of the size of
    one agent ellipsoid, the smallest the planner builds)."""

    n_agents = 1

    def __init__(self, base: Any) -> None:
        self.base = base

    def __getattr__(self, key: str) -> Any:
        return getattr(self.base, key)

    def snapshot(self, step: int) -> Any:
        s = self.base.snapshot(0)
        return type(s)(
            centers=s.centers[:1] + FAR, matrices=s.matrices[:1], velocities=0 * s.velocities[:1]
        )


def _clear_of_worker(scn: Scenario, q: np.ndarray) -> bool:
    """d² ≥ 1 for every link / worker ellipsoid pair, at t = 0 and after the worker's motion."""
    from planner.geometry import ellipsoid_distance_sq

    state = scn.robot.link_state(q, np.zeros_like(q))
    end = int(np.ceil(float(scn.agents.duration) / scn.dt)) + 1  # type: ignore[attr-defined]
    for step in (0, end):
        snap = scn.agents.snapshot(step)
        d2 = ellipsoid_distance_sq(
            state.center[:, None], state.Q[:, None], snap.centers[None], snap.matrices[None]
        )
        if np.min(d2) < 1.0:
            return False
    return True


@functools.lru_cache(maxsize=8)
def pairs(arm: str, n: int) -> tuple[Scenario, list[tuple[np.ndarray, np.ndarray]]]:
    """The base scenario and ``n`` seeded start/goal configuration pairs (see the docstring)."""
    scn = load_scenario(BASE[arm])
    robot = scn.robot
    rng = np.random.default_rng(SEED + ARMS.index(arm))
    lo, hi = np.maximum(robot.q_lower, -np.pi), np.minimum(robot.q_upper, np.pi)
    lo, hi = lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo)
    out: list[tuple[np.ndarray, np.ndarray]] = []
    while len(out) < n:
        qs, qg = rng.uniform(lo, hi, (2, robot.n))
        xs, xg = robot.end_effector(np.stack([qs, qg])).pos
        if np.linalg.norm(xs - xg) < 0.2 or min(xs[2], xg[2]) < 0.05:
            continue
        if not (_clear_of_worker(scn, qs) and _clear_of_worker(scn, qg)):
            continue
        out.append((qs, qg))
    return scn, out


def scenario_for(scn: Scenario, qs: np.ndarray, qg: np.ndarray, worker: bool) -> Scenario:
    ee = scn.robot.end_effector(np.stack([qs, qg]))
    rot = ee.rotation
    return dataclasses.replace(
        scn,
        q_start=qs,
        q_goal=qg,
        start_pos=ee.pos[0],
        goal_pos=ee.pos[1],
        start_normal=rot[0][:, 0],
        start_sliding=rot[0][:, 1],
        goal_normal=rot[1][:, 0],
        goal_sliding=rot[1][:, 1],
        agents=scn.agents if worker else FarAway(scn.agents),
        max_steps=MAX_STEPS,
    )


def run_one(job: tuple[str, int, str, str, int]) -> dict[str, Any]:
    arm, k, formulation, agents, n_pairs = job
    scn, pp = pairs(arm, n_pairs)
    qs, qg = pp[k]
    run_scn = scenario_for(scn, qs, qg, agents == "worker")
    t0 = time.perf_counter()
    sim = Simulation(run_scn, RunOptions(formulation=formulation))
    log = sim.run()
    s = summarize(log, run_scn.dt, run_scn.params["S_a"])
    last = log.steps[-1]
    sa = sim.config.safety.S_a
    return {
        "arm": arm,
        "pair": k,
        "formulation": formulation,
        "agents": agents,
        "status": s["status"],
        "steps_to_goal": s["steps_to_goal"],
        "joint_goal_step": s["joint_goal_step"],
        "final_distance": float(np.linalg.norm(last.ee - run_scn.goal_pos)),
        "max_si": s["max_si"],
        "unsafe_steps": int(sum(st.si > sa + 1e-3 for st in log.steps)),
        "fallbacks": s["fallbacks"],
        "replan_median_s": s["replan_time_median_s"],
        "wall_s": time.perf_counter() - t0,
    }


def table(results: list[dict[str, Any]]) -> str:
    rows = [
        "| arm | formulation | agents | runs | reached (≤ 1 cm, at rest) | stuck | not reached "
        "| joint attraction used | median steps to goal | max SI | unsafe runs (SI > S_a + 1e-3) "
        "| replan median (ms) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    keys = sorted({(r["arm"], r["formulation"], r["agents"]) for r in results},
                  key=lambda t: (ARMS.index(t[0]), t[1], t[2]))  # fmt: skip
    for arm, form, agents in keys:
        rs = [
            r for r in results if (r["arm"], r["formulation"], r["agents"]) == (arm, form, agents)
        ]
        n = len(rs)
        reached = sum(r["status"] == "reached" for r in rs)
        stuck = sum(r["status"] == "stuck" for r in rs)
        steps = [r["steps_to_goal"] for r in rs if r["steps_to_goal"] is not None]
        rows.append(
            f"| {arm} | {form.upper()} | {agents} | {n} | {reached} ({100 * reached / n:.0f} %) "
            f"| {stuck} | {n - reached - stuck} "
            f"| {sum(r['joint_goal_step'] is not None for r in rs)} "
            f"| {int(np.median(steps)) if steps else '–'} | {max(r['max_si'] for r in rs):.4f} "
            f"| {sum(r['unsafe_steps'] > 0 for r in rs)} "
            f"| {1e3 * np.median([r['replan_median_s'] for r in rs]):.1f} |"
        )
    return "\n".join(rows) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=50)
    ap.add_argument("--arms", default=",".join(ARMS))
    ap.add_argument("--formulations", default="qp,qps")
    ap.add_argument("--agents", default="none,worker")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="runs/reach")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [
        (arm, k, form, agents, args.pairs)
        for agents in args.agents.split(",")
        for form in args.formulations.split(",")
        for arm in args.arms.split(",")
        for k in range(args.pairs)
    ]
    results = []
    with ProcessPoolExecutor(args.workers) as pool:
        for i, res in enumerate(pool.map(run_one, jobs, chunksize=1)):
            results.append(res)
            print(f"[{i + 1}/{len(jobs)}] {res['arm']} {res['formulation']} {res['agents']} "
                  f"pair {res['pair']}: {res['status']} ({res['steps_to_goal']}) "
                  f"max SI {res['max_si']:.3f}", flush=True)  # fmt: skip
            (out / "results.json").write_text(json.dumps(results, indent=1))
    (out / "reach.md").write_text(table(results))
    print(table(results))


if __name__ == "__main__":
    main()
