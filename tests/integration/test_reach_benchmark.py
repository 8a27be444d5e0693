"""scripts/reach_benchmark.py and scripts/arm_replan_ratio.py (issue 16): the ground-truth verdict,
the tables and the violation diagnosis, on made-up results and one short real run."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from planner.exceptions import SpecError
from planner.model import urdf_packages

SCRIPTS = Path(__file__).resolve().parents[2] / "scripts"


def _module(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"ellipsafe_{name}", SCRIPTS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


rb = _module("reach_benchmark")
ratio = _module("arm_replan_ratio")


def result(**kw: Any) -> dict[str, Any]:
    r = {
        "arm": "ur5",
        "pair": 0,
        "formulation": "qps",
        "agents": "worker",
        "prediction": "point",
        "status": "reached",
        "steps_to_goal": 400,
        "joint_goal_step": None,
        "stuck_step": None,
        "n_steps": 401,
        "final_distance": 0.005,
        "final_speed": 0.0,
        "max_si": 0.5,
        "unsafe_steps": 0,
        "silent_violations": 0,
        "agent_caused_violations": 0,
        "fallback_violations_inside": 0,
        "steps_outside_bounds": 0,
        "fallbacks": 0,
        "replan_median_s": 0.005,
        "violations": None,
    }
    r.update(kw)
    return r


VIOLATION = {
    "first_step": 43,
    "last_step": 63,
    "n_steps": 20,
    "worst_step": 57,
    "worst_si": 1.95,
    "link": "upper_arm_link",
    "ellipsoid": 1,
    "agent": 10,
    "d2": 1.04,
    "dsi_term": 0.96,
    "msi_term": 0.99,
    "governing_replans": {"brake": 2, "verified": 1},
    "outside_set_or_bounds": 0,
}


def test_safe_on_ground_truth() -> None:
    """Point prediction: safe only without a step over S_a + 1e-3; set prediction: also when
    every such step is agent-caused."""
    assert rb.safe(result())
    over = {"unsafe_steps": 20, "max_si": 1.95, "violations": VIOLATION}
    assert not rb.safe(result(**over, agent_caused_violations=20))
    assert rb.safe(result(**over, prediction="set", agent_caused_violations=20))
    assert not rb.safe(
        result(**over, prediction="set", silent_violations=3, agent_caused_violations=17)
    )


def test_table_and_details() -> None:
    over = {"unsafe_steps": 20, "max_si": 1.95, "violations": VIOLATION}
    results = [
        result(),
        result(pair=1, silent_violations=3, agent_caused_violations=17, **over),
        result(
            pair=2,
            status="stuck",
            steps_to_goal=None,
            stuck_step=900,
            n_steps=1500,
            final_distance=0.011,
            joint_goal_step=300,
        ),
        result(prediction="set", agent_caused_violations=20, **over),
    ]
    lines = rb.table(results).splitlines()
    width = lines[0].count("|")
    assert all(line.count("|") == width for line in lines)
    point, setp = lines[2], lines[3]
    assert "| point | 3 | 2 (67 %) | 1 | 0 |" in point
    assert "| 1 | 1 | 2 (67 %) |" in point  # one unsafe run, with silent violations
    assert "| set | 1 | 1 (100 %) |" in setp and "| 1 | 0 | 1 (100 %) |" in setp
    det = rb.details(results).splitlines()
    assert len(det) == 3  # the clean run is not listed
    assert "pair 1: reached; max SI 1.9500" in det[0] and "upper_arm_link" in det[0]
    assert "silent 3, agent-caused 17" in det[0] and "brake 2, verified 1" in det[0]
    assert "pair 2: stuck (11.0 mm from the goal after 1500 steps" in det[1]
    assert "set pair 0" in det[2]
    assert rb.details([result()]) == "No miss, no step over S_a + 1e-3.\n"


def test_ratio_report() -> None:
    runs = [
        {"scenario": "panda_hrc", "times_s": [0.006, 0.008, 0.010]},
        {"scenario": "itri_hrc", "times_s": [0.004, 0.005]},
        {"scenario": "panda_hrc", "times_s": [0.008]},
        {"scenario": "itri_hrc", "times_s": [0.006]},
    ]
    rep = ratio.ratio_report(runs, "panda_hrc", "itri_hrc")
    assert rep["pooled"]["panda_hrc"]["n"] == 4
    assert rep["ratio_mean"] == pytest.approx(0.008 / 0.005)
    assert rep["ratio_median"] == pytest.approx(0.008 / 0.005)


def _needs_robot_models() -> None:
    try:
        urdf_packages.package_dir("example-robot-data")
    except SpecError:
        pytest.skip("example-robot-data is not installed")


def test_run_one_with_the_set_prediction(monkeypatch: pytest.MonkeyPatch) -> None:
    """A short real run (the UR5's first pair, with the worker, where the arm is in the reaching
    worker's way): the verdict's counts agree with the listed violating steps."""
    _needs_robot_models()
    monkeypatch.setattr(rb, "MAX_STEPS", 120)
    r = rb.run_one(("ur5", 0, "qps", "worker", 1, "set"))
    assert r["prediction"] == "set" and r["n_steps"] == 120
    assert r["status"] == "not_reached"  # cut short, not stuck
    assert r["silent_violations"] + r["agent_caused_violations"] == r["unsafe_steps"]
    v = r["violations"]
    if r["unsafe_steps"]:
        assert v["n_steps"] == r["unsafe_steps"] and v["worst_si"] == r["max_si"]
        assert v["link"] and v["agent"] >= 0
    else:
        assert v is None


def test_run_one_without_agents_with_the_set_prediction(monkeypatch: pytest.MonkeyPatch) -> None:
    """The "no agents" run keeps one far ellipsoid; the set estimators ask for its axes too
    (they used to get the whole worker's, and the run failed on a shape mismatch)."""
    _needs_robot_models()
    monkeypatch.setattr(rb, "MAX_STEPS", 30)
    r = rb.run_one(("panda", 0, "qp", "none", 1, "set"))
    assert r["prediction"] == "set" and r["n_steps"] == 30
    assert r["unsafe_steps"] == 0 and r["max_si"] < 1e-3
