"""A scenario as the demo runs it: its agents wrapped so they can be dragged, within a person's
motion bounds, and a simulation whose sensor noise can be switched on and off."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from app.web.labels import DEFAULT_SIGMA, SIGMA_RANGE
from planner import RunOptions, Scenario, Simulation, evaluate, load_scenario
from planner.agents.interaction import InteractiveAgents
from planner.agents.noise import NoisySimulation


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
class Loaded:
    """A scenario ready to run: the wrapped scenario, its interactive agents, its simulation."""

    scenario: Scenario
    agents: InteractiveAgents
    sim: NoisySimulation


def load(name: str, options: RunOptions | None = None) -> Loaded:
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
    # planner's AgentModel protocol declares its attributes settable, InteractiveAgents has them
    # read-only (properties of the wrapped model): a planner typing issue, not a runtime one
    scenario = dataclasses.replace(base, agents=agents)  # type: ignore[arg-type]
    sim = NoisySimulation(
        scenario,
        options or RunOptions(stop_at_goal=False),
        mode=None,
        sigma=min(base.noise_sigma or DEFAULT_SIGMA, SIGMA_RANGE[1]),  # what the slider shows
    )
    return Loaded(scenario, agents, sim)


@dataclasses.dataclass(frozen=True)
class Snap:
    """The agents of one drawing frame: centres, matrices, velocities."""

    centers: np.ndarray
    matrices: np.ndarray
    velocities: np.ndarray


def agent_si(sim: Simulation, q: np.ndarray, qd: np.ndarray, snap: Any) -> np.ndarray:
    """SI term of every agent (its worst link pair) on ground truth, (N_o,)."""
    robot = sim.robot
    state = robot.link_state(q, qd)
    terms = evaluate(robot, state, snap.centers, snap.matrices, snap.velocities, sim.config.safety)
    p = sim.config.safety
    dsi, msi = p.k_dsi * np.asarray(terms.dsi), p.k_msi * np.asarray(terms.msi)  # (N_e, N_o)
    pair = dsi + msi if p.candidate == 1 else np.maximum(dsi, msi)  # (3.14) / (3.16)
    return pair.max(axis=0)
