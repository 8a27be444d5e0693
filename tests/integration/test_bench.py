"""``ellipsafe bench`` machinery on a tiny budget, and the fast QP path on captured replan data.

No timing is asserted: only that the table has its columns and that the values are sane.
"""

from __future__ import annotations

import argparse
import csv
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from app.bench import config, runner, tables, thesis
from app.bench import report as bench_report
from app.cli import bench as bench_cli
from planner.safety.index import evaluate
from planner.scenario.loader import load_scenario
from planner.simulation import RunOptions, Simulation
from tests.reference import momentum_gradient


@pytest.fixture(scope="module")
def report() -> runner.BenchReport:
    cfg = config.BenchConfig(
        scenarios=("two_link_rrc",),
        max_steps=4,
        nlp_replans=1,
        nlp_budget_s=60.0,
        reps=2,
        micro_scenario="two_link_rrc",
        quick=True,
        repeats=2,
    )
    return runner.run_bench(cfg)


def test_cases_have_sizes_and_sane_times(report: runner.BenchReport) -> None:
    by = {c.formulation: c for c in report.cases if not c.realtime}
    assert set(by) == {"nlp", "qp", "qps"}
    qp, qps, nlp = by["qp"], by["qps"], by["nlp"]
    # two-link, N = 16: 3 N N_j variables, 2 N N_j equalities; 2 rows × 2 links × 2 agents × N.
    assert (qp.n_variables, qp.n_equalities) == (96, 64)
    assert (qps.n_variables, qps.n_equalities) == (96, 64)
    assert qp.ineq_min == qp.ineq_max == 128
    assert 0 <= qps.ineq_min <= qps.ineq_max <= 128
    assert (nlp.n_variables, nlp.n_equalities) == (32, 0)
    assert nlp.n_replans == 1 and "first 1 replan only" in nlp.coverage
    for c in (qp, qps):
        assert c.n_steps == 4 and c.n_replans == 4 and c.timed_replans == 3
        assert "capped at 4 steps" in c.coverage
        assert c.budget_ms == pytest.approx(10.0)
        for value in (c.mean_ms, c.p99_ms, c.linearize_ms, c.solve_ms, c.first_ms):
            assert math.isfinite(value) and value > 0
        assert c.solver_ms is not None and c.solver_ms > 0
        assert c.floor_ms == pytest.approx(c.linearize_ms + c.solver_ms)
        assert c.backup_solves >= 0
        assert c.floor_ratio is not None and c.floor_ratio > 0
        assert c.osqp_iters is not None and c.osqp_iters >= 1
        assert c.errors == 0
    assert nlp.solver_ms is None and nlp.floor_ms is None
    for c in report.cases:
        assert c.thesis == thesis.DISSERTATION["two_link_rrc"][c.formulation]
        assert c.deadline_hits == 0 or c.realtime


def test_realtime_rows_follow_each_qp_row(report: runner.BenchReport) -> None:
    labels = [(c.formulation, c.realtime) for c in report.cases]
    assert labels == [("nlp", False), ("qp", False), ("qp", True), ("qps", False), ("qps", True)]
    for c in report.cases:
        if c.realtime:
            assert c.n_steps == 4 and c.n_replans == 4
            assert 0 <= c.deadline_hits <= c.n_replans
    what = [t[0] for t in tables.targets(report)]
    assert "every QP/QPS p99 replan ≤ T_c·Δt with the real-time deadline" in what


def test_micro_benchmarks(report: runner.BenchReport) -> None:
    g, o = report.gradients, report.overhead
    assert g is not None and o is not None
    assert g["rows"] == 128 and g["rel_diff"] < 1e-5  # analytic = numerical
    assert g["analytic_ms"] > 0 and g["numerical_ms"] > 0 and g["speedup"] > 0
    assert o["status"] == "optimal" and o["max_du"] < 1e-4
    for key in ("plain_ms", "fast_ms", "bare_ms", "data_ms", "update_ms"):
        assert math.isfinite(o[key]) and o[key] > 0


def test_outputs(report: runner.BenchReport, tmp_path: Path) -> None:
    md_path, csv_path = bench_report.write_report(report, tmp_path / "out")
    md = md_path.read_text(encoding="utf-8")
    header = "| " + " | ".join(tables.TABLE_COLUMNS) + " |"
    assert header in md
    lines = [line for line in md.splitlines() if line.startswith("| two_link_rrc |")]
    rows = [r for r in lines if r.count("|") == len(tables.TABLE_COLUMNS) + 1]
    assert len(rows) == 5 and len(lines) == 7  # the main table, then the QP/QPS repetitions
    assert sum("| QP rt |" in r for r in rows) == 1 and sum("| QPS rt |" in r for r in rows) == 1
    qp_row = next(r for r in rows if "| QP |" in r)
    assert "96 (96)" in qp_row and "64 (64)" in qp_row and "128 (128)" in qp_row
    assert "(8.2)" in qp_row  # the dissertation's 0.0082 s
    assert "Machine:" in md and "cvxpy" in md and "osqp" in md
    assert "## Targets" in md and "Analytic vs numerical" in md and "CVXPY overhead" in md
    assert "## Repetitions (2 runs of every QP/QPS case)" in md
    assert "Every run of a case had the same steps to goal and max SI" in md
    with csv_path.open(encoding="utf-8") as fh:
        data = list(csv.DictReader(fh))
    assert tuple(data[0]) == tables.CSV_COLUMNS
    assert [d["formulation"] for d in data] == ["nlp", "qp", "qp", "qps", "qps"]
    assert [d["realtime"] for d in data] == ["False", "False", "True", "False", "True"]
    qp = next(d for d in data if d["formulation"] == "qp")
    assert float(qp["mean_ms"]) > 0 and float(qp["thesis_mean_ms"]) == pytest.approx(8.2)
    assert int(qp["n_variables"]) == 96 and qp["thesis_inequalities"] == "128"
    assert len(qp["runs_mean_ms"].split(";")) == 2
    assert float(qp["mean_ms"]) == pytest.approx(
        min(map(float, qp["runs_mean_ms"].split(";"))), abs=1e-3
    )


def test_the_median_run_is_shown_with_every_run_attached(report: runner.BenchReport) -> None:
    """Of the repetitions of a QP/QPS case the row is the median one by mean replan time (the
    lower middle of an even number); NLP rows run once, rt rows once outside the repetitions."""
    base = next(c for c in report.cases if c.formulation == "qp" and not c.realtime)
    runs = [replace(base, mean_ms=m, p99_ms=2 * m, runs_mean_ms=()) for m in (5.0, 3.0, 9.0, 4.0)]
    chosen = runner.median_run(runs[:3])
    assert chosen.mean_ms == 5.0 and chosen.runs_mean_ms == (5.0, 3.0, 9.0)
    assert chosen.runs_p99_ms == (10.0, 6.0, 18.0) and chosen.runs_agree
    assert runner.median_run(runs).mean_ms == 4.0  # lower middle of 3, 4, 5, 9
    runs[1] = replace(runs[1], max_si=base.max_si + 0.5)
    assert not runner.median_run(runs[:3]).runs_agree
    for c in report.cases:
        expected = 0 if c.realtime else (1 if c.formulation == "nlp" else 2)
        assert len(c.runs_mean_ms) == expected and len(c.runs_p99_ms) == expected
    figures = dict((t[0], t[2]) for t in tables.targets(report))
    assert "worst single run" in figures["every QP/QPS p99 replan ≤ T_c·Δt"]


def test_thesis_reference_data() -> None:
    """The published figures of Tables 5.2 and 5.4, as the module holds them."""
    d = thesis.DISSERTATION
    assert set(d) == set(config.SCENARIOS)
    assert all(set(rows) == set(config.FORMULATIONS) for rows in d.values())
    assert d["itri_hrc"]["qp"] == thesis.ThesisRow(252, 168, "1440", 228, 0.0938, 0.0718)
    assert d["two_link_hrc"]["qps"].inequalities == "10~28"
    assert d["itri_rrc"]["nlp"].mean_s == pytest.approx(19.912)
    assert d["two_link_rrc"]["nlp"].taylor_s is None


def test_register_adds_the_subcommand(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser(prog="ellipsafe")
    sub = parser.add_subparsers(dest="command", required=True)
    bench_cli.register(sub)
    args = parser.parse_args(["bench", "--quick", "--out", str(tmp_path)])
    assert args.func is bench_cli.cmd_bench and args.quick and args.out == tmp_path
    cfg = bench_cli.config_from_args(args)
    assert cfg.quick and cfg.max_steps is not None and cfg.nlp_replans == 3
    assert cfg.scenarios == config.SCENARIOS
    args = parser.parse_args(["bench", "--scenarios", "itri_hrc", "--formulations", "qp"])
    cfg = bench_cli.config_from_args(args)
    assert cfg.scenarios == ("itri_hrc",) and cfg.formulations == ("qp",) and not cfg.quick
    assert args.out == Path("runs/bench")
    assert (
        cfg.repeats == 3
        and bench_cli.config_from_args(parser.parse_args(["bench", "--quick"])).repeats == 1
    )
    assert bench_cli.config_from_args(parser.parse_args(["bench", "--repeats", "5"])).repeats == 5
    for bad in ("0", "two"):
        with pytest.raises(SystemExit):
            parser.parse_args(["bench", "--repeats", bad])


def test_fast_path_matches_plain_cvxpy_on_a_real_replan() -> None:
    """tests/unit/optimization/test_problem.py compares on random data; this one on a replan with
    active safety rows."""
    scenario = load_scenario("two_link_hrc")
    sim = Simulation(scenario, RunOptions(formulation="qp"))
    for _ in range(13):  # the replan at step 12 plans right at S_a
        sim.step()
    qp = sim.decision.qp
    assert qp.solve(fast=True) == "optimal"
    u_fast, z_fast = np.array(qp.u.value), np.array(qp.z.value)
    assert qp.solve(fast=False) == "optimal"
    G = qp.safety_matrix()
    slack = qp.params["h"].value.reshape(len(G), -1) - np.einsum("krc,kc->kr", G, z_fast)
    assert slack.min() > -1e-5 and np.sum(slack < 1e-4) >= 1  # feasible, some rows active
    np.testing.assert_allclose(z_fast, qp.z.value, atol=1e-6)
    np.testing.assert_allclose(u_fast, qp.u.value, atol=1e-4)


def test_evaluate_momentum_gradient_matches_decision_on_a_real_replan() -> None:
    """``evaluate(gradients=True).grad_p`` (shared per-link rows) = decision's ∂p/∂z."""
    scenario = load_scenario("two_link_hrc")
    sim = Simulation(scenario, RunOptions(formulation="qp"))
    for _ in range(13):
        sim.step()
    robot, pred, n = scenario.robot, sim.prediction, scenario.robot.n
    z = sim.plan.z
    state = robot.link_state(z[:, :n], z[:, n:])
    terms = evaluate(
        robot, state, pred.centers, pred.planning_matrices, pred.velocities,
        sim.config.safety, gradients=True,
    )  # fmt: skip
    ref = momentum_gradient(robot, state, pred.centers, pred.velocities)
    assert terms.grad_p is not None and terms.grad_p.shape == ref.shape
    np.testing.assert_allclose(terms.grad_p, ref, rtol=1e-12, atol=1e-12)
