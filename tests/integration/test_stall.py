"""Stalls short of the goal: the joint-space attraction to the stored goal configuration, and
the ``stuck`` status of a run that stops short while nothing blocks it."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from planner.model.ik import solve_ik
from planner.run_log import STALL_STEPS, summarize
from planner.scenario.loader import Scenario, load_scenario
from planner.simulation import RunOptions, Simulation


class Shifted:
    """The scenario's agents moved by a constant offset (everything else delegated)."""

    def __init__(self, base: Any, offset: np.ndarray) -> None:
        self.base, self.offset = base, offset

    def __getattr__(self, key: str) -> Any:
        return getattr(self.base, key)

    def snapshot(self, step: int) -> Any:
        s = self.base.snapshot(step)
        return type(s)(centers=s.centers + self.offset, matrices=s.matrices,
                       velocities=s.velocities)  # fmt: skip


def _far(scn: Scenario) -> Any:
    return Shifted(scn.agents, np.r_[100.0, np.zeros(scn.robot.task_dim - 1)])


def test_unreachable_goal_is_reported_stuck() -> None:
    """Two-link arm, goal 6.5 cm beyond its reach, nothing near: it stretches out, stalls, the
    joint-space attraction comes on (to q_goal, here the start), it stalls again: ``stuck``."""
    scn = load_scenario("two_link_hrc")
    scn = dataclasses.replace(scn, goal_pos=np.array([0.6, 0.0]), q_goal=scn.q_start,
                              agents=_far(scn), max_steps=900)  # fmt: skip
    sim = Simulation(scn, RunOptions(formulation="qps"))
    summary = summarize(sim.run(), scn.dt, scn.params["S_a"])
    assert summary["status"] == "stuck" and not summary["reached_goal"]
    assert summary["joint_goal_step"] is not None
    assert summary["stuck_step"] >= summary["joint_goal_step"] + STALL_STEPS
    assert summary["n_steps"] == 900  # it keeps running (and trying) to the end


def test_a_robot_waiting_for_an_agent_is_not_stuck() -> None:
    """The same goal with an agent parked on the robot's way: the SI stays high, the stall is
    a wait, the objective keeps the dissertation's form (no joint attraction), not ``stuck``."""
    scn = load_scenario("two_link_hrc")
    base = scn.agents

    class Parked:
        def __getattr__(self, key: str) -> Any:
            return getattr(base, key)

        def snapshot(self, step: int) -> Any:
            s = base.snapshot(0)
            centers = s.centers.copy()
            centers[:] = [0.42, 0.0]  # in the way of the stretched arm
            return type(s)(centers=centers, matrices=s.matrices,
                           velocities=np.zeros_like(s.velocities))  # fmt: skip

    q_goal = solve_ik(scn.robot, np.array([0.5, 0.0]), tol=1e-9).q
    scn = dataclasses.replace(scn, goal_pos=np.array([0.5, 0.0]), q_goal=q_goal,
                              agents=Parked(), max_steps=500)  # fmt: skip
    sim = Simulation(scn, RunOptions(formulation="qps"))
    summary = summarize(sim.run(), scn.dt, scn.params["S_a"])
    assert summary["status"] == "not_reached"
    assert summary["joint_goal_step"] is None and summary["stuck_step"] is None
    assert summary["max_si"] > 0.5


def test_an_agent_that_waited_and_left_does_not_hide_a_later_stall() -> None:
    """The unreachable goal of the first test with an agent that comes close to the stretched
    arm for 1.5 s and leaves: that stall is a wait; once the agent has left, the next stall
    switches the attraction on and the run ends ``stuck`` (the wait's SI kept every later stall
    "blocked", reach benchmark defect B)."""
    scn = load_scenario("two_link_hrc")
    base = scn.agents
    comes, leaves = 100, 250  # steps

    class Leaving:
        def __getattr__(self, key: str) -> Any:
            return getattr(base, key)

        def snapshot(self, step: int) -> Any:
            s = base.snapshot(0)
            centers = s.centers.copy()
            centers[:] = [0.42, 0.0] if comes <= step < leaves else [100.0, 0.0]
            return type(s)(centers=centers, matrices=s.matrices,
                           velocities=np.zeros_like(s.velocities))  # fmt: skip

    scn = dataclasses.replace(scn, goal_pos=np.array([0.6, 0.0]), q_goal=scn.q_start,
                              agents=Leaving(), max_steps=1200)  # fmt: skip
    sim = Simulation(scn, RunOptions(formulation="qps"))
    summary = summarize(sim.run(), scn.dt, scn.params["S_a"])
    assert max(s.si for s in sim.log.steps[comes:leaves]) > 0.5  # it did wait for the agent
    assert summary["joint_goal_step"] is not None and summary["joint_goal_step"] > leaves
    assert summary["status"] == "stuck"


@pytest.mark.slow
def test_itri_goal_on_another_ik_branch_is_reached() -> None:
    """The pair of the issue: start at E, goal (0.5, −0.1, 0.1) pointing down. The task-space
    cost alone leaves the arm 11 mm short with joints 6 and 7 on their limits; the attraction
    to the stored goal configuration takes it there (1 cm, at rest)."""
    scn = load_scenario("itri_hrc")
    goal = np.array([0.5, -0.1, 0.1])
    ik = solve_ik(scn.robot, goal, normal=scn.goal_normal, sliding=scn.goal_sliding, tol=1e-10)
    scn = dataclasses.replace(
        scn, q_start=scn.q_goal, start_pos=scn.goal_pos, start_normal=scn.goal_normal,
        start_sliding=scn.goal_sliding, q_goal=ik.q, goal_pos=goal, agents=_far(scn),
        max_steps=1500,
    )  # fmt: skip
    sim = Simulation(scn, RunOptions(formulation="qps"))
    log = sim.run()
    summary = summarize(log, scn.dt, scn.params["S_a"])
    assert summary["status"] == "reached"
    assert summary["joint_goal_step"] is not None  # the stall happened and was taken over
    # before the attraction came on the arm had stalled short of the goal, as the issue says
    k = summary["joint_goal_step"]
    # (the issue measured 11 mm, on the earlier main; now it stalls 46 mm short, still, for 50
    # steps: the distance depends on the path taken, the stall itself does not)
    stalled = np.linalg.norm(log.steps[k].ee - goal)
    assert stalled > 0.01
    assert np.ptp([np.linalg.norm(s.ee - goal) for s in log.steps[k - 50 : k]]) < 0.005
    assert np.linalg.norm(log.steps[-1].ee - goal) <= 0.01
    # the attraction's configuration: the goal pose (forward kinematics), solved from the
    # stalled arm, and no farther from it than the stored q_goal; a reset restores the stored one
    attracted = sim.decision.goal.q
    ee = scn.robot.end_effector(attracted)
    assert np.linalg.norm(ee.pos - goal) <= 1e-5
    q_stall = log.steps[k].q
    assert np.linalg.norm(attracted - q_stall) <= np.linalg.norm(ik.q - q_stall) + 1e-9
    sim.reset()
    np.testing.assert_array_equal(sim.decision.goal.q, ik.q)
