"""Argument types and shared options of the ``ellipsafe`` sub-commands.

Each type is an argparse ``type=`` callable: it returns the parsed value or raises
:class:`argparse.ArgumentTypeError` with one line naming what is wrong. Building the parser
imports nothing heavy: the constants below are kept literal (not imported from the planner) and
tests check that they agree with :mod:`planner.agents.noise` and :mod:`planner.scenario.loader`.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

#: The noise-handling modes (the same as :data:`planner.agents.noise.MODES`).
NOISE_MODES: tuple[str, ...] = ("none", "kf", "chance", "kf_chance")
#: The chance-constraint risk α of (6.5) (the same as :data:`planner.agents.noise.DEFAULT_ALPHA`).
DEFAULT_ALPHA = 0.05
#: Largest σ accepted (m, or rad on a master's joints): 1e300 overflowed the safety index.
#: The same as :data:`planner.scenario.reader.MAX_SIGMA`.
MAX_SIGMA = 1.0
#: The agent prediction of a run that names none, wherever the sensing can take a set
#: (:data:`planner.simulation.DEFAULT_PREDICTION`).
DEFAULT_PREDICTION = "set"
#: Largest ``sweep --seeds``: the runs are listed up front (99999999999999999999 filled 23 GB).
MAX_SEEDS = 100_000


def nonnegative_float(text: str) -> float:
    """A finite number ≥ 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value >= 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite non-negative number, got {text!r}")
    return value


def noise_sigma(text: str) -> float:
    """σ: a finite number within [0, MAX_SIGMA]."""
    value = nonnegative_float(text)
    if value > MAX_SIGMA:
        raise argparse.ArgumentTypeError(f"expected a sigma of at most {MAX_SIGMA:g}, got {text!r}")
    return value


def _int_at_least(minimum: int, what: str) -> Callable[[str], int]:
    """An integer ≥ ``minimum`` (``what`` names it in the message)."""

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
    """α within (0, 1)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a probability within (0, 1), got {text!r}")
    return value


def port(text: str) -> int:
    """A TCP port, 0 … 65535 (0: any free port)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number within 0..65535, got {value}")
    return value


def seed_count(text: str) -> int:
    """``--seeds``: 1 … MAX_SEEDS."""
    value = positive_int(text)
    if value > MAX_SEEDS:
        raise argparse.ArgumentTypeError(f"expected at most {MAX_SEEDS} seeds, got {value}")
    return value


def sigma_list(text: str) -> list[float]:
    """Comma-separated σ values, at least one."""
    try:
        values = [noise_sigma(t.strip()) for t in text.split(",") if t.strip()]
    except argparse.ArgumentTypeError as exc:
        raise argparse.ArgumentTypeError(f"--noise-sigma: {exc}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one sigma, e.g. 0.005,0.02")
    return values


def mode_list(text: str) -> list[str]:
    """Comma-separated noise-handling modes of NOISE_MODES, each once, in the order given."""
    modes = [t.strip() for t in text.split(",") if t.strip()]
    bad = [m for m in modes if m not in NOISE_MODES]
    if bad or not modes:
        raise argparse.ArgumentTypeError(
            f"expected a comma-separated list of {', '.join(NOISE_MODES)}, got {text!r}"
        )
    return list(dict.fromkeys(modes))


def scheduler_address(text: str) -> str:
    """A Dask scheduler address, e.g. tcp://host:8786 (a port is required)."""
    from distributed.comm import parse_address, parse_host_port

    try:
        scheme, location = parse_address(text)
        if scheme in ("tcp", "tls"):
            _, number = parse_host_port(location)  # raises without a port
            if not 0 < int(number) < 65536:
                raise ValueError(number)
    except (ValueError, TypeError):
        raise argparse.ArgumentTypeError(
            f"expected a Dask scheduler address such as tcp://host:8786, got {text!r}"
        ) from None
    return text


def add_prediction_argument(p: argparse.ArgumentParser, note: str = "") -> None:
    """``--prediction set|point`` (``RunOptions.prediction``; None when not given: the
    simulation takes :data:`DEFAULT_PREDICTION` where the sensing can take a set)."""
    p.add_argument(
        "--prediction",
        choices=("set", "point"),
        default=None,
        help="plan against every agent motion within the scenario's declared bounds (set) or "
        f"against one predicted motion, the dissertation's (point) (default {DEFAULT_PREDICTION};"
        f" point with the noise modes none, chance and kf_chance, and with noise on a robot){note}",
    )
