"""``ellipsafe sweep``: Monte-Carlo runs over seeds × σ × noise handling, in parallel on Dask.

    ellipsafe sweep SCENARIO --seeds R --noise-sigma S[,S2…] --handling none,kf,chance
        [--formulation qps] [--candidate 1|2] [--alpha A] [--out DIR]
        [--scheduler tcp://host:port] [--workers W] [--steps N]

Seeds 0..R−1 (the same seed gives every handling the same measurements). As with
``ellipsafe run``, a run ends at the goal or after the scenario's ``max_steps``; with
``--steps N`` every run lasts exactly N steps (equal denominators for the fraction of violating
steps). The runs go to a Dask ``LocalCluster`` on this machine (``--workers`` processes, one
thread each) or, with ``--scheduler``, to an existing cluster whose workers can import ellipsafe
and read the scenario file.

Outputs in ``--out`` (default ``runs/sweep_<scenario>``): ``runs.csv`` (one row per run),
``sweep.csv`` and ``sweep.md`` (one row per σ and handling, :mod:`app.sweep.table`) and
``sweep.png``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import planner
from app.cli.argtypes import (
    DEFAULT_ALPHA,
    MAX_SEEDS,
    NOISE_MODES,
    add_prediction_argument,
    mode_list,
    positive_int,
    probability,
    scheduler_address,
    seed_count,
    sigma_list,
)
from app.output import new_folders, remove_if_empty, writable_folder


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``sweep`` sub-command to the ``ellipsafe`` parser."""
    p = sub.add_parser(
        "sweep",
        help="Monte-Carlo noise sweep: seeds × sigmas × noise handling, in parallel on Dask",
    )
    add_sweep_arguments(p)
    p.set_defaults(func=cmd_sweep)
    return p


def add_sweep_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``ellipsafe sweep``."""
    p.add_argument("scenario", help="scenario name (static_scenarios/) or path to a .toml file")
    p.add_argument(
        "--seeds", type=seed_count, required=True, help=f"R: seeds 0..R-1 (at most {MAX_SEEDS})"
    )
    p.add_argument(
        "--noise-sigma",
        type=sigma_list,
        required=True,
        metavar="S[,S2...]",
        help="sensor noise std values (m; rad for a master robot)",
    )
    p.add_argument(
        "--handling",
        type=mode_list,
        default=["none", "kf", "chance"],
        metavar="MODES",
        help=f"comma-separated noise handling, of {', '.join(NOISE_MODES)} "
        "(default none,kf,chance)",
    )
    p.add_argument("--formulation", choices=("qp", "qps", "nlp"), default="qps")
    add_prediction_argument(p, note="; with set, the noise mode is kf")
    p.add_argument(
        "--candidate",
        type=int,
        choices=(1, 2),
        default=None,
        help="SI candidate of the none/kf runs (default: the scenario's; chance modes use 2)",
    )
    p.add_argument("--alpha", type=probability, default=DEFAULT_ALPHA, help="α of (6.5)")
    p.add_argument("--out", type=Path, default=None, help="output folder (runs/sweep_<scenario>)")
    p.add_argument(
        "--scheduler",
        type=scheduler_address,
        default=None,
        metavar="ADDRESS",
        help="existing Dask scheduler address (tcp://host:port)",
    )
    p.add_argument(
        "--workers", type=positive_int, default=2, help="LocalCluster worker processes (2)"
    )
    p.add_argument(
        "--steps",
        type=positive_int,
        default=None,
        help="run exactly N steps (default: until the goal or the scenario's max_steps)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def sweep_command(args: argparse.Namespace) -> str:
    """The canonical command line of a parsed sweep (for the table's header)."""
    parts = [
        "ellipsafe sweep",
        str(args.scenario),
        f"--seeds {args.seeds}",
        "--noise-sigma " + ",".join(f"{s:g}" for s in args.noise_sigma),
        "--handling " + ",".join(args.handling),
        f"--formulation {args.formulation}",
    ]
    if args.prediction is not None:  # (a set sweep printed a point command)
        parts.append(f"--prediction {args.prediction}")
    if args.candidate is not None:
        parts.append(f"--candidate {args.candidate}")
    if args.alpha != DEFAULT_ALPHA:
        parts.append(f"--alpha {args.alpha:g}")
    if args.steps is not None:
        parts.append(f"--steps {args.steps}")
    if args.out is not None:
        parts.append(f"--out {args.out}")
    if args.scheduler:
        parts.append(f"--scheduler {args.scheduler}")
    elif args.workers != 2:
        parts.append(f"--workers {args.workers}")
    return " ".join(parts)


def cmd_sweep(args: argparse.Namespace) -> int:
    """Run the sweep (:func:`app.sweep.campaign.run_campaign`) into ``--out``."""
    from app.sweep.campaign import run_campaign

    scenario = planner.load_scenario(args.scenario)  # a bad name fails here, with one line
    target = args.out or Path("runs") / f"sweep_{scenario.name}"
    created = new_folders(target)
    out = writable_folder(target)
    try:
        return run_campaign(args, scenario, out, command=sweep_command(args))
    except BaseException:  # no empty output folder left by a sweep that never ran
        remove_if_empty(created)
        raise
