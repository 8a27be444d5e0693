"""A headless run (``ellipsafe run``): the simulation of the parsed options, noisy or not, run to
its end with a progress bar, then log.json / summary.json (and the plots) and one summary line.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from tqdm import tqdm

from app.output import writable_folder
from app.plots import write_plots
from app.report import log_document, write_run
from planner import RunOptions, Scenario, Simulation, load_scenario, summarize
from planner.agents.noise import CHANCE_MODES, DEFAULT_ALPHA, make_noisy_simulation


def noise_settings(args: argparse.Namespace, scenario: Scenario) -> dict[str, Any] | None:
    """The ``noise`` object of log.json from the parsed options, or None for exact sensing.

    Noise is on when ``--noise`` is given (σ defaults to the scenario's [noise] sigma) or
    ``--noise-sigma`` alone (then mode ``none``).
    """
    mode = getattr(args, "noise", None)
    sigma = getattr(args, "noise_sigma", None)
    if mode is None and sigma is None:
        return None
    return {
        "mode": mode or "none",
        "sigma": float(scenario.noise_sigma if sigma is None else sigma),
        "seed": int(getattr(args, "seed", 0)),
        "alpha": float(getattr(args, "alpha", DEFAULT_ALPHA)),
    }


def make_simulation(
    scenario: Scenario, options: RunOptions, noise: dict[str, Any] | None
) -> Simulation:
    """A :class:`~planner.simulation.Simulation`, noisy when ``noise`` (see
    :func:`noise_settings`) is given."""
    if noise is None:
        return Simulation(scenario, options)
    return make_noisy_simulation(
        scenario,
        options,
        mode=noise["mode"],
        sigma=noise["sigma"],
        seed=noise["seed"],
        alpha=noise["alpha"],
    )


def default_run_folder(
    name: str, args: argparse.Namespace, candidate: int, noise: dict[str, Any] | None
) -> Path:
    """runs/<scenario>_<formulation>_c<candidate>, then one part per option off its default.

    So that a run with ``--steps``, ``--estimator``, ``--realtime``, ``--lookahead`` or noise
    does not overwrite the plain run's log: e.g. ``runs/two_link_hrc_qps_c1_kf_sigma0.005_seed3``.
    """
    parts = [name, args.formulation, f"c{candidate}"]
    if args.steps is not None:
        parts.append(f"steps{args.steps}")
    if args.estimator != "ca":
        parts.append(args.estimator)
    if args.prediction is not None:  # given: the default depends on the noise mode
        parts.append(args.prediction)
    if args.realtime:
        parts.append("rt")
    if args.lookahead is not None:
        parts.append(f"lookahead{args.lookahead}")
    if noise is not None:
        parts += [noise["mode"], f"sigma{noise['sigma']:g}", f"seed{noise['seed']}"]
        if noise["mode"] in CHANCE_MODES:
            parts.append(f"alpha{noise['alpha']:g}")
    return Path("runs") / "_".join(parts)


def run_headless(args: argparse.Namespace) -> int:
    """Run the scenario of the parsed ``run`` options, write its outputs, print the summary."""
    scenario = load_scenario(args.scenario)
    options = RunOptions(
        formulation=args.formulation,
        candidate=args.candidate,
        stop_at_goal=args.steps is None,
        estimator=args.estimator,
        realtime=args.realtime,
        lookahead=args.lookahead,
        prediction=args.prediction,
    )
    noise = noise_settings(args, scenario)  # None without --noise / --noise-sigma
    sim = make_simulation(scenario, options, noise)
    out = args.out or default_run_folder(scenario.name, args, sim.config.safety.candidate, noise)
    writable_folder(out)  # before the run, not after it
    total = args.steps or scenario.max_steps
    with tqdm(total=total, desc=f"{scenario.name} {args.formulation}", unit="step") as bar:

        def advance(_k: int) -> None:
            bar.update(1)

        sim.run(total, progress=advance)
    doc = log_document(sim, noise=noise)
    write_run(out, doc)
    if args.plots:
        write_plots(doc, out)
    print(summary_line(sim, scenario, args.formulation, out))
    errors = [r["status"] for r in sim.log.replans if str(r["status"]).startswith("error")]
    if errors:  # the loop braked and went on; say why (log.json has every one)
        print(f"{len(errors)} replan(s) failed in the planner, e.g. {errors[0]}", file=sys.stderr)
    return 0


def summary_line(sim: Simulation, scenario: Scenario, formulation: str, out: Path) -> str:
    """The line ``ellipsafe run`` ends with: goal, SI, jerk, replan times, fallbacks, folder."""
    s = summarize(sim.log, scenario.dt, sim.config.safety.S_a)
    reached = f"goal at step {s['steps_to_goal']}" if s["reached_goal"] else "goal NOT reached"
    if s.get("status") == "stuck":
        reached += f" (stuck from step {s['stuck_step']}: nothing blocks it)"
    if s.get("joint_goal_step") is not None:
        reached += f", joint-space attraction from step {s['joint_goal_step']}"
    return (
        f"{scenario.name} {formulation.upper()} c{sim.config.safety.candidate}: {reached}, "
        f"max SI {s['max_si']:.4f}, max |jerk| {s['max_abs_jerk']:.0f} rad/s³, replan median "
        f"{1e3 * s['replan_time_median_s']:.2f} ms (p99 {1e3 * s['replan_time_p99_s']:.2f} ms), "
        f"fallbacks {s['fallbacks']}, SI > S_a: {s['silent_violations']} silent / "
        f"{s['agent_caused_violations']} agent-caused steps → {out}"
    )
