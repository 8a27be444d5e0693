"""Drags of agents (planner.interaction): rigid group motion, suspended scripts, drag velocities,
and a master robot following its end-effector target through IK at its joint velocity limits."""

from __future__ import annotations

import numpy as np
import pytest

from planner.exceptions import EllipsafeError
from planner.interaction import InteractiveAgents
from planner.scenario import load_scenario
from planner.world import FreeEllipsoids, HumanAgents, Keyframes, rotation_2d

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
