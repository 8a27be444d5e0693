"""A whole sweep from the parsed ``ellipsafe sweep`` options: the runs on Dask, then the files
and the table on stdout."""

from __future__ import annotations

import argparse
from pathlib import Path

from app.sweep.cluster import run_specs
from app.sweep.outputs import write_outputs
from app.sweep.table import markdown_table
from app.sweep.worker import make_specs
from planner import Scenario
from planner.scenario.paths import SCENARIOS_DIR


def run_campaign(args: argparse.Namespace, scenario: Scenario, out: Path, *, command: str) -> int:
    """Run every seed × σ × handling of ``args`` and write them to ``out`` (``command`` heads the
    table); 1 when a run failed, else 0."""
    # a shipped scenario by its name (a remote worker has its own copy), any other by its path
    shipped = Path(args.scenario).suffix != ".toml" and scenario.path.parent == SCENARIOS_DIR
    name = str(args.scenario) if shipped else str(scenario.path.resolve())
    specs = make_specs(
        name,
        seeds=args.seeds,
        sigmas=args.noise_sigma,
        handling=args.handling,
        formulation=args.formulation,
        candidate=args.candidate,
        alpha=args.alpha,
        steps=args.steps,
        prediction=args.prediction,
    )
    rows = run_specs(
        specs, scheduler=args.scheduler, workers=args.workers, progress=not args.no_progress
    )
    for r in rows:
        r["scenario"] = scenario.name
    table = write_outputs(
        out, rows, command=command, alpha=args.alpha, title=f"{scenario.name} sweep"
    )
    print(markdown_table(table), end="")
    errors = [r for r in rows if r.get("error")]
    if errors:
        print(f"{len(errors)} run(s) failed, e.g. {errors[0]['error']} (see {out / 'runs.csv'})")
    print(f"→ {out}")
    return 1 if errors else 0  # a table with failed runs in it is not a clean result
