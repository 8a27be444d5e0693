"""Benchmark: all safety constraints of the ITRI human–robot horizon with analytic gradients.

3 link ellipsoid coordinates × 20 agent ellipsoids × 12 horizon steps = 720 pairs, i.e. the
1440 constraints (4.16a)/(4.16b) of one QP iteration: values and gradients with respect to
z = (q, q̇) from ``link_state`` + ``evaluate(gradients=True)``, against the numerical reference
(Algorithm 1, central differences) measured in the same run.

Run: ``.venv/bin/python scripts/bench_safety.py [--reps N] [--candidate 1|2]``.
Target: median ≤ 1 ms.
"""

from __future__ import annotations

import argparse
import timeit

import numpy as np

from planner.model.robot import Robot, load_robot
from planner.safety.index import SafetyParams, evaluate
from planner.safety.numerical import numerical_gradients

TARGET_MS = 1.0


def scene(
    rng: np.random.Generator, horizon: int = 12, n_agents: int = 20
) -> tuple[Robot, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The ITRI arm over a horizon and a human-like cloud of moving agent ellipsoids."""
    robot = load_robot("itri_7dof")
    q = 0.5 * rng.uniform(robot.q_lower, robot.q_upper, (horizon, robot.n))
    qd = rng.uniform(-robot.qd_limit, robot.qd_limit, q.shape)
    base = np.array([0.45, 0.0, 0.45])
    centers = base + rng.normal(scale=[0.08, 0.25, 0.3], size=(n_agents, 3))
    step = rng.normal(scale=0.01, size=(n_agents, 3))
    centers = centers + np.arange(horizon)[:, None, None] * step  # (N, N_o, 3)
    axes, _ = np.linalg.qr(rng.normal(size=(n_agents, 3, 3)))
    radii = rng.uniform(0.04, 0.15, (n_agents, 3))
    P = np.einsum("iab,ib,icb->iac", axes, radii**-2.0, axes)
    P = np.broadcast_to(P, (horizon, n_agents, 3, 3)).copy()
    vel = np.broadcast_to(step / 0.01, centers.shape).copy()
    return robot, q, qd, centers, P, vel


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=500, help="timed repetitions")
    parser.add_argument("--candidate", type=int, default=1, choices=(1, 2))
    args = parser.parse_args()

    robot, q, qd, centers, P, vel = scene(np.random.default_rng(0))
    params = SafetyParams(candidate=args.candidate)

    def analytic():
        state = robot.link_state(q, qd)
        return evaluate(robot, state, centers, P, vel, params, gradients=True)

    def numerical():
        return numerical_gradients(robot, q, qd, centers, P, vel, params)

    def numerical_loop():
        return numerical_gradients(robot, q, qd, centers, P, vel, params, batched=False)

    terms = analytic()
    n_constraints = terms.g_a.size + terms.g_b.size
    num_a, num_b = numerical()
    ok = ~terms.overlap
    scale = max(np.abs(num_a).max(), np.abs(num_b).max())
    diff = max(np.abs(terms.grad_a - num_a)[ok].max(), np.abs(terms.grad_b - num_b)[ok].max())

    for _ in range(20):
        analytic()
    t_an = np.array(timeit.repeat(analytic, number=1, repeat=args.reps)) * 1e3
    reps_num = max(args.reps // 10, 5)
    t_num = np.array(timeit.repeat(numerical, number=1, repeat=reps_num)) * 1e3
    t_loop = np.array(timeit.repeat(numerical_loop, number=1, repeat=reps_num)) * 1e3
    med_an, med_num, med_loop = (float(np.median(t)) for t in (t_an, t_num, t_loop))
    verdict = "ok" if med_an <= TARGET_MS else "over target"
    print(
        f"ITRI human-robot: pairs {terms.d2.shape}, {n_constraints} constraints, "
        f"{int(terms.overlap.sum())} overlapping pairs, max SI {terms.si.max():.3g}"
    )
    print(
        f"analytic  (link_state + evaluate, gradients): median {med_an:6.3f} ms"
        f"  p10 {np.percentile(t_an, 10):6.3f}  p90 {np.percentile(t_an, 90):6.3f}"
        f"  (target ≤ {TARGET_MS:g} ms: {verdict})"
    )
    print(f"numerical (Algorithm 1, central differences, one batch): median {med_num:6.3f} ms")
    print(f"numerical (Algorithm 1, coordinate by coordinate):      median {med_loop:6.3f} ms")
    print(
        f"speed-up over numerical: {med_num / med_an:5.1f}x (batched), "
        f"{med_loop / med_an:5.1f}x (coordinate loop)"
        f"  (max |analytic − numerical| {diff / scale:.1e} of the largest entry)"
    )


if __name__ == "__main__":
    main()
