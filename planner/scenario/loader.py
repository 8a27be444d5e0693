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
    [start], [goal]   position (m), q (n), optional normal and sliding (3-D robots, unit axes)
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

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from planner.agents.human import (
    SKELETON_DIMENSIONS,
    SKELETON_DOFS,
    BoneEllipsoid,
    FreeEllipsoids,
    HumanAgents,
    Skeleton,
    SkeletonMotion,
)
from planner.agents.master_robot import MasterRobotAgents
from planner.agents.prediction_set import PERSON_MAX_ACCELERATION, PERSON_MAX_SPEED, MotionBounds
from planner.agents.world import AgentModel, Keyframes, rotation_2d, rotation_rpy
from planner.exceptions import SpecError
from planner.model.robot import Robot, load_robot
from planner.scenario.paths import SCENARIOS_DIR
from planner.scenario.tomlio import read_toml

#: Tolerance of the stored configurations: ‖x_e(q) − position‖ and ‖axis(q) − axis‖.
POSE_TOL = 1e-4

_REQUIRED_PARAMS = ("k_dsi", "k_msi", "S_a", "k_p_factor", "k_po", "k_pns", "k_u", "epsilon")
#: Accepted range of every number of [params]: wide around the dissertation's Tables 5.1/5.3,
#: narrow enough that the QP stays solvable (k_dsi = 1e300 or S_a = 1e-300 made every OSQP
#: setup fail and the robot brake at every replan, silently).
PARAM_RANGES: dict[str, tuple[float, float]] = {
    "k_dsi": (1e-3, 1e4),
    "k_msi": (1e-3, 1e4),
    "S_a": (1e-2, 1e2),
    "k_p_factor": (1e-3, 1e4),
    "k_po": (1e-4, 1e2),  # m²
    "k_pns": (0.0, 1e3),
    "k_u": (1e-6, 1e2),
    "k_v": (0.0, 1e3),
    "epsilon": (1e-3, 10.0),
    "jerk_limit": (
        1.0,
        1e6,
    ),  # rad/s³ (optional; planner.optimization.config.PlannerConfig.jerk_limit)
}
#: Ranges of the top-level numbers (dt in s) and counts that keep a load and a run bounded.
DT_RANGE = (1e-4, 1.0)
N_RANGE = (2, 200)  # N = 1 leaves (4.25) without a J_p block: nothing to plan
MAX_STEPS_LIMIT = 1_000_000
MAX_CYCLES = 1000  # master-robot route repetitions (its path is sampled at load)
MAX_WAYPOINTS = 100
#: Largest |value| of any other number in a scenario (m, s, rad, m/s): 1e300 overflowed the
#: safety index to NaN.
MAX_MAGNITUDE = 1e4
#: Largest σ (m, or rad on a master's joints) of a sensor: [noise] sigma, --noise-sigma and
#: NoisySimulation (the browser slider ends at 0.05); 1e300 overflowed the safety index.
MAX_SIGMA = 1.0
#: Declared motion bounds of a person's ellipsoids ([agents] and [[agents.ellipsoids]]) and
#: their accepted ranges: max_speed (m/s), max_acceleration (m/s²).
BOUND_KEYS = ("max_speed", "max_acceleration")
BOUND_RANGES = {"max_speed": (1e-3, 100.0), "max_acceleration": (1e-3, 1e4)}
#: A master robot's declared program limits (rad/s, rad/s²; one number or one per joint),
#: default: its spec's joint limits.
JOINT_BOUND_KEYS = ("max_joint_speed", "max_joint_acceleration")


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


class _Reader:
    """Typed access to a parsed TOML document; every failure names the file and the key."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, key: str, msg: str) -> SpecError:
        return SpecError(f"{self.path}: {key}: {msg}")

    def check_keys(self, table: dict, prefix: str, allowed: set[str]) -> None:
        for key in table:
            if key not in allowed:
                raise self.fail(
                    prefix + key, f"unknown key (expected one of: {', '.join(sorted(allowed))})"
                )

    def get(self, table: dict, key: str, prefix: str, default: Any = ...) -> Any:
        if key not in table:
            if default is ...:
                raise self.fail(prefix + key, "missing key")
            return default
        return table[key]

    def table(self, table: dict, key: str, prefix: str = "", default: Any = ...) -> dict:
        value = self.get(table, key, prefix, default)
        if not isinstance(value, dict):
            raise self.fail(prefix + key, f"must be a table, got {type(value).__name__}")
        return value

    def string(self, table: dict, key: str, prefix: str = "", default: Any = ...) -> str:
        value = self.get(table, key, prefix, default)
        if not isinstance(value, str):
            raise self.fail(prefix + key, f"must be a string, got {type(value).__name__}")
        return value

    def number(
        self,
        table: dict,
        key: str,
        prefix: str = "",
        default: Any = ...,
        *,
        positive: bool = False,
        nonnegative: bool = False,
        within: tuple[float, float] | None = None,
    ) -> float:
        """A finite number (optionally > 0 or ≥ 0) within ``within`` or ±MAX_MAGNITUDE."""
        value = self.get(table, key, prefix, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(prefix + key, f"must be a number, got {type(value).__name__}")
        value = float(value)
        if not math.isfinite(value):
            raise self.fail(prefix + key, f"must be finite, got {value}")
        if positive and value <= 0:
            raise self.fail(prefix + key, f"must be positive, got {value:g}")
        if nonnegative and value < 0:
            raise self.fail(prefix + key, f"must be non-negative, got {value:g}")
        lo, hi = within or (-MAX_MAGNITUDE, MAX_MAGNITUDE)
        if not lo <= value <= hi:
            raise self.fail(prefix + key, f"must be within [{lo:g}, {hi:g}], got {value:g}")
        return value

    def integer(
        self,
        table: dict,
        key: str,
        prefix: str = "",
        default: Any = ...,
        *,
        positive: bool = True,
        maximum: int | None = None,
    ) -> int:
        value = self.get(table, key, prefix, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(prefix + key, f"must be an integer, got {value!r}")
        if positive and value <= 0:
            raise self.fail(prefix + key, f"must be a positive integer, got {value}")
        if maximum is not None and value > maximum:
            raise self.fail(prefix + key, f"must be at most {maximum}, got {value}")
        return value

    def array(
        self, table: dict, key: str, prefix: str = "", default: Any = ..., *, shape: tuple = ()
    ) -> np.ndarray:
        """A (nested) list of finite numbers with the given shape (None = any length)."""
        value = self.get(table, key, prefix, default)

        def flat_ok(v: Any, depth: int) -> bool:
            if depth == 0:
                return isinstance(v, int | float) and not isinstance(v, bool)
            return isinstance(v, list) and all(flat_ok(x, depth - 1) for x in v)

        if not flat_ok(value, len(shape)):
            raise self.fail(prefix + key, f"must be a {len(shape)}-level list of numbers")
        try:
            arr = np.asarray(value, dtype=float)
        except ValueError:
            raise self.fail(prefix + key, "rows must have equal lengths") from None
        if arr.ndim != len(shape) or any(
            s is not None and a != s for a, s in zip(arr.shape, shape, strict=True)
        ):
            want = "×".join("n" if s is None else str(s) for s in shape)
            raise self.fail(prefix + key, f"must have shape {want}, got {list(arr.shape)}")
        if not np.all(np.isfinite(arr)):
            raise self.fail(prefix + key, "must be finite (no nan or inf)")
        if np.any(np.abs(arr) > MAX_MAGNITUDE):
            raise self.fail(prefix + key, f"entries must be within ±{MAX_MAGNITUDE:g}")
        return arr


def _unit(reader: _Reader, v: np.ndarray, key: str) -> np.ndarray:
    norm = float(np.linalg.norm(v))
    if norm < 1e-9:
        raise reader.fail(key, "must be a non-zero vector")
    if abs(norm - 1.0) > POSE_TOL:
        raise reader.fail(key, f"must be a unit vector (norm {norm:.6g})")
    return v / norm


def _robot_ref(reader: _Reader, value: str) -> str | Path:
    """A robot name (``robots/<name>.toml``) or a spec path, relative to the scenario's folder."""
    if not value.endswith(".toml"):
        return value
    path = Path(value)
    return path if path.is_absolute() else reader.path.parent / path


def _pose(
    reader: _Reader, data: dict, which: str, robot: Robot
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """[start] / [goal]: position, q (checked by FK) and the normal/sliding axes."""
    m, n = robot.task_dim, robot.n
    table = reader.table(data, which)
    pre = f"{which}."
    reader.check_keys(table, pre, {"position", "q", "normal", "sliding"})
    pos = reader.array(table, "position", pre, shape=(m,))
    q = reader.array(table, "q", pre, shape=(n,))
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


def _groups(reader: _Reader, agents: dict, names: tuple[str, ...]) -> dict[str, list[int]]:
    table = reader.table(agents, "groups", "agents.", default={})
    groups: dict[str, list[int]] = {}
    for group, members in table.items():
        key = f"agents.groups.{group}"
        if not isinstance(members, list) or not all(isinstance(x, str) for x in members):
            raise reader.fail(key, "must be a list of ellipsoid names")
        unknown = [x for x in members if x not in names]
        if unknown:
            raise reader.fail(key, f"unknown ellipsoid(s) {', '.join(unknown)}")
        groups[group] = [names.index(x) for x in members]
    return groups


def _names(reader: _Reader, items: list, key: str) -> tuple[str, ...]:
    names = tuple(reader.string(e, "name", f"{key}[{k}].") for k, e in enumerate(items))
    dup = sorted({x for x in names if names.count(x) > 1})
    if dup:
        raise reader.fail(key, f"duplicate ellipsoid names {', '.join(dup)}")
    return names


def _ellipsoid_list(reader: _Reader, agents: dict) -> list[dict]:
    items = reader.get(agents, "ellipsoids", "agents.")
    if not isinstance(items, list) or not items or not all(isinstance(e, dict) for e in items):
        raise reader.fail("agents.ellipsoids", "must be a non-empty array of tables")
    return items


def _positive_radii(reader: _Reader, table: dict, pre: str, m: int) -> np.ndarray:
    radii = reader.array(table, "radii", pre, shape=(m,))
    if np.any(radii <= 0):
        raise reader.fail(pre + "radii", f"must be positive, got {radii.tolist()}")
    return radii


def _keyframes(reader: _Reader, times: np.ndarray, values: np.ndarray, key: str) -> Keyframes:
    if np.any(np.diff(times) <= 0):
        raise reader.fail(key, "keyframe times must be strictly increasing")
    return Keyframes(times, values)


def _free_ellipsoids(reader: _Reader, agents: dict, m: int) -> FreeEllipsoids:
    items = _ellipsoid_list(reader, agents)
    names = _names(reader, items, "agents.ellipsoids")
    radii, axes, paths = [], [], []
    for k, e in enumerate(items):
        pre = f"agents.ellipsoids[{k}]."
        reader.check_keys(
            e, pre, {"name", "radii", "angle", "rpy", "center", "keyframes", *BOUND_KEYS}
        )
        radii.append(_positive_radii(reader, e, pre, m))
        if m == 2:
            if "rpy" in e:
                raise reader.fail(pre + "rpy", "planar ellipses take an angle")
            axes.append(rotation_2d(reader.number(e, "angle", pre, 0.0)))
        else:
            if "angle" in e:
                raise reader.fail(pre + "angle", "3-D ellipsoids take rpy = [roll, pitch, yaw]")
            axes.append(rotation_rpy(reader.array(e, "rpy", pre, [0.0, 0.0, 0.0], shape=(3,))))
        if ("center" in e) == ("keyframes" in e):
            raise reader.fail(pre + "center", "give exactly one of center or keyframes")
        if "center" in e:
            center = reader.array(e, "center", pre, shape=(m,))
            paths.append(Keyframes(np.zeros(1), center[None]))
        else:
            kf = reader.array(e, "keyframes", pre, shape=(None, m + 1))
            if len(kf) == 0:
                raise reader.fail(pre + "keyframes", "must list at least one [t, x, ...] row")
            paths.append(_keyframes(reader, kf[:, 0], kf[:, 1:], pre + "keyframes"))
    return FreeEllipsoids(names, np.array(radii), np.array(axes), tuple(paths))


def _skeleton(reader: _Reader, agents: dict) -> SkeletonMotion:
    sk = reader.table(agents, "skeleton", "agents.")
    pre = "agents.skeleton."
    reader.check_keys(sk, pre, {"pelvis", "facing", *SKELETON_DIMENSIONS})
    dims = {k: reader.number(sk, k, pre, positive=True) for k in SKELETON_DIMENSIONS}
    skeleton = Skeleton(
        reader.array(sk, "pelvis", pre, shape=(3,)), reader.number(sk, "facing", pre), dims
    )
    kf = reader.table(agents, "keyframes", "agents.")
    pre = "agents.keyframes."
    reader.check_keys(kf, pre, {"time", *SKELETON_DOFS})
    times = reader.array(kf, "time", pre, shape=(None,))
    if len(times) == 0:
        raise reader.fail(pre + "time", "must list at least one time")
    cols = [
        reader.array(kf, d, pre, [0.0] * len(times), shape=(len(times),)) for d in SKELETON_DOFS
    ]
    keyframes = _keyframes(reader, times, np.stack(cols, axis=1), pre + "time")
    items = _ellipsoid_list(reader, agents)
    _names(reader, items, "agents.ellipsoids")
    ells = []
    for k, e in enumerate(items):
        pre = f"agents.ellipsoids[{k}]."
        reader.check_keys(e, pre, {"name", "bone", "at", "radii", *BOUND_KEYS})
        bone = reader.get(e, "bone", pre)
        if (
            not isinstance(bone, list)
            or len(bone) != 2
            or not all(isinstance(b, str) for b in bone)
        ):
            raise reader.fail(pre + "bone", "must be two joint names [from, to]")
        at = reader.number(e, "at", pre, 0.5)
        if not 0.0 <= at <= 1.0:
            raise reader.fail(pre + "at", f"must be within [0, 1], got {at:g}")
        ells.append(
            BoneEllipsoid(e["name"], (bone[0], bone[1]), at, _positive_radii(reader, e, pre, 3))
        )
    try:
        return SkeletonMotion(skeleton, tuple(ells), keyframes)
    except ValueError as exc:
        raise reader.fail("agents.ellipsoids", str(exc)) from None


def _robot_agents(reader: _Reader, agents: dict, slave: Robot, dt: float) -> MasterRobotAgents:
    pre = "agents."
    reader.check_keys(
        agents,
        pre,
        {
            "kind",
            "robot",
            "base_position",
            "base_yaw",
            "waypoints",
            "q_start",
            "max_speed",
            "ramp_time",
            "dwell",
            "start_time",
            "cycles",
            *JOINT_BOUND_KEYS,
        },
    )
    try:
        master = load_robot(_robot_ref(reader, reader.string(agents, "robot", pre)))
    except SpecError as exc:
        raise reader.fail(pre + "robot", str(exc)) from None
    m = master.task_dim
    if m != slave.task_dim:
        raise reader.fail(pre + "robot", f"task dimension {m} differs from the slave's")
    waypoints = reader.array(agents, "waypoints", pre, shape=(None, m))
    if not 2 <= len(waypoints) <= MAX_WAYPOINTS:
        raise reader.fail(
            pre + "waypoints", f"must list 2 to {MAX_WAYPOINTS} positions, got {len(waypoints)}"
        )
    q_start = reader.array(agents, "q_start", pre, shape=(master.n,))
    if np.any(q_start < master.q_lower) or np.any(q_start > master.q_upper):
        raise reader.fail(pre + "q_start", f"outside the joint limits of {master.name}")
    kwargs: dict[str, Any] = dict(
        base_position=reader.array(agents, "base_position", pre, shape=(m,)),
        base_yaw=reader.number(agents, "base_yaw", pre, 0.0),
        waypoints=waypoints,
        q_start=q_start,
        max_speed=reader.number(agents, "max_speed", pre, positive=True),
        ramp_time=reader.number(agents, "ramp_time", pre, positive=True),
        dwell=reader.number(agents, "dwell", pre, nonnegative=True),
        start_time=reader.number(agents, "start_time", pre, 0.0, nonnegative=True),
        cycles=reader.integer(agents, "cycles", pre, 1, maximum=MAX_CYCLES),
        dt=dt,
    )
    try:
        model = MasterRobotAgents.from_route(master, **kwargs)
    except SpecError as exc:
        raise reader.fail(pre + "waypoints", str(exc)) from None
    err = float(np.linalg.norm(model.end_effector_position(q_start) - waypoints[0]))
    if err > POSE_TOL:
        raise reader.fail(
            pre + "q_start",
            f"does not reproduce agents.waypoints[0] (FK error {err:.3g} m > {POSE_TOL:g} m)",
        )
    return model


def _agents(reader: _Reader, data: dict, robot: Robot, dt: float) -> AgentModel:
    agents = reader.table(data, "agents")
    kind = reader.string(agents, "kind", "agents.")
    if kind == "robot":
        return _robot_agents(reader, agents, robot, dt)
    if kind != "human":
        raise reader.fail("agents.kind", f'must be "human" or "robot", got {kind!r}')
    model = reader.string(agents, "model", "agents.")
    if model == "ellipsoids":
        reader.check_keys(agents, "agents.", {"kind", "model", "ellipsoids", "groups", *BOUND_KEYS})
        motion: FreeEllipsoids | SkeletonMotion = _free_ellipsoids(reader, agents, robot.task_dim)
    elif model == "skeleton":
        reader.check_keys(
            agents,
            "agents.",
            {"kind", "model", "skeleton", "keyframes", "ellipsoids", "groups", *BOUND_KEYS},
        )
        if robot.task_dim != 3:
            raise reader.fail("agents.model", "a skeleton needs a 3-D robot (task_dim = 3)")
        motion = _skeleton(reader, agents)
    else:
        raise reader.fail("agents.model", f'must be "ellipsoids" or "skeleton", got {model!r}')
    human = HumanAgents(motion, dt=dt, groups=_groups(reader, agents, motion.names))
    _check_matrices(reader, human, motion)
    return human


def _check_matrices(
    reader: _Reader, human: HumanAgents, motion: FreeEllipsoids | SkeletonMotion
) -> None:
    """Agent matrices must be finite and positive definite at every keyframe time."""
    times = (
        np.unique(np.concatenate([p.times for p in motion.paths]))
        if isinstance(motion, FreeEllipsoids)
        else motion.keyframes.times
    )
    for t in times:
        with np.errstate(all="ignore"):  # extreme radii: reported below, not as warnings
            snap = human.snapshot_at(float(t))
        finite = np.isfinite(snap.matrices).all(axis=(1, 2)) & np.isfinite(snap.centers).all(1)
        ok = finite.copy()
        if finite.any():
            ok[finite] = np.all(np.linalg.eigvalsh(snap.matrices[finite]) > 0, axis=-1)
        if not ok.all():
            k = int(np.flatnonzero(~ok)[0])
            raise reader.fail(
                f"agents.ellipsoids[{k}]",
                f"agent matrix of {motion.names[k]} is not positive definite at t = {t:g} s",
            )


def _agent_bounds(reader: _Reader, data: dict, agents: AgentModel) -> MotionBounds:
    """Declared bounds of the prediction set: a master robot's joint limits (q̇ and q̈ of its
    spec); a person's max_speed / max_acceleration of [agents], overridden per ellipsoid."""
    if agents.kind == "robot":
        master = agents.robot  # type: ignore[attr-defined]
        out = []
        for key, limit in zip(JOINT_BOUND_KEYS, (master.qd_limit, master.acc_limit), strict=True):
            value = data["agents"].get(key)
            if value is None:
                out.append(np.array(limit, dtype=float))
                continue
            pre = "agents."
            if isinstance(value, list):
                arr = reader.array(data["agents"], key, pre, shape=(master.n,))
            else:
                arr = np.full(master.n, reader.number(data["agents"], key, pre))
            if np.any(arr <= 0) or np.any(arr > 1e4):
                raise reader.fail(pre + key, "must be positive and at most 1e4")
            out.append(arr)
        return MotionBounds(out[0], out[1], joint_space=True)
    table = data["agents"]
    default = {"max_speed": PERSON_MAX_SPEED, "max_acceleration": PERSON_MAX_ACCELERATION}
    top = {
        k: reader.number(table, k, "agents.", default[k], within=BOUND_RANGES[k])
        for k in BOUND_KEYS
    }
    per = {k: np.full(agents.n_agents, top[k]) for k in BOUND_KEYS}
    for i, e in enumerate(table.get("ellipsoids", [])):
        for k in BOUND_KEYS:
            if k in e:
                per[k][i] = reader.number(e, k, f"agents.ellipsoids[{i}].", within=BOUND_RANGES[k])
    return MotionBounds(per["max_speed"], per["max_acceleration"])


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
