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

import functools
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

RUN_BUTTONS = ("Play", "Pause", "Step", "Reset")
CANDIDATES = {"1 (3.14)": 1, "2 (3.16)": 2}
FORMULATIONS = {"QPS": "qps", "QP": "qp"}  # NLP does not keep up in real time: offline only
S_A_RANGE = (0.1, 10.0)
K_MSI_RANGE = (0.1, 500.0)  # SafetyParams needs k_msi > 0
SPEED_RANGE = (0.1, 2.0)
#: Noise handling in the browser: exact sensing, or a mode of planner.noise.MODES.
NOISE_MODES = {
    "off (exact sensing)": None,
    "none: raw estimate (4.1)": "none",
    "kf: Kalman filter (6.1)": "kf",
    "chance constraints (6.5)": "chance",
    "kf + chance constraints": "kf_chance",
}
SIGMA_RANGE = (0.0, 0.05)  # m for human agents, rad for a master robot's joints
DEFAULT_SIGMA = 0.005  # the slider's start when the scenario has no [noise] sigma
ALPHA_RANGE = (0.001, 0.5)
PLOT_PANEL_WIDTH = 400  # px
CONTROL_PANEL_WIDTH = 340  # px
REVERT_DELAY_S = 1.0  # a refused slider value goes back to the value in effect after this pause
#: A typed number (S_a, k_msi, α) takes effect once it has not changed for this long: browsers
#: send every keystroke, and "99" must not apply S_a = 9 on the way to being refused.
SETTLE_S = 0.6


def number_text(value: float) -> str:
    """A number as a text field shows it (shortest form that reads back the same)."""
    return repr(float(value)).removesuffix(".0")


def parse_number(value: Any) -> float | None:
    """A typed number: a float or int, or text that reads as one ("0.8", " 1e-3 "); else None."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int | float):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value.strip())
        except ValueError:
            return None
    return None


class Actions(Protocol):
    """What the panel asks of the app (all thread-safe)."""

    def select_scenario(self, name: str) -> None: ...
    def play(self) -> None: ...
    def pause(self) -> None: ...
    def step_once(self) -> None: ...
    def reset(self) -> None: ...
    def set_speed(self, speed: float) -> None: ...
    def set_loop(self, loop: bool) -> None: ...
    def resume_script(self) -> None: ...
    def set_candidate(self, candidate: int) -> None: ...
    def set_formulation(self, formulation: str) -> None: ...
    def set_prediction(self, prediction: str) -> None: ...
    def set_S_a(self, value: float) -> None: ...
    def set_k_msi(self, value: float) -> None: ...
    def set_noise_mode(self, mode: str | None) -> None: ...
    def set_noise_sigma(self, value: float) -> None: ...
    def set_alpha(self, value: float) -> None: ...
    def set_show_ellipsoids(self, visible: bool) -> None: ...
    def set_show_contours(self, visible: bool) -> None: ...
    def report(self, message: str, *, error: bool = False) -> None: ...


@dataclass(frozen=True)
class PanelValues:
    """Values the panel shows for a scenario (its defaults, or the options in effect)."""

    scenario: str
    candidate: int
    formulation: str
    S_a: float
    k_msi: float
    noise_mode: str | None = None
    sigma: float = DEFAULT_SIGMA
    alpha: float = 0.05
    sigma_unit: str = "m"  # "rad" when the agent is a master robot (noise on its joints)
    loop: bool = False
    prediction: str = "point"


HEADING = (
    "#### ellipsafe: a robot arm that plans around people\n"
    "The robot replans its motion online so that no ellipsoid of a person (or of another robot) "
    "comes too close to the ellipsoid coordinates of its links (C.-S. Tsai, 2014). Drag a "
    "hand's handle into its way and watch it detour, brake or evade."
)

#: The scene's colours and the plots, in the View folder: (swatch, colour, text) rows.
LEGEND_ROWS = (
    ("&#11044;", "rgb(40,170,60)", "link ellipsoid coordinate r<sub>e</sub>&sup2; = 1"),
    ("&#9711;", "rgb(150,95,40)", "its contour r<sub>e</sub>&sup2; = 2 (Fig. 3.2) ..."),
    ("&#9711;", "rgb(210,40,40)", "... and r<sub>e</sub>&sup2; = 4"),
    ("&#11044;", "rgb(60,190,60)", "an agent (a body part, a master's link), safe ..."),
    ("&#11044;", "rgb(235,190,50)", "... its safety index halfway to S<sub>a</sub> ..."),
    ("&#11044;", "rgb(235,40,50)", "... at S<sub>a</sub> or above"),
    ("&#9632;", "rgb(140,90,215)", "the master robot (robot&ndash;robot scenarios)"),
    ("&#9644;", "rgb(230,120,0)", "planned end-effector path over the horizon"),
    ("&#9644;", "rgb(90,90,90)", "the end-effector's recent path"),
    ("&#9679;", "rgb(20,90,230)", "the sensor's noisy agent centres (Sensor noise on)"),
    ("&#9679;", "rgb(220,40,40)", "Start and ..."),
    ("&#9679;", "rgb(40,170,60)", "... Goal of the end-effector"),
)
LEGEND_NOTES = (
    "SI candidate 1 (3.14) adds k<sub>dsi</sub>&middot;DSI and k<sub>msi</sub>&middot;MSI, "
    "candidate 2 (3.16) takes the larger. QP keeps every safety row (4.37), QPS the selected "
    "ones (4.6); NLP is offline only (<code>ellipsafe run --formulation nlp</code>). Sensor: "
    "measurement noise on the agents (a master: its joints) every T<sub>c</sub> steps and how "
    "the planner handles it (Chapter 6); the chance modes use candidate 2. Plots: the broad "
    "blue band is the SI, the dashed line S<sub>a</sub>."
)


def legend_html() -> str:
    """The legend as HTML (coloured swatches, then the notes on the controls and plots)."""
    rows = "".join(
        f'<div><span style="color: {color}">{mark}</span> {text}</div>'
        for mark, color, text in LEGEND_ROWS
    )
    style = "font-size: 0.8em; line-height: 1.45; padding: 0 0.75em 0.5em 0.75em"
    return f'<div style="{style}">{rows}<div style="margin-top: 0.4em">{LEGEND_NOTES}</div></div>'


#: The Prediction dropdown: what the plans are verified against (RunOptions.prediction).
PREDICTIONS = {"one motion (thesis)": "point", "every bounded motion": "set"}


def prediction_label(prediction: str) -> str:
    return next(k for k, v in PREDICTIONS.items() if v == prediction)


def candidate_label(candidate: int) -> str:
    return next(k for k, v in CANDIDATES.items() if v == candidate)


def formulation_label(formulation: str) -> str:
    return next(k for k, v in FORMULATIONS.items() if v == formulation)


def noise_label(mode: str | None) -> str:
    return next(k for k, v in NOISE_MODES.items() if v == mode)


class ControlPanel:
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
        self.gui = gui
        self.actions = actions
        self._sync = threading.local()  # this thread is showing values (set_value)
        self.revert_delay_s = REVERT_DELAY_S
        self.settle_s = SETTLE_S
        self._typed: dict[str, int] = {}  # per typed number: the generation of its last value
        self._typed_lock = threading.Lock()
        self._accepted = {**self._accepted_of(values), "speed": 1.0}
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

    # -- construction -------------------------------------------------------------------------

    def _guard(self, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        """Callbacks never raise into viser: errors are reported in the panel."""

        @functools.wraps(fn)
        def wrapped(event: Any) -> None:
            if getattr(self._sync, "on", False):
                return  # a value the app shows, not a user's
            try:
                fn(event)
            except Exception as exc:  # report, keep serving
                self.actions.report(f"{fn.__name__}: {type(exc).__name__}: {exc}", error=True)

        return wrapped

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
            # a number still being typed belongs to the scenario being left: forget it before
            # the (slow) load, or its timer, firing meanwhile, would apply it to the new one
            self.forget_typing()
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

    @staticmethod
    def _accepted_of(values: PanelValues) -> dict[str, float]:
        """The numbers in effect, shown again when a typed value is refused."""
        return {
            "S_a": values.S_a,
            "k_msi": values.k_msi,
            "sigma": values.sigma,
            "alpha": values.alpha,
        }

    def _number(
        self,
        key: str,
        bounds: tuple[float, float],
        apply: Callable[[float], None],
        *,
        typed: bool = False,
    ) -> Callable[[Any], None]:
        """The callback of a number control: a value within ``bounds`` is applied, any other
        (NaN included) refused with a message and the value in effect shown again.

        ``typed`` (a number field): the value is decided on only once it has settled (no newer
        value for ``settle_s``), so the prefixes a browser sends while a number is typed never
        take effect. Sliders decide at once (every value they send is one the user chose).
        """
        handle = getattr(self, key)

        def decide(value: Any) -> None:
            lo, hi = bounds
            number = parse_number(value)
            if number is not None and lo <= number <= hi:  # NaN fails both comparisons
                apply(number)
                self._accepted[key] = number
                return
            kept = self._accepted[key]
            shown = value.strip() if isinstance(value, str) else repr(value)
            self.actions.report(
                f"{key} = {shown or '(empty)'} refused: it must be a number within "
                f"[{lo:g}, {hi:g}]; keeping {kept:g}.",
                error=True,
            )
            if typed:  # the typing has ended: show the value in effect now
                self.set_value(handle, number_text(kept))
            else:
                self._revert_later(handle, value, key)

        def on_number(_: Any) -> None:
            value = handle.value
            if not typed or self.settle_s <= 0:
                decide(value)
                return
            with self._typed_lock:
                generation = self._typed[key] = self._typed.get(key, 0) + 1

            def settled() -> None:
                with self._typed_lock:
                    if self._typed.get(key) != generation:
                        return  # a newer value (or a scenario's) came meanwhile
                try:
                    decide(value)
                except Exception as exc:  # a timer thread: report, never raise
                    self.actions.report(f"set_{key}: {type(exc).__name__}: {exc}", error=True)

            timer = threading.Timer(self.settle_s, settled)
            timer.daemon = True
            timer.start()

        on_number.__name__ = f"set_{key}"
        return on_number

    def _revert_later(self, handle: Any, refused: Any, key: str) -> None:
        """Show the value in effect again, unless a newer value arrives first.

        Browsers send every keystroke ("0", "0.", "0.5"), so an out-of-range prefix of a valid
        number must not be overwritten while it is being typed.
        """

        def same(a: Any, b: Any) -> bool:  # NaN is refused too, and NaN != NaN
            return a == b or (isinstance(a, float) and isinstance(b, float) and a != a and b != b)

        def revert() -> None:
            if same(handle.value, refused):
                self.set_value(handle, self._accepted[key])

        if self.revert_delay_s <= 0:
            revert()
            return
        timer = threading.Timer(self.revert_delay_s, revert)
        timer.daemon = True
        timer.start()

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

    def set_value(self, handle: Any, value: Any) -> None:
        """Show a value without firing the control's action."""
        self._sync.on = True  # viser runs the callbacks at once, in this thread
        try:
            handle.value = value
        finally:
            self._sync.on = False

    def forget_typing(self) -> None:
        """Drop every typed number that has not settled yet (its timer then does nothing)."""
        with self._typed_lock:
            for key in self._typed:
                self._typed[key] += 1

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
