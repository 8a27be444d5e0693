"""Property tests: whatever the agents do, the receding-horizon loop keeps a sane robot.

Hypothesis places agents at random -- far away, overlapping each other, inside the robot, glued to
its link origins or its end-effector, teleporting or ambushing it, with huge or tiny radii and wild
velocities -- through whole replans of ``two_link_hrc`` and ``itri_hrc``: the scenario's agents are
replaced by :class:`RandomAgents` (an :class:`~planner.agents.world.AgentModel`) and 20 control
steps run, from the scenario's start or from a random state moving at up to 90 % of the velocity
limits (from which every joint can still stop inside its range). Never an exception, never NaN in
the state, and no logged q, q̇, q̈ beyond the robot's joint position, velocity and acceleration
limits (1e-9 tolerance)."""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner.agents.world import (
    AgentModel,
    AgentSnapshot,
    ellipsoid_matrices,
    rotation_2d,
    rotation_rpy,
)
from planner.scenario.loader import load_scenario
from planner.simulation import RunOptions, Simulation

TOL = 1e-9
STEPS = 20
N_AGENTS = 3
PLACEMENTS = ("free", "link", "end_effector", "overlap", "teleport", "ambush")
FAR = 50.0  # m: an agent "far" away does not constrain the robot


@dataclass
class AgentSpec:
    """How one random agent moves (drawn by hypothesis)."""

    placement: str  # "far" or one of PLACEMENTS ("ambush": far, then on a link from some step)
    link: int  # link ellipsoid to sit on ("link"), agent to overlap ("overlap")
    offset: np.ndarray  # (m,) from that anchor, or the position ("free")
    radii: np.ndarray  # (m,)
    angles: np.ndarray  # (3,) rotation (planar: the first)
    velocity: np.ndarray  # (m,) true velocity reported, and drift of a free agent
    seed: int  # teleports


@dataclass
class RandomAgents:
    """An :class:`AgentModel` whose ellipsoids follow :class:`AgentSpec` s, some of them tracking
    the robot's current links (read from the simulation at each call)."""

    dim: int
    dt: float
    specs: list[AgentSpec] = field(default_factory=list)
    sim: Simulation | None = None
    kind: str = "human"
    groups: dict[str, list[int]] = field(default_factory=dict)

    @property
    def n_agents(self) -> int:
        return N_AGENTS

    @property
    def radii(self) -> np.ndarray:
        return np.array([s.radii for s in self.specs])

    def rotations(self, step: int) -> np.ndarray:
        if not self.specs:  # before the first example (the set's priming at construction)
            return np.broadcast_to(np.eye(self.dim), (N_AGENTS, self.dim, self.dim)).copy()
        if self.dim == 2:
            return np.array([rotation_2d(float(s.angles[0])) for s in self.specs])
        return np.array([rotation_rpy(s.angles) for s in self.specs])

    def snapshot(self, step: int) -> AgentSnapshot:
        if self.sim is None:  # measured before the simulation is attached (a set's priming)
            centers = np.full((N_AGENTS, self.dim), FAR)
            unit = np.broadcast_to(np.eye(self.dim), (N_AGENTS, self.dim, self.dim)).copy()
            return AgentSnapshot(centers, unit, np.zeros((N_AGENTS, self.dim)))
        robot, m = self.sim.robot, self.dim
        n = robot.n
        state = robot.link_state(self.sim.z[:n], self.sim.z[n:])
        ee = robot.end_effector(self.sim.z[:n]).pos
        centers = np.zeros((N_AGENTS, m))
        t = step * self.dt
        for i, s in enumerate(self.specs):
            if s.placement == "far" or (s.placement == "ambush" and step < s.seed % STEPS):
                centers[i] = np.full(m, FAR) + s.offset
            elif s.placement == "free":
                centers[i] = s.offset + s.velocity * t
            elif s.placement in ("link", "ambush"):
                centers[i] = state.center[s.link % robot.n_ell] + s.offset
            elif s.placement == "end_effector":
                centers[i] = ee + s.offset
            elif s.placement == "overlap":
                centers[i] = centers[max(i - 1, 0)] + s.offset  # on top of the previous one
            else:  # a new random place near the robot at every step
                rng = np.random.default_rng([s.seed, abs(step), int(step < 0)])  # (−T_c: priming)
                centers[i] = rng.uniform(-0.8, 0.8, m)
        matrices = ellipsoid_matrices(self.rotations(step), self.radii)
        velocities = np.array([s.velocity for s in self.specs])
        return AgentSnapshot(centers, matrices, velocities)


assert isinstance(RandomAgents(2, 0.01), AgentModel)  # the protocol the simulation expects


@dataclass
class Setup:
    sim: Simulation
    agents: RandomAgents


_SETUPS: dict[str, Setup] = {}


def setup(name: str) -> Setup:
    """One simulation per scenario, reused across examples (reset before each)."""
    if name not in _SETUPS:
        base = load_scenario(name)
        agents = RandomAgents(base.robot.task_dim, base.dt)
        scenario = dataclasses.replace(base, agents=agents)
        sim = Simulation(scenario, RunOptions(stop_at_goal=False))
        agents.sim = sim
        _SETUPS[name] = Setup(sim, agents)
    return _SETUPS[name]


finite = {"allow_nan": False, "allow_infinity": False}
radius = st.one_of(
    st.sampled_from([1e-6, 1e-3, 50.0, 1e3]),  # tiny and huge
    st.floats(0.01, 1.0, **finite),
)


def agent_spec(m: int) -> st.SearchStrategy[AgentSpec]:
    vec = st.lists(st.floats(-1.0, 1.0, **finite), min_size=m, max_size=m).map(np.array)
    small = st.one_of(st.just(np.zeros(m)), vec.map(lambda v: 0.05 * v))
    speed = st.one_of(st.just(np.zeros(m)), vec, vec.map(lambda v: 50.0 * v))
    return st.builds(
        AgentSpec,
        placement=st.one_of(st.just("far"), st.sampled_from(PLACEMENTS)),
        link=st.integers(0, 5),
        offset=st.one_of(small, vec),
        radii=st.lists(radius, min_size=m, max_size=m).map(np.array),
        angles=st.lists(st.floats(-np.pi, np.pi, **finite), min_size=3, max_size=3).map(np.array),
        velocity=speed,
        seed=st.integers(0, 2**31 - 1),
    )


@dataclass(frozen=True)
class Start:
    """A start state: the scenario's (None) or fractions of the joint ranges and speed limits."""

    where: np.ndarray | None = None  # (7,) in [0, 1]: position within the recoverable range
    speed: np.ndarray | None = None  # (7,) in [-1, 1]: fraction of the velocity limit


def start_state(sim: Simulation, start: Start) -> np.ndarray:
    """z_0 from which every joint can still stop inside its limits at full deceleration."""
    robot = sim.robot
    n = robot.n
    if start.where is None or start.speed is None:
        return sim.z.copy()
    qd = 0.9 * start.speed[:n] * robot.qd_limit
    stop = qd**2 / (2.0 * robot.acc_limit) + 0.02  # braking distance plus a margin (rad)
    lo = robot.q_lower + np.where(qd < 0, stop, 0.02)
    hi = robot.q_upper - np.where(qd > 0, stop, 0.02)
    q = lo + start.where[:n] * (hi - lo)
    return np.concatenate([q, qd])


def run_and_check(
    name: str,
    specs: list[AgentSpec],
    formulation: str,
    start: Start | None = None,
    prediction: str = "point",
) -> None:
    s = setup(name)
    s.agents.specs = specs
    sim = s.sim
    sim.set_options(RunOptions(formulation=formulation, stop_at_goal=False, prediction=prediction))
    sim.reset()
    sim.z = start_state(sim, start or Start())
    robot = sim.robot
    n = robot.n
    with np.errstate(all="ignore"):  # extreme radii may overflow in the SI: not a failure
        for _ in range(STEPS):
            sim.step()  # must not raise
            assert np.all(np.isfinite(sim.z)), f"state not finite: {sim.z}"
    assert len(sim.log.steps) == STEPS
    assert len(sim.log.replans) == -(-STEPS // sim.config.Tc)  # a replan every T_c steps
    # the loop turns a planner exception into a brake: that must not be how it "survives"
    errors = [r["status"] for r in sim.log.replans if str(r["status"]).startswith("error")]
    assert not errors, f"{len(errors)} replans raised in the planner, e.g. {errors[0]}"
    for k, rec in enumerate(sim.log.steps):
        where = f"step {k} ({sim.log.replans[k // sim.config.Tc]['status']})"
        for key, value in (("q", rec.q), ("qd", rec.qd), ("qdd", rec.qdd)):
            assert value.shape == (n,) and np.all(np.isfinite(value)), f"{where}: {key} {value}"
        assert np.all(rec.q >= robot.q_lower - TOL), f"{where}: q {rec.q} below the limits"
        assert np.all(rec.q <= robot.q_upper + TOL), f"{where}: q {rec.q} above the limits"
        assert np.all(np.abs(rec.qd) <= robot.qd_limit + TOL), f"{where}: q̇ {rec.qd}"
        assert np.all(np.abs(rec.qdd) <= robot.acc_limit + TOL), f"{where}: q̈ {rec.qdd}"
    # the state after the last step too
    assert np.all(np.abs(sim.z[n:]) <= robot.qd_limit + TOL)
    assert np.all((sim.z[:n] >= robot.q_lower - TOL) & (sim.z[:n] <= robot.q_upper + TOL))


SETTINGS = settings(
    max_examples=20,
    deadline=None,
    derandomize=True,  # the same examples on every run (a CI failure reproduces locally)
    suppress_health_check=[HealthCheck.too_slow],
)


@pytest.mark.parametrize("name", ["two_link_hrc", "itri_hrc"])
def test_random_agents_never_break_the_loop(name: str) -> None:
    m = load_scenario(name).robot.task_dim

    @SETTINGS
    @given(
        specs=st.lists(agent_spec(m), min_size=N_AGENTS, max_size=N_AGENTS),
        formulation=st.sampled_from(["qps", "qp"]),
        prediction=st.sampled_from(["point", "set"]),
        start=st.one_of(
            st.just(Start()),
            st.builds(
                Start,
                where=st.lists(st.floats(0, 1, **finite), min_size=7, max_size=7).map(np.array),
                speed=st.lists(st.floats(-1, 1, **finite), min_size=7, max_size=7).map(np.array),
            ),
        ),
    )
    def check(specs: list[AgentSpec], formulation: str, prediction: str, start: Start) -> None:
        run_and_check(name, specs, formulation, start, prediction)
        fallbacks.extend(r["fallback"] for r in setup(name).sim.log.replans)

    fallbacks: list[str | None] = []
    check()
    replans = -(-STEPS // setup(name).sim.config.Tc)
    assert len(fallbacks) >= SETTINGS.max_examples * replans  # every example ran whole
    print(f"\n{name}: {len(fallbacks)} replans, fallbacks {Counter(fallbacks)}")


@pytest.mark.parametrize("prediction", ["point", "set"])
@pytest.mark.parametrize("name", ["two_link_hrc", "itri_hrc"])
def test_every_agent_on_the_robot(name: str, prediction: str) -> None:
    """The worst case, explicitly: every agent centred on a link origin, then on the gripper."""
    m = load_scenario(name).robot.task_dim
    zero = np.zeros(m)
    for placement in ("link", "end_effector"):
        specs = [
            AgentSpec(placement, i, zero, np.full(m, 0.05), np.zeros(3), zero, 0)
            for i in range(N_AGENTS)
        ]
        run_and_check(name, specs, "qps", prediction=prediction)
        # no plan keeps SI ≤ S_a: every replan falls back (brake, or the evasive soft QP)
        assert all(r["fallback"] in ("brake", "evade") for r in setup(name).sim.log.replans)
