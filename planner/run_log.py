"""The log of a run and its summary: one record per control step, the replans, the stall
monitor, and the ``summary`` object of log.json (steps to goal, max SI, jerk, violations)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: SI above S_a by more than this counts as a violation in the summary (silent or agent-caused)
VIOLATION_TOL = 1e-3
GOAL_TOL = 0.01  # m: end-effector within 1 cm of the goal ...
REST_TOL = 0.01  # rad/s: ... with every joint speed below this ("at rest")

# Stalls: for STALL_STEPS control steps the distance to the goal has not dropped by
# max(STALL_PROGRESS, STALL_PROGRESS_REL × the distance) while the goal is not reached (short of
# it, or within 1 cm but not at rest): a slow creep (2 mm per second at 5 cm) counts as a stall.
STALL_STEPS = 100
STALL_PROGRESS = 1e-3  # m
STALL_PROGRESS_REL = 0.1
STALL_PROGRESS_Q = 1e-2  # rad (‖q − q_goal‖, once the joint-space attraction is on)
# A creep is a stall too: before the joint-space attraction is on, the distance to the goal has
# not halved within CREEP_STEPS control steps (3 s). A geometric creep of 10–25 % per 100 steps
# passes the test above and reached the goal only after 15–18 s (docs/real_arms.md, defect A);
# runs that get there without help halved their distance within 3 s (worst ratio 0.55 over 200
# seeded reach pairs and the 8 shipped scenarios, creeps 0.65–0.70: scripts/creep_ratio.py).
CREEP_STEPS = 300
CREEP_RATIO = 0.5
# A stall while the true SI came above this fraction of S_a is a robot waiting for an agent
# ("blocked"); below it nothing blocks the robot: the first such stall switches on the
# joint-space attraction to the goal configuration, a second one is reported as ``stuck``.
BLOCKED_SI_FRACTION = 0.5


@dataclass
class StallMonitor:
    """Progress of the end-effector towards the goal (see STALL_STEPS)."""

    best: float = float("inf")  # closest distance to the goal so far (m), since the last reset
    best_q: float = float("inf")  # closest ‖q − q_goal‖ (rad), since the attraction is on
    since: int = 0  # step of the last progress
    max_si: float = 0.0  # largest true SI since then
    joint_goal_step: int | None = None  # when the joint-space attraction was switched on
    stuck_step: int | None = None  # when the robot was found stuck (nothing blocking it)
    # (distance, true SI) of the last CREEP_STEPS + 1 steps, since the last restart
    recent: deque[tuple[float, float]] = field(
        default_factory=lambda: deque(maxlen=CREEP_STEPS + 1)
    )

    def update(self, step: int, dist: float, qdist: float, si: float) -> bool:
        """Record one step; True when the robot has stalled short of the goal (no progress
        for STALL_STEPS, or a creep: see CREEP_STEPS)."""
        self.recent.append((dist, si))
        if (
            self.joint_goal_step is None
            and len(self.recent) == self.recent.maxlen
            and dist > CREEP_RATIO * self.recent[0][0]
        ):
            self.max_si = max(s for _, s in self.recent)  # what the creep window met
            return True
        moving_q = self.joint_goal_step is not None and qdist < self.best_q - STALL_PROGRESS_Q
        need = max(STALL_PROGRESS, STALL_PROGRESS_REL * self.best) if self.best < np.inf else 0.0
        if dist < self.best - need or moving_q:
            self.best, self.since, self.max_si = min(dist, self.best), step, si
            if self.joint_goal_step is not None:
                self.best_q = min(qdist, self.best_q)
            return False
        self.max_si = max(self.max_si, si)
        # called only while the goal is not reached: short of it, or within 1 cm but not at rest
        return step - self.since >= STALL_STEPS

    def restart(self, step: int, dist: float, qdist: float) -> None:
        self.best, self.best_q, self.since, self.max_si = dist, qdist, step, 0.0
        self.recent.clear()


@dataclass
class StepRecord:
    """One control step of the log (see README, log.json)."""

    t: float
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    ee: np.ndarray
    si: float
    dsi_term: float
    msi_term: float
    centers: np.ndarray
    matrices: np.ndarray
    velocities: np.ndarray
    measured_centers: np.ndarray | None = None
    # the replan whose plan brought the robot to this state (index into RunLog.replans; None
    # before the first) and whether the agents were inside the set that plan assumed (None
    # with point prediction) and within their declared bounds (ground truth)
    governing_replan: int | None = None
    inside_set: bool | None = None
    within_bounds: bool = True


@dataclass
class RunLog:
    """Everything a run produced."""

    steps: list[StepRecord] = field(default_factory=list)
    replans: list[dict[str, Any]] = field(default_factory=list)
    steps_to_goal: int | None = None
    stall: StallMonitor = field(default_factory=StallMonitor)


def violation_counts(log: RunLog, S_a: float) -> dict[str, int]:
    """Steps with SI > S_a + VIOLATION_TOL on ground truth, by who caused them.

    *Silent* (a defect): the plan that brought the robot there was verified (no fallback) and
    the agents were inside the set it assumed (with point prediction: within their declared
    bounds). *Agent-caused*: the governing replan fell back (brake, evade, kept plan), or an
    agent left its set or its declared bounds. Of the agent-caused steps,
    ``fallback_violations_inside`` counts those under a fallback with every agent inside its set
    and bounds: the agents did nothing the set excludes, yet no verified plan was found (an
    agent that could not be escaped, or the set's tail past the next measurement,
    docs/prediction_set.md).
    """
    silent = agent = outside = fallback_inside = 0
    for s in log.steps:
        inside = s.within_bounds if s.inside_set is None else s.inside_set and s.within_bounds
        outside += not inside
        if s.si <= S_a + VIOLATION_TOL:
            continue
        g = s.governing_replan
        verified = g is not None and log.replans[g]["fallback"] is None
        if verified and inside:
            silent += 1
        else:
            agent += 1
            fallback_inside += inside and not verified
    return {
        "silent_violations": silent,
        "agent_caused_violations": agent,
        "fallback_violations_inside": fallback_inside,
        "steps_outside_bounds": outside,
    }


def summarize(log: RunLog, dt: float, S_a: float) -> dict[str, Any]:
    """The ``summary`` object of log.json."""
    qdd = np.array([s.qdd for s in log.steps])
    jerk = np.diff(qdd, axis=0) / dt if len(qdd) > 1 else np.zeros((0,))
    times = np.array([r["time_s"] for r in log.replans]) if log.replans else np.zeros(1)
    stall = log.stall
    if log.steps_to_goal is not None:
        status = "reached"
    elif stall.stuck_step is not None and stall.since == stall.stuck_step:
        status = "stuck"  # stalled short of the goal with nothing blocking it
    else:
        status = "not_reached"
    return {
        "status": status,
        "reached_goal": log.steps_to_goal is not None,
        "steps_to_goal": log.steps_to_goal,
        "joint_goal_step": stall.joint_goal_step,
        "stuck_step": stall.stuck_step,
        "max_si": float(max((s.si for s in log.steps), default=0.0)),
        "max_abs_jerk": float(np.abs(jerk).max()) if jerk.size else 0.0,
        "replan_time_median_s": float(np.median(times)),
        "replan_time_p99_s": float(np.percentile(times, 99)),
        "fallbacks": int(sum(r["fallback"] is not None for r in log.replans)),
        **violation_counts(log, S_a),
        "n_steps": len(log.steps),
        "n_replans": len(log.replans),
    }
