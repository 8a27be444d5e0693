"""Scenario files (``static_scenarios/<name>.toml``): loading and validation.

A scenario fixes everything a run needs (sections 2.3.4, 5.2 and 5.3): the robot, the control
period Δt, the sensor period T_c, the horizon N, the optimisation parameters of Tables 5.1/5.3, the
start and goal (task-space pose and the joint configuration found offline by IK, which the loader
checks by forward kinematics but never recomputes), the agents' true motion and optional noise.

File layout (every number finite; see the four shipped files for complete examples)::

    name, description, robot (a name in robots/ or a spec path, relative to the scenario's folder),
    dt, Tc (≤ N), N, max_steps
    [params]   k_dsi, k_msi, S_a, k_p_factor, k_po, k_pns, k_u, epsilon, candidate (1 | 2)
               (k_p = k_p_factor · N / k_po; further numeric keys are passed through);
               optional lookahead_steps (integer ≥ 0, default 0: the soft look-ahead rows of
               planner.optimization.decision) and jerk_limit (rad/s³, default 1500)
    [start], [goal]   position (m), q (n; optional: without it, the pose's IK solution within
                      the joint limits), optional normal and sliding (3-D robots, unit axes)
    [noise]    optional: sigma (m, default 0) and further numeric keys
    [agents]   kind = "human": model = "ellipsoids" ([[agents.ellipsoids]] name, radii, angle or
                   rpy, center or keyframes [[t, x, ...], ...]) or model = "skeleton"
                   ([agents.skeleton] pelvis, facing and the segment lengths; [agents.keyframes]
                   time and the joint angles; [[agents.ellipsoids]] name, bone, at, radii);
                   optional [agents.groups] name = [ellipsoid names]
               kind = "robot": robot, base_position, base_yaw, waypoints, q_start, max_speed,
                   ramp_time, dwell, optional start_time and cycles

Every problem raises :class:`SpecError` with one sentence naming the file and the key.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner.agents.prediction_set import MotionBounds
from planner.agents.world import AgentModel
from planner.exceptions import SpecError
from planner.model.ik import solve_ik
from planner.model.robot import Robot, load_robot
from planner.scenario.agent_specs import _agent_bounds, _agents
from planner.scenario.paths import SCENARIOS_DIR
from planner.scenario.reader import (
    _REQUIRED_PARAMS,
    DT_RANGE,
    MAX_SIGMA,
    MAX_STEPS_LIMIT,
    N_RANGE,
    PARAM_RANGES,
    POSE_TOL,
    _Reader,
    _robot_ref,
    _unit,
)
from planner.scenario.tomlio import read_toml


#: Tolerance of the stored configurations: ‖x_e(q) − position‖ and ‖axis(q) − axis‖.
@dataclass(frozen=True)
class Scenario:
    """A validated scenario.

    Attributes:
        name: scenario name.
        description: one-paragraph description.
        path: the file it was loaded from.
        robot: the (slave) robot model.
        dt: controller sampling time Δt (s).
        Tc: sensor period in control steps T_c (section 4.2).
        N: planning horizon (steps).
        max_steps: run length limit (steps).
        params: k_dsi, k_msi, S_a, k_p (derived, = k_p_factor·N/k_po), k_p_factor, k_po, k_pns,
            k_u, epsilon and any further numeric keys of [params] (Tables 5.1, 5.3).
        candidate: overall safety index, 1 (3.14) or 2 (3.16).
        q_start, q_goal: joint configurations, (n,).
        start_pos, goal_pos: end-effector positions x_s, x_g, (m,).
        start_normal, start_sliding, goal_normal, goal_sliding: unit normal (x) and sliding (y)
            axes of ``ee_link`` at start and goal, (m,) (the planar robot: in-plane axes).
        agents: the agents' true motion.
        noise_sigma: measurement noise standard deviation (m), 0 = none.
        noise: every numeric entry of [noise] (``sigma`` included).
        agent_bounds: declared bounds on the agents' motion (the prediction set): a person's
            ``max_speed`` / ``max_acceleration`` of [agents] (per ellipsoid in
            [[agents.ellipsoids]]; defaults :data:`planner.agents.prediction_set.PERSON_MAX_SPEED`
            and ``PERSON_MAX_ACCELERATION``), a master robot's own joint limits.
    """

    name: str
    description: str
    path: Path
    robot: Robot
    dt: float
    Tc: int
    N: int
    max_steps: int
    params: dict[str, float]
    candidate: int
    q_start: np.ndarray
    q_goal: np.ndarray
    start_pos: np.ndarray
    start_normal: np.ndarray
    start_sliding: np.ndarray
    goal_pos: np.ndarray
    goal_normal: np.ndarray
    goal_sliding: np.ndarray
    agents: AgentModel
    noise_sigma: float
    noise: dict[str, float]
    agent_bounds: MotionBounds


def list_scenarios() -> list[str]:
    """Names of the scenario files in ``static_scenarios/``."""
    return sorted(p.stem for p in SCENARIOS_DIR.glob("*.toml"))


def _pose(
    reader: _Reader, data: dict, which: str, robot: Robot
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """[start] / [goal]: position, q (checked by FK) and the normal/sliding axes."""
    m, n = robot.task_dim, robot.n
    table = reader.table(data, which)
    pre = f"{which}."
    reader.check_keys(table, pre, {"position", "q", "normal", "sliding"})
    pos = reader.array(table, "position", pre, shape=(m,))
    q = (
        reader.array(table, "q", pre, shape=(n,))
        if "q" in table
        else _solved_q(reader, table, pre, robot, pos)
    )
    outside = (q < robot.q_lower) | (q > robot.q_upper)
    if np.any(outside):
        joints = ", ".join(robot.chain.joint_names[j] for j in np.flatnonzero(outside))
        raise reader.fail(pre + "q", f"outside the joint limits of {robot.name} ({joints})")
    ee = robot.end_effector(q)
    err = float(np.linalg.norm(ee.pos - pos))
    if err > POSE_TOL:
        raise reader.fail(
            pre + "q",
            f"does not reproduce {which}.position (FK error {err:.3g} m > {POSE_TOL:g} m): "
            f"unreachable {which} or stale q (rerun scripts/make_scenarios.py)",
        )
    axes_fk = ee.rotation[:, :2]  # normal (x) and sliding (y) axes of ee_link, (3, 2)
    axes = []
    for k, key in enumerate(("normal", "sliding")):
        fk = axes_fk[:m, k] / np.linalg.norm(axes_fk[:m, k])
        if key not in table:
            axes.append(fk)
            continue
        if m != 3:
            raise reader.fail(pre + key, "orientation axes are only used by 3-D robots")
        v = _unit(reader, reader.array(table, key, pre, shape=(m,)), pre + key)
        err = float(np.linalg.norm(v - fk))
        if err > POSE_TOL:
            raise reader.fail(
                pre + "q",
                f"does not reproduce {which}.{key} (error {err:.3g} > {POSE_TOL:g}): unreachable "
                f"{which} orientation or stale q (rerun scripts/make_scenarios.py)",
            )
        axes.append(v)
    return pos, q, axes[0], axes[1]


def _solved_q(reader: _Reader, table: dict, pre: str, robot: Robot, pos: np.ndarray) -> np.ndarray:
    """A [start] / [goal] without ``q``: the pose's IK solution within the joint limits
    (:func:`planner.model.ik.solve_ik`, seed 0, so the same file always gives the same q; the
    one farthest from the limits), for a scenario written by hand for a newly fitted arm."""
    axes: dict[str, np.ndarray | None] = {"normal": None, "sliding": None}
    for key in axes:
        if key in table:
            if robot.task_dim != 3:
                raise reader.fail(pre + key, "orientation axes are only used by 3-D robots")
            v = reader.array(table, key, pre, shape=(robot.task_dim,))
            axes[key] = _unit(reader, v, pre + key)
    try:
        return solve_ik(robot, pos, normal=axes["normal"], sliding=axes["sliding"]).q
    except SpecError as exc:
        raise reader.fail(
            pre + "q", f"not given, and no IK solution within the limits: {exc}"
        ) from None


def _params(reader: _Reader, data: dict, N: int) -> tuple[dict[str, float], int]:
    table = reader.table(data, "params")
    reader.check_keys(table, "params.", {*PARAM_RANGES, "candidate", "lookahead_steps"})
    params: dict[str, float] = {}
    for key in table:
        if key in ("candidate", "lookahead_steps"):
            continue
        params[key] = reader.number(table, key, "params.", within=PARAM_RANGES[key])
    for key in _REQUIRED_PARAMS:
        if key not in params:
            raise reader.fail("params." + key, "missing key")
    candidate = reader.integer(table, "candidate", "params.")
    if candidate not in (1, 2):
        raise reader.fail("params.candidate", f"must be 1 (3.14) or 2 (3.16), got {candidate}")
    params["k_p"] = params["k_p_factor"] * N / params["k_po"]
    # steps past the horizon checked by the soft look-ahead rows (planner.optimization.decision); 0:
    # none
    params["lookahead_steps"] = reader.integer(
        table, "lookahead_steps", "params.", default=0, positive=False, maximum=MAX_STEPS_LIMIT
    )
    if params["lookahead_steps"] < 0:
        raise reader.fail("params.lookahead_steps", "must be 0 (off) or a positive integer")
    return params, candidate


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load and validate a scenario by name (``static_scenarios/<name>.toml``) or path.

    Raises:
        SpecError: unknown scenario, unreadable or non-UTF-8 file, TOML syntax error, missing
            key, wrong type, non-finite or out-of-range number (T_c > N included), unknown robot,
            start/goal outside the joint limits or not reproduced by the stored q, malformed
            agents; the message names the file and key.
    """
    path = Path(name_or_path)
    if path.suffix != ".toml":  # a shipped scenario's name first, then a file of that path
        shipped = SCENARIOS_DIR / f"{name_or_path}.toml"
        if shipped.exists():
            path = shipped
        elif path.is_dir():
            raise SpecError(f"{path}: is a folder, not a scenario file (.toml)")
        elif not path.is_file():
            known = list_scenarios()
            raise SpecError(
                f"unknown scenario {str(name_or_path)!r}; known scenarios: {', '.join(known)}"
                if known
                else f"unknown scenario {str(name_or_path)!r}; {SCENARIOS_DIR} holds no "
                "scenario (.toml): check ELLIPSAFE_ROOT"
            )
    elif path.is_dir():
        raise SpecError(f"{path}: is a folder, not a scenario file (.toml)")
    data = read_toml(path, "scenario file")
    reader = _Reader(path)
    reader.check_keys(
        data,
        "",
        {
            "name",
            "description",
            "robot",
            "dt",
            "Tc",
            "N",
            "max_steps",
            "params",
            "start",
            "goal",
            "noise",
            "agents",
        },
    )
    name = reader.string(data, "name")
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name):  # names output folders
        raise reader.fail("name", "must be letters, digits, '_', '-' or '.', not starting with '.'")
    description = reader.string(data, "description", default="")
    try:
        robot = load_robot(_robot_ref(reader, reader.string(data, "robot")))
    except SpecError as exc:
        raise reader.fail("robot", str(exc)) from None
    dt = reader.number(data, "dt", within=DT_RANGE)
    N = reader.integer(data, "N")
    if not N_RANGE[0] <= N <= N_RANGE[1]:
        raise reader.fail("N", f"must be within [{N_RANGE[0]}, {N_RANGE[1]}], got {N}")
    Tc = reader.integer(data, "Tc")
    if Tc > N:
        raise reader.fail("Tc", f"must not exceed the horizon N = {N} (got {Tc})")
    max_steps = reader.integer(data, "max_steps", maximum=MAX_STEPS_LIMIT)
    params, candidate = _params(reader, data, N)
    start_pos, q_start, start_normal, start_sliding = _pose(reader, data, "start", robot)
    goal_pos, q_goal, goal_normal, goal_sliding = _pose(reader, data, "goal", robot)
    noise_table = reader.table(data, "noise", default={})
    reader.check_keys(noise_table, "noise.", {"sigma"})
    noise = {
        k: reader.number(noise_table, k, "noise.", within=(0.0, MAX_SIGMA)) for k in noise_table
    }
    noise.setdefault("sigma", 0.0)
    agents = _agents(reader, data, robot, dt)
    agent_bounds = _agent_bounds(reader, data, agents)
    return Scenario(
        name=name,
        description=description,
        path=path,
        robot=robot,
        dt=dt,
        Tc=Tc,
        N=N,
        max_steps=max_steps,
        params=params,
        candidate=candidate,
        q_start=q_start,
        q_goal=q_goal,
        start_pos=start_pos,
        start_normal=start_normal,
        start_sliding=start_sliding,
        goal_pos=goal_pos,
        goal_normal=goal_normal,
        goal_sliding=goal_sliding,
        agents=agents,
        noise_sigma=noise["sigma"],
        noise=noise,
        agent_bounds=agent_bounds,
    )
