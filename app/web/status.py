"""The status panel of the demo as markdown (from the numbers of :meth:`DemoApp.status`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from planner.agents.noise import CHANCE_MODES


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
        loop = "; a loop restart is a reset" if s.get("loop") else ""
        until = f"*Resume script* or reset{loop}"
        lines += ["", f"**{doing.capitalize()}**: {what} (script suspended until {until})"]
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
