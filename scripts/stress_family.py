"""Generated stress family (issue 15): agent motions the prediction does not expect.

A seeded generator of agent-motion variants of the shipped scenarios, each within the agents'
declared motion bounds, run headless with the prediction set and with the point prediction:

* ``two_link_hrc`` and ``itri_hrc`` (people): keyframe edits of the shipped motions — sudden
  stops mid-reach, reversals, a hand parked on the goal or on the start for seconds, reaches
  deeper into the robot's S–E path, changes of speed up to the bounds;
* ``two_link_rrc`` (a master robot): its waypoints edited so that it sweeps through the slave's
  goal (with dwells, repeated cycles and changed speeds).

Every moving segment is a minimum-jerk keyframe segment (people) or a master route leg. A
segment's shortest duration allowed by the declared bounds is measured on the material points
the ground-truth check uses (planner.agents.bounds_check), and each segment gets that duration
divided by a speed factor u ∈ (0, 1] (u = 0.97: at the bounds). The whole motion is then checked
with planner.agents.bounds_check.BoundsMonitor step by step; a variant that breaks its bounds is
repaired by slowing its moving segments (counted), and discarded if that does not help or if the
scenario does not load (e.g. a master route through its joint limits; counted).

"Goal free at the end": after the last keyframe (the agents at rest for good), the robot resting
at the scenario's goal configuration q_goal has ground-truth SI ≤ S_a against the final agents.

Usage::

    python scripts/stress_family.py --n 200 --seed 0 --out DIR --jobs 2

writes DIR/variants/*.toml, DIR/results.jsonl (one line per run), DIR/table.md.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core per worker process

import argparse  # noqa: E402
import itertools  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import multiprocessing  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from collections.abc import Iterable  # noqa: E402
from dataclasses import dataclass, field, replace  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

from planner.agents.bounds_check import BOUNDS_RTOL, BoundsMonitor, material_points  # noqa: E402
from planner.agents.human import HumanAgents  # noqa: E402
from planner.agents.world import Keyframes  # noqa: E402
from planner.exceptions import SpecError  # noqa: E402
from planner.run_log import summarize  # noqa: E402
from planner.safety.index import evaluate  # noqa: E402
from planner.scenario.loader import Scenario, load_scenario  # noqa: E402
from planner.scenario.paths import SCENARIOS_DIR  # noqa: E402
from planner.scenario.tomlio import read_toml  # noqa: E402
from planner.simulation import RunOptions, Simulation, planner_config  # noqa: E402

FAMILIES = ("two_link_hrc", "itri_hrc", "two_link_rrc")
#: Share of the variants per family (two_link_hrc, itri_hrc, two_link_rrc).
FAMILY_SHARE = (0.45, 0.25, 0.3)
HUMAN_KINDS = ("stop", "reversal", "park_goal", "park_start", "deeper", "speed")
ROBOT_KINDS = ("sweep", "sweep_dwell", "sweep_cycles", "speed")
MODES = ("set", "point")
#: Control steps a run gets after the agents' last keyframe when the goal is free at the end
#: (the shipped runs need 20–100) and when it is not (safety is still measured).
BUDGET_FREE = 300
BUDGET_BLOCKED = 60
SPEED_AT_BOUND = 0.97  # the fastest speed factor u: 3 % below the bounds (discretisation)
MAX_REPAIRS = 6
REPAIR_SLOWDOWN = 1.15
#: Longest hold of a parked hand / a stop (s).
MAX_HOLD = 2.0

# --------------------------------------------------------------------------------------------
# TOML writing (the standard library only reads TOML)
# --------------------------------------------------------------------------------------------


def _literal(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(f"cannot write {v} to TOML")
        return repr(v)
    if isinstance(value, np.ndarray):
        return _literal(value.tolist())
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_literal(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def _is_table_array(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def to_toml(doc: dict[str, Any], prefix: str = "") -> str:
    """TOML text of a document of scalars, lists, tables and arrays of tables."""
    lines = [
        f"{k} = {_literal(v)}"
        for k, v in doc.items()
        if not isinstance(v, dict) and not _is_table_array(v)
    ]
    out = "\n".join(lines) + ("\n" if lines else "")
    for k, v in doc.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out += f"\n[{name}]\n" + to_toml(v, name + ".")
        elif _is_table_array(v):
            for item in v:
                out += f"\n[[{name}]]\n" + to_toml(item, name + ".")
    return out


# --------------------------------------------------------------------------------------------
# Variants
# --------------------------------------------------------------------------------------------


@dataclass
class Variant:
    """One generated scenario (its TOML document) and how it was made."""

    family: str
    kind: str
    index: int
    seed: int
    doc: dict[str, Any]
    notes: dict[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return f"{self.family}_{self.kind}_{self.index:04d}"


@dataclass
class _Base:
    """A shipped scenario: its document and the loaded model."""

    doc: dict[str, Any]
    scenario: Scenario


_BASES: dict[str, _Base] = {}


def base(family: str) -> _Base:
    if family not in _BASES:
        path = SCENARIOS_DIR / f"{family}.toml"
        _BASES[family] = _Base(read_toml(path, "scenario file"), load_scenario(path))
    return _BASES[family]


def _copy(doc: Any) -> Any:
    return json.loads(json.dumps(doc))


def _speed_factor(rng: np.random.Generator) -> float:
    """u ∈ (0, 1]: a third of the segments at the bounds, the rest spread over [0.4, 0.97]."""
    return SPEED_AT_BOUND if rng.random() < 0.35 else float(rng.uniform(0.4, SPEED_AT_BOUND))


def _holds(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.round(rng.uniform(lo, hi), 3))


# -- people: a motion is a list of (value, hold after reaching it, speed factor) -----------------


@dataclass
class _Plan:
    """Keyframe values visited in order, each reached with speed factor u, then held."""

    start: np.ndarray
    delay: float
    moves: list[tuple[np.ndarray, float, float]]  # (value, u, hold after)


def _segment_min_time(sample: Any, a: np.ndarray, b: np.ndarray, bounds: tuple) -> float:
    """Shortest duration T of a min-jerk segment a → b within the bounds (v_max, a_max per
    ellipsoid): measured at T = 1 s on the material points, then T = max(v₁, √a₁) because a
    segment of duration T has speeds v₁/T and accelerations a₁/T²."""
    if np.allclose(a, b):
        return 0.0
    dt = 2e-3
    t = np.arange(-2, int(1 / dt) + 3) * dt
    pts = sample(Keyframes(np.array([0.0, 1.0]), np.stack([a, b])), t)  # (T, N_o, D, m)
    v = np.linalg.norm(np.diff(pts, axis=0), axis=-1) / dt
    acc = np.linalg.norm(np.diff(pts, 2, axis=0), axis=-1) / dt**2
    vmax, amax = bounds
    v1 = float(np.max(v / vmax[None, :, None]))
    a1 = float(np.max(acc / amax[None, :, None]))
    return max(v1, math.sqrt(a1), 0.05)


def _keyframes_of(plan: _Plan, min_time: Any) -> tuple[np.ndarray, np.ndarray]:
    """Times and values: rest for ``delay``, then each move at T_min/u, then its hold."""
    times, values = [0.0], [plan.start]
    t, current = 0.0, plan.start
    if plan.delay > 0:
        t += plan.delay
        times.append(t)
        values.append(current)
    for value, u, hold in plan.moves:
        T = min_time(current, value)
        if T <= 0:
            continue
        t += T / u
        times.append(t)
        values.append(value)
        if hold > 0:
            t += hold
            times.append(t)
            values.append(value)
        current = value
    return np.round(np.array(times), 4), np.array(values)


def _human_plan(
    rng: np.random.Generator, kind: str, rest: np.ndarray, reach: np.ndarray, targets: dict
) -> tuple[_Plan, dict[str, Any]]:
    """The keyframe plan of one moving part (a hand's centre, or the skeleton's DOFs).

    ``reach`` is the shipped reach; ``targets`` gives the kind-specific end values
    (``goal``, ``start``, ``deep``) computed by the family.
    """
    u = _speed_factor
    delay = _holds(rng, 0.0, 0.5)
    notes: dict[str, Any] = {"delay": delay}
    moves: list[tuple[np.ndarray, float, float]] = []
    if kind == "stop":  # reach fast, stop abruptly part-way, hold, then go on/back/stay
        f = float(rng.uniform(0.3, 1.0))
        hold = _holds(rng, 0.3, MAX_HOLD)
        mid = rest + f * (reach - rest)
        moves.append((mid, u(rng), hold))
        then = rng.choice(["back", "on", "stay"], p=[0.5, 0.3, 0.2])
        if then == "on":
            moves += [(reach, u(rng), _holds(rng, 0.0, 1.0)), (rest, u(rng), 0.0)]
        elif then == "back":
            moves.append((rest, u(rng), 0.0))
        notes.update(fraction=round(f, 3), hold=hold, then=str(then))
    elif kind == "reversal":  # out, back part-way, out again, back
        f1, f3 = rng.uniform(0.5, 1.0, size=2)
        f2 = float(rng.uniform(0.0, 0.5)) * f1
        for f in (f1, f2, f3):
            moves.append((rest + f * (reach - rest), u(rng), _holds(rng, 0.0, 0.3)))
        moves.append((rest, u(rng), 0.0))
        notes.update(fractions=[round(float(x), 3) for x in (f1, f2, f3)])
    elif kind in ("park_goal", "park_start", "deeper"):
        key = {"park_goal": "goal", "park_start": "start", "deeper": "deep"}[kind]
        hold = _holds(rng, 1.0, MAX_HOLD) if kind != "deeper" else _holds(rng, 0.0, 1.5)
        moves.append((targets[key], u(rng), hold))
        leaves = kind == "deeper" or rng.random() < 0.8
        if leaves:
            moves.append((rest, u(rng), 0.0))
        notes.update(hold=hold, leaves=bool(leaves))
    elif kind == "speed":  # the shipped reach and return, every segment at its own speed
        moves = [
            (reach, u(rng), _holds(rng, 0.0, 1.5)),
            (rest, u(rng), 0.0),
        ]
        if rng.random() < 0.5:  # and once more
            moves += [(reach, u(rng), _holds(rng, 0.0, 1.0)), (rest, u(rng), 0.0)]
    else:
        raise ValueError(f"unknown kind {kind!r}")
    notes["speed_factors"] = [round(m[1], 3) for m in moves]
    return _Plan(rest, delay, moves), notes


def _free_sampler(radii: np.ndarray, rot: np.ndarray) -> Any:
    """Material points of one free ellipsoid following keyframes, (T, 1, D, m)."""

    def sample(kf: Keyframes, t: np.ndarray) -> np.ndarray:
        c = kf(t)[0]
        pts = material_points(np.zeros((1, c.shape[-1])), rot[None], radii[None])[0]
        return c[:, None, None, :] + pts[None, None]

    return sample


def two_link_hrc_variant(rng: np.random.Generator, kind: str) -> tuple[dict, dict]:
    b = base("two_link_hrc")
    doc = _copy(b.doc)
    sc = b.scenario
    ells = doc["agents"]["ellipsoids"]
    idx = {e["name"]: k for k, e in enumerate(ells)}
    goal, start = sc.goal_pos, sc.start_pos
    if kind == "park_start" or (kind == "deeper" and rng.random() < 0.4):
        hand = "right_hand"
        rest = np.array(ells[idx[hand]]["center"], float)
        reach = rest + np.array([-0.1, 0.0])
    else:
        hand = "left_hand"
        kf = np.array(ells[idx[hand]]["keyframes"], float)
        rest, reach = kf[0, 1:], kf[2, 1:]  # shipped: rest (0.65, -0.22), out (0.45, -0.22)
    k = idx[hand]
    radii = np.array(ells[k]["radii"], float)
    # the hand (long axis along x) covers the point with its far end d beyond it
    cover = np.array([float(rng.uniform(0.0, 0.12)), float(rng.uniform(-0.03, 0.03))])
    deep = reach + np.array([-float(rng.uniform(0.05, 0.15)), float(rng.uniform(-0.08, 0.05))])
    targets = {"goal": goal + cover, "start": start + cover, "deep": deep}
    plan, notes = _human_plan(rng, kind, rest, reach, targets)
    a_max = np.array([float(ells[k].get("max_acceleration", sc.agent_bounds.max_acceleration[k]))])
    v_max = np.array([float(ells[k].get("max_speed", sc.agent_bounds.max_speed[k]))])
    sample = _free_sampler(radii, np.eye(2))
    times, values = _keyframes_of(
        plan, lambda a, b_: _segment_min_time(sample, a, b_, (v_max, a_max))
    )
    e = ells[k]
    e.pop("center", None)
    e["keyframes"] = [[float(t), *map(float, v)] for t, v in zip(times, values, strict=True)]
    notes["hand"] = hand
    return doc, notes


_DOF_BOUNDS = (
    np.array([0.0, -0.5, -0.8, 0.0, -0.5, -0.8, 0.0]),
    np.array([0.8, 2.6, 0.8, 2.6, 2.6, 0.8, 2.6]),
)


def _skeleton_ik(skeleton: Any, x0: np.ndarray, side: str, target: np.ndarray) -> np.ndarray:
    """DOFs near x0 putting the ``side`` fist at ``target`` (lean and that arm move)."""
    cols = [0, 1, 2, 3] if side == "left" else [0, 4, 5, 6]

    def residual(x: np.ndarray) -> np.ndarray:
        d = x0.copy()
        d[cols] = x
        return np.concatenate([skeleton.joints(d)[f"{side}_fist"] - target, 1e-3 * (x - x0[cols])])

    lo, hi = _DOF_BOUNDS[0][cols], _DOF_BOUNDS[1][cols]
    sol = least_squares(residual, np.clip(x0[cols], lo, hi), bounds=(lo, hi), xtol=1e-12)
    out = x0.copy()
    out[cols] = sol.x
    return np.round(out, 6)


def itri_hrc_variant(rng: np.random.Generator, kind: str) -> tuple[dict, dict]:
    b = base("itri_hrc")
    doc = _copy(b.doc)
    sc = b.scenario
    agents: HumanAgents = sc.agents  # type: ignore[assignment]
    motion = agents.motion
    skeleton = motion.skeleton  # type: ignore[union-attr]
    kf = doc["agents"]["keyframes"]
    dofs = [k for k in kf if k != "time"]
    from planner.agents.human import SKELETON_DOFS

    table = np.array([kf.get(d, [0.0] * len(kf["time"])) for d in SKELETON_DOFS]).T
    rest, reach = table[0], table[2]  # shipped: rest, reach (held), rest
    side = "left" if rng.random() < 0.5 else "right"
    # start from a partial reach of the other arm
    targets: dict[str, np.ndarray] = {}
    notes: dict[str, Any] = {"side": side}
    if kind in ("park_goal", "park_start", "deeper"):
        if kind == "park_goal":
            point = sc.goal_pos + rng.uniform(-0.03, 0.03, size=3)
        elif kind == "park_start":
            point = sc.start_pos + rng.uniform(-0.03, 0.03, size=3)
        else:  # the fist of the shipped reach, depth further toward the S-E segment
            fist = skeleton.joints(reach)[f"{side}_fist"]
            s, e = sc.start_pos, sc.goal_pos
            lam = np.clip((fist - s) @ (e - s) / ((e - s) @ (e - s)), 0.0, 1.0)
            toward = s + lam * (e - s) - fist
            depth = float(rng.uniform(0.05, 0.15))
            point = fist + depth * toward / max(np.linalg.norm(toward), 1e-9)
            notes["depth"] = round(depth, 3)
        x = _skeleton_ik(skeleton, reach if kind == "deeper" else rest, side, point)
        miss = float(np.linalg.norm(skeleton.joints(x)[f"{side}_fist"] - point))
        notes["target_miss_m"] = round(miss, 3)  # ITRI's worker cannot reach S (> 0.2 m away)
        targets = {"goal": x, "start": x, "deep": x}
    plan, more = _human_plan(rng, kind, rest, reach, targets)
    notes.update(more)
    vmax, amax = sc.agent_bounds.max_speed, sc.agent_bounds.max_acceleration

    def sample(keyframes: Keyframes, t: np.ndarray) -> np.ndarray:
        m2 = replace(motion, keyframes=keyframes)  # type: ignore[type-var]
        c, rot, _ = m2.pose(t)
        return _points(c, rot, agents.radii)

    times, values = _keyframes_of(
        plan, lambda a, b_: _segment_min_time(sample, a, b_, (vmax, amax))
    )
    new = {"time": [float(t) for t in times]}
    for j, d in enumerate(SKELETON_DOFS):
        if d in dofs or np.any(values[:, j] != 0):
            new[d] = [float(v) for v in values[:, j]]
    doc["agents"]["keyframes"] = new
    return doc, notes


def two_link_rrc_variant(rng: np.random.Generator, kind: str) -> tuple[dict, dict]:
    """The master's end effector sweeps across the direction of the slave's goal: from S_m to
    a point on one side of it and on to a point on the other side (and back the same way)."""
    b = base("two_link_rrc")
    doc = _copy(b.doc)
    sc = b.scenario
    ag = doc["agents"]
    p_b = np.array(ag["base_position"], float)
    to_goal = sc.goal_pos - p_b
    theta = math.atan2(to_goal[1], to_goal[0])
    n_pts = int(rng.integers(1, 3))
    pts = []
    sides = [1.0, -1.0] if rng.random() < 0.5 else [-1.0, 1.0]
    for j in range(n_pts + 1):
        delta = sides[j % 2] * math.radians(float(rng.uniform(0.0, 25.0)))
        r = float(rng.uniform(0.40, 0.50))
        pts.append(p_b + r * np.array([math.cos(theta + delta), math.sin(theta + delta)]))
    ag["waypoints"] = [ag["waypoints"][0], *[[round(float(x), 4) for x in p] for p in pts]]
    ag["max_speed"] = round(float(rng.uniform(0.25, 0.6)), 3)
    ag["ramp_time"] = round(float(rng.uniform(0.15, 0.5)), 3)
    ag["start_time"] = round(float(rng.uniform(0.0, 0.5)), 3)
    ag["dwell"] = round(float(rng.uniform(0.0, 0.8)), 3)
    if kind == "sweep_dwell":  # parks at the last sweep point, near the slave's goal
        ag["dwell"] = round(float(rng.uniform(1.0, MAX_HOLD)), 3)
    elif kind == "sweep_cycles":
        ag["cycles"] = 2
        ag["dwell"] = round(float(rng.uniform(0.0, 0.3)), 3)
    elif kind == "speed":
        ag["max_speed"] = round(float(rng.uniform(0.4, 1.0)), 3)
        ag["ramp_time"] = round(float(rng.uniform(0.1, 0.3)), 3)
    return doc, {"waypoints": ag["waypoints"], "max_speed": ag["max_speed"]}


def _slow_down(family: str, doc: dict, factor: float) -> None:
    """Repair: stretch every moving segment (holds stay) by ``factor``."""
    if family == "two_link_rrc":
        ag = doc["agents"]
        ag["max_speed"] = round(ag["max_speed"] / factor, 4)
        ag["ramp_time"] = round(ag["ramp_time"] * factor, 4)
        return
    if family == "two_link_hrc":
        rows = [e for e in doc["agents"]["ellipsoids"] if "keyframes" in e]
        for e in rows:
            kf = np.array(e["keyframes"], float)
            kf[:, 0] = _stretch(kf[:, 0], kf[:, 1:], factor)
            e["keyframes"] = kf.tolist()
        return
    kf = doc["agents"]["keyframes"]
    values = np.array([v for k, v in kf.items() if k != "time"]).T
    kf["time"] = _stretch(np.array(kf["time"]), values, factor).tolist()


def _stretch(times: np.ndarray, values: np.ndarray, factor: float) -> np.ndarray:
    dur = np.diff(times)
    moving = np.any(np.diff(values, axis=0) != 0, axis=1)
    dur = np.where(moving, dur * factor, dur)
    return np.round(np.concatenate([[times[0]], times[0] + np.cumsum(dur)]), 4)


def _points(centers: np.ndarray, rot: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """planner.agents.bounds_check.material_points over a batch of times, (T, N_o, D, m)."""
    T, n_o, m = centers.shape
    r = np.broadcast_to(radii, (T, n_o, m)).reshape(-1, m)
    pts = material_points(centers.reshape(-1, m), rot.reshape(-1, m, m), r)
    return pts.reshape(T, n_o, *pts.shape[1:])


def bounds_ok(scenario: Scenario, n_steps: int) -> bool:
    """The check of planner.agents.bounds_check.BoundsMonitor at every step 1..n_steps, vectorised
    over the steps (the monitor itself takes ~10 ms a step on ITRI's skeleton): material points
    (people) or joints (a master robot), speed over each step ≤ v_max and second difference
    ≤ a_max, with the monitor's tolerances. :func:`bounds_ok_monitor` is the monitor itself."""
    agents, b, dt = scenario.agents, scenario.agent_bounds, scenario.dt
    t = np.arange(n_steps + 1) * dt
    if b.joint_space:
        x = agents.joint_state_at(t)[0]  # type: ignore[attr-defined]
        vmax, amax = b.max_speed, b.max_acceleration

        def size(d: np.ndarray) -> np.ndarray:
            return np.abs(d)
    else:
        centers, rot, _ = agents.pose(t)  # type: ignore[attr-defined]
        x = _points(centers, rot, agents.radii)
        vmax, amax = b.max_speed[:, None], b.max_acceleration[:, None]

        def size(d: np.ndarray) -> np.ndarray:
            return np.linalg.norm(d, axis=-1)

    v_ok = np.all(size(np.diff(x, axis=0)) / dt <= vmax * (1 + BOUNDS_RTOL))
    a_ok = np.all(size(np.diff(x, 2, axis=0)) / dt**2 <= amax * (1 + BOUNDS_RTOL) + 1e-9)
    return bool(v_ok and a_ok)


def bounds_ok_monitor(scenario: Scenario, n_steps: int) -> bool:
    """Ground truth over the whole motion: BoundsMonitor at every step 0..n_steps."""
    mon = BoundsMonitor(scenario)
    agents = scenario.agents
    return all(mon.observe(k, agents.snapshot(k)) for k in range(n_steps + 1))


def end_time(scenario: Scenario) -> float:
    """Time after which the agents rest for good (s)."""
    return float(scenario.agents.duration)


def goal_si_at_end(scenario: Scenario) -> float:
    """Ground-truth SI of the robot resting at q_goal against the agents at rest after the
    script (the definition of "goal free at the end": this ≤ S_a)."""
    snap = scenario.agents.snapshot_at(end_time(scenario) + scenario.dt)
    robot = scenario.robot
    state = robot.link_state(scenario.q_goal, np.zeros(robot.n))
    params = planner_config(scenario, RunOptions()).safety
    return float(evaluate(robot, state, snap.centers, snap.matrices, snap.velocities, params).si)


def run_steps(scenario: Scenario, free: bool) -> int:
    return math.ceil(end_time(scenario) / scenario.dt) + (BUDGET_FREE if free else BUDGET_BLOCKED)


MAKERS = {
    "two_link_hrc": two_link_hrc_variant,
    "itri_hrc": itri_hrc_variant,
    "two_link_rrc": two_link_rrc_variant,
}


def family_counts(n: int) -> dict[str, int]:
    counts = [round(n * s) for s in FAMILY_SHARE]
    counts[0] += n - sum(counts)
    return dict(zip(FAMILIES, counts, strict=True))


@dataclass
class Generated:
    variant: Variant
    path: Path
    scenario: Scenario
    repairs: int
    goal_si: float
    max_steps: int

    @property
    def goal_free(self) -> bool:
        return self.goal_si <= self.scenario.params["S_a"]


def make_variant(
    family: str, seed: int, index: int, folder: Path, kind: str | None = None
) -> tuple[Generated | None, str]:
    """Generate, write, load and bounds-check one variant; (None, reason) if discarded."""
    rng = np.random.default_rng([seed, index, FAMILIES.index(family)])
    kinds = ROBOT_KINDS if family == "two_link_rrc" else HUMAN_KINDS
    kind = kind or kinds[index % len(kinds)]
    doc, notes = MAKERS[family](rng, kind)
    var = Variant(family, kind, index, seed, doc, notes)
    doc["name"] = var.name
    doc["description"] = f"stress variant {kind} of {family} (seed {seed}, index {index})"
    robot = doc["robot"]
    if robot.endswith(".toml") and not Path(robot).is_absolute():
        doc["robot"] = str((SCENARIOS_DIR / robot).resolve())
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{var.name}.toml"
    for repairs in range(MAX_REPAIRS + 1):
        if repairs:
            _slow_down(family, doc, REPAIR_SLOWDOWN)
        path.write_text(
            f"# generated by scripts/stress_family.py: {json.dumps(notes)}\n" + to_toml(doc),
            encoding="utf-8",
        )
        try:
            scenario = load_scenario(path)
        except SpecError as exc:
            path.unlink()
            return None, f"does not load: {exc}"
        goal_si = goal_si_at_end(scenario)
        free = goal_si <= scenario.params["S_a"]
        steps = run_steps(scenario, free)
        if bounds_ok(scenario, steps):
            scenario = replace(scenario, max_steps=steps)
            return Generated(var, path, scenario, repairs, goal_si, steps), ""
    path.unlink()
    return None, f"outside its bounds after {MAX_REPAIRS} repairs"


def load_generated(folder: Path) -> list[Generated]:
    """The variants an earlier batch wrote to ``folder`` (to resume it without regenerating):
    family, kind and index from the name, notes from the header line."""
    items = []
    for path in sorted(folder.glob("*.toml")):
        header = path.read_text(encoding="utf-8").split("\n", 1)[0]
        notes = json.loads(header.split(": ", 1)[1]) if ": " in header else {}
        scenario = load_scenario(path)
        family = next(f for f in FAMILIES if path.stem.startswith(f + "_"))
        kind, index = path.stem[len(family) + 1 :].rsplit("_", 1)
        doc = read_toml(path, "scenario file")
        seed = int(doc["description"].split("(seed ")[1].split(",")[0])
        goal_si = goal_si_at_end(scenario)
        steps = run_steps(scenario, goal_si <= scenario.params["S_a"])
        var = Variant(family, kind, int(index), seed, doc, notes)
        items.append(Generated(var, path, replace(scenario, max_steps=steps), -1, goal_si, steps))
    return items


def generate(n: int, seed: int, folder: Path) -> tuple[list[Generated], dict[str, Any]]:
    """n variants over the families (discarded ones replaced by further indices)."""
    out: list[Generated] = []
    stats: dict[str, Any] = {f: {"repaired": 0, "discarded": 0, "reasons": []} for f in FAMILIES}
    for family, count in family_counts(n).items():
        index = 0
        made = 0
        while made < count:
            g, why = make_variant(family, seed, index, folder)
            index += 1
            if g is None:
                stats[family]["discarded"] += 1
                stats[family]["reasons"].append(f"index {index - 1}: {why}")
                if stats[family]["discarded"] > 5 * count + 20:
                    raise RuntimeError(f"{family}: too many discarded variants ({why})")
                continue
            stats[family]["repaired"] += g.repairs > 0
            out.append(g)
            made += 1
    return out, stats


# --------------------------------------------------------------------------------------------
# Runs
# --------------------------------------------------------------------------------------------


def run_variant(path: str, mode: str, max_steps: int) -> dict[str, Any]:
    """One headless run (exact sensing, QPS, the default estimator); its summary."""
    t0 = time.perf_counter()
    scenario = load_scenario(path)
    sim = Simulation(scenario, RunOptions(prediction=mode))
    log = sim.run(max_steps=max_steps)
    S_a = sim.config.safety.S_a
    s = summarize(log, scenario.dt, S_a)
    first_silent = next(
        (
            k
            for k, st in enumerate(log.steps)
            if st.si > sim.config.safety.S_a + 1e-3
            and st.governing_replan is not None
            and log.replans[st.governing_replan]["fallback"] is None
            and (st.within_bounds if st.inside_set is None else st.inside_set and st.within_bounds)
        ),
        None,
    )
    keep = (
        "reached_goal",
        "steps_to_goal",
        "max_si",
        "fallbacks",
        "silent_violations",
        "agent_caused_violations",
        "steps_outside_bounds",
        "n_steps",
        "max_abs_jerk",
    )
    out = {k: s[k] for k in keep}
    # who caused the agent-caused steps: the robot at rest (an agent walked into it: only an
    # evasion could help), the distance term alone over S_a, agents outside set or bounds
    over = [st for st in log.steps if st.si > S_a + 1e-3]
    inside = [
        st.within_bounds if st.inside_set is None else st.inside_set and st.within_bounds
        for st in over
    ]
    out.update(
        violation_steps_robot_at_rest=sum(float(np.max(np.abs(st.qd))) <= 0.01 for st in over),
        violation_steps_dsi_over=sum(st.dsi_term > S_a + 1e-3 for st in over),
        violation_steps_agent_outside=sum(not x for x in inside),
        fallback_kinds=dict(Counter(str(r["fallback"]) for r in log.replans if r["fallback"])),
        first_silent_step=first_silent,
        first_violation_step=next(
            (k for k, st in enumerate(log.steps) if st.si > S_a + 1e-3), None
        ),
        wall_s=round(time.perf_counter() - t0, 2),
    )
    return out


def _task(args: tuple[str, str, int]) -> tuple[str, str, dict[str, Any]]:
    path, mode, steps = args
    try:
        return path, mode, run_variant(path, mode, steps)
    except Exception as exc:  # report, never lose the batch
        return path, mode, {"error": f"{type(exc).__name__}: {exc}"}


def run_all(
    items: list[Generated],
    modes: Iterable[str],
    jobs: int,
    progress: bool = True,
    sink: Path | None = None,
    done: set[tuple[str, str]] | frozenset = frozenset(),
    modes_first: bool = False,
) -> list[dict[str, Any]]:
    """Every variant in every mode over ``jobs`` processes; each row is appended to ``sink``
    (JSON lines) as soon as it is done, so that an interrupted batch keeps its results."""
    modes = list(modes)
    by_family: dict[str, list[Generated]] = {}
    for g in items:
        by_family.setdefault(g.variant.family, []).append(g)
    # round-robin over the families, both modes of a variant together: a partial batch is a
    # fair sample of the whole
    order = [g for group in itertools.zip_longest(*by_family.values()) for g in group if g]
    if modes_first:  # every variant in the first mode, then in the next (--resume)
        tasks = [(str(g.path), m, g.max_steps) for m in modes for g in order]
    else:
        tasks = [(str(g.path), m, g.max_steps) for g in order for m in modes]
    tasks = [t for t in tasks if (Path(t[0]).stem, t[1]) not in done]
    by_path = {str(g.path): g for g in items}
    rows: list[dict[str, Any]] = []
    ctx = multiprocessing.get_context("spawn" if sys.platform == "darwin" else "fork")
    t0 = time.perf_counter()
    fh = sink.open("a", encoding="utf-8") if sink is not None else None
    try:
        with ctx.Pool(jobs) as pool:
            for k, (path, mode, res) in enumerate(pool.imap(_task, tasks), 1):
                g = by_path[path]
                row = {
                    "name": g.variant.name,
                    "family": g.variant.family,
                    "kind": g.variant.kind,
                    "seed": g.variant.seed,
                    "index": g.variant.index,
                    "mode": mode,
                    "goal_free": g.goal_free,
                    "goal_si_end": round(g.goal_si, 4),
                    "max_steps": g.max_steps,
                    "repairs": g.repairs,
                    "notes": g.variant.notes,
                    **res,
                }
                rows.append(row)
                if fh is not None:
                    fh.write(json.dumps(row) + "\n")
                    fh.flush()
                if progress and (k % 20 == 0 or k == len(tasks)):
                    print(f"  {k}/{len(tasks)} runs, {time.perf_counter() - t0:.0f} s", flush=True)
    finally:
        if fh is not None:
            fh.close()
    return rows


# --------------------------------------------------------------------------------------------
# Table
# --------------------------------------------------------------------------------------------


def _fmt(x: float | None, digits: int = 2) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def aggregate(rows: list[dict[str, Any]], key: str = "family") -> list[dict[str, Any]]:
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r[key], r["mode"]), []).append(r)
    out = []
    order = {f: k for k, f in enumerate((*FAMILIES, *HUMAN_KINDS, *ROBOT_KINDS))}
    for (g, mode), rs in sorted(groups.items(), key=lambda kv: (order.get(kv[0][0], 99), kv[0][1])):
        ok = [r for r in rs if "error" not in r]
        free = [r for r in ok if r["goal_free"]]
        reached = [r for r in free if r["reached_goal"]]
        steps = [r["steps_to_goal"] for r in ok if r["steps_to_goal"] is not None]
        out.append(
            {
                key: g,
                "mode": mode,
                "variants": len(rs),
                "errors": len(rs) - len(ok),
                "silent_steps": sum(r["silent_violations"] for r in ok),
                "silent_variants": sum(r["silent_violations"] > 0 for r in ok),
                "agent_steps": sum(r["agent_caused_violations"] for r in ok),
                "agent_variants": sum(r["agent_caused_violations"] > 0 for r in ok),
                "outside_bounds_steps": sum(r["steps_outside_bounds"] for r in ok),
                "at_rest_steps": sum(r["violation_steps_robot_at_rest"] for r in ok),
                # agent-caused only by the fallback: the agents were inside their set
                "fallback_only_steps": sum(
                    r["agent_caused_violations"] - r["violation_steps_agent_outside"] for r in ok
                ),
                "goal_free": len(free),
                "reached_pct": 100.0 * len(reached) / len(free) if free else float("nan"),
                "fallbacks_mean": float(np.mean([r["fallbacks"] for r in ok])) if ok else 0.0,
                "steps_median": float(np.median(steps)) if steps else None,
                "max_si": max((r["max_si"] for r in ok), default=0.0),
            }
        )
    return out


def markdown(agg: list[dict[str, Any]], key: str = "family") -> str:
    head = (
        f"| {key} | prediction | variants | silent viol. steps (variants) | agent-caused steps "
        "(variants) | of which: agents inside set, robot at rest | steps outside bounds | goal "
        "free at end | goal reached (% of free) | fallbacks (mean) | steps to goal (median) | "
        "max SI |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = [
        f"| {a[key]} | {a['mode']} | {a['variants']}"
        + (f" ({a['errors']} errors)" if a["errors"] else "")
        + f" | {a['silent_steps']} ({a['silent_variants']}) | {a['agent_steps']} "
        f"({a['agent_variants']}) | {a['fallback_only_steps']}, {a['at_rest_steps']} | "
        f"{a['outside_bounds_steps']} | "
        f"{a['goal_free']} | "
        f"{_fmt(a['reached_pct'], 1)} | {_fmt(a['fallbacks_mean'])} | "
        f"{_fmt(a['steps_median'], 0)} | {_fmt(a['max_si'], 3)} |"
        for a in agg
    ]
    return head + "\n".join(lines) + "\n"


def totals(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return aggregate([{**r, "all": "all"} for r in rows], key="all")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=200, help="number of variants (≥ 3)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes")
    ap.add_argument("--modes", default="set,point", help="comma-separated predictions")
    ap.add_argument(
        "--tabulate", action="store_true", help="only write the table of DIR/results.jsonl"
    )
    ap.add_argument(
        "--resume",
        action="store_true",
        help="finish an interrupted batch in DIR (every variant in the first mode first)",
    )
    args = ap.parse_args(argv)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if args.n < 3 or args.jobs < 1 or any(m not in MODES for m in modes) or args.seed < 0:
        ap.error(f"need --n ≥ 3, --jobs ≥ 1, --seed ≥ 0 and --modes from {MODES}")
    out = args.out.resolve()
    if out == SCENARIOS_DIR.resolve() or SCENARIOS_DIR.resolve() in out.parents:
        ap.error("--out must not be static_scenarios/")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    sink = out / "results.jsonl"
    if args.tabulate:  # the table of an earlier (maybe interrupted) batch
        rows = [json.loads(line) for line in sink.read_text(encoding="utf-8").splitlines()]
        stats = json.loads((out / "generation.json").read_text(encoding="utf-8"))
        n_var, t_gen = len({r["name"] for r in rows}), float("nan")
    elif args.resume:  # an interrupted batch: its variants, the runs not done yet
        rows = [json.loads(line) for line in sink.read_text(encoding="utf-8").splitlines()]
        stats = json.loads((out / "generation.json").read_text(encoding="utf-8"))
        items = load_generated(out / "variants")
        done = {(r["name"], r["mode"]) for r in rows}
        print(f"resuming: {len(items)} variants, {len(done)} runs done", flush=True)
        rows += run_all(items, modes, args.jobs, sink=sink, done=done, modes_first=True)
        n_var, t_gen = len(items), float("nan")
    else:
        items, stats = generate(args.n, args.seed, out / "variants")
        t_gen = time.perf_counter() - t0
        (out / "generation.json").write_text(json.dumps(stats, indent=1), encoding="utf-8")
        print(f"generated {len(items)} variants in {t_gen:.0f} s", flush=True)
        sink.write_text("", encoding="utf-8")
        rows = run_all(items, modes, args.jobs, sink=sink)
        n_var = len(items)
    text = (
        f"`python scripts/stress_family.py --n {args.n} --seed {args.seed} --jobs {args.jobs}`"
        f" — {n_var} variants, {len(rows)} runs, generation {t_gen:.0f} s, total "
        f"{time.perf_counter() - t0:.0f} s\n\n"
        + markdown(aggregate(rows))
        + "\n"
        + markdown(totals(rows), key="all")
        + "\nBy kind:\n\n"
        + markdown(aggregate(rows, key="kind"), key="kind")
        + "\nGeneration (repaired: slowed down to keep the bounds; discarded): "
        + json.dumps({f: {k: v for k, v in s.items() if k != "reasons"} for f, s in stats.items()})
        + "\n"
    )
    (out / "table.md").write_text(text, encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
