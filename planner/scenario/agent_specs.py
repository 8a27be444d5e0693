"""The ``[agents]`` table of a scenario file: free ellipsoids, a skeleton or a master robot,
their groups and their declared motion bounds."""

from __future__ import annotations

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
from planner.scenario.reader import (
    BOUND_KEYS,
    BOUND_RANGES,
    JOINT_BOUND_KEYS,
    MAX_CYCLES,
    MAX_WAYPOINTS,
    POSE_TOL,
    _Reader,
    _robot_ref,
)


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
