"""The browser demo (``ellipsafe serve``): one shared simulation, drawn live with viser.

Threads:

* the **control loop** runs the receding horizon paced to real time: a control step every
  Δt / speed of wall-clock time, a replan every T_c steps (inside
  :meth:`~planner.simulation.Simulation.step`). It keeps its clock: a late step is run at once
  and the schedule is not shifted (only a backlog beyond ``MAX_LAG`` is dropped), and a replan
  (with the agents' prediction before it) longer than its budget T_c·Δt is counted as an
  overrun;
* the **drawing loop** moves the scene about 30 times a second and sends the plots and the status
  about 10 times a second, each batch inside ``server.atomic()``; nodes are created once per
  scenario and only their properties change;
* viser's thread pool runs the GUI and drag callbacks.

Every connected browser sees the same simulation, the same controls and the same scene (a new
browser receives the current state). A toggle takes effect at the next replan
(:meth:`Simulation.set_options`). An exception in a callback or in the planner is reported in the
panel and never ends a loop. The parts of :class:`DemoApp` are described in :mod:`app.web.state`.
"""

from __future__ import annotations

import signal
import threading
import time
from typing import Any

import viser

from app.web import page
from app.web.controls import DemoControls
from app.web.gui import ControlPanel
from planner import list_scenarios

DEFAULT_SCENARIO = "two_link_hrc"
SCENE_HZ = 30.0
PLOT_EVERY = 3  # drawing frames per plot/status update (about 10 Hz)
MAX_LAG = 0.25  # s: a backlog longer than this is dropped instead of caught up


class DemoApp(DemoControls):
    """The browser demo: a viser server, the shared simulation and the threads that run it.

    Args:
        scenario: scenario to start with.
        host, port: where to serve (port 0: any free port).
        paced: start the control and drawing threads (tests leave them off and call
            :meth:`tick`, :meth:`advance` and :meth:`draw` themselves).
        verbose: let viser print its banner.
        loop: start the run again after the goal (the Loop checkbox).
        prediction: ``RunOptions.prediction`` to start with ("point" or "set"; None: the
            simulation's default, the set).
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
        prediction: str | None = None,
    ) -> None:
        super().__init__(scenario, paced=paced, loop=loop, prediction=prediction)
        self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self.server.scene.set_up_direction("+z")
        # no shadow maps and no HDRI environment lighting: in a software-rendered page (no GPU)
        # the Panda and UR5 of panda_ur5_rrc drew 0.33 frames/s with viser's defaults, 0.97
        # without shadows and 3.3 without either; two_link_hrc 23 -> 51 (docs/decisions.md)
        self.server.scene.configure_default_lights(cast_shadow=False)
        self.server.scene.configure_environment_map(None)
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

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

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


def serve(
    scenario: str = DEFAULT_SCENARIO,
    *,
    host: str = "127.0.0.1",
    port: int = 8080,
    loop: bool = True,
    prediction: str | None = None,
) -> None:
    """Run the demo until interrupted (``ellipsafe serve``); SIGTERM stops it cleanly too.

    SIGTERM and Ctrl+C only set a flag that the main loop waits on: raised as an exception
    inside the start-up they could land in a library that swallows it (trimesh, loading the
    robot's meshes, catches BaseException) and end the process with a traceback instead.
    """
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:  # docker stop (PID 1), kill, Ctrl+C
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    app: DemoApp | None = None
    try:
        app = DemoApp(scenario, host=host, port=port, paced=True, loop=loop, prediction=prediction)
        if stop.is_set():  # stopped while starting
            return
        print(f"ellipsafe demo ({scenario}) at {app.url}  (Ctrl+C to stop)", flush=True)
        app.play()
        while not stop.wait(1.0):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if app is not None:
            app.stop()
