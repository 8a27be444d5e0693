"""The control step of the demo: one step Δt of the shared simulation (a replan every T_c
steps), the loop that starts the run again after the goal, and the drags of the agents' handles.

Looping (the *Loop* checkbox, on in ``ellipsafe serve``): once the robot is at its goal, at rest,
and the agents' script is over, the run holds ``LOOP_HOLD_S`` (simulated or wall-clock time,
whichever passes first) and starts again (robot at its start, agents' script from t = 0, drags
undone; a master robot's cycles repeat), so a page opened later is never a still picture. The
plots run on across a restart.

Drags while playing follow the pointer within a person's motion bounds
(:func:`~app.web.session.drag_bounds`, :class:`planner.agents.followers.MotionLimiter`); while
paused no time passes and a drag places the group at once.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from app.web.shapes import task_pose
from app.web.state import DemoState

KEEP_STEPS = 2000  # log entries kept in memory (the demo runs indefinitely)
#: s at the goal (script over) before a loop restarts: of simulated time, or of wall-clock time
#: when that passes first (a loaded machine runs the demo slower than real time).
LOOP_HOLD_S = 2.0


class DemoStepping(DemoState):
    """The control step, the loop and the drags (see the module docstring)."""

    def tick(self) -> None:
        """One control step Δt of the shared simulation (replanning every T_c steps)."""
        self._apply_drags()
        with self.state_lock:
            sim = self.sim
            n_replans = len(sim.log.replans)
            try:
                rec = sim.step()
            except Exception as exc:  # the planner failed outside its own guard
                self.errors += 1
                self.report(f"planner: {type(exc).__name__}: {exc}", error=True)
                return
            self.trace.append(np.asarray(rec.ee, dtype=float))
            t = self._t_offset + rec.t  # plot time
            self.plots.append_step(t, rec.si, rec.dsi_term, rec.msi_term, rec.qdd)
            self._rtf_samples.append((time.perf_counter(), self._t_offset + sim.t))
            if len(sim.log.replans) > n_replans:
                self._on_replan(sim.log.replans[-1], t)
            if len(sim.log.steps) > KEEP_STEPS:
                del sim.log.steps[: len(sim.log.steps) - KEEP_STEPS]
            if len(sim.log.replans) > KEEP_STEPS:
                del sim.log.replans[: len(sim.log.replans) - KEEP_STEPS]
            self._check_loop()

    def script_end(self) -> float:
        """Time (s) at which the agents' script is over (0 when they have none)."""
        return float(getattr(self.agents.inner, "duration", 0.0) or 0.0)

    def _loop_ready(self) -> bool:
        """The loop may restart: the robot at its goal, at rest, the script over, no pointer
        holding a handle."""
        sim = self.sim
        return (
            sim.t >= self.script_end()
            and not self.agents.dragging
            and not self.scene.dragging
            and sim.at_goal(sim.z)
        )

    def _check_loop(self) -> None:
        """Restart the run once the loop condition has held for LOOP_HOLD_S (under the lock)."""
        if not self.loop or not self._loop_ready():
            self._goal_since = None
            return
        sim = self.sim
        if self._goal_since is None:
            self._goal_since, self._goal_wall = sim.t, time.monotonic()
        elif sim.t - self._goal_since >= LOOP_HOLD_S - 1e-9 or (
            self.paced and time.monotonic() - self._goal_wall >= LOOP_HOLD_S
        ):
            self._restart()

    def _restart(self) -> None:
        """Start the run again (the loop): like Reset, but the plots run on (under the lock)."""
        sim = self.sim
        self._t_offset += sim.t
        self.agents.reset()
        sim.reset()
        self.trace.clear()
        self._plan_key = self._plan_ee = None
        self._goal_since = None
        self.loops += 1
        self.report(f"loop {self.loops}: at the goal and the script over: starting again")

    def loop_countdown(self) -> float | None:
        """Seconds (simulated) until the loop restarts, or None when it is not counting down."""
        if not self.loop or self._goal_since is None:
            return None
        left = LOOP_HOLD_S - (self.sim.t - self._goal_since)
        if self.paced:
            left = min(left, LOOP_HOLD_S - (time.monotonic() - self._goal_wall))
        return max(0.0, left)

    def _on_replan(self, entry: dict[str, Any], t: float) -> None:
        self.replans_seen += 1
        # the controller's cycle: the agents' measurement and prediction, then the replan
        cycle_s = entry["time_s"] + entry.get("predict_s", 0.0)
        if cycle_s > self.scenario.Tc * self.scenario.dt:
            self.overruns += 1
        if entry["fallback"] is not None:
            self.fallbacks += 1
        self.last_fallback = entry["fallback"]
        status = str(entry["status"])
        if status.startswith("error"):
            self.errors += 1
            self.report(f"planner at t = {t:.2f} s: {status}", error=True)
        self.plots.append_replan(t, cycle_s)

    def advance(self, steps: int) -> None:
        """Run ``steps`` control steps now, unpaced (tests, the Step button)."""
        for _ in range(steps):
            self.tick()

    def on_drag(self, group: str, phase: str, position: np.ndarray, wxyz: np.ndarray) -> None:
        """A handle moved in some browser: grab / move / release the group.

        Args:
            group: the group's name (``agents.groups``).
            phase: ``"start"``, ``"update"`` or ``"end"``.
            position: the handle's position, (3,).
            wxyz: its orientation quaternion, (4,).
        """
        event = (group, phase, np.array(position, dtype=float), np.array(wxyz, dtype=float))
        with self._drag_lock:  # never waits for a replan: applied before the next step or frame
            last = self._drag_events[-1] if self._drag_events else None
            if phase == "update" and last is not None and last[:2] == (group, "update"):
                self._drag_events[-1] = event  # only the newest pose of a move matters
            else:
                self._drag_events.append(event)
        if not self.paced:
            self._apply_drags()

    def _apply_drags(self) -> None:
        """Hand the queued drag events to the agents (under the state lock)."""
        with self._drag_lock:
            events, self._drag_events = self._drag_events, []
            epoch = self._scenario_epoch
        if not events:
            return
        with self.state_lock:
            if epoch != self._scenario_epoch:
                return  # a scenario switch came between taking and applying: old agents' drags
            m = self.agents.task_dim
            for group, phase, position, wxyz in events:
                try:
                    pos, rot = task_pose(position, wxyz, m)
                    if phase == "start":
                        self.agents.grab(group, pos, rot)
                    else:
                        self.agents.drag(group, pos, rot)
                        if phase == "end":
                            self.agents.release(group)
                except Exception as exc:
                    self.report(f"drag of {group}: {type(exc).__name__}: {exc}", error=True)
