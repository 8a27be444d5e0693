"""What the prediction set costs per replan: point against set, interleaved in one process.

    python scripts/prediction_cost.py [--repeats 3] [--scenarios two_link_hrc,...]
        [--formulations qp,qps]

For every scenario and formulation the two predictions run one after the other, ``--repeats``
times (point, set, point, set, …), headless and without a deadline, so that both see the same
machine load. Prints, per case, the mean and median replan time of each prediction (the median
over the repeats of each run's mean and median) and the ratio set/point, then the ratio of the
summed means over all cases. Replan times are wall-clock: compare ratios, not absolute values.
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np

from planner.scenario.loader import load_scenario
from planner.simulation import RunOptions, Simulation

SCENARIOS = ("two_link_hrc", "two_link_rrc", "itri_hrc", "itri_rrc")


def replan_times(scenario: str, formulation: str, prediction: str) -> np.ndarray:
    """Replan times (s) of one headless run to the goal."""
    scn = load_scenario(scenario)
    sim = Simulation(scn, RunOptions(formulation=formulation, prediction=prediction))
    log = sim.run()
    return np.array([r["time_s"] for r in log.replans])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--scenarios", default=",".join(SCENARIOS))
    parser.add_argument("--formulations", default="qp,qps")
    args = parser.parse_args(argv)
    rows, totals = [], {"point": 0.0, "set": 0.0}
    for scenario in args.scenarios.split(","):
        for formulation in args.formulations.split(","):
            stats: dict[str, list[tuple[float, float]]] = {"point": [], "set": []}
            for _ in range(args.repeats):
                for prediction in ("point", "set"):
                    t = replan_times(scenario, formulation, prediction)
                    stats[prediction].append((float(t.mean()), float(np.median(t))))
            mean = {k: statistics.median(m for m, _ in v) for k, v in stats.items()}
            median = {k: statistics.median(d for _, d in v) for k, v in stats.items()}
            for k in totals:
                totals[k] += mean[k]
            rows.append(
                f"| {scenario} | {formulation.upper()} | {1e3 * mean['point']:.2f} / "
                f"{1e3 * median['point']:.2f} | {1e3 * mean['set']:.2f} / "
                f"{1e3 * median['set']:.2f} | {mean['set'] / mean['point']:.2f} |"
            )
            print(rows[-1], flush=True)
    print()
    head = "| scenario | formulation | point mean / median (ms) | set mean / median (ms) |"
    print(head + " mean set/point |")
    print("| --- | --- | --- | --- | --- |")
    print("\n".join(rows))
    print(f"\nsummed means, set/point: {totals['set'] / totals['point']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
