"""One replan without a scenario file: a robot, one person's hand, the planner, the plan.

The two-link arm rests at S and is to go to E while a hand (an ellipse) moves into its way at
0.2 m/s; the hand's prediction over the horizon l = 1..N is built here as arrays.
"""

import numpy as np

import planner

robot = planner.load_robot("two_link")  # a shipped spec (or the path of your own .toml)
q_start, q_goal = np.array([0.3485, 0.7426]), np.array([-0.9385, 0.7426])
ee = robot.end_effector(q_goal)
goal = planner.Goal(ee.pos, normal=ee.rotation[:2, 0], sliding=ee.rotation[:2, 1])
N, dt = 16, 0.01
safety = planner.SafetyParams(k_dsi=1.0, k_msi=25.0, S_a=1.0, candidate=1)
weights = planner.QPWeights(k_p=10.0 * N / 0.36, k_pns=0.0, k_u=0.0025, k_v=0.5)
config = planner.PlannerConfig(dt, N, Tc=3, weights=weights, epsilon=0.5, safety=safety)
decision = planner.DecisionMaker(robot, config, goal, n_agents=1)

velocity = np.array([-0.2, 0.0])  # m/s, towards the robot
centers = np.array([0.62, 0.12]) + np.arange(1, N + 1)[:, None, None] * dt * velocity
matrices = np.broadcast_to(np.diag([0.15**-2, 0.03**-2]), (N, 1, 2, 2))  # radii 0.15, 0.03 m
velocities = np.broadcast_to(velocity, (N, 1, 2))  # shapes (N, N_o, m) and (N, N_o, m, m)
hand = planner.AgentPrediction(centers, matrices, velocities)

z0 = np.concatenate([q_start, np.zeros(robot.n)])  # (q, q̇): at rest
plan = decision.replan(z0, np.zeros(robot.n), hand)
print(f"status {plan.status}, fallback {plan.fallback}, {plan.passes} pass(es)", end=", ")
print(f"{1e3 * plan.time_s:.1f} ms, first q̈ {np.round(plan.u[0], 3)} rad/s²")

q, qd = plan.z[:, : robot.n], plan.z[:, robot.n :]  # the planned states z_(1..N)
terms = planner.evaluate(robot, robot.link_state(q, qd), centers, matrices, velocities, safety)
print(f"SI along the plan (evaluated again): max {terms.si.max():.3f}, S_a = {safety.S_a:g}")
d0, dN = (np.linalg.norm(robot.end_effector(x).pos - goal.pos) for x in (q_start, q[-1]))
print(f"distance to the goal: {d0:.3f} m -> {dN:.3f} m after {N} steps")
