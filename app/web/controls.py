"""The actions of the demo's control panel (:class:`app.web.gui.Actions`): run controls,
planner and sensor options, the view toggles and the scenario switch. Each is thread-safe; an
option takes effect at the next replan (:meth:`Simulation.set_options`)."""

from __future__ import annotations

import dataclasses
from typing import Any

from app.web.labels import SPEED_RANGE
from app.web.session import load
from app.web.status import sensor_text
from app.web.view import DemoView
from planner import RunOptions, list_scenarios
from planner.agents.noise import takes_set


class DemoControls(DemoView):
    """What the control panel asks of the app (see the module docstring)."""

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
            # a mode that plans against one predicted motion takes the point prediction with it
            # (as the chance modes take candidate 2); the prediction comes back if it is refused
            before = sim.options
            to_point = sim.prediction_kind == "set" and not takes_set(
                settings["mode"], sim.scenario.agents.kind
            )
            try:
                if to_point:
                    sim.set_options(dataclasses.replace(before, prediction="point"))
                sim.set_noise(settings["mode"], settings["sigma"], settings["alpha"])
            except ValueError:
                sim.set_options(before)
                raise
            finally:  # refused or not, the panel shows what is in effect
                self.panel.show(self._panel_values())  # under the lock: never a stale value
            text = sensor_text(sim.noise, self.sigma_unit)
        note = " (it plans against one predicted motion: prediction = point)" if to_point else ""
        self.report(f"sensor: {text}: takes effect at the next replan{note}")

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
            # a number still being typed belongs to the scenario being left: forget it before
            # the (slow) load, or its timer, firing meanwhile, would apply it to the new one
            self.panel.forget_typing()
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
