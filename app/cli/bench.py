"""``ellipsafe bench``: problem sizes and replan times of NLP/QP/QPS against the thesis
(:mod:`app.bench`), or with ``--scaling`` the growth with the horizon and the agents
(:mod:`app.bench.scaling`)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from app.bench.config import (
    AGENT_COUNTS,
    DEFAULT_SEED,
    DEFAULT_STEPS,
    FORMULATIONS,
    HORIZONS,
    SCALING_FORMULATIONS,
    SCENARIOS,
    BenchConfig,
    ScalingConfig,
)
from app.cli.argtypes import add_prediction_argument, positive_int
from app.output import writable_folder
from planner.exceptions import EllipsafeError


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``bench`` sub-command to the ``ellipsafe`` parser."""
    p = sub.add_parser("bench", help="problem sizes and replan times of NLP/QP/QPS vs the thesis")
    p.add_argument("--quick", action="store_true", help="about a minute: capped runs")
    p.add_argument("--out", type=Path, default=Path("runs/bench"), help="output folder")
    p.add_argument(
        "--scenarios", nargs="+", choices=SCENARIOS, default=None, help="subset of scenarios"
    )
    p.add_argument("--formulations", nargs="+", choices=FORMULATIONS, default=None, help="subset")
    p.add_argument(
        "--repeats",
        type=positive_int,
        default=None,
        help="runs of every QP/QPS case; the table shows the median one (default 3, --quick 1)",
    )
    add_prediction_argument(p)
    p.add_argument(
        "--no-realtime",
        action="store_true",
        help="skip the QP/QPS runs with the real-time deadline (rows 'rt')",
    )
    add_scaling_arguments(p)
    p.set_defaults(func=cmd_bench)


def add_scaling_arguments(p: argparse.ArgumentParser) -> None:
    """``--scaling`` and its options on the ``bench`` parser."""
    p.add_argument(
        "--scaling",
        action="store_true",
        help="the scaling bench instead: itri_hrc with horizons N and with n moving spheres",
    )
    p.add_argument(
        "--steps",
        type=positive_int,
        default=None,
        help=f"--scaling: control steps per run (default {DEFAULT_STEPS})",
    )
    p.add_argument(
        "--horizons",
        nargs="*",
        type=positive_int,
        default=None,
        help=f"--scaling: horizon series (default {' '.join(map(str, HORIZONS))}; none: skip)",
    )
    p.add_argument(
        "--agent-counts",
        nargs="*",
        type=positive_int,
        default=None,
        help=f"--scaling: ellipsoids of the agent series (default "
        f"{' '.join(map(str, AGENT_COUNTS))}; none: skip)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help=f"--scaling: seed of the moving spheres (default {DEFAULT_SEED})",
    )


def config_from_args(args: argparse.Namespace) -> BenchConfig:
    """BenchConfig of the parsed arguments."""
    cfg = BenchConfig.quick_mode() if args.quick else BenchConfig()
    changes: dict[str, Any] = {}
    if args.scenarios:
        changes["scenarios"] = tuple(args.scenarios)
    if args.formulations:
        changes["formulations"] = tuple(args.formulations)
    if args.no_realtime:
        changes["realtime"] = False
    if args.repeats is not None:
        changes["repeats"] = args.repeats
    changes["prediction"] = args.prediction
    return BenchConfig(**{**asdict(cfg), **changes})


def refuse_scaling_options(args: argparse.Namespace) -> None:
    """A ``--scaling`` option given to the plain bench: one clear message."""
    for name in ("steps", "horizons", "agent_counts", "seed"):
        if getattr(args, name, None) is not None:
            flag = "--" + name.replace("_", "-")
            raise EllipsafeError(f"{flag} belongs to the scaling bench: add --scaling")


def scaling_config_from_args(args: argparse.Namespace) -> ScalingConfig:
    """ScalingConfig of the parsed ``bench --scaling`` arguments (checked when it runs:
    :func:`app.bench.scaling.check_config`)."""
    cfg = ScalingConfig()
    forms = getattr(args, "formulations", None) or SCALING_FORMULATIONS
    return ScalingConfig(
        horizons=cfg.horizons if args.horizons is None else tuple(args.horizons),
        agent_counts=cfg.agent_counts if args.agent_counts is None else tuple(args.agent_counts),
        formulations=tuple(f for f in forms if f != "nlp"),
        steps=args.steps or cfg.steps,
        seed=cfg.seed if args.seed is None else args.seed,
    )


def cmd_bench(args: argparse.Namespace) -> int:
    """Run the bench, write bench.md / bench.csv, print the table and the machine (or, with
    ``--scaling``, the scaling bench: scaling.md, .csv, .json, .png in the same folder)."""
    from app.bench import report, runner, scaling, scaling_report

    if args.scaling:
        scaling_cfg = scaling_config_from_args(args)
        scaling.check_config(scaling_cfg)
        writable_folder(args.out)
        done = scaling.run_scaling(scaling_cfg, progress=_say("scaling"))
        md, csv_path, png = scaling_report.write_report(done, Path(args.out))
        print(md.read_text(encoding="utf-8"))
        print(f"wrote {md}, {csv_path} and {png}")
        return 0
    refuse_scaling_options(args)
    cfg = config_from_args(args)
    writable_folder(args.out)  # before the bench, not after it
    result = runner.run_bench(cfg, progress=_say("bench"))
    md, csv_path = report.write_report(result, args.out)
    print(report.render_markdown(result))
    print(f"wrote {md} and {csv_path}")
    return 0


def _say(tag: str) -> Callable[[str], None]:
    def say(msg: str) -> None:
        print(f"[{tag}] {msg}", file=sys.stderr, flush=True)

    return say
