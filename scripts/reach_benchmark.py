"""Reachable-goal benchmark: seeded random start/goal pairs per arm, QP and QPS, headless.

    python scripts/reach_benchmark.py [--pairs 50] [--arms panda,ur5,xarm7,itri_7dof]
        [--formulations qp,qps] [--agents none,worker] [--prediction point|set] [--workers 2]
        [--out runs/reach]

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
``stuck`` (stalled short of the goal with nothing blocking it) or ``not_reached``. The plans are
verified against ``--prediction`` (``RunOptions.prediction``: ``point``, the default, or ``set``).

Ground truth: a run is *safe* when its SI stays ≤ S_a + 1e-3 at every step; with ``set``
prediction a run whose violating steps are all agent-caused (``summarize``'s
``agent_caused_violations``: the governing replan fell back, or an agent left its set or bounds)
also counts as safe, and only ``silent_violations`` (a verified plan, the agents inside its set)
make it unsafe. Every miss and every run with SI > S_a + 1e-3 is listed below the table with its
first and worst violating step, the worst link / agent-ellipsoid pair there and the status of the
governing replans. Writes ``results.json`` and ``reach.md`` (the tables of docs/real_arms.md)
into ``--out``.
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

from planner.run_log import summarize
from planner.scenario.loader import Scenario, load_scenario
from planner.simulation import RunOptions, Simulation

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

    def rotations(self, step: int) -> np.ndarray:
        """The kept ellipsoid's axes, fixed (the set estimators ask for them)."""
        return self.base.rotations(0)[:1]


def _clear_of_worker(scn: Scenario, q: np.ndarray) -> bool:
    """d² ≥ 1 for every link / worker ellipsoid pair, at t = 0 and after the worker's motion."""
    from planner.safety.geometry import ellipsoid_distance_sq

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


def violation_details(sim: Simulation, log: Any, S_a: float) -> dict[str, Any] | None:
    """Where a run exceeds S_a + 1e-3 on ground truth: first, last and worst step, the worst
    link / agent-ellipsoid pair at the worst step (its d²), and the governing replans' status."""
    from planner.run_log import VIOLATION_TOL
    from planner.safety.index import evaluate

    bad = [k for k, st in enumerate(log.steps) if st.si > S_a + VIOLATION_TOL]
    if not bad:
        return None
    worst = max(bad, key=lambda k: log.steps[k].si)
    st = log.steps[worst]
    robot = sim.robot
    terms = evaluate(
        robot,
        robot.link_state(st.q, st.qd),
        st.centers,
        st.matrices,
        st.velocities,
        sim.config.safety,
    )
    cand = sim.config.safety.candidate
    k_msi = sim.config.safety.k_msi
    total = terms.g_a + k_msi * terms.msi if cand == 1 else np.maximum(terms.g_a, k_msi * terms.msi)
    j, i = np.unravel_index(int(np.argmax(total)), total.shape)
    governing = sorted({log.steps[k].governing_replan for k in bad} - {None})
    fallbacks: dict[str, int] = {}
    for g in governing:
        key = str(log.replans[g]["fallback"] or "verified")
        fallbacks[key] = fallbacks.get(key, 0) + 1
    return {
        "first_step": bad[0],
        "last_step": bad[-1],
        "n_steps": len(bad),
        "worst_step": worst,
        "worst_si": float(st.si),
        "link": robot.chain.link_names[int(robot.ell_link[j])],
        "ellipsoid": int(j),
        "agent": int(i),
        "d2": float(terms.d2[j, i]),
        "dsi_term": float(st.dsi_term),
        "msi_term": float(st.msi_term),
        "governing_replans": fallbacks,
        "outside_set_or_bounds": int(
            sum(
                not (log.steps[k].within_bounds and log.steps[k].inside_set is not False)
                for k in bad
            )
        ),
    }


def run_one(job: tuple[str, int, str, str, int, str]) -> dict[str, Any]:
    arm, k, formulation, agents, n_pairs, prediction = job
    scn, pp = pairs(arm, n_pairs)
    qs, qg = pp[k]
    run_scn = scenario_for(scn, qs, qg, agents == "worker")
    t0 = time.perf_counter()
    sim = Simulation(run_scn, RunOptions(formulation=formulation, prediction=prediction))
    log = sim.run()
    s = summarize(log, run_scn.dt, run_scn.params["S_a"])
    last = log.steps[-1]
    sa = sim.config.safety.S_a
    return {
        "arm": arm,
        "pair": k,
        "formulation": formulation,
        "agents": agents,
        "prediction": prediction,
        "status": s["status"],
        "steps_to_goal": s["steps_to_goal"],
        "joint_goal_step": s["joint_goal_step"],
        "stuck_step": s["stuck_step"],
        "n_steps": s["n_steps"],
        "final_distance": float(np.linalg.norm(last.ee - run_scn.goal_pos)),
        "final_speed": float(np.max(np.abs(last.qd))),
        "max_si": s["max_si"],
        "unsafe_steps": int(sum(st.si > sa + 1e-3 for st in log.steps)),
        "silent_violations": s["silent_violations"],
        "agent_caused_violations": s["agent_caused_violations"],
        "fallback_violations_inside": s["fallback_violations_inside"],
        "steps_outside_bounds": s["steps_outside_bounds"],
        "fallbacks": s["fallbacks"],
        "n_replans": s["n_replans"],
        "replan_median_s": s["replan_time_median_s"],
        "replan_mean_s": float(np.mean([r["time_s"] for r in log.replans])),
        "violations": violation_details(sim, log, sa),
        "wall_s": time.perf_counter() - t0,
    }


def safe(r: dict[str, Any]) -> bool:
    """Safe on ground truth (see the module docstring): no step over S_a + 1e-3, or, planned
    against the prediction set, every such step agent-caused."""
    if r["unsafe_steps"] == 0:
        return True
    return r.get("prediction", "point") == "set" and r["silent_violations"] == 0


def _key(r: dict[str, Any]) -> tuple[str, str, str, str]:
    return r["arm"], r["formulation"], r["agents"], r.get("prediction", "point")


def table(results: list[dict[str, Any]]) -> str:
    rows = [
        "| arm | formulation | agents | prediction | runs | reached (≤ 1 cm, at rest) | stuck "
        "| not reached | joint attraction used | median steps to goal | max SI "
        "| runs with SI > S_a + 1e-3 | of them with silent violations | safe on ground truth "
        "| replan median (ms) |",
        "|" + " --- |" * 15,
    ]
    keys = sorted({_key(r) for r in results},
                  key=lambda t: (ARMS.index(t[0]), t[1], t[2], t[3]))  # fmt: skip
    for arm, form, agents, pred in keys:
        rs = [r for r in results if _key(r) == (arm, form, agents, pred)]
        n = len(rs)
        reached = sum(r["status"] == "reached" for r in rs)
        stuck = sum(r["status"] == "stuck" for r in rs)
        steps = [r["steps_to_goal"] for r in rs if r["steps_to_goal"] is not None]
        n_safe = sum(safe(r) for r in rs)
        rows.append(
            f"| {arm} | {form.upper()} | {agents} | {pred} | {n} "
            f"| {reached} ({100 * reached / n:.0f} %) | {stuck} | {n - reached - stuck} "
            f"| {sum(r['joint_goal_step'] is not None for r in rs)} "
            f"| {int(np.median(steps)) if steps else '–'} | {max(r['max_si'] for r in rs):.4f} "
            f"| {sum(r['unsafe_steps'] > 0 for r in rs)} "
            f"| {sum(r.get('silent_violations', 0) > 0 for r in rs)} "
            f"| {n_safe} ({100 * n_safe / n:.0f} %) "
            f"| {1e3 * np.median([r['replan_median_s'] for r in rs]):.1f} |"
        )
    return "\n".join(rows) + "\n"


def details(results: list[dict[str, Any]]) -> str:
    """One line per miss and per run with SI > S_a + 1e-3 (see :func:`violation_details`)."""
    lines = []
    for r in sorted(results, key=lambda r: (ARMS.index(r["arm"]), *_key(r)[1:], r["pair"])):
        v = r.get("violations")
        if r["status"] == "reached" and not v:
            continue
        head = (
            f"* {r['arm']} {r['formulation'].upper()} {r['agents']} {r.get('prediction', 'point')}"
            f" pair {r['pair']}: {r['status']}"
        )
        if r["status"] != "reached":
            head += (
                f" ({r['final_distance'] * 1e3:.1f} mm from the goal after {r['n_steps']} steps,"
                f" max |q̇| {r.get('final_speed', float('nan')):.3f} rad/s, joint attraction"
                f" from step {r['joint_goal_step']}, stuck step {r['stuck_step']})"
            )
        if v:
            gov = ", ".join(f"{k} {n}" for k, n in sorted(v["governing_replans"].items()))
            head += (
                f"; max SI {r['max_si']:.4f}: {v['n_steps']} steps over S_a + 1e-3"
                f" (steps {v['first_step']}–{v['last_step']}), worst at step {v['worst_step']}"
                f" {v['link']} / agent ellipsoid {v['agent']} (d² {v['d2']:.3f},"
                f" k_dsi·DSI {v['dsi_term']:.3f}, k_msi·MSI {v['msi_term']:.3f});"
                f" silent {r['silent_violations']}, agent-caused {r['agent_caused_violations']}"
                f" (under a fallback with the agents inside: {r['fallback_violations_inside']},"
                f" outside set/bounds: {v['outside_set_or_bounds']}); governing replans: {gov}"
            )
        lines.append(head)
    return "\n".join(lines) + "\n" if lines else "No miss, no step over S_a + 1e-3.\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=50)
    ap.add_argument("--arms", default=",".join(ARMS))
    ap.add_argument("--formulations", default="qp,qps")
    ap.add_argument("--agents", default="none,worker")
    ap.add_argument("--prediction", choices=("point", "set"), default="point")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="runs/reach")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [
        (arm, k, form, agents, args.pairs, args.prediction)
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
                  f"{res['prediction']} pair {res['pair']}: {res['status']} "
                  f"({res['steps_to_goal']}) max SI {res['max_si']:.3f} "
                  f"silent {res['silent_violations']} {res['wall_s']:.1f} s",
                  flush=True)  # fmt: skip
            (out / "results.json").write_text(json.dumps(results, indent=1))
    report = table(results) + "\n" + details(results)
    (out / "reach.md").write_text(report)
    print(report)


if __name__ == "__main__":
    main()
