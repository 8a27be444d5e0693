"""What the parts of the browser demo share: the loaded scenario and its simulation, the locks,
the counters of the status panel and the message line.

:class:`~app.web.server.DemoApp` is built in layers, each adding one concern to the one below:
:class:`DemoState` (this module), :class:`~app.web.stepping.DemoStepping` (the control step,
the loop, the drags), :class:`~app.web.view.DemoView` (scene, plots, status),
:class:`~app.web.controls.DemoControls` (the panel's actions) and ``DemoApp`` (the server and
its threads). ``state_lock`` guards the simulation and its options, ``view_lock`` the scene
nodes (always taken in that order).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque

import numpy as np
import viser

from app.web.gui import ControlPanel
from app.web.labels import PanelValues
from app.web.live_plots import LivePlots
from app.web.scene import SceneView
from app.web.scene_nodes import TRACE_POINTS
from app.web.session import load
from planner import RunOptions, Scenario
from planner.agents.interaction import InteractiveAgents
from planner.agents.noise import NoisySimulation

MESSAGE_S = 12.0  # s a message stays in the panel


class DemoState:
    """The shared state of the demo (see the module docstring).

    Args:
        scenario: scenario to start with.
        paced: the control and drawing threads run (tests leave them off).
        loop: start the run again after the goal.
        prediction: ``RunOptions.prediction`` to start with.
    """

    server: viser.ViserServer
    panel: ControlPanel
    scene: SceneView
    plots: LivePlots

    def __init__(self, scenario: str, *, paced: bool, loop: bool, prediction: str | None) -> None:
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
            prediction=self.sim.prediction_kind,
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
