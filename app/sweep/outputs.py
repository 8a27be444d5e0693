"""The files of a sweep: runs.csv, sweep.csv, sweep.md and sweep.png (and runs.csv read back)."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from app.sweep.table import TABLE_COLUMNS, aggregate, markdown_table
from app.sweep.worker import RUN_COLUMNS
from planner.agents.noise import MODES as NOISE_MODES


def _write_csv(path: Path, rows: list[dict[str, Any]], columns: Sequence[str]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k) for k in columns})


def write_plot(table: list[dict[str, Any]], path: Path, *, alpha: float | None = None) -> None:
    """Grouped bars per σ and handling: violations, goal, jerk, replan time (PNG)."""
    sigmas = sorted({r["sigma"] for r in table})
    modes = [m for m in NOISE_MODES if any(r["handling"] == m for r in table)]
    panels = (
        ("violating_steps", "violating steps (fraction)"),
        ("runs_with_violation", "runs with a violation (fraction)"),
        ("reached_goal", "runs reaching the goal (fraction)"),
        ("steps_to_goal_mean", "steps to goal (mean of those)"),
        ("rms_jerk_mean", "RMS jerk per run (mean, rad/s³)"),
        ("max_jerk_mean", "max |jerk| per run (mean, rad/s³)"),
    )
    fig, axes = plt.subplots(2, 3, figsize=(14, 7))
    width = 0.8 / max(len(modes), 1)
    x = np.arange(len(sigmas))
    for ax, (key, title) in zip(axes.flat, panels, strict=True):
        for j, mode in enumerate(modes):
            vals = []
            for s in sigmas:
                hit = [r[key] for r in table if r["sigma"] == s and r["handling"] == mode]
                vals.append(hit[0] if hit else math.nan)
            ax.bar(x + (j - (len(modes) - 1) / 2) * width, vals, width, label=mode)
        if key == "violating_steps" and alpha is not None:
            ax.axhline(alpha, color="k", ls="--", lw=1, label=f"α = {alpha:g}")
        ax.set_xticks(x, [f"σ = {s:g}" for s in sigmas])
        ax.set_title(title, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes.flat[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(
    out: Path,
    rows: list[dict[str, Any]],
    *,
    command: str | None = None,
    alpha: float | None = None,
    title: str | None = None,
) -> list[dict[str, Any]]:
    """runs.csv, sweep.csv, sweep.md and sweep.png in ``out``; returns the table."""
    out.mkdir(parents=True, exist_ok=True)
    table = aggregate(rows)
    _write_csv(out / "runs.csv", rows, RUN_COLUMNS)
    _write_csv(out / "sweep.csv", table, [k for k, _ in TABLE_COLUMNS] + ["errors"])
    md = []
    if title:
        md.append(f"# {title}\n")
    if command:
        md.append(f"```\n{command}\n```\n")
    md.append(markdown_table(table))
    (out / "sweep.md").write_text("\n".join(md))
    write_plot(table, out / "sweep.png", alpha=alpha)
    return table


def read_runs(path: Path) -> list[dict[str, Any]]:
    """Rows of a ``runs.csv`` (for re-aggregating partial or merged sweeps)."""

    def conv(key: str, v: str) -> Any:
        if v == "":
            return None
        if key in ("scenario", "handling", "prediction", "error"):
            return v
        if key == "reached_goal":
            return v == "True"
        return float(v)

    with path.open() as fh:
        return [{k: conv(k, v) for k, v in r.items()} for r in csv.DictReader(fh)]
