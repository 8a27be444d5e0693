"""Benchmark: forward kinematics and Jacobians of the ITRI arm over a 12-step horizon.

Times what one planning iteration needs from the kinematics: the three link ellipsoid
coordinates (centres, frames, Q, Jacobians, velocities and ∂ẋ_c/∂q) and the end-effector point
with its normal/sliding points and their Jacobians (4.23)–(4.36), for q of shape (12, 7).

Run: ``.venv/bin/python scripts/bench_kinematics.py [--reps N]``. Target: median ≤ 100 µs.
"""

from __future__ import annotations

import argparse
import timeit

import numpy as np

from planner.model.robot import load_robot

TARGET_US = 100.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=2000, help="timed repetitions")
    parser.add_argument("--horizon", type=int, default=12, help="horizon length N")
    args = parser.parse_args()

    robot = load_robot("itri_7dof")
    rng = np.random.default_rng(0)
    q = rng.uniform(robot.q_lower, robot.q_upper, (args.horizon, robot.n))
    qd = rng.uniform(-robot.qd_limit, robot.qd_limit, q.shape)

    def shared() -> None:
        robot.kinematics(q, qd)

    def separate() -> None:
        robot.link_state(q, qd)
        robot.end_effector(q)

    for name, fn in (("kinematics (one FK)", shared), ("link_state + end_effector", separate)):
        for _ in range(50):  # warm-up
            fn()
        times = np.array(timeit.repeat(fn, number=1, repeat=args.reps)) * 1e6
        med = float(np.median(times))
        verdict = "ok" if med <= TARGET_US else "over target"
        print(
            f"{name:28s} q {q.shape}: median {med:7.1f} µs  p10 {np.percentile(times, 10):6.1f}"
            f"  p90 {np.percentile(times, 90):6.1f}  (target ≤ {TARGET_US:.0f} µs: {verdict})"
        )


if __name__ == "__main__":
    main()
