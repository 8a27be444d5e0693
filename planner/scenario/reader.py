"""The checked reading of a scenario file: the ranges every value must lie in and
:class:`_Reader`, which names the file and the key in every :class:`SpecError`."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from planner.exceptions import SpecError

POSE_TOL = 1e-4

_REQUIRED_PARAMS = ("k_dsi", "k_msi", "S_a", "k_p_factor", "k_po", "k_pns", "k_u", "epsilon")
#: Accepted range of every number of [params]: wide around the dissertation's Tables 5.1/5.3,
#: narrow enough that the QP stays solvable (k_dsi = 1e300 or S_a = 1e-300 made every OSQP
#: setup fail and the robot brake at every replan, silently).
PARAM_RANGES: dict[str, tuple[float, float]] = {
    "k_dsi": (1e-3, 1e4),
    "k_msi": (1e-3, 1e4),
    "S_a": (1e-2, 1e2),
    "k_p_factor": (1e-3, 1e4),
    "k_po": (1e-4, 1e2),  # m²
    "k_pns": (0.0, 1e3),
    "k_u": (1e-6, 1e2),
    "k_v": (0.0, 1e3),
    "epsilon": (1e-3, 10.0),
    "jerk_limit": (
        1.0,
        1e6,
    ),  # rad/s³ (optional; planner.optimization.config.PlannerConfig.jerk_limit)
}
#: Ranges of the top-level numbers (dt in s) and counts that keep a load and a run bounded.
DT_RANGE = (1e-4, 1.0)
N_RANGE = (2, 200)  # N = 1 leaves (4.25) without a J_p block: nothing to plan
MAX_STEPS_LIMIT = 1_000_000
MAX_CYCLES = 1000  # master-robot route repetitions (its path is sampled at load)
MAX_WAYPOINTS = 100
#: Largest |value| of any other number in a scenario (m, s, rad, m/s): 1e300 overflowed the
#: safety index to NaN.
MAX_MAGNITUDE = 1e4
#: Largest σ (m, or rad on a master's joints) of a sensor: [noise] sigma, --noise-sigma and
#: NoisySimulation (the browser slider ends at 0.05); 1e300 overflowed the safety index.
MAX_SIGMA = 1.0
#: Declared motion bounds of a person's ellipsoids ([agents] and [[agents.ellipsoids]]) and
#: their accepted ranges: max_speed (m/s), max_acceleration (m/s²).
BOUND_KEYS = ("max_speed", "max_acceleration")
BOUND_RANGES = {"max_speed": (1e-3, 100.0), "max_acceleration": (1e-3, 1e4)}
#: A master robot's declared program limits (rad/s, rad/s²; one number or one per joint),
#: default: its spec's joint limits.
JOINT_BOUND_KEYS = ("max_joint_speed", "max_joint_acceleration")


class _Reader:
    """Typed access to a parsed TOML document; every failure names the file and the key."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, key: str, msg: str) -> SpecError:
        return SpecError(f"{self.path}: {key}: {msg}")

    def check_keys(self, table: dict, prefix: str, allowed: set[str]) -> None:
        for key in table:
            if key not in allowed:
                raise self.fail(
                    prefix + key, f"unknown key (expected one of: {', '.join(sorted(allowed))})"
                )

    def get(self, table: dict, key: str, prefix: str, default: Any = ...) -> Any:
        if key not in table:
            if default is ...:
                raise self.fail(prefix + key, "missing key")
            return default
        return table[key]

    def table(self, table: dict, key: str, prefix: str = "", default: Any = ...) -> dict:
        value = self.get(table, key, prefix, default)
        if not isinstance(value, dict):
            raise self.fail(prefix + key, f"must be a table, got {type(value).__name__}")
        return value

    def string(self, table: dict, key: str, prefix: str = "", default: Any = ...) -> str:
        value = self.get(table, key, prefix, default)
        if not isinstance(value, str):
            raise self.fail(prefix + key, f"must be a string, got {type(value).__name__}")
        return value

    def number(
        self,
        table: dict,
        key: str,
        prefix: str = "",
        default: Any = ...,
        *,
        positive: bool = False,
        nonnegative: bool = False,
        within: tuple[float, float] | None = None,
    ) -> float:
        """A finite number (optionally > 0 or ≥ 0) within ``within`` or ±MAX_MAGNITUDE."""
        value = self.get(table, key, prefix, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(prefix + key, f"must be a number, got {type(value).__name__}")
        value = float(value)
        if not math.isfinite(value):
            raise self.fail(prefix + key, f"must be finite, got {value}")
        if positive and value <= 0:
            raise self.fail(prefix + key, f"must be positive, got {value:g}")
        if nonnegative and value < 0:
            raise self.fail(prefix + key, f"must be non-negative, got {value:g}")
        lo, hi = within or (-MAX_MAGNITUDE, MAX_MAGNITUDE)
        if not lo <= value <= hi:
            raise self.fail(prefix + key, f"must be within [{lo:g}, {hi:g}], got {value:g}")
        return value

    def integer(
        self,
        table: dict,
        key: str,
        prefix: str = "",
        default: Any = ...,
        *,
        positive: bool = True,
        maximum: int | None = None,
    ) -> int:
        value = self.get(table, key, prefix, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(prefix + key, f"must be an integer, got {value!r}")
        if positive and value <= 0:
            raise self.fail(prefix + key, f"must be a positive integer, got {value}")
        if maximum is not None and value > maximum:
            raise self.fail(prefix + key, f"must be at most {maximum}, got {value}")
        return value

    def array(
        self, table: dict, key: str, prefix: str = "", default: Any = ..., *, shape: tuple = ()
    ) -> np.ndarray:
        """A (nested) list of finite numbers with the given shape (None = any length)."""
        value = self.get(table, key, prefix, default)

        def flat_ok(v: Any, depth: int) -> bool:
            if depth == 0:
                return isinstance(v, int | float) and not isinstance(v, bool)
            return isinstance(v, list) and all(flat_ok(x, depth - 1) for x in v)

        if not flat_ok(value, len(shape)):
            raise self.fail(prefix + key, f"must be a {len(shape)}-level list of numbers")
        try:
            arr = np.asarray(value, dtype=float)
        except ValueError:
            raise self.fail(prefix + key, "rows must have equal lengths") from None
        if arr.ndim != len(shape) or any(
            s is not None and a != s for a, s in zip(arr.shape, shape, strict=True)
        ):
            want = "×".join("n" if s is None else str(s) for s in shape)
            raise self.fail(prefix + key, f"must have shape {want}, got {list(arr.shape)}")
        if not np.all(np.isfinite(arr)):
            raise self.fail(prefix + key, "must be finite (no nan or inf)")
        if np.any(np.abs(arr) > MAX_MAGNITUDE):
            raise self.fail(prefix + key, f"entries must be within ±{MAX_MAGNITUDE:g}")
        return arr


def _unit(reader: _Reader, v: np.ndarray, key: str) -> np.ndarray:
    norm = float(np.linalg.norm(v))
    if norm < 1e-9:
        raise reader.fail(key, "must be a non-zero vector")
    if abs(norm - 1.0) > POSE_TOL:
        raise reader.fail(key, f"must be a unit vector (norm {norm:.6g})")
    return v / norm


def _robot_ref(reader: _Reader, value: str) -> str | Path:
    """A robot name (``robots/<name>.toml``) or a spec path, relative to the scenario's folder."""
    if not value.endswith(".toml"):
        return value
    path = Path(value)
    return path if path.is_absolute() else reader.path.parent / path
