"""The report of ``ellipsafe bench --scaling``: fitted slopes, the table, the log–log plot and
scaling.md / .csv / .json / .png."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import matplotlib.ticker
import numpy as np

from app.bench.scaling import ScalingCase, ScalingReport
from app.bench.timing import machine_line
from app.output import write_json


def loglog_slope(x: Sequence[float], y: Sequence[float]) -> float:
    """Least-squares slope of log y against log x (nan with fewer than two usable points)."""
    xa, ya = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    ok = (xa > 0) & (ya > 0) & np.isfinite(xa) & np.isfinite(ya)
    if np.count_nonzero(ok) < 2 or np.ptp(xa[ok]) == 0:
        return math.nan
    return float(np.polyfit(np.log(xa[ok]), np.log(ya[ok]), 1)[0])


def _series(report: ScalingReport, series: str, formulation: str) -> list[ScalingCase]:
    cases = [c for c in report.cases if c.series == series and c.formulation == formulation]
    return sorted(cases, key=lambda c: (c.N, c.n_agents))


def slopes(report: ScalingReport) -> dict[str, float]:
    """Fitted log–log slopes: mean replan against N (horizon series) and against the
    candidate rows (agent series), per formulation."""
    out: dict[str, float] = {}
    for f in report.config.formulations:
        h = _series(report, "horizon", f)
        a = _series(report, "agents", f)
        out[f"horizon_{f}"] = loglog_slope([c.N for c in h], [c.mean_ms for c in h])
        out[f"agents_{f}"] = loglog_slope([c.candidate_rows for c in a], [c.mean_ms for c in a])
        out[f"horizon-cpu_{f}"] = loglog_slope([c.N for c in h], [c.cpu_ms for c in h])
        out[f"agents-cpu_{f}"] = loglog_slope([c.candidate_rows for c in a], [c.cpu_ms for c in a])
    return out


def _fmt(x: float | None, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:,.{digits}f}"


HEADER = (
    "series", "form.", "N", "ellipsoids", "safety rows (max)", "OSQP vars / rows / nnz A",
    "build ms", "build peak MB", "RSS MB", "first ms", "mean ms", "×base", "p99 ms",
    "p99 / T_c·Δt", "CPU ms", "linearize ms", "predict ms", "solver ms", "OSQP iters",
    "Clarabel solves", "passes", "steps", "fallbacks", "max SI", "steps over S_a: silent / agent",
)  # fmt: skip


def table_rows(report: ScalingReport) -> list[list[str]]:
    rows = []
    for series in ("horizon", "agents"):
        for f in report.config.formulations:
            cases = _series(report, series, f)
            base = cases[0].mean_ms if cases else math.nan
            for c in cases:
                rows.append(
                    [
                        series, f.upper(), str(c.N), str(c.n_agents), str(c.rows_max),
                        f"{c.n_variables} / {c.n_constraints} / {c.nnz_A}",
                        _fmt(c.build_ms, 0), _fmt(c.build_peak_mb, 1), _fmt(c.rss_mb, 0),
                        _fmt(c.first_ms, 1), _fmt(c.mean_ms), _fmt(c.mean_ms / base),
                        _fmt(c.p99_ms), _fmt(c.p99_ms / c.budget_ms), _fmt(c.cpu_ms),
                        _fmt(c.linearize_ms), _fmt(c.predict_ms),
                        _fmt(c.solver_ms), _fmt(c.osqp_iters, 0), str(c.clarabel_solves),
                        _fmt(c.passes), f"{c.n_steps}" + (" (goal)" if c.reached_goal else ""),
                        str(c.fallbacks), _fmt(c.max_si, 3),
                        f"{c.silent_steps} / {c.agent_caused_steps}",
                    ]
                )  # fmt: skip
    return rows


def render_markdown(report: ScalingReport, plot: Path | None = None) -> str:
    """scaling.md: the machine, the table and the slopes (and the plot, when given)."""
    cfg = report.config
    lines = [
        "# ellipsafe bench --scaling",
        "",
        machine_line(report.machine),
        "",
        f"Base scenario {cfg.scenario}; every run capped at {cfg.steps} control steps; spheres "
        f"seed {cfg.seed}; whole bench {report.wall_s:.0f} s. Statistics leave out the first "
        "replan (its time is *first ms*); *×base* = mean over the series' first row; *CPU ms* = "
        "this process's CPU time per replan step (less sensitive than wall time to a loaded "
        "machine); *predict ms* = the agents' measurement and prediction before each replan, "
        "not part of the replan's mean and p99.",
        "",
        "| " + " | ".join(HEADER) + " |",
        "| " + " | ".join("---" for _ in HEADER) + " |",
    ]
    lines += ["| " + " | ".join(r) + " |" for r in table_rows(report)]
    lines += ["", "Fitted log–log slopes of the mean replan time (wall; CPU):", ""]
    sl = slopes(report)
    for f in cfg.formulations:
        for series, against in (("horizon", "N"), ("agents", "safety rows (2 N_e N_o N)")):
            wall, cpu = sl[f"{series}_{f}"], sl[f"{series}-cpu_{f}"]
            lines.append(
                f"- {series} series, {f.upper()}: {_fmt(wall)}; CPU {_fmt(cpu)} (against {against})"
            )
    if plot is not None:
        lines += ["", f"![scaling]({plot.name})"]
    return "\n".join(lines) + "\n"


def plot_scaling(report: ScalingReport, path: Path) -> Path | None:
    """Log–log plot of the mean (and p99) replan time against N and against the rows."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    sl = slopes(report)
    for ax, series, xlabel in (
        (axes[0], "horizon", "horizon N"),
        (axes[1], "agents", "safety rows of the full QP (2 N_e N_o N)"),
    ):
        for f, color in zip(report.config.formulations, ("tab:blue", "tab:orange"), strict=False):
            cases = _series(report, series, f)
            if not cases:
                continue
            x = np.array([c.N if series == "horizon" else c.candidate_rows for c in cases], float)
            mean = np.array([c.mean_ms for c in cases])
            p99 = np.array([c.p99_ms for c in cases])
            ax.loglog(
                x,
                mean,
                "o-",
                color=color,
                label=f"{f.upper()} mean (slope {sl[f'{series}_{f}']:.2f})",
            )
            ax.loglog(x, p99, "x--", color=color, alpha=0.6, label=f"{f.upper()} p99")
            if series == "horizon":  # the horizons themselves as ticks
                ax.set_xticks(x, [f"{v:g}" for v in x])
                ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        if series == "horizon" and report.cases:
            budget = report.cases[0].budget_ms
            ax.axhline(budget, color="gray", lw=0.8, ls=":", label="T_c·Δt")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("replan time (ms)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_title(f"{report.config.scenario}: horizon series")
    axes[1].set_title(f"{report.config.scenario}: agent series (moving spheres)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(report: ScalingReport, out: Path) -> tuple[Path, Path, Path]:
    """scaling.md, scaling.csv, scaling.json and scaling.png in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    png = plot_scaling(report, out / "scaling.png")
    md = out / "scaling.md"
    md.write_text(render_markdown(report, png), encoding="utf-8")
    csv_path = out / "scaling.csv"
    rows = [asdict(c) for c in report.cases]
    with csv_path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]) if rows else ["series"])
        writer.writeheader()
        writer.writerows(rows)
    write_json(
        out / "scaling.json",
        {
            "config": asdict(report.config),
            "machine": report.machine,
            "wall_s": report.wall_s,
            "slopes": slopes(report),
            "cases": rows,
        },
        indent=1,
    )
    return md, csv_path, out / "scaling.png"
