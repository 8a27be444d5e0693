"""Ground-truth safety of itri_hrc against its horizon N, point against set (issue 19).

    python scripts/horizon_safety.py [--horizons 12,24,48] [--steps 150] [--formulation qps]

Each N runs the first ``--steps`` control steps of ``itri_hrc`` with the horizon replaced
(k_p = k_p_factor·N/k_po, as the loader does: ``app.scaling.with_horizon``), once per
prediction, and prints max SI, silent violation steps, agent-caused steps, fallbacks and max
|jerk| from the run's summary (ground truth, planner.run_log.summarize).
"""

from __future__ import annotations

import argparse

from app.scaling import with_horizon
from planner.run_log import summarize
from planner.scenario.loader import load_scenario
from planner.simulation import PREDICTIONS, RunOptions, Simulation


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizons", default="12,24,48")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--formulation", default="qps", choices=("qp", "qps"))
    args = parser.parse_args(argv)
    base = load_scenario("itri_hrc")
    print(
        "| N | prediction | max SI | silent steps | agent-caused steps | fallbacks | max abs jerk |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for N in (int(x) for x in args.horizons.split(",")):
        scn = with_horizon(base, N)
        for prediction in sorted(PREDICTIONS):
            sim = Simulation(scn, RunOptions(formulation=args.formulation, prediction=prediction))
            s = summarize(sim.run(max_steps=args.steps), scn.dt, scn.params["S_a"])
            print(
                f"| {N} | {prediction} | {s['max_si']:.3f} | {s['silent_violations']} | "
                f"{s['agent_caused_violations']} | {s['fallbacks']} | {s['max_abs_jerk']:.0f} |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
