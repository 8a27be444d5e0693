"""The rows of bench.csv and of the table in bench.md, and the issue's targets."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

from app.bench.runner import BenchReport

CSV_COLUMNS = (
    "scenario",
    "formulation",
    "n_variables",
    "n_equalities",
    "ineq_min",
    "ineq_max",
    "steps_to_goal",
    "n_steps",
    "n_replans",
    "timed_replans",
    "coverage",
    "budget_ms",
    "first_ms",
    "mean_ms",
    "p99_ms",
    "p99_budget",
    "linearize_ms",
    "solve_ms",
    "solver_ms",
    "osqp_iters",
    "backup_solves",
    "floor_ms",
    "floor_ratio",
    "fallbacks",
    "errors",
    "max_si",
    "realtime",
    "deadline_hits",
    "thesis_variables",
    "thesis_equalities",
    "thesis_inequalities",
    "thesis_iterations",
    "thesis_mean_ms",
    "thesis_taylor_ms",
    "runs_mean_ms",
    "runs_p99_ms",
)

TABLE_COLUMNS = (
    "scenario",
    "form.",
    "variables (thesis)",
    "equalities (thesis)",
    "inequalities (thesis)",
    "steps to goal (thesis)",
    "mean ms (thesis)",
    "p99 ms",
    "p99 / T_c·Δt",
    "linearize ms (thesis Taylor)",
    "solve ms",
    "solver ms",
    "OSQP iters",
    "Clarabel solves",
    "floor ms",
    "mean / floor",
    "first ms",
    "fallbacks",
    "deadline hits",
    "max SI",
    "coverage",
)


def csv_rows(report: BenchReport) -> list[dict[str, Any]]:
    """One flat dict per case, keys :data:`CSV_COLUMNS`."""
    rows = []
    for c in report.cases:
        t = c.thesis
        row = {k: v for k, v in asdict(c).items() if k in CSV_COLUMNS}
        row.update(
            p99_budget=c.p99_budget,
            floor_ratio=c.floor_ratio,
            thesis_variables=t.variables if t else None,
            thesis_equalities=t.equalities if t else None,
            thesis_inequalities=t.inequalities if t else None,
            thesis_iterations=t.iterations if t else None,
            thesis_mean_ms=1e3 * t.mean_s if t else None,
            thesis_taylor_ms=1e3 * t.taylor_s if t and t.taylor_s is not None else None,
            runs_mean_ms=";".join(f"{x:.3f}" for x in c.runs_mean_ms) or None,
            runs_p99_ms=";".join(f"{x:.3f}" for x in c.runs_p99_ms) or None,
        )
        rows.append({k: row.get(k) for k in CSV_COLUMNS})
    return rows


def num(x: float | None, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if abs(x) >= 1000:
        return f"{x:,.0f}"
    return f"{x:.{digits}f}"


def _beside(ours: str, thesis: str | None) -> str:
    return ours if thesis is None else f"{ours} ({thesis})"


def table_rows(report: BenchReport) -> list[list[str]]:
    """The cells of the main table, columns :data:`TABLE_COLUMNS`."""
    out = []
    for c in report.cases:
        t = c.thesis
        ineq = str(c.ineq_min) if c.ineq_min == c.ineq_max else f"{c.ineq_min}–{c.ineq_max}"
        goal = str(c.steps_to_goal) if c.steps_to_goal is not None else "–"
        out.append(
            [
                c.scenario,
                c.formulation.upper() + (" rt" if c.realtime else ""),
                _beside(str(c.n_variables), str(t.variables) if t else None),
                _beside(str(c.n_equalities), str(t.equalities) if t else None),
                _beside(ineq, t.inequalities if t else None),
                _beside(goal, str(t.iterations) if t else None),
                _beside(num(c.mean_ms), num(1e3 * t.mean_s, 1) if t else None),
                num(c.p99_ms),
                num(c.p99_budget),
                _beside(
                    num(c.linearize_ms, 3) if c.formulation != "nlp" else "–",
                    num(1e3 * t.taylor_s, 1) if t and t.taylor_s is not None else "–",
                ),
                num(c.solve_ms),
                num(c.solver_ms),
                num(c.osqp_iters, 0),
                str(c.backup_solves) if c.formulation != "nlp" else "–",
                num(c.floor_ms),
                num(c.floor_ratio),
                num(c.first_ms, 0),
                f"{c.fallbacks}" + (f" ({c.errors} errors)" if c.errors else ""),
                f"{c.deadline_hits}" if c.realtime else "–",
                num(c.max_si, 4),
                c.coverage,
            ]
        )
    return out


def md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def targets(report: BenchReport) -> list[tuple[str, bool | None, str]]:
    """The issue's targets: (what, met? (None: not measured), the measured figure)."""
    by = {(c.scenario, c.formulation): c for c in report.cases if not c.realtime}
    out: list[tuple[str, bool | None, str]] = []
    for form, limit in (("qp", 10.0), ("qps", 5.0)):
        c = by.get(("itri_hrc", form))
        what = f"ITRI human–robot {form.upper()} mean replan ≤ {limit:g} ms"
        if c is None:
            out.append((what, None, "not run"))
        else:
            runs = (
                f"; runs {', '.join(f'{x:.2f}' for x in c.runs_mean_ms)}"
                if len(c.runs_mean_ms) > 1
                else ""
            )
            out.append((what, c.mean_ms <= limit, f"{c.mean_ms:.2f} ms{runs}"))
    qp_cases = [c for c in report.cases if c.formulation != "nlp" and not c.realtime]
    rt_cases = [c for c in report.cases if c.realtime]
    for group, label in ((qp_cases, ""), (rt_cases, " with the real-time deadline")):
        if not group:
            continue
        over = [f"{c.scenario} {c.formulation.upper()}" for c in group if c.p99_budget > 1]
        worst = max(group, key=lambda c: c.p99_budget)
        unsafe = [f"{c.scenario} {c.formulation.upper()}" for c in group if c.max_si > c.S_a + 1e-3]
        single = max(
            ((p / c.budget_ms, c) for c in group for p in c.runs_p99_ms if len(c.runs_p99_ms) > 1),
            key=lambda pc: pc[0],
            default=None,
        )
        out.append(
            (
                f"every QP/QPS p99 replan ≤ T_c·Δt{label}",
                not over,
                f"worst {worst.scenario} {worst.formulation.upper()} {worst.p99_budget:.2f}×"
                + (f"; over: {', '.join(over)}" if over else "")
                + (
                    f"; worst single run {single[1].scenario} {single[1].formulation.upper()} "
                    f"{single[0]:.2f}×"
                    if single is not None
                    else ""
                )
                + (f"; SI above S_a + 1e-3 in {', '.join(unsafe)}" if unsafe else ""),
            )
        )
    ratios = [(c.floor_ratio, c) for c in qp_cases if c.floor_ratio is not None]
    if ratios:
        over = [f"{c.scenario} {c.formulation.upper()}" for r, c in ratios if r > 2]
        r, c = max(ratios, key=lambda rc: rc[0])
        out.append(
            (
                "whole mean replan ≤ 2× floor (mean linearize + bare OSQP/Clarabel)",
                not over,
                f"worst {c.scenario} {c.formulation.upper()} {r:.2f}×"
                + (f"; over: {', '.join(over)}" if over else ""),
            )
        )
    return out
