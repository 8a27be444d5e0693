"""log.json and summary.json of a headless run (the keys are a public contract: see README)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from app.output import write_json
from planner.run_log import RunLog, summarize
from planner.scenario.loader import Scenario
from planner.simulation import Simulation


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def log_document(sim: Simulation, *, noise: dict[str, Any] | None = None) -> dict[str, Any]:
    """The whole log.json document of a finished (or stopped) simulation."""
    sc: Scenario = sim.scenario
    log: RunLog = sim.log
    cfg = sim.config
    steps = [
        {
            "t": round(s.t, 10),
            "q": s.q.tolist(),
            "qd": s.qd.tolist(),
            "qdd": s.qdd.tolist(),
            "ee": s.ee.tolist(),
            "si": _finite(s.si),
            "dsi_term": _finite(s.dsi_term),
            "msi_term": _finite(s.msi_term),
            "governing_replan": s.governing_replan,
            "inside_set": s.inside_set,
            "within_bounds": s.within_bounds,
        }
        for s in log.steps
    ]
    agents: dict[str, Any] = {
        "centers": [s.centers.tolist() for s in log.steps],
        "matrices": [s.matrices.tolist() for s in log.steps],
        "velocities": [s.velocities.tolist() for s in log.steps],
    }
    if any(s.measured_centers is not None for s in log.steps):
        agents["measured_centers"] = [
            None if s.measured_centers is None else s.measured_centers.tolist() for s in log.steps
        ]
    return {
        "scenario": sc.name,
        "robot": sc.robot.name,
        "dt": sc.dt,
        "Tc": sc.Tc,
        "N": sc.N,
        "formulation": cfg.formulation,
        "candidate": cfg.safety.candidate,
        "noise": noise or {"mode": "none", "sigma": 0.0},
        "params": {
            **{k: float(v) for k, v in sc.params.items()},
            "k_dsi": cfg.safety.k_dsi,
            "k_msi": cfg.safety.k_msi,
            "S_a": cfg.safety.S_a,
            "epsilon": cfg.epsilon,
        },
        "goal": {
            "position": sc.goal_pos.tolist(),
            "normal": sc.goal_normal.tolist(),
            "sliding": sc.goal_sliding.tolist(),
            "q": sc.q_goal.tolist(),
        },
        "steps": steps,
        "agents": agents,
        "replans": log.replans,
        "summary": summarize(log, sc.dt, cfg.safety.S_a),
    }


def write_run(out: Path, doc: dict[str, Any]) -> None:
    """Write log.json and summary.json into ``out`` (created if needed; ``run`` checked that it
    can be written before the run, :func:`app.output.writable_folder`), strict JSON."""
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "log.json", doc)
    write_json(out / "summary.json", doc["summary"], indent=2)
