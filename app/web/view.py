"""What the demo shows: the scene (moved about 30 times a second), the live plots and the status
panel. Nodes are created once per scenario (:class:`~app.web.scene.SceneView`) and only their
properties change; each batch is sent inside ``server.atomic()``."""

from __future__ import annotations

from typing import Any

import numpy as np

from app.web.live_plots import LivePlots
from app.web.scene import Frame, SceneView
from app.web.session import Snap, agent_si
from app.web.shapes import node_name
from app.web.status import sensor_text, status_markdown
from app.web.stepping import DemoStepping
from planner import Simulation


class DemoView(DemoStepping):
    """The scene, the plots and the status of the demo (see the module docstring)."""

    def _build_view(self) -> None:
        root = f"/{node_name(self.scenario.name)}_{self._scenario_epoch}"  # never reused
        self.scene = SceneView(self.server, self.scenario, self.agents, self.on_drag, root=root)
        self.scene.set_ellipsoids_visible(bool(self.panel.show_ellipsoids.value))
        self.scene.set_contours_visible(bool(self.panel.show_contours.value))
        sc = self.scenario
        with self.panel.plot_folder:
            self.plots = LivePlots(
                self.server.gui,
                dt=sc.dt,
                Tc=sc.Tc,
                n_joints=sc.robot.n,
                S_a=self.sim.config.safety.S_a,
            )
        pos, look, up = self.scene.camera_pose()
        cam = self.server.initial_camera
        cam.position, cam.look_at, cam.up = pos, look, up
        for client in self.server.get_clients().values():
            client.camera.up_direction = up
            client.camera.position = pos
            client.camera.look_at = look

    def _frame(self) -> tuple[Frame, Any, Simulation]:
        """Copy what to draw from the simulation (under the state lock)."""
        sim, agents = self.sim, self.agents
        n = sim.robot.n
        if sim.log.steps:
            rec = sim.log.steps[-1]
            q, qd, velocities = rec.q, rec.qd, rec.velocities
        else:
            q, qd = sim.z[:n].copy(), sim.z[n:].copy()
            velocities = np.array(agents.snapshot(sim.step_index).velocities)
        centers, matrices = agents.current_geometry()  # held groups where their handles are
        snap = Snap(centers, matrices, velocities)
        plan_ee = None
        if sim.plan is not None:
            if self._plan_key != id(sim.plan):
                self._plan_key = id(sim.plan)
                self._plan_ee = np.asarray(sim.robot.end_effector(sim.plan.z[:, :n]).pos)
            assert self._plan_ee is not None
            ee_now = sim.robot.end_effector(q).pos
            rest = self._plan_ee[max(sim.plan_offset - 1, 0) :]
            plan_ee = np.concatenate([ee_now[None], rest])
        master_q = agents.master_joints() if agents.kind == "robot" else None
        dragging = self.scene.dragging
        anchors = {
            k: (p.position, p.rotation) for k, p in agents.anchors().items() if k not in dragging
        }
        trace = np.array(self.trace) if self.trace else np.zeros((0, sim.robot.task_dim))
        noisy = sim.sensor is not None and agents.kind != "robot" and sim.measured is not None
        measured = np.array(sim.measured) if noisy else None  # a master's joints: not drawn
        set_centers = set_matrices = None
        pred = sim.prediction
        guarded = sim.options.prediction == "set" and pred is not None and pred.set is not None
        if (
            guarded
            and pred is not None
            and pred.set is not None
            and len(pred.centers) >= sim.config.Tc
        ):
            k = sim.config.Tc - 1  # the end of the steps the plan executes
            set_centers, set_matrices = np.array(pred.centers[k]), np.array(pred.set.matrices[k])
        frame = Frame(
            q=np.array(q),
            link_centers=np.zeros(0),
            link_rotations=np.zeros(0),
            agent_centers=snap.centers,
            agent_matrices=snap.matrices,
            agent_level=np.zeros(agents.n_agents),
            plan_ee=plan_ee,
            trace=trace,
            master_q=master_q,
            anchors=anchors,
            measured=measured,
            set_centers=set_centers,
            set_matrices=set_matrices,
        )
        return frame, (q, qd, snap), sim

    def draw(self) -> None:
        """Move the scene to the simulation's current state."""
        self._apply_drags()
        with self.state_lock:
            frame, (q, qd, snap), sim = self._frame()
        robot = sim.robot
        state = robot.link_state(np.asarray(q), np.asarray(qd))
        frame.link_centers = np.asarray(state.center)
        frame.link_rotations = np.asarray(state.rotation)
        try:
            si = agent_si(sim, np.asarray(q), np.asarray(qd), snap)
            frame.agent_level = si / sim.config.safety.S_a
        except Exception as exc:  # keep drawing without colours
            self.report(f"agent SI: {type(exc).__name__}: {exc}", error=True)
        with self.view_lock:
            if sim is not self.sim:
                return  # the scenario changed meanwhile
            with self.server.atomic():
                self.scene.update(frame)

    def draw_plots(self) -> None:
        with self.view_lock, self.server.atomic():
            self.plots.push()

    def status(self) -> dict[str, Any]:
        """The numbers of the status panel."""
        with self.state_lock:
            sim = self.sim
            n = sim.robot.n
            rec = sim.log.steps[-1] if sim.log.steps else None
            ee = sim.robot.end_effector(sim.z[:n]).pos
            plan = sim.plan
            rtf = None
            if self.playing and len(self._rtf_samples) > 10:
                (w0, s0), (w1, s1) = self._rtf_samples[0], self._rtf_samples[-1]
                rtf = (s1 - s0) / (w1 - w0) if w1 > w0 else None
            return {
                "scenario": self.scenario.name,
                "t": sim.t,
                "playing": self.playing,
                "distance_to_goal": float(np.linalg.norm(ee - self.scenario.goal_pos)),
                "at_goal": sim.at_goal(sim.z),
                "si": None if rec is None else rec.si,
                "S_a": sim.config.safety.S_a,
                "candidate": sim.config.safety.candidate,
                "formulation": sim.config.formulation,
                "prediction": sim.options.prediction,
                "binding": self._binding_text(plan),
                "sensor": sensor_text(sim.noise, self.sigma_unit),
                "n_safety_constraints": None if plan is None else plan.n_safety_constraints,
                "solver_status": None if plan is None else plan.status,
                "fallback": None if plan is None else plan.fallback,
                "fallbacks": self.fallbacks,
                "rtf": rtf,
                "speed": self.speed,
                "overruns": self.overruns,
                "replans": self.replans_seen,
                "budget_ms": 1e3 * self.scenario.Tc * self.scenario.dt,
                "held": sorted(self.agents.held),
                "dragging": sorted(self.agents.dragging),
                "outrun": [(g, *self.agents.motion_bounds[g]) for g in sorted(self.agents.outrun)],
                "loop": self.loop,
                "loops": self.loops,
                "restart_in": self.loop_countdown(),
                "reachable": self.agents.target_reachable,
                "errors": self.errors,
            }

    def _binding_text(self, plan: Any) -> str | None:
        """What the plan keeps its distance or its speed for: the row nearest to S_a."""
        if plan is None or plan.binding is None:
            return None
        term, _link, agent, g = plan.binding
        if g < 0.5 * self.sim.config.safety.S_a:
            return None
        names = getattr(self.agents, "names", None) or []
        who = names[agent] if agent < len(names) else f"agent ellipsoid {agent}"
        what = "approach speed (MSI)" if term == "momentum" else "distance (DSI)"
        return f"{what} to {who}, SI {g:.2f} in the plan"

    def update_status(self) -> None:
        s = self.status()
        self.panel.status.content = status_markdown(s)
        self._expire_message()
