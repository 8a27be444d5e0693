"""Command-line pieces of the measurement-noise feature (Chapter 6): the noise options of ``run``
and the ``sweep`` sub-command.

Wiring (in :mod:`app.cli`)::

    add_noise_arguments(p)        # in _add_run, after the other arguments
    register_sweep(sub)           # in build_parser, beside _add_run(sub) / _add_serve(sub)

and in ``cmd_run``::

    noise = noise_settings(args, scenario)          # None without --noise / --noise-sigma
    sim = make_simulation(scenario, options, noise)  # a plain Simulation when noise is None
    ...
    doc = log_document(sim, noise=noise)
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

#: The noise-handling modes (the same as :data:`planner.noise.MODES`; kept literal here so that
#: building the parser does not import the planner).
NOISE_MODES: tuple[str, ...] = ("none", "kf", "chance", "kf_chance")
DEFAULT_ALPHA = 0.05


def nonnegative_float(text: str) -> float:
    """argparse type: a finite number ≥ 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value >= 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite non-negative number, got {text!r}")
    return value


#: Largest σ accepted (m, or rad on a master's joints): 1e300 overflowed the safety index.
#: The same as :data:`planner.scenario.MAX_SIGMA` (literal for the same reason as NOISE_MODES).
MAX_SIGMA = 1.0


def noise_sigma(text: str) -> float:
    """argparse type of σ: a finite number within [0, MAX_SIGMA]."""
    value = nonnegative_float(text)
    if value > MAX_SIGMA:
        raise argparse.ArgumentTypeError(f"expected a sigma of at most {MAX_SIGMA:g}, got {text!r}")
    return value


def _int_at_least(minimum: int, what: str) -> Callable[[str], int]:
    """argparse type: an integer ≥ ``minimum`` (``what`` names it in the message)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
        return value

    return parse


positive_int = _int_at_least(1, "a positive integer")
nonnegative_int = _int_at_least(0, "a non-negative integer")


def probability(text: str) -> float:
    """argparse type: α within (0, 1)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a probability within (0, 1), got {text!r}")
    return value


def add_noise_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--noise``, ``--noise-sigma``, ``--seed`` and ``--alpha`` to a parser."""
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


def noise_settings(args: argparse.Namespace, scenario: Any) -> dict[str, Any] | None:
    """The ``noise`` object of log.json from the parsed options, or None for exact sensing.

    Noise is on when ``--noise`` is given (σ defaults to the scenario's [noise] sigma) or
    ``--noise-sigma`` alone (then mode ``none``).
    """
    mode = getattr(args, "noise", None)
    sigma = getattr(args, "noise_sigma", None)
    if mode is None and sigma is None:
        return None
    return {
        "mode": mode or "none",
        "sigma": float(scenario.noise_sigma if sigma is None else sigma),
        "seed": int(getattr(args, "seed", 0)),
        "alpha": float(getattr(args, "alpha", DEFAULT_ALPHA)),
    }


def make_simulation(scenario: Any, options: Any, noise: dict[str, Any] | None) -> Any:
    """A :class:`~planner.simulation.Simulation`, noisy when ``noise`` (see
    :func:`noise_settings`) is given."""
    if noise is None:
        from planner.simulation import Simulation

        return Simulation(scenario, options)
    from planner.noise import make_noisy_simulation

    return make_noisy_simulation(
        scenario,
        options,
        mode=noise["mode"],
        sigma=noise["sigma"],
        seed=noise["seed"],
        alpha=noise["alpha"],
    )


def register_sweep(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``sweep`` sub-command (Monte-Carlo noise sweep on Dask, :mod:`app.sweep`)."""
    from app.sweep import add_sweep_arguments, cmd_sweep

    p = sub.add_parser(
        "sweep",
        help="Monte-Carlo noise sweep: seeds × sigmas × noise handling, in parallel on Dask",
    )
    add_sweep_arguments(p)
    p.set_defaults(func=cmd_sweep)
    return p
