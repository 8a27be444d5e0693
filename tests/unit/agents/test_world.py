"""Ground-truth agent motion (planner.agents.world) and inverse kinematics (planner.model.ik)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from planner.agents.human import HumanAgents
from planner.agents.master_robot import MasterRobotAgents, SpeedProfile
from planner.agents.world import AgentModel, Keyframes, min_jerk
from planner.exceptions import SpecError
from planner.model.ik import solve_ik, track_path
from planner.model.robot import load_robot
from planner.scenario.loader import list_scenarios, load_scenario

SCENARIOS = ["itri_hrc", "itri_rrc", "two_link_hrc", "two_link_rrc"]


@pytest.fixture(scope="module")
def scenarios():
    return {name: load_scenario(name) for name in list_scenarios()}


# --------------------------------------------------------------------------------------------
# Keyframes and speed profiles
# --------------------------------------------------------------------------------------------


def test_min_jerk_boundary_values():
    s, ds = min_jerk(np.array([-1.0, 0.0, 0.5, 1.0, 2.0]))
    np.testing.assert_allclose(s, [0.0, 0.0, 0.5, 1.0, 1.0])
    np.testing.assert_allclose(ds, [0.0, 0.0, 1.875, 0.0, 0.0])


def test_keyframes_interpolate_rest_and_clamp():
    kf = Keyframes(np.array([0.0, 1.0, 3.0]), np.array([[0.0, 1.0], [2.0, 1.0], [-1.0, 0.0]]))
    v, r = kf(np.array([-1.0, 0.0, 1.0, 3.0, 5.0]))
    np.testing.assert_allclose(v, [[0, 1], [0, 1], [2, 1], [-1, 0], [-1, 0]])
    np.testing.assert_allclose(r, 0.0, atol=1e-15)
    t = np.linspace(0.05, 2.95, 37)
    h = 1e-6
    fd = (kf(t + h)[0] - kf(t - h)[0]) / (2 * h)
    np.testing.assert_allclose(kf(t)[1], fd, atol=1e-7)


def test_keyframes_reject_unsorted_times():
    with pytest.raises(ValueError):
        Keyframes(np.array([0.0, 0.0]), np.zeros((2, 1)))


@pytest.mark.parametrize("length", [0.05, 0.3017, 0.7778])
def test_speed_profile_bounds_and_arrives(length):
    prof = SpeedProfile(length, 0.33, 0.3)
    t = np.linspace(-0.1, prof.duration + 0.1, 4001)
    s, v = prof(t)
    assert v.max() <= 0.33 + 1e-12
    assert s[0] == 0.0
    assert s[-1] == pytest.approx(length, abs=1e-12)
    assert np.all(np.diff(s) >= -1e-15)
    np.testing.assert_allclose(np.gradient(s, t)[5:-5], v[5:-5], atol=2e-3)
    assert v[0] == 0.0 and v[-1] == 0.0


# --------------------------------------------------------------------------------------------
# Every scenario's agents
# --------------------------------------------------------------------------------------------


def _times(agents) -> np.ndarray:
    return np.linspace(0.0, agents.duration + 0.3, 97)


@pytest.mark.parametrize("name", SCENARIOS)
def test_agents_follow_the_protocol(scenarios, name):
    agents = scenarios[name].agents
    assert isinstance(agents, AgentModel)
    assert agents.kind == ("human" if name.endswith("hrc") else "robot")
    expected = {"two_link_hrc": 8, "two_link_rrc": 2, "itri_hrc": 20, "itri_rrc": 3}[name]
    assert agents.n_agents == expected  # Tables 5.2 and 5.4: 2·N_e·N_o·N constraints
    m = agents.dim
    snap = agents.snapshot(0)
    assert snap.centers.shape == (expected, m)
    assert snap.matrices.shape == (expected, m, m)
    assert snap.velocities.shape == (expected, m)
    assert agents.radii.shape == (expected, m)
    assert agents.rotations(0).shape == (expected, m, m)
    for members in agents.groups.values():
        assert members and all(0 <= i < expected for i in members)


@pytest.mark.parametrize("name", SCENARIOS)
def test_matrices_are_the_ellipsoids_of_radii_and_axes(scenarios, name):
    agents = scenarios[name].agents
    for step in (0, 57, 123, 201):
        snap, rot = agents.snapshot(step), agents.rotations(step)
        eye = np.broadcast_to(np.eye(agents.dim), rot.shape)
        np.testing.assert_allclose(np.swapaxes(rot, -1, -2) @ rot, eye, atol=1e-12)
        np.testing.assert_allclose(snap.matrices, np.swapaxes(snap.matrices, -1, -2), atol=1e-9)
        assert np.all(np.linalg.eigvalsh(snap.matrices) > 0)
        # surface points c + R (r ∘ u) lie on (x − c)ᵀ P (x − c) = 1
        u = np.eye(agents.dim)
        pts = np.einsum("iab,ikb->ika", rot, u[None] * agents.radii[:, None])
        val = np.einsum("ika,iab,ikb->ik", pts, snap.matrices, pts)
        np.testing.assert_allclose(val, 1.0, rtol=1e-9)


@pytest.mark.parametrize("name", SCENARIOS)
def test_velocities_are_the_derivative_of_the_centres(scenarios, name):
    agents = scenarios[name].agents
    h = 1e-6
    for t in _times(agents)[1::6]:
        v = agents.snapshot_at(t).velocities
        fd = (agents.snapshot_at(t + h).centers - agents.snapshot_at(t - h).centers) / (2 * h)
        np.testing.assert_allclose(v, fd, atol=1e-6)


@pytest.mark.parametrize("name", SCENARIOS)
def test_motion_is_continuous_and_rests_at_the_ends(scenarios, name):
    agents = scenarios[name].agents
    steps = np.arange(0, round((agents.duration + 0.3) / agents.dt))
    snaps = [agents.snapshot(int(k)) for k in steps]
    centers = np.array([s.centers for s in snaps])
    vel = np.array([s.velocities for s in snaps])
    vmax = np.linalg.norm(vel, axis=-1).max()
    jumps = np.linalg.norm(np.diff(centers, axis=0), axis=-1).max()
    assert jumps <= vmax * agents.dt * 1.01 + 1e-12
    np.testing.assert_allclose(vel[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(vel[-1], 0.0, atol=1e-12)
    # the agents come back to where they started
    np.testing.assert_allclose(centers[-1], centers[0], atol=1e-9)
    # step-level central differences (what a T_c-sampled estimator sees) agree to O(Δt²)
    fd = (centers[2:] - centers[:-2]) / (2 * agents.dt)
    np.testing.assert_allclose(fd, vel[1:-1], atol=0.02 * max(vmax, 1e-3))


# --------------------------------------------------------------------------------------------
# Scenario specifics (section 2.3.4)
# --------------------------------------------------------------------------------------------


def test_two_link_human_left_hand_matches_the_text(scenarios):
    agents = scenarios["two_link_hrc"].agents
    assert isinstance(agents, HumanAgents)
    i = agents.names.index("left_hand")
    np.testing.assert_allclose(agents.radii[i], [0.15, 0.03])
    t = np.arange(0.0, agents.duration + 0.5, 0.005)
    c, rot, v = agents.pose(t)
    np.testing.assert_allclose(c[0, i], [0.65, -0.22])
    np.testing.assert_allclose(c[:, i, 1], -0.22)  # along the X-axis only
    np.testing.assert_allclose(
        rot[:, i], np.broadcast_to(np.eye(2), rot[:, i].shape), atol=1e-15
    )  # long axis along x
    leftmost = c[:, i, 0] - 0.15
    assert leftmost.min() == pytest.approx(0.3, abs=1e-9)
    assert c[-1, i, 0] == pytest.approx(0.65)  # returns
    k_min = int(np.argmin(c[:, i, 0]))
    vx = v[:, i, 0]
    assert np.all(vx[:k_min] <= 1e-12) and np.all(vx[k_min:] >= -1e-12)  # out, pause, back
    assert 0.2 < np.abs(vx).max() < 1.0  # a bell-shaped velocity of a human reach (Fig. 2.8)
    # six circles of radius 0.06 to the right of the workspace; the right hand does not move
    body = agents.groups["body"]
    assert len(body) == 6
    np.testing.assert_allclose(agents.radii[body], 0.06)
    assert np.all((c[:, body, 0] > 0.75) & (c[:, body, 0] < 0.95))
    j = agents.names.index("right_hand")
    np.testing.assert_allclose(c[:, j], np.broadcast_to(c[0, j], c[:, j].shape))
    np.testing.assert_allclose(agents.radii[j], [0.15, 0.03])


def test_two_link_right_hand_is_in_the_way_of_the_straight_path(scenarios):
    scn = scenarios["two_link_hrc"]
    robot, agents = scn.robot, scn.agents
    j = agents.names.index("right_hand")
    snap = agents.snapshot(0)
    q = scn.q_start
    worst = np.inf
    for y in np.linspace(0.3, -0.3, 25):
        q = solve_ik(robot, np.array([0.4, y]), q_seed=q, restarts=0).q
        worst = min(
            worst, _min_d2(robot.link_state(q, 0 * q), snap.centers[[j]], snap.matrices[[j]]).min()
        )
    assert worst < 1.0


def test_itri_fists_reach_the_stated_farthest_positions(scenarios):
    agents = scenarios["itri_hrc"].agents
    t = np.arange(0.0, agents.duration + 0.5, 0.01)
    c = agents.pose(t)[0]
    for side, target in (("left", [0.234, 0.201, -0.011]), ("right", [0.255, 0.527, -0.007])):
        i = agents.names.index(f"{side}_fist")
        dist = np.linalg.norm(c[:, i] - target, axis=-1)
        assert dist.min() < 0.02
        assert dist[0] > 0.2  # at rest the fists are away from E
    np.testing.assert_allclose(c[-1], c[0], atol=1e-12)


def test_itri_human_is_twenty_ellipsoids_on_a_rigid_skeleton(scenarios):
    agents = scenarios["itri_hrc"].agents
    names = agents.names
    assert len(names) == 20
    for side in ("left", "right"):
        assert (
            sum(
                n.startswith(side) and n.split("_", 1)[1] in ("thigh", "shank", "foot")
                for n in names
            )
            == 3
        )
        assert sum(n.startswith(side) for n in names) == 8  # 3 leg + 5 arm
    motion = agents.motion
    rest = motion.joints(0.0)
    reach = motion.joints(1.5)
    for e in motion.ellipsoids:
        a, b = e.bone
        l0 = np.linalg.norm(rest[b] - rest[a])
        assert np.linalg.norm(reach[b] - reach[a]) == pytest.approx(l0, abs=1e-12)
        if e.at == 0.5:  # the long radius is half the bone's length (section 2.3.4)
            assert e.radii[0] == pytest.approx(0.5 * l0, abs=1e-4)
    # the worker leans forward (toward the robot, -x) and comes back
    assert reach["head_top"][0] < rest["head_top"][0] - 0.15


def _master_ee(agents: MasterRobotAgents, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    q, qd = agents.joint_state_at(t)
    ee = agents.robot.end_effector(q)
    vel = np.einsum("tmn,tn->tm", ee.jac, qd) @ agents.base_rot.T
    return agents.end_effector_position(q), vel


@pytest.mark.parametrize(
    ("name", "s_m", "e_m", "vmax", "dwell"),
    [
        ("two_link_rrc", [0.7517, -0.2], [0.45, -0.2], 0.33, 1.0),
        ("itri_rrc", [0.9, 0.4, 0.15], [0.15, 0.2, 0.1], 0.583, 0.0),
    ],
)
def test_master_follows_its_path_within_the_speed(scenarios, name, s_m, e_m, vmax, dwell):
    agents = scenarios[name].agents
    assert isinstance(agents, MasterRobotAgents)
    s_m, e_m = np.array(s_m), np.array(e_m)
    t = np.arange(0.0, agents.duration + 0.2, 0.002)
    x, v = _master_ee(agents, t)
    u = (e_m - s_m) / np.linalg.norm(e_m - s_m)
    rel = x - s_m
    off_path = np.linalg.norm(rel - np.outer(rel @ u, u), axis=-1)
    assert off_path.max() < 1e-4
    assert np.all((rel @ u > -1e-6) & (rel @ u < np.linalg.norm(e_m - s_m) + 1e-6))
    speed = np.linalg.norm(v, axis=-1)
    assert speed.max() <= 1.01 * vmax
    assert speed.max() >= 0.99 * vmax  # it does move at the stated speed
    np.testing.assert_allclose(x[0], s_m, atol=1e-9)
    np.testing.assert_allclose(x[-1], s_m, atol=1e-9)
    at_end = np.linalg.norm(x - e_m, axis=-1) < 1e-6
    assert at_end.any()
    assert at_end.sum() * 0.002 >= dwell - 0.01
    # the agents are its link ellipsoids: the FK map reproduces the snapshot
    for step in (0, 77, 150, 240):
        snap = agents.snapshot(step)
        q = agents.joint_position(step)
        centers, matrices = agents.ellipsoids_from_joints(q)
        np.testing.assert_allclose(centers, snap.centers, atol=1e-12)
        np.testing.assert_allclose(matrices, snap.matrices, atol=1e-9)
        vel = agents.ellipsoid_velocities(q, agents.joint_velocity(step))
        np.testing.assert_allclose(vel, snap.velocities, atol=1e-12)
    q = agents.joint_state_at(t)[0]
    assert np.all(q >= agents.robot.q_lower) and np.all(q <= agents.robot.q_upper)


def test_two_link_master_links_lie_to_the_right(scenarios):
    agents = scenarios["two_link_rrc"].agents
    t = np.arange(0.0, agents.duration, 0.01)
    q = agents.joint_state_at(t)[0]
    frames = agents.robot.chain.joint_frames(q)
    elbow = frames[:, 1, :2, 3] + agents.base_position
    ee = agents.end_effector_position(q)
    assert np.all(elbow[:, 0] > ee[:, 0])
    np.testing.assert_allclose(agents.base_position, [0.75, 0.2])


def test_master_batched_fk_matches_per_step(scenarios):
    agents = scenarios["itri_rrc"].agents
    q = np.array([agents.joint_position(k) for k in (10, 20, 30)])
    centers, matrices = agents.ellipsoids_from_joints(q)
    assert centers.shape == (3, 3, 3) and matrices.shape == (3, 3, 3, 3)
    np.testing.assert_allclose(centers[1], agents.snapshot(20).centers, atol=1e-12)


# --------------------------------------------------------------------------------------------
# Inverse kinematics
# --------------------------------------------------------------------------------------------


def _min_d2(state, centers: np.ndarray, matrices: np.ndarray, n: int = 720) -> np.ndarray:
    """Sampled min of (x − x_c)ᵀ Q (x − x_c) over each planar agent surface, (N_e, No).

    Surface points x = c + L⁻ᵀ u with P = L Lᵀ and |u| = 1, independent of the world's axes.
    """
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    u = np.stack([np.cos(th), np.sin(th)], -1)
    chol = np.linalg.cholesky(matrices)
    pts = centers[:, None] + np.einsum("iba,pb->ipa", np.linalg.inv(chol), u)
    diff = pts[None] - state.center[:, None, None]
    return np.einsum("jipa,jab,jipb->jip", diff, state.Q, diff).min(-1)


@pytest.mark.parametrize("robot_name", ["two_link", "itri_7dof"])
def test_ik_reaches_forward_kinematics_targets(robot_name):
    robot = load_robot(robot_name)
    rng = np.random.default_rng(3)
    for _ in range(3):
        q_true = rng.uniform(0.8 * robot.q_lower, 0.8 * robot.q_upper)
        ee = robot.end_effector(q_true)
        axes = {}
        if robot.task_dim == 3:
            axes = dict(normal=ee.rotation[:, 0], sliding=ee.rotation[:, 1])
        res = solve_ik(robot, ee.pos, restarts=6, **axes)
        assert res.residual <= 1e-6
        assert np.all(res.q >= robot.q_lower) and np.all(res.q <= robot.q_upper)
        got = robot.end_effector(res.q)
        np.testing.assert_allclose(got.pos, ee.pos, atol=1e-6)
        if axes:
            np.testing.assert_allclose(got.rotation[:, :2], ee.rotation[:, :2], atol=1e-6)


def test_ik_is_deterministic_and_prefers_the_seed():
    robot = load_robot("two_link")
    a = solve_ik(robot, np.array([0.4, -0.3]), seed=5)
    b = solve_ik(robot, np.array([0.4, -0.3]), seed=5)
    np.testing.assert_array_equal(a.q, b.q)
    for seed_q in ([-0.9, 0.8], [-0.3, -0.8]):  # the two elbow branches
        q = solve_ik(robot, np.array([0.4, -0.3]), q_seed=np.array(seed_q)).q
        assert np.sign(q[1]) == np.sign(seed_q[1])


def test_ik_raises_on_unreachable_targets():
    two = load_robot("two_link")
    with pytest.raises(SpecError, match="unreachable"):
        solve_ik(two, np.array([0.6, 0.0]), restarts=3)  # beyond L1 + L2 = 0.535
    with pytest.raises(SpecError, match="3-D"):
        solve_ik(two, np.array([0.4, 0.0]), normal=np.array([1.0, 0.0, 0.0]))
    itri = load_robot("itri_7dof")
    with pytest.raises(SpecError, match="unreachable"):  # pointing straight down at S (2.3.4)
        solve_ik(
            itri,
            np.array([0.4, -0.4, 0.15]),
            normal=np.array([1.0, 0, 0]),
            sliding=np.array([0, -1.0, 0]),
            restarts=4,
        )


def test_track_path_is_continuous():
    robot = load_robot("itri_7dof")
    q0 = solve_ik(robot, np.array([0.4, 0.0, 0.3])).q
    s = np.linspace(0, 1, 101)[:, None]
    path = np.array([0.4, 0.0, 0.3]) + s * np.array([-0.1, 0.3, -0.1])
    qs = track_path(robot, path, q0)
    np.testing.assert_allclose(robot.end_effector(qs).pos, path, atol=1e-8)
    assert np.abs(np.diff(qs, axis=0)).max() < 0.05
    with pytest.raises(SpecError, match="unreachable"):
        track_path(robot, np.array([[0.4, 0.0, 0.3], [2.0, 0.0, 0.3]]), q0)


def test_route_pairs_are_consecutive():
    # the itertools.pairwise legs of a three-waypoint route chain end to start
    robot = load_robot("two_link")
    wps = np.array([[0.45, 0.0], [0.3, 0.2], [0.2, 0.35]])
    q0 = solve_ik(robot, wps[0], q_seed=np.array([0.3, 0.8])).q
    agents = MasterRobotAgents.from_route(
        robot,
        base_position=np.zeros(2),
        base_yaw=0.0,
        waypoints=wps,
        q_start=q0,
        max_speed=0.2,
        ramp_time=0.2,
        dwell=0.5,
        dt=0.01,
    )
    t = np.arange(0.0, agents.duration + 0.1, 0.01)
    x = agents.end_effector_position(agents.joint_state_at(t)[0])
    for w in wps:
        assert np.linalg.norm(x - w, axis=-1).min() < 1e-6
    for a, b in itertools.pairwise(x):
        assert np.linalg.norm(b - a) <= 0.2 * 0.01 * 1.01


def test_a_bone_along_its_reference_axis_still_gets_an_orthonormal_frame(scenarios):
    """A keyframed pose may turn a bone onto the axis its frame is referenced to (the check at
    load sees only the keyframes): the frame then takes another axis instead of 0/0 = NaN."""
    import dataclasses

    motion = scenarios["itri_hrc"].agents.motion
    t = np.linspace(0.0, 2.0, 7)
    centers, rotations, _ = motion.pose(t)
    bone_axis = rotations[..., 0]  # e1 of every ellipsoid at every t
    copy = dataclasses.replace(motion)
    object.__setattr__(copy, "_ref", bone_axis[3].copy())  # every reference along its bone
    centers2, rot2, _ = copy.pose(t)
    np.testing.assert_array_equal(centers2, centers)
    assert np.all(np.isfinite(rot2))
    eye = np.broadcast_to(np.eye(3), rot2.shape)
    np.testing.assert_allclose(np.swapaxes(rot2, -1, -2) @ rot2, eye, atol=1e-12)
    np.testing.assert_allclose(rot2[..., 0], bone_axis, atol=1e-15)  # e1 is still the bone
