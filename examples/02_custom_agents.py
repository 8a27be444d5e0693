"""Agents of your own: any object with the attributes and methods of planner.AgentModel.

A hand sweeps sideways across the two-link arm's path, x(t) = c + A sin(ωt) ŷ, in place of
two_link_hrc's worker; its declared motion bounds (A·ω, A·ω²) go with it.
"""

import argparse
import dataclasses

import numpy as np

import planner


class SweepingHand:
    kind, n_agents, dim, groups = "human", 1, 2, {"hand": [0]}
    radii, c, A, w = np.array([[0.12, 0.03]]), np.array([[0.55, 0.0]]), 0.15, 1.5  # m, m, m, 1/s

    def __init__(self, dt: float) -> None:
        self.dt = dt

    def rotations(self, step: int) -> np.ndarray:  # axes as columns, (N_o, m, m)
        return planner.rotation_2d(np.pi / 2)[None]  # the long axis along the sweep

    def snapshot(self, step: int) -> planner.AgentSnapshot:
        s, rot, up = self.w * step * self.dt, self.rotations(step), np.array([[0.0, 1.0]])
        x, v = self.c + self.A * np.sin(s) * up, self.A * self.w * np.cos(s) * up  # (N_o, m)
        return planner.AgentSnapshot(x, planner.ellipsoid_matrices(rot, self.radii), v, rot)


parser = argparse.ArgumentParser(description="A scenario with agents defined in code.")
parser.add_argument("--steps", type=int, default=400, help="at most this many (default 400)")
args = parser.parse_args()
if args.steps < 1:
    parser.error("--steps must be at least 1")
base = planner.load_scenario("two_link_hrc")  # the robot, start, goal and parameters
hand = SweepingHand(base.dt)
assert isinstance(hand, planner.AgentModel)  # the Protocol the simulation relies on
bounds = planner.MotionBounds(np.array([hand.A * hand.w]), np.array([hand.A * hand.w**2]))
sim = planner.Simulation(dataclasses.replace(base, agents=hand, agent_bounds=bounds))
log = sim.run(args.steps)
si, S_a = np.array([s.si for s in log.steps]), sim.config.safety.S_a
print(f"{len(log.steps)} steps, goal at step {log.steps_to_goal}, max SI {si.max():.3f}", end="")
print(f" (S_a {S_a:g}), {np.sum(si > S_a + 1e-3)} steps above S_a")
