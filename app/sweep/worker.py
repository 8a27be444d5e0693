"""One Monte-Carlo run of ``ellipsafe sweep`` and the list of runs of a sweep.

Every run is one :func:`planner.agents.noise.make_noisy_simulation` of the scenario; the same seed
gives every handling the same measurements. :func:`run_one` is at the top level of this module
so that Dask pickles it by reference.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from planner import RunOptions, Scenario, Simulation, evaluate, load_scenario, summarize
from planner.agents.noise import DEFAULT_ALPHA, make_noisy_simulation

VIOLATION_TOL = 1e-3

RUN_COLUMNS: tuple[str, ...] = (
    "scenario",
    "handling",
    "prediction",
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


@functools.lru_cache(maxsize=8)
def _scenario(name_or_path: str) -> Scenario:
    return load_scenario(name_or_path)


def ground_truth_si(sim: Simulation) -> np.ndarray:
    """SI of every logged step, recomputed from the logged state and ground-truth agents."""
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
    row: dict[str, Any] = {k: spec.get(k) for k in ("scenario", "handling", "sigma", "seed")}
    t0 = time.perf_counter()
    try:
        scenario = _scenario(spec["scenario"])
        options = RunOptions(
            formulation=spec.get("formulation", "qps"),
            candidate=spec.get("candidate"),
            stop_at_goal=spec.get("steps") is None,
            prediction=spec.get("prediction"),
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
            prediction=sim.options.prediction,  # None in the spec: the mode's default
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
    prediction: str | None = None,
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
