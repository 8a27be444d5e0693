"""The control panel of the browser demo: GUI handles wired to the app's actions.

Every control does something (no placeholders). Each callback is guarded: an exception is
reported in the panel's message line and never reaches viser's thread pool. Numbers outside their
range are refused with a message, and the field goes back to the value in effect once typing
pauses.

The control panel (docked right) opens with a heading and the scenario's description, then the
folders *Simulation* (scenario, run controls, loop, speed, resume script), *Planner* (SI
candidate, formulation, S_a, k_msi), *Sensor* (noise handling, σ, α of the chance constraints;
Chapter 6), *View* (with the legend of the scene's colours) and *Status*; the *Live plots* have a
panel of their own, docked left. Dropdowns carry no hover hint (a hint's tooltip popped up over
the controls after every choice): what they mean is in the legend.
"""

from __future__ import annotations

from typing import Any

from app.web.inputs import Actions, PanelInputs
from app.web.labels import (
    ALPHA_RANGE,
    CANDIDATES,
    CONTROL_PANEL_WIDTH,
    FORMULATIONS,
    HEADING,
    K_MSI_RANGE,
    NOISE_MODES,
    PLOT_PANEL_WIDTH,
    PREDICTIONS,
    RUN_BUTTONS,
    S_A_RANGE,
    SIGMA_RANGE,
    SPEED_RANGE,
    PanelValues,
    candidate_label,
    formulation_label,
    legend_html,
    noise_label,
    number_text,
    prediction_label,
)


class ControlPanel(PanelInputs):
    """GUI handles of the demo (shared by every connected browser).

    Args:
        gui: ``server.gui``.
        actions: the app.
        scenarios: names offered in the scenario dropdown.
        values: initial values.
    """

    def __init__(
        self, gui: Any, actions: Actions, scenarios: list[str], values: PanelValues
    ) -> None:
        super().__init__(gui, actions, values)
        self.heading = gui.add_markdown(HEADING)
        self.description = gui.add_markdown("")
        self._build_simulation(scenarios, values)
        self._build_planner(values)
        self._build_sensor(values)
        self._build_view()
        with gui.add_folder("Status"):
            self.status = gui.add_markdown("starting…")
            self.message = gui.add_markdown("")
        # the live plots get a window of their own, docked on the left of the scene
        self.plot_panel = gui.add_panel()
        self.plot_folder = self.plot_panel.add_tab("Live plots")
        self.plot_panel.dock_left()
        self.plot_panel.set_width(PLOT_PANEL_WIDTH)
        gui.main_panel.dock_right()
        gui.main_panel.set_width(CONTROL_PANEL_WIDTH)

    def _build_simulation(self, scenarios: list[str], values: PanelValues) -> None:
        gui = self.gui
        with gui.add_folder("Simulation"):
            self.scenario = gui.add_dropdown(
                "Scenario", tuple(scenarios), initial_value=values.scenario
            )
            self.run = gui.add_button_group("Run", RUN_BUTTONS)
            self.loop = gui.add_checkbox(
                "Loop",
                values.loop,
                hint="start again 2 s after the goal once the agents' script is over",
            )
            self.speed = gui.add_slider(
                "Speed ×",
                min=SPEED_RANGE[0],
                max=SPEED_RANGE[1],
                step=0.1,
                initial_value=1.0,
                hint="simulated time per wall-clock time (1 = real time)",
            )
            self.resume = gui.add_button(
                "Resume script", hint="dragged agents go back to their scripted motion"
            )

        @self._guard
        def on_scenario(_: Any) -> None:
            self.actions.select_scenario(str(self.scenario.value))

        @self._guard
        def on_run(event: Any) -> None:
            {
                "Play": self.actions.play,
                "Pause": self.actions.pause,
                "Step": self.actions.step_once,
                "Reset": self.actions.reset,
            }[str(event.target.value)]()

        @self._guard
        def on_resume(_: Any) -> None:
            self.actions.resume_script()

        @self._guard
        def on_loop(_: Any) -> None:
            self.actions.set_loop(bool(self.loop.value))

        self.scenario.on_update(on_scenario)
        self.run.on_click(on_run)
        self.loop.on_update(on_loop)
        self.speed.on_update(
            self._guard(self._number("speed", SPEED_RANGE, self.actions.set_speed))
        )
        self.resume.on_click(on_resume)

    def _build_planner(self, values: PanelValues) -> None:
        gui = self.gui
        with gui.add_folder("Planner"):
            self.candidate = gui.add_dropdown(
                "SI candidate",
                tuple(CANDIDATES),
                initial_value=candidate_label(values.candidate),
            )
            self.formulation = gui.add_dropdown(
                "Formulation",
                tuple(FORMULATIONS),
                initial_value=formulation_label(values.formulation),
            )
            self.prediction = gui.add_dropdown(
                "Prediction",
                tuple(PREDICTIONS),
                initial_value=prediction_label(values.prediction),
            )
            # typed numbers are text fields, read here: a browser's number field clamps a value
            # on leaving it (the clamp was applied instead of refused), drops an "e" (1e2 → 12)
            # and sends nothing for text it cannot read (the field stayed blank)
            self.S_a = gui.add_text(
                "S_a",
                number_text(values.S_a),
                hint=f"acceptable safety index, {S_A_RANGE[0]:g} … {S_A_RANGE[1]:g}",
            )
            self.k_msi = gui.add_text(
                "k_msi",
                number_text(values.k_msi),
                hint=f"weight of the MSI (3.15), {K_MSI_RANGE[0]:g} … {K_MSI_RANGE[1]:g}",
            )

        @self._guard
        def on_candidate(_: Any) -> None:
            self.actions.set_candidate(CANDIDATES[str(self.candidate.value)])

        @self._guard
        def on_formulation(_: Any) -> None:
            self.actions.set_formulation(FORMULATIONS[str(self.formulation.value)])

        @self._guard
        def on_prediction(_: Any) -> None:
            label = str(self.prediction.value)
            if label not in PREDICTIONS:
                raise ValueError(f"unknown prediction {label!r}")
            self.actions.set_prediction(PREDICTIONS[label])

        self.candidate.on_update(on_candidate)
        self.formulation.on_update(on_formulation)
        self.prediction.on_update(on_prediction)
        self.S_a.on_update(
            self._guard(self._number("S_a", S_A_RANGE, self.actions.set_S_a, typed=True))
        )
        self.k_msi.on_update(
            self._guard(self._number("k_msi", K_MSI_RANGE, self.actions.set_k_msi, typed=True))
        )

    def _build_sensor(self, values: PanelValues) -> None:
        gui = self.gui
        with gui.add_folder("Sensor"):
            self._noise_shown = noise_label(values.noise_mode)
            self.noise = gui.add_dropdown(
                "Noise",
                tuple(NOISE_MODES),
                initial_value=self._noise_shown,
            )
            self.sigma = gui.add_slider(
                f"σ ({values.sigma_unit})",
                min=SIGMA_RANGE[0],
                max=SIGMA_RANGE[1],
                step=0.001,
                initial_value=values.sigma,
                hint="standard deviation of the sensor noise per coordinate (6.1b)",
            )
            self.alpha = gui.add_text(
                "α",
                number_text(values.alpha),
                hint=f"risk of the chance constraints (6.5), {ALPHA_RANGE[0]:g} … "
                f"{ALPHA_RANGE[1]:g}",
            )

        @self._guard
        def on_noise(_: Any) -> None:
            label = str(self.noise.value)
            if label not in NOISE_MODES:
                self.set_value(self.noise, self._noise_shown)
                raise ValueError(f"unknown noise handling {label!r}")
            self.actions.set_noise_mode(NOISE_MODES[label])

        self.noise.on_update(on_noise)
        self.sigma.on_update(
            self._guard(self._number("sigma", SIGMA_RANGE, self.actions.set_noise_sigma))
        )
        self.alpha.on_update(
            self._guard(self._number("alpha", ALPHA_RANGE, self.actions.set_alpha, typed=True))
        )

    def _build_view(self) -> None:
        gui = self.gui
        with gui.add_folder("View"):
            self.show_ellipsoids = gui.add_checkbox("Ellipsoid coordinates", True)
            self.show_contours = gui.add_checkbox("Contours r_e² = 2, 4", True)
            self.legend = gui.add_html(legend_html())

        @self._guard
        def on_ellipsoids(_: Any) -> None:
            self.actions.set_show_ellipsoids(bool(self.show_ellipsoids.value))

        @self._guard
        def on_contours(_: Any) -> None:
            self.actions.set_show_contours(bool(self.show_contours.value))

        self.show_ellipsoids.on_update(on_ellipsoids)
        self.show_contours.on_update(on_contours)

    # -- programmatic updates -----------------------------------------------------------------

    def show_scenario(self, name: str, description: str) -> None:
        """The description panel of a scenario (its file's ``description``)."""
        text = " ".join(description.split()) or "(no description)"
        self.description.content = f"**Scenario {name}.** {text}"

    def show(self, values: PanelValues) -> None:
        """Show a scenario's values (after loading it)."""
        self.set_value(self.scenario, values.scenario)
        self.set_value(self.loop, values.loop)
        self.set_value(self.candidate, candidate_label(values.candidate))
        self.set_value(self.formulation, formulation_label(values.formulation))
        self.set_value(self.prediction, prediction_label(values.prediction))
        self.set_value(self.S_a, number_text(values.S_a))
        self.set_value(self.k_msi, number_text(values.k_msi))
        self._noise_shown = noise_label(values.noise_mode)
        self.set_value(self.noise, self._noise_shown)
        self.sigma.label = f"σ ({values.sigma_unit})"
        self.set_value(self.sigma, values.sigma)
        self.set_value(self.alpha, number_text(values.alpha))
        self.forget_typing()  # a value still being typed does not outlive the scenario
        self._accepted = {**self._accepted_of(values), "speed": self._accepted["speed"]}
