"""Ground-truth safety of the shipped scenarios against their horizon N (issue 19).

    python scripts/horizon_safety.py [--scenarios S ...] [--horizons [N ...]]
        [--formulations qp qps] [--predictions set] [--steps K]

Each scenario runs with its own horizon and with every ``--horizons`` N (default 24 48; none:
its own only; k_p = k_p_factor·N/k_po, as the loader does: ``app.bench.scaling.with_horizon``),
per formulation and prediction, to the goal or the scenario's ``max_steps`` (``--steps K``: at
most K steps), and prints one markdown row per run from the run's summary (ground truth,
:func:`planner.run_log.summarize`): the step the goal was reached at, max SI, steps over S_a
that the planner did not see coming (silent) and those an agent caused, fallbacks and max |jerk|.
"""

from __future__ import annotations

import argparse

from app.bench.scaling import with_horizon
from planner.run_log import summarize
from planner.scenario.loader import list_scenarios, load_scenario
from planner.simulation import PREDICTIONS, RunOptions, Simulation

SHIPPED = ("two_link_hrc", "two_link_rrc", "itri_hrc", "itri_rrc")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--scenarios", nargs="+", default=list(SHIPPED), choices=list_scenarios())
    parser.add_argument("--horizons", nargs="*", type=int, default=[24, 48])
    parser.add_argument("--formulations", nargs="+", default=["qp", "qps"], choices=("qp", "qps"))
    parser.add_argument("--predictions", nargs="+", default=["set"], choices=sorted(PREDICTIONS))
    parser.add_argument("--steps", type=int, default=None, help="at most this many steps")
    args = parser.parse_args(argv)
    print(
        "| scenario | N | form. | prediction | goal at step | max SI | silent steps "
        "| agent-caused steps | fallbacks | max abs jerk |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name in args.scenarios:
        base = load_scenario(name)
        horizons = [base.N, *(N for N in args.horizons if N != base.N)]
        for N in horizons:
            scenario = with_horizon(base, N)
            steps = scenario.max_steps if args.steps is None else args.steps
            for formulation in args.formulations:
                for prediction in args.predictions:
                    options = RunOptions(formulation=formulation, prediction=prediction)
                    log = Simulation(scenario, options).run(max_steps=steps)
                    s = summarize(log, scenario.dt, scenario.params["S_a"])
                    goal = "–" if log.steps_to_goal is None else str(log.steps_to_goal)
                    print(
                        f"| {name} | {N} | {formulation.upper()} | {prediction} | {goal} | "
                        f"{s['max_si']:.4f} | {s['silent_violations']} | "
                        f"{s['agent_caused_violations']} | {s['fallbacks']} | "
                        f"{s['max_abs_jerk']:.0f} |",
                        flush=True,
                    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
