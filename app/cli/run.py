"""``ellipsafe run SCENARIO``: a scenario headless, to log.json and summary.json
(:mod:`app.headless`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from app.cli.argtypes import (
    DEFAULT_ALPHA,
    NOISE_MODES,
    add_prediction_argument,
    noise_sigma,
    nonnegative_int,
    positive_int,
    probability,
)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``run`` sub-command to the ``ellipsafe`` parser."""
    p = sub.add_parser("run", help="run a scenario headless and write log.json / summary.json")
    p.add_argument("scenario", help="scenario name (static_scenarios/) or path to a .toml file")
    p.add_argument(
        "--formulation",
        choices=("qp", "qps", "nlp"),
        default="qps",
        help="QP (section 4.4.3), QPS (section 4.6) or the NLP (4.10) (default qps)",
    )
    p.add_argument(
        "--candidate",
        type=int,
        choices=(1, 2),
        default=None,
        help="safety-index candidate (3.14) or (3.16) (default: the scenario's params.candidate)",
    )
    p.add_argument(
        "--steps",
        type=positive_int,
        default=None,
        help="run exactly this many steps (default: until the goal or the scenario's max_steps)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output folder (default runs/<scenario>_<formulation>_c<candidate>, with the "
        "options that differ from the defaults appended; see README)",
    )
    p.add_argument("--plots", action="store_true", help="also write path/SI/jerk PNG figures")
    p.add_argument(
        "--estimator",
        choices=("ca", "cv2", "cv"),
        default="ca",
        help="agent prediction: ca = constant acceleration (default), cv2 = constant velocity "
        "from a lag-free difference, cv = the dissertation's (4.1)",
    )
    p.add_argument(
        "--realtime",
        action="store_true",
        help="end every replan within T_c*dt, as a real controller must (results then depend "
        "on this machine's speed); default: no deadline, repeatable",
    )
    p.add_argument(
        "--lookahead",
        type=nonnegative_int,
        default=None,
        metavar="STEPS",
        help="control steps past the horizon that the soft look-ahead rows check (default: the "
        "scenario's params.lookahead_steps; 0: the dissertation's horizon only)",
    )
    add_prediction_argument(p, note="; with noise, set takes --noise kf")
    add_noise_arguments(p)
    p.set_defaults(func=cmd_run)


def add_noise_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--noise``, ``--noise-sigma``, ``--seed`` and ``--alpha`` (Chapter 6) to a parser."""
    g = parser.add_argument_group("measurement noise (Chapter 6)")
    g.add_argument(
        "--noise",
        choices=NOISE_MODES,
        default=None,
        help="noise handling: none = raw constant-velocity estimate (4.1); kf = Kalman filter "
        "(6.1); chance = chance constraints (6.32)/(6.44), candidate 2; kf_chance = chance "
        "constraints with the Kalman filter's covariance (default: no noise)",
    )
    g.add_argument(
        "--noise-sigma",
        type=noise_sigma,
        default=None,
        metavar="SIGMA",
        help="sensor noise std (m for agent centres, rad for a master robot's joints; default: "
        "the scenario's [noise] sigma)",
    )
    g.add_argument(
        "--seed", type=nonnegative_int, default=0, help="noise seed (runs repeat; default 0)"
    )
    g.add_argument(
        "--alpha",
        type=probability,
        default=DEFAULT_ALPHA,
        help=f"chance-constraint risk α of (6.5) (default {DEFAULT_ALPHA})",
    )


def cmd_run(args: argparse.Namespace) -> int:
    """Run the scenario headless (see :func:`app.headless.run_headless`)."""
    from app.headless import run_headless

    return run_headless(args)
