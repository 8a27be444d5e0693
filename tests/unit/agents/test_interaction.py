"""Drags of agents (planner.agents.interaction): rigid group motion, suspended scripts, drag
velocities, and a master robot following its end-effector target through IK at its joint velocity
limits."""

from __future__ import annotations

import numpy as np
import pytest

from planner.agents.human import FreeEllipsoids, HumanAgents
from planner.agents.interaction import InteractiveAgents
from planner.agents.world import Keyframes, rotation_2d
from planner.exceptions import EllipsafeError
from planner.scenario.loader import load_scenario

DT = 0.01


def _worker() -> HumanAgents:
    """A hand moving along −x for 1 s and a fixed two-circle body."""
    motion = FreeEllipsoids(
        names=("hand", "body_a", "body_b"),
        radii=np.array([[0.15, 0.03], [0.06, 0.06], [0.06, 0.06]]),
        axes=np.stack([np.eye(2)] * 3),
        paths=(
            Keyframes(np.array([0.0, 1.0]), np.array([[0.65, -0.22], [0.45, -0.22]])),
            Keyframes(np.zeros(1), np.array([[0.82, -0.06]])),
            Keyframes(np.zeros(1), np.array([[0.82, 0.06]])),
        ),
    )
    return HumanAgents(motion, dt=DT, groups={"hand": [0], "body": [1, 2]})


def test_wrapper_is_transparent_without_drags() -> None:
    inner = _worker()
    agents = InteractiveAgents(inner, DT)
    assert (agents.kind, agents.n_agents, agents.dim) == ("human", 3, 2)
    for k in (0, 10, 50):
        a, b = agents.snapshot(k), inner.snapshot(k)
        np.testing.assert_array_equal(a.centers, b.centers)
        np.testing.assert_array_equal(a.velocities, b.velocities)
    np.testing.assert_array_equal(agents.radii, inner.radii)  # forwarded


def test_dragged_group_moves_rigidly_and_reports_the_drag_velocity() -> None:
    agents = InteractiveAgents(_worker(), DT, velocity_window_s=0.05)
    for k in range(20):
        agents.snapshot(k)
    anchor = agents.anchors()["body"]
    np.testing.assert_allclose(anchor.position, [0.82, 0.0])
    before = agents.snapshot(20).centers.copy()
    agents.grab("body", anchor.position, anchor.rotation)
    v = np.array([0.0, -0.4])  # m/s
    for k in range(21, 61):
        agents.drag("body", anchor.position + (k - 20) * DT * v)
        snap = agents.snapshot(k)
    np.testing.assert_allclose(snap.centers[1:], before[1:] + 40 * DT * v, atol=1e-12)
    np.testing.assert_allclose(snap.velocities[1:], np.stack([v, v]), atol=1e-9)  # the MSI sees it
    np.testing.assert_allclose(
        snap.centers[0], agents.inner.snapshot(60).centers[0]
    )  # hand: script
    # a quarter turn about the handle: the circles swap sides, the matrices turn with them
    rot = rotation_2d(np.pi / 2)
    agents.drag("body", anchor.position + 40 * DT * v, rot)
    snap = agents.snapshot(61)
    c = anchor.position + 40 * DT * v
    np.testing.assert_allclose(snap.centers[1], c + rot @ (before[1] - anchor.position), atol=1e-12)


def test_script_stays_suspended_until_resume_and_reset() -> None:
    agents = InteractiveAgents(_worker(), DT)
    agents.snapshot(0)
    start = agents.anchors()["hand"].position
    agents.grab("hand", start)
    agents.drag("hand", start + np.array([0.0, 0.2]))
    agents.release("hand")
    assert agents.held == {"hand"} and agents.dragging == set()
    for k in range(1, 80):  # the script would move the hand by 0.2 m along −x meanwhile
        snap = agents.snapshot(k)
    np.testing.assert_allclose(snap.centers[0], start + np.array([0.0, 0.2]))
    np.testing.assert_allclose(snap.velocities[0], 0.0)  # at rest where it was left
    agents.resume()
    assert agents.held == set()
    np.testing.assert_allclose(agents.snapshot(80).centers[0], agents.inner.snapshot(80).centers[0])
    agents.grab("hand", start)
    agents.drag("hand", start + np.array([0.1, 0.0]))
    agents.reset()
    assert agents.held == set()
    np.testing.assert_allclose(agents.snapshot(0).centers, agents.inner.snapshot(0).centers)


def test_newest_grab_owns_agents_of_overlapping_groups() -> None:
    inner = _worker()
    inner.groups["everything"] = [0, 1, 2]
    agents = InteractiveAgents(inner, DT)
    agents.snapshot(0)
    a = agents.anchors()
    agents.grab("everything", a["everything"].position)
    agents.drag("everything", a["everything"].position + np.array([0.0, 0.1]))
    agents.grab("hand", a["hand"].position + np.array([0.0, 0.1]))
    agents.drag("hand", a["hand"].position + np.array([0.0, 0.3]))
    snap = agents.snapshot(1)
    np.testing.assert_allclose(snap.centers[0], inner.snapshot(0).centers[0] + np.array([0.0, 0.3]))
    np.testing.assert_allclose(
        snap.centers[1:], inner.snapshot(0).centers[1:] + np.array([0.0, 0.1])
    )


def test_bad_drags_are_refused_with_a_message() -> None:
    agents = InteractiveAgents(_worker(), DT)
    with pytest.raises(EllipsafeError, match="no draggable group"):
        agents.grab("tail", np.zeros(2))
    with pytest.raises(EllipsafeError, match="finite"):
        agents.drag("hand", np.array([np.nan, 0.0]))


def test_master_follows_its_target_through_ik_at_its_velocity_limits() -> None:
    scenario = load_scenario("two_link_rrc")
    inner = scenario.agents
    agents = InteractiveAgents(inner, scenario.dt)
    for k in range(3):
        q = agents.joint_position(k)
        agents.snapshot(k)
    np.testing.assert_allclose(q, inner.joint_position(2))
    ee = agents.anchors()["master"].position
    np.testing.assert_allclose(ee, inner.end_effector_position(q), atol=1e-12)
    target = ee + np.array([-0.15, 0.05])
    agents.grab("master", ee)
    agents.drag("master", target)
    limit = inner.robot.qd_limit * scenario.dt
    prev = q
    for k in range(3, 200):
        snap = agents.snapshot(k)
        q = agents.joint_position(k)
        assert np.all(np.abs(q - prev) <= limit + 1e-12)  # never faster than the master can move
        prev = q
    np.testing.assert_allclose(inner.end_effector_position(q), target, atol=1e-6)
    np.testing.assert_allclose(snap.velocities, 0.0, atol=1e-9)  # arrived: at rest
    np.testing.assert_allclose(snap.centers, inner.ellipsoids_from_joints(q)[0])
    # out of reach: flagged, the master stays at its last reachable goal
    agents.drag("master", np.array([5.0, 5.0]))
    agents.snapshot(200)
    assert not agents.target_reachable
    # resume: back to the script at the same limits, then exactly on it
    agents.resume()
    for k in range(201, 600):
        q = agents.joint_position(k)
        agents.snapshot(k)
    np.testing.assert_allclose(q, inner.joint_position(599))


# -- drags within a person's motion bounds (MotionLimiter, PoseFollower) ------------------------

V_MAX, A_MAX = 2.0, 10.0


def _bounds_held(positions: np.ndarray, dt: float, v: float, a: float) -> None:
    """Speeds and accelerations from finite differences of the positions stay within bounds."""
    vel = np.diff(positions, axis=0) / dt
    acc = np.diff(vel, axis=0) / dt
    assert np.linalg.norm(vel, axis=-1).max() <= v * (1 + 1e-9)
    assert np.linalg.norm(acc, axis=-1).max() <= a * (1 + 1e-9)


def _time_optimal(d: float, v: float, a: float) -> float:
    """Rest-to-rest time over distance d at speed ≤ v and acceleration ≤ a (bang-coast-bang)."""
    return d / v + v / a if d >= v * v / a else 2.0 * np.sqrt(d / a)


@pytest.mark.parametrize("jump", [0.004, 0.05, 0.3, 1.5])
def test_a_limiter_reaches_a_still_target_exactly_within_its_bounds(jump: float) -> None:
    from planner.agents.followers import MotionLimiter

    target = np.array([0.6, -0.8]) * jump
    f = MotionLimiter(V_MAX, A_MAX, DT, np.zeros(2))
    path = [f.position.copy()] + [f.step(target) for _ in range(400)]
    path = np.array(path)
    _bounds_held(path, DT, V_MAX, A_MAX)
    dist = np.linalg.norm(path - target, axis=1)
    assert np.all(np.diff(dist) <= 1e-15)  # never past the target and back
    reached = int(np.argmax(dist == 0.0))
    assert dist[reached] == 0.0 and not f.velocity.any()  # on it, at rest
    assert reached * DT <= _time_optimal(jump, V_MAX, A_MAX) + 2 * DT  # and about as fast as can be
    assert not f.outrun


def test_a_limiter_follows_a_jumpy_pointer_and_says_when_it_is_outrun() -> None:
    """A pointer sent in jumps (every 12 steps, as a slow page does) along a path a person could
    make: the follower stays within the bounds, is never outrun, and ends on the pointer. A flick
    of 1 m in one event outruns it."""
    from planner.agents.followers import MotionLimiter

    rng = np.random.default_rng(7)
    t = np.arange(300) * DT
    pointer = np.stack([0.3 * np.sin(2.0 * t), 0.2 * np.cos(3.0 * t)], axis=1)  # ≤ 0.85 m/s
    sent = pointer[(np.arange(300) // 12) * 12]  # the page sends every 12th pose
    sent = sent + rng.normal(0.0, 0.002, sent.shape)  # and some jitter
    f = MotionLimiter(V_MAX, A_MAX, DT, sent[0])
    path = np.array([f.position.copy()] + [f.step(p) for p in sent])
    _bounds_held(path, DT, V_MAX, A_MAX)
    outruns = []
    for _ in range(100):  # the pointer stops: reached
        f.step(sent[-1])
        outruns.append(f.outrun)
    np.testing.assert_array_equal(f.position, sent[-1])
    assert not any(outruns)
    f.step(sent[-1] + np.array([1.0, 0.0]))  # a flick
    assert f.outrun
    assert np.linalg.norm(f.velocity) <= A_MAX * DT * (1 + 1e-9)  # it only starts to move


def test_a_limiter_refuses_bad_bounds_and_targets() -> None:
    from planner.agents.followers import MotionLimiter

    for v, a, dt in ((0.0, 1.0, 0.01), (1.0, -1.0, 0.01), (float("nan"), 1.0, 0.01), (1, 1, 0)):
        with pytest.raises(EllipsafeError):
            MotionLimiter(v, a, dt, np.zeros(2))
    f = MotionLimiter(1.0, 1.0, 0.01, np.zeros(2))
    for bad in (np.array([np.nan, 0.0]), np.zeros(3)):
        with pytest.raises(EllipsafeError):
            f.step(bad)
    assert not f.position.any()


def test_rotation_vectors_match_scipy() -> None:
    from scipy.spatial.transform import Rotation

    from planner.agents.followers import _rotation_matrix, _rotation_vector

    rng = np.random.default_rng(3)
    for w in [*rng.normal(size=(20, 3)), np.array([0.0, 0.0, np.pi - 1e-8]), np.zeros(3)]:
        r = Rotation.from_rotvec(w).as_matrix()
        np.testing.assert_allclose(_rotation_matrix(np.asarray(w)), r, atol=1e-12)
        np.testing.assert_allclose(
            _rotation_matrix(_rotation_vector(r)), r, atol=1e-7
        )  # log then exp: the same rotation (the vector itself wraps at π)
    for angle in (-3.0, -0.5, 0.0, 2.0):
        np.testing.assert_allclose(_rotation_vector(rotation_2d(angle)), [angle])


def test_a_flicked_group_moves_as_a_person_could_and_the_estimator_sees_that() -> None:
    """Drags within bounds (0.5 m/s, 4 m/s²): a 0.4 m flick of the body in one pointer event is
    followed within the bounds (the centres' finite differences and the velocities handed to the
    estimator), the group is outrun at first, reaches the pointer and stays rigid. Without
    limit_motion (paused) the same drag places the group at once."""
    v_max, a_max = 0.5, 4.0
    agents = InteractiveAgents(_worker(), DT, motion_bounds={"body": (v_max, a_max)})
    for k in range(5):
        agents.snapshot(k)
    anchor = agents.anchors()["body"]
    before = agents.snapshot(5).centers[1:].copy()
    agents.grab("body", anchor.position, anchor.rotation)
    jump = np.array([-0.4, 0.0])
    agents.drag("body", anchor.position + jump)
    centers, velocities, outrun = [], [], []
    for k in range(6, 200):
        snap = agents.snapshot(k)
        centers.append(snap.centers[1:].copy())
        velocities.append(snap.velocities[1:].copy())
        outrun.append("body" in agents.outrun)
    centers_a = np.array(centers)
    for j in range(2):
        _bounds_held(centers_a[:, j], DT, v_max, a_max)
    assert np.linalg.norm(np.array(velocities), axis=-1).max() <= v_max * (1 + 1e-9)
    assert outrun[0] and not outrun[-1]
    np.testing.assert_allclose(centers_a[-1], before + jump, atol=1e-12)
    np.testing.assert_allclose(
        centers_a[:, 1] - centers_a[:, 0],
        np.broadcast_to(before[1] - before[0], centers_a[:, 0].shape),
        atol=1e-12,
    )
    # the same drag while paused: the group is where the pointer is at once
    agents.drag("body", anchor.position)
    agents.limit_motion = False
    agents.drag("body", anchor.position + 2 * jump)
    np.testing.assert_allclose(agents.current_geometry()[0][1:], before + 2 * jump, atol=1e-12)
    assert agents.outrun == set()


def test_a_look_before_the_start_leaves_no_trace() -> None:
    """A set estimator first measures one sensor period before the start; a group then placed
    at the start (a drag while paused) must not move at the jump over that period (it read as
    7 m/s, and the true SI as 101)."""
    agents = InteractiveAgents(_worker(), DT, motion_bounds={"body": (0.5, 4.0)})
    agents.limit_motion = False  # paused
    before = agents.snapshot(-3).centers.copy()
    anchor = agents.anchors()["body"]
    agents.grab("body", anchor.position, anchor.rotation)
    agents.drag("body", anchor.position + np.array([-0.4, 0.0]))
    snap = agents.snapshot(0)
    np.testing.assert_allclose(snap.centers[1:], before[1:] + np.array([-0.4, 0.0]), atol=1e-12)
    np.testing.assert_array_equal(snap.velocities[1:], 0.0)


def test_a_turned_group_turns_within_the_bounds() -> None:
    """A quarter turn of the body about its handle in one event: no point of the group (centre
    plus radius) moves faster than the speed bound; it ends turned by 90°."""
    v_max, a_max = 0.5, 4.0
    agents = InteractiveAgents(_worker(), DT, motion_bounds={"body": (v_max, a_max)})
    agents.snapshot(0)
    anchor = agents.anchors()["body"]
    before = agents.snapshot(0).centers[1:].copy()
    agents.grab("body", anchor.position, anchor.rotation)
    agents.drag("body", anchor.position, rotation_2d(np.pi / 2))
    centers = np.array([agents.snapshot(k).centers[1:].copy() for k in range(1, 300)])
    radius = 0.06
    speed = np.linalg.norm(np.diff(centers, axis=0), axis=-1) / DT  # centre speed
    reach = np.linalg.norm(before - anchor.position, axis=-1) + radius
    assert np.all(
        speed * (reach / np.linalg.norm(before - anchor.position, axis=-1)) <= v_max * (1 + 1e-6)
    )
    turned = (before - anchor.position) @ rotation_2d(np.pi / 2).T + anchor.position
    np.testing.assert_allclose(centers[-1], turned, atol=1e-9)


def test_a_group_grabbed_mid_motion_slows_down_within_the_bounds() -> None:
    """The hand is grabbed halfway through its reach (about 0.3 m/s) and the pointer held
    still: the hand keeps its velocity and brakes at the acceleration bound back onto the
    pointer (before, it stopped dead in one step: about 30 m/s² against the bound of 4)."""
    v_max, a_max = 0.5, 4.0
    agents = InteractiveAgents(_worker(), DT, motion_bounds={"hand": (v_max, a_max)})
    centers = [agents.snapshot(k).centers[0].copy() for k in range(51)]
    speed = np.linalg.norm(centers[-1] - centers[-2]) / DT
    assert speed > 0.2
    anchor = agents.anchors()["hand"]
    agents.grab("hand", anchor.position, anchor.rotation)
    centers += [agents.snapshot(k).centers[0].copy() for k in range(51, 200)]
    path = np.array(centers)
    _bounds_held(path[40:], DT, v_max, a_max)
    overshoot = anchor.position[0] - path[51:, 0].min()  # the reach goes along −x
    np.testing.assert_allclose(overshoot, speed**2 / (2 * a_max), rtol=0.2)
    np.testing.assert_allclose(path[-1], anchor.position, atol=1e-9)


def test_a_group_placed_while_paused_is_at_rest_and_flagged_once() -> None:
    """Paused (limit_motion off), a drag places the hand 0.3 m away at once: no time passed, so
    after Play its truth velocity is zero (not the jump over the velocity window), and the
    placement is reported once to the estimator's owner (take_placement); a drag while playing
    is not a placement."""
    agents = InteractiveAgents(_worker(), DT, motion_bounds={"hand": (0.5, 4.0)})
    for k in range(20):
        agents.snapshot(k)
    assert not agents.take_placement()
    agents.limit_motion = False  # paused
    anchor = agents.anchors()["hand"]
    agents.grab("hand", anchor.position, anchor.rotation)
    agents.drag("hand", anchor.position + np.array([0.0, 0.3]))
    agents.release("hand")
    agents.limit_motion = True  # Play
    snap = agents.snapshot(20)
    np.testing.assert_allclose(snap.centers[0], anchor.position + np.array([0.0, 0.3]), atol=1e-12)
    np.testing.assert_array_equal(snap.velocities[0], 0.0)
    assert agents.take_placement() and not agents.take_placement()
    agents.drag("hand", anchor.position)  # playing: followed within the bounds
    agents.snapshot(21)
    assert not agents.take_placement()
    agents.limit_motion = False
    agents.resume("hand")  # back on its script at once, while paused
    assert agents.take_placement()
