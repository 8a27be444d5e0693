"""The stall monitor (planner.run_log.StallMonitor): stalls, creeps and plain progress, on
synthetic distance series (the whole runs are in tests/integration/test_stall.py)."""

from __future__ import annotations

import numpy as np
import pytest

from planner.run_log import CREEP_RATIO, CREEP_STEPS, STALL_STEPS, StallMonitor


def _first_stall(dist: np.ndarray, si: float = 0.0, attracted: bool = False) -> int | None:
    mon = StallMonitor(joint_goal_step=0 if attracted else None)
    for k, d in enumerate(dist):
        if mon.update(k, float(d), 1.0, si):
            return k
    return None


def test_no_progress_is_a_stall_after_stall_steps() -> None:
    assert _first_stall(np.full(500, 0.3)) == STALL_STEPS


@pytest.mark.parametrize("per_100", [0.11, 0.15, 0.2])
def test_a_geometric_creep_is_a_stall_within_creep_steps(per_100: float) -> None:
    """10–25 % per 100 steps passes the no-progress test (10 % of the distance per 100 steps)
    but is a creep: the distance does not halve within CREEP_STEPS."""
    k = np.arange(1000)
    dist = 0.3 * (1 - per_100) ** (k / 100)  # ≥ 3 cm: above the 1 mm floor of "progress"
    assert (1 - per_100) ** (CREEP_STEPS / 100) > CREEP_RATIO  # a creep by the definition
    assert _first_stall(dist) == CREEP_STEPS
    # without the creep test nothing stops it: the no-progress test alone never fires
    assert _first_stall(dist, attracted=True) is None


def test_an_approach_that_halves_within_creep_steps_is_progress() -> None:
    k = np.arange(1000)
    dist = 0.5 * 0.5 ** (k / (0.9 * CREEP_STEPS))  # halves every 0.9 × CREEP_STEPS
    assert _first_stall(dist) is None


def test_a_creep_window_remembers_the_largest_si() -> None:
    """The blocked verdict (the true SI met near S_a) looks at the whole creep window."""
    mon = StallMonitor()
    dist = 0.1 * 0.88 ** (np.arange(CREEP_STEPS + 1) / 100)
    si = np.zeros(CREEP_STEPS + 1)
    si[10] = 0.8  # an agent came near early in the window, long before its last progress
    fired = [
        mon.update(k, float(d), 1.0, float(s))
        for k, (d, s) in enumerate(zip(dist, si, strict=True))
    ]
    assert fired[-1] and not any(fired[:-1])
    assert mon.max_si == pytest.approx(0.8)
    mon.restart(CREEP_STEPS, float(dist[-1]), 1.0)
    assert not mon.recent and mon.max_si == 0.0


def test_a_replan_logs_its_prediction_time_beside_its_own(monkeypatch: pytest.MonkeyPatch) -> None:
    """``predict_s`` is the agents' measurement and prediction before a replan (here made to
    take at least 50 ms); ``time_s`` is the replan's own time, as the decision maker measured
    it (the bench's replan times)."""
    import time

    from planner import RunOptions, Simulation, load_scenario

    sim = Simulation(load_scenario("two_link_hrc"), RunOptions(formulation="qps"))
    real = sim._measure_and_predict

    def slow(snapshot):  # type: ignore[no-untyped-def]
        time.sleep(0.05)
        return real(snapshot)

    measured: list[float] = []
    replan = sim.decision.replan

    def timed(*args, **kwargs):  # type: ignore[no-untyped-def]
        result = replan(*args, **kwargs)
        measured.append(result.time_s)
        return result

    monkeypatch.setattr(sim, "_measure_and_predict", slow)
    monkeypatch.setattr(sim.decision, "replan", timed)
    for _ in range(2 * sim.config.Tc):
        sim.step()
    assert len(sim.log.replans) == 2
    assert [r["time_s"] for r in sim.log.replans] == measured
    assert all(r["predict_s"] >= 0.05 for r in sim.log.replans)
