"""A shipped scenario, run headless, to the same log.json / summary.json as `ellipsafe run`.

Run: python examples/00_headless_run.py --scenario two_link_hrc --out runs/example
"""

import argparse
from pathlib import Path

import planner
from app.report import log_document, write_run

parser = argparse.ArgumentParser(description="Run a scenario headless and write its log.")
parser.add_argument("--scenario", default="two_link_hrc", help="a shipped name or a .toml path")
parser.add_argument("--steps", type=int, default=None, help="default: until the goal")
parser.add_argument("--out", type=Path, default=Path("runs/00_headless_run"))
args = parser.parse_args()
if args.steps is not None and args.steps < 1:
    parser.error("--steps must be at least 1")
try:
    scenario = planner.load_scenario(args.scenario)
except planner.EllipsafeError as exc:
    parser.error(str(exc))  # one line, exit code 2

sim = planner.Simulation(scenario, planner.RunOptions(stop_at_goal=args.steps is None))
sim.run(args.steps)
doc = log_document(sim)
write_run(args.out, doc)
s = doc["summary"]
print(f"{scenario.name}: {s['n_steps']} steps, goal reached {s['reached_goal']}, max SI", end=" ")
print(f"{s['max_si']:.3f} (S_a {sim.config.safety.S_a:g}) -> {args.out / 'log.json'}")
