"""The noise options of ``run`` and the Monte-Carlo ``sweep`` on Dask (app/cli, app/sweep)."""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np
import pytest

from app.cli import sweep as sweep_cli
from app.cli.argtypes import NOISE_MODES
from app.cli.run import add_noise_arguments
from app.headless import make_simulation, noise_settings
from app.sweep.outputs import read_runs
from app.sweep.table import aggregate, markdown_table
from app.sweep.worker import ground_truth_si, run_one
from planner.agents.noise import MODES, NoisySimulation
from planner.scenario.loader import load_scenario
from planner.simulation import RunOptions, Simulation


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ellipsafe")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run")
    run.add_argument("scenario")
    add_noise_arguments(run)
    sweep_cli.register(sub)
    return parser


def test_modes_agree() -> None:
    from app.cli.argtypes import DEFAULT_ALPHA as CLI_ALPHA
    from app.cli.argtypes import DEFAULT_PREDICTION as CLI_PREDICTION
    from app.cli.argtypes import MAX_SIGMA as CLI_MAX_SIGMA
    from planner.agents.noise import DEFAULT_ALPHA
    from planner.scenario.reader import MAX_SIGMA
    from planner.simulation import DEFAULT_PREDICTION

    assert NOISE_MODES == MODES
    assert CLI_MAX_SIGMA == MAX_SIGMA
    assert CLI_ALPHA == DEFAULT_ALPHA
    assert CLI_PREDICTION == DEFAULT_PREDICTION


def test_noise_arguments_and_settings() -> None:
    scenario = load_scenario("two_link_hrc")
    p = _parser()
    args = p.parse_args(["run", "two_link_hrc"])
    assert noise_settings(args, scenario) is None
    assert type(make_simulation(scenario, RunOptions(), None)) is Simulation
    args = p.parse_args(["run", "x", "--noise", "kf", "--noise-sigma", "0.01", "--seed", "4"])
    noise = noise_settings(args, scenario)
    assert noise == {"mode": "kf", "sigma": 0.01, "seed": 4, "alpha": 0.05}
    sim = make_simulation(scenario, RunOptions(), noise)
    assert isinstance(sim, NoisySimulation) and sim.noise == noise
    args = p.parse_args(["run", "x", "--noise-sigma", "0.02", "--alpha", "0.1"])
    assert noise_settings(args, scenario)["mode"] == "none"
    for bad in (["--noise", "kalman"], ["--noise-sigma", "-1"], ["--alpha", "1"], ["--seed", "x"]):
        with pytest.raises(SystemExit):
            p.parse_args(["run", "x", *bad])
    with pytest.raises(SystemExit):
        p.parse_args(["sweep", "x", "--seeds", "2", "--noise-sigma", "0.01", "--handling", "kf,x"])


def test_ground_truth_si_matches_the_log() -> None:
    scenario = load_scenario("two_link_hrc")
    sim = NoisySimulation(scenario, RunOptions(), mode="none", sigma=0.01, seed=0)
    sim.run(20)
    np.testing.assert_allclose(ground_truth_si(sim), [s.si for s in sim.log.steps], rtol=1e-9)


def test_run_one_reports_a_run_and_never_raises() -> None:
    """The row's numbers against the same run recomputed here: violating steps and max SI from
    the ground-truth SI (tested against the log above), RMS jerk from the logged accelerations."""
    spec = {"scenario": "two_link_hrc", "handling": "kf", "sigma": 0.005, "seed": 1, "steps": 9,
            "prediction": "point"}  # fmt: skip
    row = run_one(spec)
    assert row["error"] is None and row["n_steps"] == 9 and row["candidate"] == 1
    assert row["prediction"] == "point"
    named_none = {**spec, "steps": 2, "prediction": None}  # kf on people: the set
    assert run_one(named_none)["prediction"] == "set"
    assert run_one({**named_none, "handling": "chance"})["prediction"] == "point"
    scenario = load_scenario("two_link_hrc")
    options = RunOptions(stop_at_goal=False, prediction="point")
    sim = NoisySimulation(scenario, options, mode="kf", sigma=0.005, seed=1)
    sim.run(9)
    si = ground_truth_si(sim)
    S_a = sim.config.safety.S_a
    assert row["violating_steps"] == int(np.sum(si > S_a + 1e-3)) > 0  # kf's start-up transient
    assert row["max_si"] == pytest.approx(si.max(), rel=1e-12)
    jerk = np.diff([s.qdd for s in sim.log.steps], axis=0) / scenario.dt
    assert row["rms_jerk"] == pytest.approx(np.sqrt(np.mean(jerk**2)), rel=1e-12)
    assert row["max_abs_jerk"] == pytest.approx(np.abs(jerk).max(), rel=1e-9)
    fallbacks = sum(r["fallback"] is not None for r in sim.log.replans)
    assert row["fallbacks"] == fallbacks and row["reached_goal"] is False
    bad = run_one({**spec, "scenario": "no_such_scenario"})
    assert bad["error"] and "no_such_scenario" in bad["error"]


def test_aggregate_statistics() -> None:
    rows = [
        {"sigma": 0.01, "handling": "kf", "seed": s, "n_steps": 100, "violating_steps": v,
         "reached_goal": g is not None, "steps_to_goal": g, "max_abs_jerk": j, "rms_jerk": j / 2,
         "max_si": 1.0 + v / 10, "replan_ms_mean": 2.0, "fallbacks": 1, "error": None}
        for s, (v, g, j) in enumerate([(0, 50, 10.0), (5, None, 30.0), (0, 70, 20.0)])
    ]  # fmt: skip
    rows.append({**rows[0], "error": "boom"})
    (row,) = aggregate(rows)
    assert row["runs"] == 3 and row["errors"] == 1
    assert row["runs_with_violation"] == pytest.approx(1 / 3)
    assert row["violating_steps"] == pytest.approx(5 / 300)
    assert row["reached_goal"] == pytest.approx(2 / 3)
    assert row["steps_to_goal_mean"] == 60 and row["steps_to_goal_p95"] == pytest.approx(69)
    assert row["max_jerk_mean"] == 20 and row["max_jerk_max"] == 30
    assert row["rms_jerk_mean"] == 10 and row["max_si_max"] == 1.5
    md = markdown_table([row])
    assert md.count("\n") == 3 and "| 0.01 | kf | – | 3 | 1 |" in md  # (no prediction given)


def test_two_seed_sweep_on_a_local_cluster(tmp_path: Path, capsys) -> None:
    out = tmp_path / "sweep"
    args = _parser().parse_args(
        ["sweep", "two_link_hrc", "--seeds", "2", "--noise-sigma", "0.005", "--handling",
         "none,kf,chance", "--steps", "30", "--out", str(out), "--no-progress"]
    )  # fmt: skip
    t0 = time.perf_counter()
    assert args.func(args) == 0
    assert time.perf_counter() - t0 < 60
    for name in ("runs.csv", "sweep.csv", "sweep.md", "sweep.png"):
        assert (out / name).stat().st_size > 0
    runs = read_runs(out / "runs.csv")
    assert len(runs) == 6 and not any(r["error"] for r in runs)
    assert {(r["handling"], int(r["seed"])) for r in runs} == {
        (m, s) for m in ("none", "kf", "chance") for s in (0, 1)
    }
    assert all(int(r["n_steps"]) == 30 for r in runs)
    assert {int(r["candidate"]) for r in runs if r["handling"] == "chance"} == {2}
    with (out / "sweep.csv").open() as fh:
        table = list(csv.DictReader(fh))
    assert [r["handling"] for r in table] == ["none", "kf", "chance"]
    md = (out / "sweep.md").read_text()
    assert "ellipsafe sweep two_link_hrc --seeds 2" in md and "| chance |" in md
    assert "→" in capsys.readouterr().out


def test_a_sweep_runs_on_an_existing_scheduler(tmp_path: Path) -> None:
    """``--scheduler ADDRESS`` sends the runs to a cluster that is already running (here an
    in-process one) and names it in the command line of the table."""
    from dask.distributed import LocalCluster

    from app.cli.main import main

    out = tmp_path / "sweep"
    with LocalCluster(
        n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0"
    ) as cluster:
        argv = ["sweep", "two_link_hrc", "--seeds", "1", "--noise-sigma", "0.005",
                "--handling", "kf", "--steps", "10", "--out", str(out), "--no-progress",
                "--scheduler", cluster.scheduler_address]  # fmt: skip
        assert main(argv) == 0
    runs = read_runs(out / "runs.csv")
    assert len(runs) == 1 and not runs[0]["error"] and int(runs[0]["n_steps"]) == 10
    assert f"--scheduler {cluster.scheduler_address}" in (out / "sweep.md").read_text()


@pytest.mark.parametrize(
    "address", ["notanaddress", "tcp://", "tcp://host-without-port", "tcp://h:0", "tcp://h:99999"]
)
def test_a_malformed_scheduler_address_is_one_line(address: str, capsys) -> None:
    from app.cli.main import main

    with pytest.raises(SystemExit) as exc:
        main(["sweep", "two_link_hrc", "--seeds", "1", "--noise-sigma", "0",
              "--scheduler", address])  # fmt: skip
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--scheduler" in err and repr(address) in err


def test_an_unreachable_scheduler_is_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys, tmp_path: Path
) -> None:
    import app.sweep.cluster
    from app.cli.main import main

    monkeypatch.chdir(tmp_path)  # the default --out is relative: runs/sweep_<scenario>
    monkeypatch.setattr(app.sweep.cluster, "SCHEDULER_TIMEOUT_S", 1.0)
    argv = ["sweep", "two_link_hrc", "--seeds", "1", "--noise-sigma", "0", "--steps", "5",
            "--no-progress", "--scheduler", "tcp://127.0.0.1:1"]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "--scheduler tcp://127.0.0.1:1: no Dask scheduler answered within 1 s" in err
    assert not (tmp_path / "runs").exists()  # the sweep never ran: no empty output folder left


def test_the_printed_command_repeats_the_prediction() -> None:
    """The table's header is a command that reruns the sweep: a set sweep's says so (it
    printed the point command)."""
    base = ["sweep", "two_link_hrc", "--seeds", "2", "--noise-sigma", "0.005", "--handling", "kf"]
    with_set = sweep_cli.sweep_command(_parser().parse_args([*base, "--prediction", "set"]))
    assert "--prediction set" in with_set
    assert "--prediction" not in sweep_cli.sweep_command(_parser().parse_args(base))
