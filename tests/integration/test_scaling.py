"""``ellipsafe bench --scaling`` on a tiny series: sizes, the scenario variants, slopes, files.

No timing is asserted: only that the table holds what the runs did.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from app.bench import config, scaling, scaling_report
from app.cli.main import main
from planner.scenario.loader import load_scenario

TINY = config.ScalingConfig(horizons=(3, 6), agent_counts=(2, 4), steps=4)


@pytest.fixture(scope="module")
def report() -> scaling.ScalingReport:
    return scaling.run_scaling(TINY)


def test_every_case_ran_with_its_size(report: scaling.ScalingReport) -> None:
    robot = load_scenario("itri_hrc").robot
    assert len(report.cases) == 8
    for c in report.cases:
        expect_agents = 20 if c.series == "horizon" else c.n_agents
        assert c.n_agents == expect_agents
        if c.series == "agents":
            assert c.N == 12
        assert c.candidate_rows == 2 * robot.n_ell * c.n_agents * c.N
        if c.formulation == "qp":  # the full QP: every candidate row
            assert c.rows_max == c.candidate_rows
        else:
            assert 0 <= c.rows_max <= c.candidate_rows
        # OSQP's x holds at least z (2 n N), w (n N) and ρ (N)
        assert c.n_variables >= 3 * robot.n * c.N + c.N
        assert c.n_steps == 4 and c.n_replans == 2  # T_c = 3: replans at steps 0 and 3
        assert c.fallbacks == 0 and c.errors == 0
        assert 0 < c.max_si < c.S_a
        assert c.silent_steps == c.agent_caused_steps == 0
        assert c.mean_ms > 0 and c.p99_ms >= c.mean_ms and c.build_ms > 0 and c.predict_ms > 0
        assert c.osqp_iters >= 1 and c.passes >= 1
        assert c.build_peak_mb is None or c.build_peak_mb >= 0
    horizon_qp = [c for c in report.cases if c.series == "horizon" and c.formulation == "qp"]
    assert [c.N for c in horizon_qp] == [3, 6]


def test_with_horizon_matches_a_loaded_file(tmp_path: Path) -> None:
    """The variant equals the scenario file with N edited (the loader's k_p rule)."""
    base = load_scenario("itri_hrc")
    text = base.path.read_text(encoding="utf-8")
    edited, count = re.subn(r"(?m)^N = 12\b", "N = 30", text)
    assert count == 1
    path = tmp_path / "itri_hrc_n30.toml"
    path.write_text(edited, encoding="utf-8")  # the robot is named, not a relative path
    loaded = load_scenario(path)
    variant = scaling.with_horizon(base, 30)
    assert variant.N == loaded.N == 30
    assert variant.params == pytest.approx(loaded.params)
    with pytest.raises(ValueError):
        scaling.with_horizon(base, 2)  # below T_c = 3


def test_spheres_are_seeded_prefixes_inside_their_box() -> None:
    a = scaling.sphere_agents(5, seed=3, dt=0.01)
    b = scaling.sphere_agents(12, seed=3, dt=0.01)
    c = scaling.sphere_agents(5, seed=4, dt=0.01)
    assert a.n_agents == 5 and b.n_agents == 12
    t = np.linspace(0.0, 8.0, 81)
    ca, _, va = a.pose(t)
    cb, _, vb = b.pose(t)
    np.testing.assert_array_equal(ca, cb[:, :5])
    np.testing.assert_array_equal(va, vb[:, :5])
    assert not np.allclose(ca, c.pose(t)[0])
    lo, hi = scaling.SPHERE_BOX
    assert np.all(cb >= lo - 1e-12) and np.all(cb <= hi + 1e-12)  # min-jerk never overshoots
    np.testing.assert_array_equal(b.radii[:, 0], b.radii[:, 2])  # spheres
    # the reported velocities are the centres' derivative (central differences)
    h = 1e-6
    fd = (b.pose(t + h)[0] - b.pose(t - h)[0]) / (2 * h)
    np.testing.assert_allclose(vb, fd, atol=1e-5)
    with pytest.raises(ValueError):
        scaling.sphere_agents(0, seed=0, dt=0.01)


def test_spheres_keep_within_a_persons_declared_bounds() -> None:
    """Speed and acceleration of every sphere (dense central differences of the centres) stay
    within the declared defaults, which the itri_hrc variant of the agent series declares."""
    from planner.agents.prediction_set import PERSON_MAX_ACCELERATION, PERSON_MAX_SPEED

    spheres = scaling.sphere_agents(scaling.MAX_AGENTS, seed=0, dt=0.01)
    t, h = np.linspace(0.0, 12.0, 24001), 1e-4
    centres = spheres.pose(t)[0]
    v = (spheres.pose(t + h)[0] - spheres.pose(t - h)[0]) / (2 * h)
    a = (spheres.pose(t + h)[0] - 2 * centres + spheres.pose(t - h)[0]) / h**2
    assert np.linalg.norm(v, axis=-1).max() <= PERSON_MAX_SPEED
    assert np.linalg.norm(a, axis=-1).max() <= PERSON_MAX_ACCELERATION + 1e-3
    assert np.linalg.norm(v, axis=-1).max() > 0.5 * PERSON_MAX_SPEED  # they do move fast
    variant = scaling.with_spheres(load_scenario("itri_hrc"), 40, seed=0)
    np.testing.assert_array_equal(variant.agent_bounds.max_speed, PERSON_MAX_SPEED)


def test_loglog_slope_recovers_a_power_law() -> None:
    x = np.array([12.0, 24.0, 48.0, 96.0])
    assert scaling_report.loglog_slope(x, 3.0 * x**1.5) == pytest.approx(1.5)
    assert scaling_report.loglog_slope(x, 0.2 * x) == pytest.approx(1.0)
    assert np.isnan(scaling_report.loglog_slope([1.0], [2.0]))
    assert np.isnan(scaling_report.loglog_slope([1.0, 2.0], [float("nan"), 1.0]))


def test_report_files(report: scaling.ScalingReport, tmp_path: Path) -> None:
    md, csv_path, png = scaling_report.write_report(report, tmp_path / "out")
    text = md.read_text(encoding="utf-8")
    assert text.count("\n| horizon |") == 4 and text.count("\n| agents |") == 4
    assert "horizon series, QP:" in text and "scaling.png" in text
    assert png.stat().st_size > 1000 and png.read_bytes()[:4] == b"\x89PNG"
    assert len(csv_path.read_text(encoding="utf-8").strip().splitlines()) == 9
    assert (tmp_path / "out" / "scaling.json").exists()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--steps", "5"], "--steps belongs to the scaling bench"),
        (["--seed", "1"], "--seed belongs to the scaling bench"),
        (["--scaling", "--horizons", "2"], "--horizons: 2 must lie in"),
        (["--scaling", "--agent-counts", "100000"], "--agent-counts: 100000 exceeds"),
        (["--scaling", "--horizons", "--agent-counts"], "both series are empty"),
        (["--scaling", "--formulations", "nlp"], "QP and QPS only"),
    ],
)
def test_bad_scaling_arguments_give_one_line(
    args: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["bench", *args, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_a_bad_steps_value_is_refused_by_the_parser(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["bench", "--scaling", "--steps", "0", "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "--steps" in err and len(err.splitlines()) == 1
