"""bench.md and bench.csv of a bench run."""

from __future__ import annotations

import csv
from pathlib import Path

from app.bench.runner import BenchReport
from app.bench.tables import (
    CSV_COLUMNS,
    TABLE_COLUMNS,
    csv_rows,
    md_table,
    num,
    table_rows,
    targets,
)
from app.bench.timing import machine_line
from planner.simulation import DEFAULT_PREDICTION


def render_markdown(report: BenchReport) -> str:
    """The whole report as markdown."""
    cfg = report.config
    mode = "quick" if cfg.quick else "normal"
    cap = f"capped at {cfg.max_steps} control steps" if cfg.max_steps else "run to the goal"
    parts = [
        f"# ellipsafe bench ({mode} mode)",
        "",
        f"Machine: {machine_line(report.machine)}.",
        "",
        f"Agent prediction: {cfg.prediction or DEFAULT_PREDICTION}. "
        f"QP/QPS runs: {cap} (or the scenario's max_steps). NLP runs: only the first "
        f"{cfg.nlp_replans} replans, or fewer once they took {cfg.nlp_budget_s:g} s "
        "(see *coverage*). Statistics leave out the first replan of each run (CVXPY "
        "canonicalisation, OSQP setup; its time is *first ms*). In brackets: the "
        "dissertation's figures (Tsai 2014, Tables 5.2 and 5.4; its times are means per "
        "iteration, its linearisation column is the numerical Taylor expansion).",
        "",
        md_table(TABLE_COLUMNS, table_rows(report)),
        "",
        "*Columns*: inequalities = safety rows of the (last-pass) QP, min–max over replans "
        "(NLP: its nonlinear safety constraints, besides linear state bounds); NLP has no "
        "equalities (states eliminated through the dynamics) and N·N_j variables. "
        "T_c·Δt = the real-time budget (30 ms with a human, 10 ms with a master robot). "
        "*solver ms* = time inside `osqp.OSQP.solve` and the Clarabel backup solves per replan, "
        "*OSQP iters* = ADMM iterations per replan (all passes and fallbacks), *Clarabel "
        "solves* = backup solves in the whole run (OSQP out of its iteration budget, and "
        "every QP after that while the plan rides the rows it could not finish on); "
        "*floor* = mean linearize + solver ms; *mean / floor* = whole mean replan over it. "
        "*rt* rows: the same run with the real-time deadline T_c·Δt per replan (what is left "
        "of it bounds each solve, OSQP leaving its Clarabel backup the time a backup takes; "
        "once it is spent no further verification pass or evasive solve starts, the best "
        "verified plan or a fallback is taken); *deadline hits* "
        "= replans that ran out of it. *max SI* = the largest ground-truth SI of the run.",
    ]
    g = report.gradients
    if g is not None:
        parts += [
            "",
            f"## Analytic vs numerical gradients ({g['scenario']}, replan {g['replan']})",
            "",
            f"Values and gradients of all {g['rows']} safety rows ({g['pairs']} pairs) of "
            "one horizon; median of repetitions.",
            "",
            md_table(
                ("method", "median ms"),
                [
                    ["analytic: link_state + evaluate(gradients=True)", num(g["analytic_ms"], 3)],
                    ["numerical: numerical_gradients (Algorithm 1)", num(g["numerical_ms"], 3)],
                    ["speed-up", f"{g['speedup']:.1f}×"],
                ],
            ),
            "",
            f"max |analytic − numerical| = {g['rel_diff']:.1e} of the largest entry.",
        ]
    o = report.overhead
    if o is not None:
        parts += [
            "",
            f"## CVXPY overhead vs OSQP alone ({o['scenario']}, replan {o['replan']})",
            "",
            f"The captured QP ({o['variables']} variables, {o['rows']} rows, status "
            f"{o['status']}; {o['cold_iters']} OSQP iterations cold, {o['warm_iters']} when "
            "re-solved warm): median time per solve, all warm-started on the same data.",
            "",
            md_table(
                ("path", "median ms"),
                [
                    ["qp.solve(fast=False): CVXPY Problem.solve", num(o["plain_ms"], 3)],
                    ["qp.solve(fast=True): compiled parameter map + OSQP", num(o["fast_ms"], 3)],
                    ["bare qp._compiled.solver.solve()", num(o["bare_ms"], 3)],
                    ["(fast path's problem_data() alone)", num(o["data_ms"], 3)],
                    [
                        "(OSQP update(q, l, u, Ax) alone: new A, KKT refactorisation)",
                        num(o["update_ms"], 3),
                    ],
                ],
            ),
            "",
            f"max |u_fast − u_plain| = {o['max_du']:.1e} rad/s² (the fast path's first solve "
            "against CVXPY's own, warm-started).",
        ]
    repeated = [c for c in report.cases if len(c.runs_mean_ms) > 1]
    if repeated:
        parts += [
            "",
            f"## Repetitions ({len(repeated[0].runs_mean_ms)} runs of every QP/QPS case)",
            "",
            "The table shows the run with the median mean replan time; every run, in order. "
            + (
                "Every run of a case had the same steps to goal and max SI: only the clock differs."
                if all(c.runs_agree for c in repeated)
                else "Steps to goal or max SI differed between runs of: "
                + ", ".join(
                    f"{c.scenario} {c.formulation.upper()}" for c in repeated if not c.runs_agree
                )
                + "."
            ),
            "",
            md_table(
                ("scenario", "form.", "mean ms of the runs", "p99 / T_c·Δt of the runs"),
                [
                    [
                        c.scenario,
                        c.formulation.upper(),
                        ", ".join(num(x) for x in c.runs_mean_ms),
                        ", ".join(num(x / c.budget_ms) for x in c.runs_p99_ms),
                    ]
                    for c in repeated
                ],
            ),
        ]
    parts += ["", "## Targets", ""]
    for what, met, figure in targets(report):
        verdict = "not measured" if met is None else ("met" if met else "NOT met")
        parts.append(f"- {what}: **{verdict}** ({figure})")
    parts += ["", f"Bench took {report.elapsed_s:.0f} s.", ""]
    return "\n".join(parts)


def write_report(report: BenchReport, out: Path) -> tuple[Path, Path]:
    """Write bench.md and bench.csv into ``out``; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    md, csv_path = out / "bench.md", out / "bench.csv"
    md.write_text(render_markdown(report), encoding="utf-8")
    with csv_path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for row in csv_rows(report):
            writer.writerow(
                {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()}
            )
    return md, csv_path
