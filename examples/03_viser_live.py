"""The planner inside your own viser app: two_link_hrc live in the browser, S_a on a slider.

Run: python examples/03_viser_live.py, then open http://localhost:8080 (--seconds: stop after).
"""

import argparse
import time

import numpy as np
import viser

import planner

parser = argparse.ArgumentParser(description="The planner, live in a viser scene.")
parser.add_argument("--port", type=int, default=8080)
parser.add_argument("--seconds", type=float, default=np.inf, help="stop after this long")
args = parser.parse_args()
sim = planner.Simulation(planner.load_scenario("two_link_hrc"))
robot, agents = sim.robot, sim.scenario.agents
server = viser.ViserServer(host="127.0.0.1", port=args.port)
cam = server.initial_camera  # a top view of the plane
cam.position, cam.look_at, cam.up = (0.45, 0.0, 1.3), (0.45, 0.0, 0.0), (0.0, 1.0, 0.0)
s_a = server.gui.add_slider("S_a", min=0.5, max=2.0, step=0.05, initial_value=1.0)
status = server.gui.add_markdown("")
nodes = []  # one flat ellipsoid per link ellipse, then per agent ellipse
for k, r in enumerate(np.concatenate([robot.ell_radii, agents.radii])):
    color = (60, 120, 220) if k < robot.n_ell else (220, 90, 60)
    nodes.append(server.scene.add_icosphere(f"/ellipse/{k}", color=color, scale=(*r, 0.01)))

end = time.monotonic() + args.seconds
while time.monotonic() < end:  # the loop is yours: read the GUI, step, draw
    t0 = time.monotonic()
    if s_a.value != sim.config.safety.S_a:  # applies from the next replan
        sim.set_options(planner.RunOptions(S_a=s_a.value))
    rec = sim.step() if sim.log.steps_to_goal is None else sim.log.steps[-1]
    state = robot.link_state(rec.q, rec.qd)
    centers = np.concatenate([state.center, rec.centers])
    rots = np.concatenate([state.rotation, agents.rotations(sim.step_index - 1)])
    half = np.arctan2(rots[:, 1, 0], rots[:, 0, 0]) / 2  # planar: a rotation about z
    for node, c, h in zip(nodes, centers, half, strict=True):
        node.position, node.wxyz = (*c, 0.0), (np.cos(h), 0.0, 0.0, np.sin(h))
    status.content = f"t = {rec.t:.2f} s, SI = {rec.si:.3f}"
    time.sleep(max(0.0, sim.scenario.dt - (time.monotonic() - t0)))  # at most real time
print(f"stopped after {sim.step_index} steps, max SI {max(s.si for s in sim.log.steps):.3f}")
server.stop()
