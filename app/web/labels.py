"""The words and numbers of the demo's control panel: ranges, the dropdowns' labels, the heading,
the legend of the scene's colours, and the values a scenario starts with."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from planner.simulation import DEFAULT_PREDICTION

RUN_BUTTONS = ("Play", "Pause", "Step", "Reset")
CANDIDATES = {"1 (3.14)": 1, "2 (3.16)": 2}
FORMULATIONS = {"QPS": "qps", "QP": "qp"}  # NLP does not keep up in real time: offline only
S_A_RANGE = (0.1, 10.0)
K_MSI_RANGE = (0.1, 500.0)  # SafetyParams needs k_msi > 0
SPEED_RANGE = (0.1, 2.0)
#: Noise handling in the browser: exact sensing, or a mode of planner.agents.noise.MODES.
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
    prediction: str = DEFAULT_PREDICTION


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
