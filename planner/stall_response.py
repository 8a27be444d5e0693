"""What the receding-horizon loop does when the robot stalls short of its goal: wait for an agent
that blocks it, else switch the joint-space attraction on towards the goal pose's IK solution
nearest the stalled arm, else mark the run stuck (the stall itself is
:class:`~planner.run_log.StallMonitor`'s judgement)."""

from __future__ import annotations

import dataclasses

import numpy as np

from planner.exceptions import SpecError
from planner.model.ik import solve_ik
from planner.model.robot import Robot
from planner.optimization.config import Planner, PlannerConfig
from planner.run_log import BLOCKED_SI_FRACTION, RunLog
from planner.scenario.loader import Scenario


class StallResponse:
    """The stall response of :class:`~planner.simulation.Simulation` (which sets the attributes
    declared here)."""

    scenario: Scenario
    robot: Robot
    config: PlannerConfig
    decision: Planner
    log: RunLog
    step_index: int
    z: np.ndarray

    def _watch_stall(self, dist: float, qdist: float, si: float) -> None:
        """A stall with nothing blocking the robot switches the joint-space attraction on (the
        task-space cost (4.11) has local minima, e.g. on joint limits); a second one, or one
        without a goal configuration to attract to, marks the run ``stuck``."""
        mon, k = self.log.stall, self.step_index
        if not mon.update(k, dist, qdist, si):
            return
        if mon.max_si >= BLOCKED_SI_FRACTION * self.config.safety.S_a:
            # waiting for an agent: not stuck; the next window judges afresh (without the restart
            # an agent that came near once kept every later stall "blocked")
            mon.restart(k, dist, qdist)
            return
        if mon.joint_goal_step is None:
            self._goal_configuration_nearby()
        if mon.joint_goal_step is None and self.decision.attract_joint_goal(True):
            mon.joint_goal_step = k
        else:
            mon.stuck_step = k  # the latest stall
        mon.restart(k, dist, qdist)

    def _goal_configuration_nearby(self) -> None:
        """Attract to the goal pose's IK solution nearest the stalled configuration (a local
        solve from it), when there is one within the limits, instead of the stored q_goal,
        which may lie on another IK branch: attracted there, an arm 1–4 cm from the goal on its
        own branch was dragged 0.4–0.65 m away (docs/real_arms.md, defect C)."""
        sc, n = self.scenario, self.robot.n
        planar = self.robot.task_dim == 2
        try:
            ik = solve_ik(
                self.robot, sc.goal_pos, q_seed=self.z[:n], restarts=0,
                normal=None if planar else sc.goal_normal,
                sliding=None if planar else sc.goal_sliding,
            )  # fmt: skip
        except SpecError:
            return  # no solution from here: the stored configuration stays
        self.decision.goal = dataclasses.replace(self.decision.goal, q=ik.q)
