"""The browser demo (``ellipsafe serve``): one shared simulation, drawn live with viser.

Threads:

* the **control loop** runs the receding horizon paced to real time: a control step every
  Δt / speed of wall-clock time, a replan every T_c steps (inside
  :meth:`~planner.simulation.Simulation.step`). It keeps its clock: a late step is run at once
  and the schedule is not shifted (only a backlog beyond ``MAX_LAG`` is dropped), and a replan
  longer than its budget T_c·Δt is counted as an overrun;
* the **drawing loop** moves the scene about 30 times a second and sends the plots and the status
  about 10 times a second, each batch inside ``server.atomic()``; nodes are created once per
  scenario and only their properties change;
* viser's thread pool runs the GUI and drag callbacks.

Every connected browser sees the same simulation, the same controls and the same scene (a new
browser receives the current state). ``state_lock`` guards the simulation and its options,
``view_lock`` the scene nodes (always taken in that order). A toggle takes effect at the next
replan (:meth:`Simulation.set_options`). An exception in a callback or in the planner is
reported in the panel and never ends a loop.

Looping (the *Loop* checkbox, on in ``ellipsafe serve``): once the robot is at its goal, at rest,
and the agents' script is over, the run holds ``LOOP_HOLD_S`` (simulated or wall-clock time,
whichever passes first) and starts again
(robot at its start, agents' script from t = 0, drags undone; a master robot's cycles repeat), so
a page opened later is never a still picture. The plots run on across a restart.

Drags while playing follow the pointer within a person's motion bounds (:func:`drag_bounds`,
:class:`planner.interaction.MotionLimiter`); while paused no time passes and a drag places the
group at once.
"""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import threading
import time
from collections import deque
from typing import Any

import numpy as np
import viser

from app import page
from app.gui import (
    DEFAULT_SIGMA,
    SIGMA_RANGE,
    SPEED_RANGE,
    ControlPanel,
    PanelValues,
)
from app.live_plots import LivePlots
from app.scene import TRACE_POINTS, Frame, SceneView, node_name, task_pose
from planner.interaction import InteractiveAgents
from planner.noise import CHANCE_MODES, NoisySimulation
from planner.safety import evaluate
from planner.scenario import Scenario, list_scenarios, load_scenario
from planner.simulation import RunOptions, Simulation

DEFAULT_SCENARIO = "two_link_hrc"
SCENE_HZ = 30.0
PLOT_EVERY = 3  # drawing frames per plot/status update (about 10 Hz)
MAX_LAG = 0.25  # s: a backlog longer than this is dropped instead of caught up
KEEP_STEPS = 2000  # log entries kept in memory (the demo runs indefinitely)
#: s at the goal (script over) before a loop restarts: of simulated time, or of wall-clock time
#: when that passes first (a loaded machine runs the demo slower than real time).
LOOP_HOLD_S = 2.0
MESSAGE_S = 12.0  # s a message stays in the panel


def drag_bounds(scenario: Scenario, group_indices: Any) -> tuple[float, float]:
    """(max speed m/s, max acceleration m/s²) of a dragged group: the smallest over its agent
    ellipsoids of the scenario's declared bounds (``scenario.agent_bounds``, the prediction
    set's; a person's defaults 2.0 m/s and 2.5 m/s²)."""
    bounds = scenario.agent_bounds
    idx = np.asarray(group_indices, dtype=int)
    speed = np.asarray(bounds.max_speed, dtype=float).reshape(-1)[idx]
    accel = np.asarray(bounds.max_acceleration, dtype=float).reshape(-1)[idx]
    return float(speed.min()), float(accel.min())


@dataclasses.dataclass(frozen=True)
class _Loaded:
    """A scenario ready to run: the wrapped scenario, its interactive agents, its simulation."""

    scenario: Scenario
    agents: InteractiveAgents
    sim: NoisySimulation


def load(name: str, options: RunOptions | None = None) -> _Loaded:
    """Load a scenario and wrap its agents so they can be dragged; sensing starts exact (the
    Sensor controls switch noise on, :meth:`NoisySimulation.set_noise`)."""
    base = load_scenario(name)
    bounds = (
        {g: drag_bounds(base, idx) for g, idx in base.agents.groups.items()}
        if base.agents.kind != "robot"  # a master follows its target at its joint limits
        else None
    )
    agents = InteractiveAgents(base.agents, base.dt, motion_bounds=bounds)
    agents.limit_motion = False  # the demo starts paused
    scenario = dataclasses.replace(base, agents=agents)
    sim = NoisySimulation(
        scenario,
        options or RunOptions(stop_at_goal=False),
        mode=None,
        sigma=min(base.noise_sigma or DEFAULT_SIGMA, SIGMA_RANGE[1]),  # what the slider shows
    )
    return _Loaded(scenario, agents, sim)


def agent_si(sim: Simulation, q: np.ndarray, qd: np.ndarray, snap: Any) -> np.ndarray:
    """SI term of every agent (its worst link pair) on ground truth, (N_o,)."""
    robot = sim.robot
    state = robot.link_state(q, qd)
    terms = evaluate(robot, state, snap.centers, snap.matrices, snap.velocities, sim.config.safety)
    p = sim.config.safety
    dsi, msi = p.k_dsi * np.asarray(terms.dsi), p.k_msi * np.asarray(terms.msi)  # (N_e, N_o)
    pair = dsi + msi if p.candidate == 1 else np.maximum(dsi, msi)  # (3.14) / (3.16)
    return pair.max(axis=0)


class DemoApp:
    """The browser demo: a viser server, the shared simulation and the threads that run it.

    Args:
        scenario: scenario to start with.
        host, port: where to serve (port 0: any free port).
        paced: start the control and drawing threads (tests leave them off and call
            :meth:`tick`, :meth:`advance` and :meth:`draw` themselves).
        verbose: let viser print its banner.
    """

    def __init__(
        self,
        scenario: str = DEFAULT_SCENARIO,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        paced: bool = True,
        verbose: bool = False,
        loop: bool = False,
        prediction: str = "point",
    ) -> None:
        self.state_lock = threading.RLock()
        self.view_lock = threading.RLock()
        self.paced = paced
        self.playing = False
        self.speed = 1.0
        self.messages: deque[str] = deque(maxlen=50)
        self._message_at = 0.0  # time.monotonic() of the message shown
        self.errors = 0
        self.loop = bool(loop)
        self.loops = 0  # restarts so far
        self._goal_since: float | None = None  # sim time the loop condition has held since
        self._goal_wall: float = 0.0  # and its wall-clock time (time.monotonic())
        self._t_offset = 0.0  # plot time of the current run's t = 0 (plots run on across loops)
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._threads: list[threading.Thread] = []
        self._drag_lock = threading.Lock()
        self._drag_events: list[tuple[str, str, np.ndarray, np.ndarray]] = []
        self._scenario_epoch = 0  # counts scenario loads; a drag event belongs to one of them
        self.loaded = load(scenario, RunOptions(stop_at_goal=False, prediction=prediction))
        self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self.server.scene.set_up_direction("+z")
        self._reset_counters()
        self.panel = ControlPanel(self.server.gui, self, list_scenarios(), self._panel_values())
        self.panel.show_scenario(self.scenario.name, self.scenario.description)
        page.prepare(self.server, self.panel.plot_panel)
        with self.view_lock:
            self._build_view()
        self.draw()
        self.update_status()
        if paced:
            self.start()

    # -- properties ---------------------------------------------------------------------------

    @property
    def sim(self) -> NoisySimulation:
        return self.loaded.sim

    @property
    def agents(self) -> InteractiveAgents:
        return self.loaded.agents

    @property
    def scenario(self) -> Scenario:
        return self.loaded.scenario

    @property
    def sigma_unit(self) -> str:
        """Unit of σ: the master robot's joints (rad) or the agent centres (m) are measured."""
        return "rad" if self.agents.kind == "robot" else "m"

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    def _panel_values(self) -> PanelValues:
        cfg = self.sim.config
        return PanelValues(
            scenario=self.scenario.name,
            candidate=cfg.safety.candidate,
            formulation=cfg.formulation,
            S_a=float(cfg.safety.S_a),
            k_msi=float(cfg.safety.k_msi),
            noise_mode=self.sim.mode,
            sigma=self.sim.sigma,
            alpha=self.sim.alpha,
            sigma_unit=self.sigma_unit,
            loop=self.loop,
            prediction=self.sim.options.prediction,
        )

    def _reset_counters(self) -> None:
        self.overruns = 0
        self.replans_seen = 0
        self.fallbacks = 0
        self.last_fallback: str | None = None
        self.trace: deque[np.ndarray] = deque(maxlen=TRACE_POINTS)
        self._rtf_samples: deque[tuple[float, float]] = deque(maxlen=200)  # (wall, plot time)
        self._plan_key: int | None = None
        self._plan_ee: np.ndarray | None = None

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

    # -- threads ------------------------------------------------------------------------------

    def start(self) -> None:
        """Start the control and drawing loops."""
        if self._threads:
            return
        self._stop.clear()
        for target, name in ((self._control_loop, "control"), (self._draw_loop, "draw")):
            th = threading.Thread(target=target, name=f"ellipsafe-{name}", daemon=True)
            th.start()
            self._threads.append(th)

    def stop(self) -> None:
        """Stop both loops and the server."""
        self._stop.set()
        self._wake.set()
        for th in self._threads:
            th.join(timeout=5.0)
        self._threads.clear()
        self.server.stop()

    def _control_loop(self) -> None:
        next_t = time.perf_counter()
        while not self._stop.is_set():
            if not self.playing:
                self._wake.wait(0.05)
                self._wake.clear()
                next_t = time.perf_counter()
                continue
            try:
                self.tick()
            except Exception as exc:  # never let the loop die
                self.report(f"control loop: {type(exc).__name__}: {exc}", error=True)
            next_t += self.scenario.dt / self.speed
            lag = time.perf_counter() - next_t
            if lag < 0:
                self._stop.wait(-lag)
            elif lag > MAX_LAG:
                next_t = time.perf_counter()

    def _draw_loop(self) -> None:
        frame = 0
        period = 1.0 / SCENE_HZ
        next_t = time.perf_counter()
        while not self._stop.is_set():
            try:
                self.draw()
                if frame % PLOT_EVERY == 0:
                    self.draw_plots()
                    self.update_status()
            except Exception as exc:  # a drawing error must not end the demo
                self.report(f"drawing: {type(exc).__name__}: {exc}", error=True)
            frame += 1
            next_t += period
            delay = next_t - time.perf_counter()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.perf_counter()

    # -- the control step ---------------------------------------------------------------------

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
        if entry["time_s"] > self.scenario.Tc * self.scenario.dt:
            self.overruns += 1
        if entry["fallback"] is not None:
            self.fallbacks += 1
        self.last_fallback = entry["fallback"]
        status = str(entry["status"])
        if status.startswith("error"):
            self.errors += 1
            self.report(f"planner at t = {t:.2f} s: {status}", error=True)
        self.plots.append_replan(t, entry["time_s"])

    def advance(self, steps: int) -> None:
        """Run ``steps`` control steps now, unpaced (tests, the Step button)."""
        for _ in range(steps):
            self.tick()

    # -- actions (GUI callbacks; thread-safe) -------------------------------------------------

    def report(self, message: str, *, error: bool = False) -> None:
        """Show a message in the panel (and keep it in :attr:`messages`)."""
        text = ("**Error:** " if error else "") + message
        self.messages.append(text)
        self._message_at = time.monotonic()
        with contextlib.suppress(AttributeError):  # before the panel exists
            self.panel.message.content = text

    def _expire_message(self) -> None:
        """The message line empties MESSAGE_S after its message (it stayed forever)."""
        if self._message_at and time.monotonic() - self._message_at > MESSAGE_S:
            self._message_at = 0.0
            self.panel.message.content = ""

    def _set_playing(self, playing: bool) -> None:
        with self.state_lock:
            self.playing = playing
            self.agents.limit_motion = playing  # paused: no time passes, a drag places at once

    def play(self) -> None:
        self._rtf_samples.clear()  # measure the real-time factor from now on
        self._set_playing(True)
        self._wake.set()

    def pause(self) -> None:
        self._set_playing(False)

    def step_once(self) -> None:
        """Pause and advance one control step."""
        self._set_playing(False)
        self.tick()
        self.draw()

    def reset(self) -> None:
        """Back to the scenario's start; every drag undone, plots cleared."""
        with self.state_lock:
            self.agents.reset()
            self.sim.reset()
            self._reset_counters()
            self._t_offset = 0.0
            self._goal_since = None
            self.loops = 0
            self.plots.clear()
        self.report("reset")
        self.draw()

    def set_loop(self, loop: bool) -> None:
        """Loop the run (restart LOOP_HOLD_S after the goal once the script is over)."""
        with self.state_lock:
            self.loop = bool(loop)
            self._goal_since = None
        self.report("loop on: the run starts again 2 s after the goal" if loop else "loop off")

    def set_speed(self, speed: float) -> None:
        lo, hi = SPEED_RANGE
        if not lo <= speed <= hi:
            raise ValueError(f"speed must lie within [{lo:g}, {hi:g}], got {speed:g}")
        self.speed = float(speed)

    def resume_script(self) -> None:
        with self.state_lock:
            held = sorted(self.agents.held)
            self.agents.resume()
        self.report(f"scripted motion resumed ({', '.join(held) or 'nothing was held'})")

    def _set_options(self, **changes: Any) -> None:
        with self.state_lock:
            options = dataclasses.replace(self.sim.options, **changes)
            self.sim.set_options(options)
            self.plots.set_S_a(self.sim.config.safety.S_a)
            values = self._panel_values()
            self.panel.show(values)  # what is in effect (the chance modes keep candidate 2)
        what = ", ".join(f"{k} = {v}" for k, v in changes.items())
        forced = "candidate" in changes and changes["candidate"] != values.candidate
        note = f" (the chance constraints keep candidate {values.candidate})" if forced else ""
        self.report(f"{what}: takes effect at the next replan{note}")

    def _set_noise(self, **changes: Any) -> None:
        """Sensor noise (Chapter 6): mode, sigma or alpha; the robot keeps its state."""
        with self.state_lock:
            sim = self.sim
            settings = {"mode": sim.mode, "sigma": sim.sigma, "alpha": sim.alpha, **changes}
            try:
                sim.set_noise(settings["mode"], settings["sigma"], settings["alpha"])
            finally:  # refused or not, the panel shows what is in effect
                self.panel.show(self._panel_values())  # under the lock: never a stale value
            text = sensor_text(sim.noise, self.sigma_unit)
        self.report(f"sensor: {text}: takes effect at the next replan")

    def set_noise_mode(self, mode: str | None) -> None:
        self._set_noise(mode=mode)

    def set_noise_sigma(self, value: float) -> None:
        self._set_noise(sigma=float(value))

    def set_alpha(self, value: float) -> None:
        self._set_noise(alpha=float(value))

    def set_candidate(self, candidate: int) -> None:
        if candidate not in (1, 2):
            raise ValueError(f"SI candidate must be 1 or 2, got {candidate}")
        self._set_options(candidate=candidate)

    def set_formulation(self, formulation: str) -> None:
        if formulation not in ("qp", "qps"):
            raise ValueError(f"formulation must be qp or qps in the browser, got {formulation}")
        self._set_options(formulation=formulation)

    def set_prediction(self, prediction: str) -> None:
        """Plan against one predicted motion ("point") or every bounded one ("set"); a
        combination the sensor mode cannot take is refused and the panel shows what is in
        effect."""
        if prediction not in ("point", "set"):
            raise ValueError(f"prediction must be point or set, got {prediction!r}")
        try:
            self._set_options(prediction=prediction)
        except ValueError:
            with self.state_lock:
                self.panel.show(self._panel_values())
            raise

    def set_S_a(self, value: float) -> None:
        self._set_options(S_a=float(value))

    def set_k_msi(self, value: float) -> None:
        self._set_options(k_msi=float(value))

    def set_show_ellipsoids(self, visible: bool) -> None:
        with self.view_lock:
            self.scene.set_ellipsoids_visible(visible)

    def set_show_contours(self, visible: bool) -> None:
        with self.view_lock:
            self.scene.set_contours_visible(visible)

    def select_scenario(self, name: str) -> None:
        """Load another scenario (the planner options return to the scenario's; the prediction
        stays)."""
        if name == self.scenario.name:
            return
        try:
            if name not in list_scenarios():  # a browser may only pick a shipped scenario
                raise ValueError(f"unknown scenario {name!r}")
            prediction = self.sim.options.prediction
            loaded = load(name, RunOptions(stop_at_goal=False, prediction=prediction))
        except Exception:
            self.panel.set_value(self.panel.scenario, self.scenario.name)
            raise
        with self._drag_lock:  # drags in flight belong to the old scenario's agents
            self._drag_events = []
        with self.state_lock:
            self._scenario_epoch += 1  # events already taken from the queue are now stale
            self.loaded = loaded
            loaded.agents.limit_motion = self.playing
            self._reset_counters()
            self._t_offset = 0.0
            self._goal_since = None
            self.loops = 0
            with self.view_lock, self.server.atomic():
                self.scene.remove()
                self.plots.remove()
                self._build_view()
            self.panel.show(self._panel_values())
            self.panel.show_scenario(name, self.scenario.description)
        self.report(f"scenario {name} loaded")
        self.draw()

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

    # -- drawing ------------------------------------------------------------------------------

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
        snap = _Snap(centers, matrices, velocities)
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
        if guarded and pred is not None and len(pred.centers) >= sim.config.Tc:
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


@dataclasses.dataclass(frozen=True)
class _Snap:
    centers: np.ndarray
    matrices: np.ndarray
    velocities: np.ndarray


def _fmt(x: float | None, spec: str = ".3f") -> str:
    return "–" if x is None or not np.isfinite(x) else format(x, spec)


def sensor_text(noise: dict[str, Any] | None, unit: str) -> str:
    """The sensor in a few words: "exact", or the mode with σ (and α in the chance modes)."""
    if not noise:
        return "exact"
    text = f"{noise['mode']}, σ = {noise['sigma']:g} {unit}"
    if noise["mode"] in CHANCE_MODES:
        text += f", α = {noise['alpha']:g}"
    return text


PREDICTION_TEXT = {
    "point": "one predicted motion (thesis)",
    "set": "every motion within the agents' bounds",
}


def status_markdown(s: dict[str, Any]) -> str:
    """The status panel as markdown."""
    state = "playing" if s["playing"] else "paused"
    looping = ""
    if s.get("loop"):
        looping = f" · loop {s.get('loops', 0) + 1}"
    lines = [
        f"**{s['scenario']}** · t = {s['t']:.2f} s · {state}{looping} · "
        f"{s['formulation'].upper()}, candidate {s['candidate']}",
        "",
        "| | |",
        "|---|---|",
        f"| distance to goal | {_fmt(s['distance_to_goal'])} m"
        + (" (at the goal, at rest)" if s["at_goal"] else "")
        + " |",
        f"| SI now | {_fmt(s['si'])} (S_a = {s['S_a']:g}) |",
        f"| prediction | {PREDICTION_TEXT.get(s.get('prediction', 'point'), '–')} |",
        f"| slowing for | {s.get('binding') or 'nothing near'} |",
        f"| sensor | {s['sensor']} |",
        f"| safety constraints in the QP | {s['n_safety_constraints'] or 0} |",
        f"| solver status | {s['solver_status'] or '–'} |",
        f"| fallbacks | {s['fallbacks']} |",
        f"| real-time factor | {_fmt(s['rtf'], '.2f')} (speed × {s['speed']:g}) |",
        f"| replan overruns | {s['overruns']} of {s['replans']} (budget {s['budget_ms']:.0f} ms) |",
    ]
    if s["fallback"] == "brake":
        lines += [
            "",
            "**Braking**: an agent is too close for any safe plan (fallback *brake*); the "
            "robot resumes when it leaves.",
        ]
    elif s["fallback"] == "evade":
        lines += [
            "",
            "**Evading**: no plan keeps the SI below S_a; the robot follows the plan that "
            "exceeds it least, which beat braking (fallback *evade*).",
        ]
    elif s["fallback"] == "kept_previous":
        lines += ["", "No new safe plan: following the previous one (fallback *kept_previous*)."]
    if s["held"]:
        what = ", ".join(s["held"])
        doing = "dragging" if s["dragging"] else "held"
        lines += [
            "",
            f"**{doing.capitalize()}**: {what} (script suspended until *Resume script* or reset)",
        ]
    for group, speed, accel in s.get("outrun", ()):
        lines += [
            "",
            f"**The pointer outruns the {group}**: a person moves it at most {speed:g} m/s and "
            f"{accel:g} m/s², so it follows the handle and catches up when the pointer slows.",
        ]
    if s.get("restart_in") is not None:
        lines += [
            "",
            f"At the goal, script over: starting again in {s['restart_in']:.1f} s (Loop).",
        ]
    if not s["reachable"]:
        lines += ["", "the master's end-effector target is out of its reach"]
    if s["errors"]:
        lines += ["", f"errors so far: {s['errors']} (see the message below)"]
    return "\n".join(lines)


def serve(
    scenario: str = DEFAULT_SCENARIO,
    *,
    host: str = "127.0.0.1",
    port: int = 8080,
    loop: bool = True,
    prediction: str = "point",
) -> None:
    """Run the demo until interrupted (``ellipsafe serve``); SIGTERM stops it cleanly too."""

    def on_term(signum: int, _frame: Any) -> None:  # docker stop (PID 1) and kill: stop cleanly
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_term)  # before anything can be reached
    app: DemoApp | None = None
    try:
        app = DemoApp(scenario, host=host, port=port, paced=True, loop=loop, prediction=prediction)
        print(f"ellipsafe demo ({scenario}) at {app.url}  (Ctrl+C to stop)", flush=True)
        app.play()
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        if app is not None:
            app.stop()
