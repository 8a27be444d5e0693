"""The table of a sweep: one row per σ and noise handling, aggregated over the runs.

The columns (``sweep.csv``, ``sweep.md``):

* ``runs_with_violation``: fraction of runs with any ground-truth violation, SI > S_a + 1e-3
  where SI is recomputed from the logged robot state against the ground-truth agents (with the
  run's candidate: 2 under chance constraints);
* ``violating_steps``: violating steps / all steps, pooled over the runs;
* ``reached_goal``, ``steps_to_goal_mean``, ``steps_to_goal_p95`` (over the runs that reached it);
* ``max_jerk_mean``, ``max_jerk_max``: each run's max |jerk| (rad/s³), averaged and maximum;
  ``rms_jerk_mean``: each run's root-mean-square joint jerk, averaged (a single braking step
  saturates the max, the RMS shows the smoothness of the whole run);
* ``max_si_max``: the largest ground-truth SI of any run;
* ``replan_ms_mean``: mean wall-clock time of a replan; ``fallbacks_mean``: per run.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np

from planner.agents.noise import MODES as NOISE_MODES

#: Columns of ``sweep.csv`` / ``sweep.md`` (key, markdown header).
TABLE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("sigma", "σ"),
    ("handling", "handling"),
    ("prediction", "prediction"),
    ("runs", "runs"),
    ("runs_with_violation", "runs with violation"),
    ("violating_steps", "violating steps"),
    ("reached_goal", "reached goal"),
    ("steps_to_goal_mean", "steps to goal (mean)"),
    ("steps_to_goal_p95", "steps to goal (p95)"),
    ("max_jerk_mean", "max abs jerk (mean, rad/s³)"),
    ("max_jerk_max", "max abs jerk (max, rad/s³)"),
    ("rms_jerk_mean", "RMS jerk (mean, rad/s³)"),
    ("max_si_max", "max SI (max)"),
    ("replan_ms_mean", "replan (mean, ms)"),
    ("fallbacks_mean", "fallbacks/run"),
)


def _nan_stat(values: Sequence[float], fn: Callable[[Any], Any]) -> float:
    return float(fn(values)) if values else math.nan


def aggregate(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """One table row per (σ, handling), by σ then by the order of NOISE_MODES (runs with an
    error counted out of every statistic but counted in the "errors" column)."""
    groups: dict[tuple[float, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((float(r["sigma"]), str(r["handling"])), []).append(r)
    table = []
    for (sigma, mode), group in sorted(
        groups.items(), key=lambda kv: (kv[0][0], NOISE_MODES.index(kv[0][1]))
    ):
        ok = [r for r in group if not r.get("error")]
        total_steps = sum(int(r["n_steps"]) for r in ok)
        goal = [int(r["steps_to_goal"]) for r in ok if r["reached_goal"]]
        jerk = [float(r["max_abs_jerk"]) for r in ok]
        table.append(
            {
                "sigma": sigma,
                "handling": mode,
                "prediction": "/".join(sorted({r["prediction"] for r in ok if r.get("prediction")}))
                or None,
                "runs": len(ok),
                "errors": len(group) - len(ok),
                "runs_with_violation": _nan_stat(
                    [float(int(r["violating_steps"]) > 0) for r in ok], np.mean
                ),
                "violating_steps": (
                    sum(int(r["violating_steps"]) for r in ok) / total_steps
                    if total_steps
                    else math.nan
                ),
                "reached_goal": _nan_stat([float(bool(r["reached_goal"])) for r in ok], np.mean),
                "steps_to_goal_mean": _nan_stat(goal, np.mean),
                "steps_to_goal_p95": _nan_stat(goal, lambda v: np.percentile(v, 95)),
                "max_jerk_mean": _nan_stat(jerk, np.mean),
                "max_jerk_max": _nan_stat(jerk, np.max),
                "rms_jerk_mean": _nan_stat([float(r["rms_jerk"]) for r in ok], np.mean),
                "max_si_max": _nan_stat([float(r["max_si"]) for r in ok], np.max),
                "replan_ms_mean": _nan_stat([float(r["replan_ms_mean"]) for r in ok], np.mean),
                "fallbacks_mean": _nan_stat([float(r["fallbacks"]) for r in ok], np.mean),
            }
        )
    return table


def _fmt(key: str, value: Any) -> str:
    if isinstance(value, str):
        return value
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    if key == "sigma":
        return f"{value:g}"
    if key in ("runs", "errors"):
        return str(int(value))
    if key in ("runs_with_violation", "reached_goal"):
        return f"{value:.2f}"
    if key == "violating_steps":
        return f"{value:.4f}"
    if key in ("replan_ms_mean", "fallbacks_mean"):
        return f"{value:.1f}"
    if key == "max_si_max":
        return f"{value:.3f}"
    return f"{value:.0f}"


def markdown_table(table: list[dict[str, Any]]) -> str:
    """The sweep table as GitHub markdown."""
    cols = list(TABLE_COLUMNS)
    if any(r.get("errors") for r in table):
        cols.insert(cols.index(("runs", "runs")) + 1, ("errors", "errors"))
    lines = [
        "| " + " | ".join(h for _, h in cols) + " |",
        "| " + " | ".join("---" for _ in cols) + " |",
    ]
    lines += ["| " + " | ".join(_fmt(k, r.get(k)) for k, _ in cols) + " |" for r in table]
    return "\n".join(lines) + "\n"
