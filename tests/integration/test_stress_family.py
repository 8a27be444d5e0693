"""Bounded version of the generated stress family (issue 15, scripts/stress_family.py).

Variants drawn by hypothesis from the same generator must keep their agents within the declared
bounds (planner.agents.bounds_check) and, planned against the prediction set, show no silent
violation (SI > S_a + 1e-3 under a verified plan with the agents inside their set). Runs are capped
at a few hundred control steps, which cover the first approach, stop or sweep of every kind (the
full family: ``scripts/stress_family.py --n 200``, docs/stress_family.md).
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner.scenario.loader import load_scenario

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "stress_family.py"
#: control steps of a test run, per family (the motions start within 0.5 s and their first
#: reach, stop or sweep is over by ~2 s; two_link_rrc replans every step)
STEPS = {"two_link_hrc": 260, "itri_hrc": 180, "two_link_rrc": 200}


def _module() -> ModuleType:
    spec = importlib.util.spec_from_file_location("ellipsafe_stress_family", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


sf = _module()


@settings(
    max_examples=8,
    deadline=None,
    derandomize=True,  # the same examples on every machine: a failure can be rerun by seed
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(
    family=st.sampled_from(sf.FAMILIES),
    index=st.integers(0, 10_000),
    seed=st.integers(0, 2**16),
)
def test_generated_variants_keep_bounds_and_have_no_silent_violation(
    family: str, index: int, seed: int, tmp_path_factory: pytest.TempPathFactory
) -> None:
    folder = tmp_path_factory.mktemp("stress")
    g, why = sf.make_variant(family, seed, index, folder)
    if g is None:  # discarded by the generator (counted in a full run): nothing to run
        assert why
        return
    # within bounds over the whole motion, as the generator promises
    assert sf.bounds_ok(g.scenario, g.max_steps)
    steps = min(STEPS[family], g.max_steps)
    res = sf.run_variant(str(g.path), "set", steps)
    info = json.dumps({"family": family, "seed": seed, "index": index, **res}, default=str)
    assert res["steps_outside_bounds"] == 0, info  # the run's own BoundsMonitor agrees
    assert res["silent_violations"] == 0, info


def test_vectorised_bounds_check_agrees_with_the_monitor(tmp_path: Path) -> None:
    """bounds_ok (used on every variant) is BoundsMonitor vectorised over the steps: the same
    verdict on generated variants, and both refuse a hand twice as fast as its bounds allow."""
    for family, index in (("two_link_hrc", 2), ("itri_hrc", 0), ("two_link_rrc", 3)):
        g, _ = sf.make_variant(family, 5, index, tmp_path)
        assert g is not None
        n = min(g.max_steps, 400)
        assert sf.bounds_ok(g.scenario, n) and sf.bounds_ok_monitor(g.scenario, n)
    g, _ = sf.make_variant("two_link_hrc", 5, 4, tmp_path)
    assert g is not None
    doc = g.variant.doc
    hand = next(e for e in doc["agents"]["ellipsoids"] if "keyframes" in e)
    kf = np.array(hand["keyframes"], float)
    kf[1:, 0] = kf[0, 0] + (kf[1:, 0] - kf[0, 0]) / 2.0  # every segment twice as fast
    hand["keyframes"] = kf.tolist()
    path = tmp_path / "too_fast.toml"
    path.write_text(sf.to_toml(doc), encoding="utf-8")
    fast = load_scenario(path)
    assert not sf.bounds_ok(fast, g.max_steps)
    assert not sf.bounds_ok_monitor(fast, g.max_steps)


def test_goal_free_at_the_end(tmp_path: Path) -> None:
    """The shipped scenarios end with the goal free; a hand left on the goal blocks it."""
    for family in sf.FAMILIES:
        scn = sf.base(family).scenario
        assert sf.goal_si_at_end(scn) <= scn.params["S_a"]
    doc = sf._copy(sf.base("two_link_hrc").doc)
    hand = next(e for e in doc["agents"]["ellipsoids"] if e["name"] == "left_hand")
    goal = sf.base("two_link_hrc").scenario.goal_pos
    hand["keyframes"] = [[0.0, 0.65, -0.22], [1.0, float(goal[0]) + 0.05, float(goal[1])]]
    path = tmp_path / "parked.toml"
    path.write_text(sf.to_toml(doc), encoding="utf-8")
    parked = load_scenario(path)
    assert sf.goal_si_at_end(parked) > parked.params["S_a"]


def test_cli_refuses_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    for argv in (["--n", "1", "--out", "x"], ["--n", "5", "--out", "x", "--modes", "wrong"]):
        with pytest.raises(SystemExit) as exc:
            sf.main(argv)
        assert exc.value.code == 2
    assert "need --n" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        sf.main(["--n", "5", "--out", str(sf.SCENARIOS_DIR)])
