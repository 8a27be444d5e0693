"""The browser demo's server without a browser: GUI handles and the drag handler drive the shared
simulation, which is stepped directly (the paced loop is off unless a test starts it)."""

from __future__ import annotations

import time
import urllib.request
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from app.web.labels import (
    CANDIDATES,
    DEFAULT_SIGMA,
    FORMULATIONS,
    candidate_label,
    noise_label,
    prediction_label,
)
from app.web.server import DemoApp
from app.web.shapes import lift
from app.web.status import status_markdown
from planner.safety.index import evaluate
from planner.simulation import DEFAULT_PREDICTION

QUAT_ID = np.array([1.0, 0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def app() -> Iterator[DemoApp]:
    demo = DemoApp("two_link_hrc", host="127.0.0.1", port=0, paced=False)
    demo.panel.settle_s = 0.0  # typed numbers are decided at once (test_typed_numbers_settle)
    yield demo
    demo.stop()


@pytest.fixture()
def fresh(app: DemoApp) -> DemoApp:
    """The shared app at its start with the scenario's options."""
    app.pause()
    if app.scenario.name != "two_link_hrc":
        app.panel.scenario.value = "two_link_hrc"
    app.panel.noise.value = noise_label(None)  # exact sensing (before the candidate: chance
    app.panel.sigma.value = DEFAULT_SIGMA  # modes keep candidate 2; before the prediction:
    app.panel.prediction.value = prediction_label(DEFAULT_PREDICTION)  # they refuse the set)
    app.panel.alpha.value = "0.05"
    app.panel.candidate.value = "1 (3.14)"
    app.panel.formulation.value = "QPS"
    app.panel.S_a.value = "1"
    app.panel.k_msi.value = "25"
    app.reset()
    return app


def _true_si(app: DemoApp, rec) -> float:
    """SI of a logged step recomputed from ground truth (not the logged value)."""
    sim = app.sim
    state = sim.robot.link_state(rec.q, rec.qd)
    terms = evaluate(sim.robot, state, rec.centers, rec.matrices, rec.velocities, sim.config.safety)
    return float(terms.si)


def _drag(app: DemoApp, group: str, path: np.ndarray, steps_per_point: int = 1) -> None:
    """Grab a group's handle, move it along ``path`` (task space) while the simulation runs."""
    start = app.agents.anchors()[group].position
    app.on_drag(group, "start", lift(start), QUAT_ID)
    for p in path:
        app.on_drag(group, "update", lift(p), QUAT_ID)
        app.advance(steps_per_point)
    app.on_drag(group, "end", lift(path[-1]), QUAT_ID)


def test_server_listens_on_localhost_with_a_free_port(app: DemoApp) -> None:
    assert app.server.get_host() == "127.0.0.1"
    assert app.server.get_port() > 0
    with urllib.request.urlopen(app.url, timeout=10) as resp:
        assert resp.status == 200
        assert b"<html" in resp.read(2000).lower()


def test_scene_holds_robot_ellipsoids_agents_and_handles(app: DemoApp) -> None:
    scene = app.scene
    assert len(scene.link_frames) == app.sim.robot.n_ell
    assert len(scene.agent_frames) == app.agents.n_agents
    assert set(scene.handles) == set(app.agents.groups)
    assert len(scene.contours) == 2 * app.sim.robot.n_ell


def _park_hands(app: DemoApp) -> None:
    """Both hands held out of the robot's way (its straight run from S to E is then free)."""
    for group, where in (("right_hand", (0.75, 0.5)), ("left_hand", (0.75, -0.5))):
        _drag(app, group, np.array([where]), steps_per_point=0)


def test_hand_dragged_into_the_path_makes_the_plan_detour_and_stays_safe(fresh: DemoApp) -> None:
    app = fresh
    reference = DemoApp("two_link_hrc", port=0, paced=False)  # the same run, no hand in the way
    try:
        _park_hands(app)
        _park_hands(reference)
        # paused at S, the left hand is dragged onto the robot's path (its run to E bulges out to
        # x ≈ 0.53 around y = 0): the ellipse then spans x = 0.47 … 0.77 at y = 0
        hand = np.array([0.62, 0.0])
        parked = app.agents.anchors()["left_hand"].position
        _drag(app, "left_hand", parked + np.linspace(0, 1, 10)[:, None] * (hand - parked), 0)
        assert app.agents.held == {"left_hand", "right_hand"}
        Tc, n = app.scenario.Tc, app.sim.robot.n
        app.advance(Tc)
        reference.advance(Tc)
        np.testing.assert_allclose(app.sim.log.steps[-1].centers[7], hand)  # the world follows

        def clearance(sim) -> float:  # closest end-effector point to the hand: run and plan
            ee_plan = sim.robot.end_effector(sim.plan.z[:, :n]).pos
            ee_run = np.array([rec.ee for rec in sim.log.steps])
            return float(np.min(np.linalg.norm(np.concatenate([ee_run, ee_plan]) - hand, axis=1)))

        app.advance(40 - Tc)
        reference.advance(40 - Tc)
        assert clearance(app.sim) > clearance(reference.sim) + 0.05  # it goes around the hand
        worst = max(_true_si(app, rec) for rec in app.sim.log.steps)
        assert worst <= app.sim.config.safety.S_a + 1e-3
    finally:
        reference.stop()


def test_a_drag_is_measured_like_a_camera_would(fresh: DemoApp) -> None:
    """A drag while the simulation runs (drags then follow within the group's bounds; paused,
    they place it at rest): once the follower has caught up, the truth velocity and the
    estimator's are the pointer's."""
    app = fresh
    app.advance(3)
    app.agents.limit_motion = True  # as while playing (advance() steps the paused app)
    v = np.array([0.0, 0.3])  # m/s, the body dragged sideways
    start = app.agents.anchors()["body"].position
    dt = app.scenario.dt
    _drag(app, "body", start + dt * np.arange(1, 61)[:, None] * v)
    app.agents.limit_motion = False
    rec = app.sim.log.steps[-1]
    body = app.agents.groups["body"]
    np.testing.assert_allclose(rec.velocities[body], np.tile(v, (len(body), 1)), atol=1e-9)
    # the estimator got the dragged positions every T_c steps: it predicts the same velocity
    np.testing.assert_allclose(
        app.sim.prediction.velocities[0, body], np.tile(v, (len(body), 1)), atol=1e-9
    )


def test_switching_candidate_or_formulation_changes_the_planner_at_the_next_replan(
    fresh: DemoApp,
) -> None:
    app = fresh
    Tc = app.scenario.Tc
    app.advance(2 * Tc)
    old_decision = app.sim.decision
    app.panel.candidate.value = "2 (3.16)"
    assert app.sim.options.candidate == CANDIDATES["2 (3.16)"]
    assert app.sim.config.safety.candidate == 2
    new_decision = app.sim.decision
    assert new_decision is not old_decision and new_decision.prev is None  # not used yet
    app.advance(Tc)
    assert new_decision.prev is not None  # the next replan was made by the new planner
    assert new_decision.config.safety.candidate == 2

    qps_rows = app.sim.log.replans[-1]["n_safety_constraints"]
    app.panel.formulation.value = "QP"
    assert app.sim.config.formulation == FORMULATIONS["QP"]
    app.advance(Tc)
    qp_rows = app.sim.log.replans[-1]["n_safety_constraints"]
    all_rows = app.sim.config.N * 2 * app.sim.robot.n_ell * app.agents.n_agents
    assert qp_rows == all_rows > qps_rows  # QP: every row of (4.37); QPS: the selected ones


def test_the_prediction_dropdown_plans_against_the_set_and_says_what_it_slows_for(
    fresh: DemoApp,
) -> None:
    app = fresh
    app.panel.prediction.value = prediction_label("point")
    assert app.sim.options.prediction == "point"
    app.panel.prediction.value = prediction_label("set")
    assert app.sim.options.prediction == "set"
    app.advance(90)
    assert app.sim.prediction is not None and app.sim.prediction.set is not None
    assert any(s.inside_set is not None for s in app.sim.log.steps)
    app.draw()  # the grown ellipsoids are shown faintly, each containing its agent
    assert all(node.visible for node in app.scene.set_frames)
    for sphere, radii in zip(app.scene.set_spheres, app.agents.radii, strict=True):
        assert min(sphere.scale[:2]) >= min(radii) - 1e-9
    s = app.status()
    assert s["prediction"] == "set"
    assert "every motion within the agents' bounds" in status_markdown(s)
    # a point-only noise mode takes the point prediction with it, and says so
    app.panel.noise.value = noise_label("none")
    assert app.sim.mode == "none" and app.sim.options.prediction == "point"
    assert app.panel.prediction.value == prediction_label("point")
    assert "prediction = point" in app.messages[-1]
    app.panel.prediction.value = prediction_label("set")  # refused while that mode is on
    assert app.sim.options.prediction == "point" and app.sim.mode == "none"
    assert app.messages[-1].startswith("**Error:**") and "prediction 'point'" in app.messages[-1]
    assert app.panel.prediction.value == prediction_label("point")
    app.panel.noise.value = noise_label(None)
    app.panel.prediction.value = prediction_label("set")
    app.panel.noise.value = noise_label("kf")  # the filter's set is allowed
    assert app.sim.mode == "kf" and app.sim.options.prediction == "set"
    app.panel.noise.value = noise_label(None)
    app.panel.scenario.value = "itri_hrc"  # the prediction stays across a scenario switch
    assert app.sim.options.prediction == "set"
    assert app.panel.prediction.value == prediction_label("set")
    app.panel.prediction.value = prediction_label("point")
    app.draw()
    assert not any(node.visible for node in app.scene.set_frames)


def test_bad_gui_values_are_refused_with_a_message(fresh: DemoApp) -> None:
    app = fresh
    app.panel.S_a.value = "50"
    assert app.sim.config.safety.S_a == 1.0
    assert "refused" in app.messages[-1] and "S_a" in app.messages[-1]
    deadline = time.monotonic() + 5
    while app.panel.S_a.value != "1" and time.monotonic() < deadline:
        time.sleep(0.05)
    assert app.panel.S_a.value == "1"  # then the field shows the value in effect again
    app.panel.k_msi.value = "-3"
    assert app.sim.config.safety.k_msi == 25.0
    assert "refused" in app.panel.message.content
    app.panel.S_a.value = "0.8"  # inside the range: accepted, at the next replan
    assert app.sim.config.safety.S_a == 0.8
    app.advance(app.scenario.Tc)
    assert app.sim.decision.config.safety.S_a == 0.8
    app.advance(1)  # still alive


def test_an_exception_in_the_planner_is_reported_and_the_run_goes_on(fresh: DemoApp) -> None:
    app = fresh
    _park_hands(app)
    app.advance(6)
    decision = app.sim.decision

    def broken(*_args, **_kwargs):
        raise RuntimeError("injected failure")

    original = decision.replan
    decision.replan = broken  # type: ignore[method-assign]
    try:
        step = app.sim.step_index
        app.advance(2 * app.scenario.Tc)
        assert app.sim.step_index == step + 2 * app.scenario.Tc  # the loop kept stepping
        assert app.sim.plan.fallback == "brake"
        assert any("injected failure" in m for m in app.messages)
        app.update_status()
        assert "Braking" in app.panel.status.content
    finally:
        decision.replan = original  # type: ignore[method-assign]
    app.advance(30)
    assert app.sim.plan.fallback != "brake"  # recovered
    assert max(np.abs(r.qd).max() for r in app.sim.log.steps[-20:]) > 0.05  # moving again

    # an exception outside the planner's own guard (here: the world) in the paced loop
    agents = app.agents
    real = agents.snapshot
    calls = {"n": 0}

    def flaky(step: int):
        calls["n"] += 1
        if calls["n"] == 1:
            raise ValueError("sensor glitch")
        return real(step)

    agents.snapshot = flaky  # type: ignore[method-assign]
    try:
        app.start()
        app.play()
        step = app.sim.step_index
        deadline = time.monotonic() + 10
        while app.sim.step_index < step + 20 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert app.sim.step_index >= step + 20  # the control loop survived
        assert any("sensor glitch" in m for m in app.messages)
    finally:
        app.pause()
        del agents.snapshot
        app._stop.set()
        app._wake.set()
        for th in app._threads:
            th.join(timeout=5)
        app._threads.clear()
        app._stop.clear()


def test_an_agent_dragged_into_the_robot_brakes_it_and_the_run_recovers(fresh: DemoApp) -> None:
    app = fresh
    _park_hands(app)
    app.advance(20)
    n = app.sim.robot.n
    centers = app.sim.robot.link_state(app.sim.z[:n], app.sim.z[n:]).center
    home = app.agents.anchors()["left_hand"].position
    _drag(app, "left_hand", np.array([centers[1]]))  # a jump onto the second link
    app.advance(2 * app.scenario.Tc)
    assert app.sim.plan.fallback == "brake"
    app.update_status()
    assert "Braking" in app.panel.status.content
    assert "suspended until *Resume script* or reset" in app.panel.status.content
    loop = app.loop
    for app.loop in (True, False):  # a loop restart undoes the hold too: the status says so
        app.update_status()
        assert ("a loop restart is a reset" in app.panel.status.content) == app.loop
    app.loop = loop
    _drag(app, "left_hand", np.array([home]))  # taken away again
    app.advance(30)
    assert app.sim.plan.fallback != "brake"
    assert max(np.abs(r.qd).max() for r in app.sim.log.steps[-20:]) > 0.05  # moving again
    app.update_status()
    assert "Braking" not in app.panel.status.content
    app.panel.resume.value = True  # "Resume script"
    assert app.agents.held == set()


def test_status_markdown_names_every_quantity(fresh: DemoApp) -> None:
    app = fresh
    app.advance(5)
    text = status_markdown(app.status())
    for what in (
        "distance to goal",
        "SI now",
        "safety constraints in the QP",
        "solver status",
        "fallbacks",
        "real-time factor",
        "replan overruns",
    ):
        assert what in text


def test_run_buttons_and_view_toggles(fresh: DemoApp) -> None:
    app = fresh
    app.panel.run.value = "Step"
    assert app.sim.step_index == 1 and not app.playing
    app.panel.run.value = "Play"
    assert app.playing
    app.panel.run.value = "Pause"
    assert not app.playing
    app.panel.run.value = "Reset"
    assert app.sim.step_index == 0
    app.panel.speed.value = 0.5
    assert app.speed == 0.5
    app.panel.show_ellipsoids.value = False
    assert not any(f.visible for f in app.scene.link_frames)
    app.panel.show_ellipsoids.value = True
    app.panel.show_contours.value = False
    assert not any(c.visible for c in app.scene.contours)
    app.panel.show_contours.value = True


@pytest.mark.parametrize("name", ["two_link_rrc", "itri_hrc", "itri_rrc"])
def test_every_scenario_loads_draws_and_drags(app: DemoApp, name: str) -> None:
    app.pause()
    app.panel.scenario.value = name
    assert app.scenario.name == name
    assert float(app.panel.S_a.value) == app.scenario.params["S_a"]
    app.advance(3)
    app.draw()
    _assert_links_drawn_where_the_robot_is(app)
    group = next(iter(app.agents.groups))
    anchor = app.agents.anchors()[group].position
    m = app.agents.task_dim
    robot_master = app.agents.kind == "robot"
    before = app.agents.master_joints() if robot_master else app.agents.current_geometry()[0]
    _drag(app, group, np.array([anchor + 0.02 * np.eye(m)[0]]))
    assert group in app.agents.held
    app.advance(3)
    app.draw()
    _assert_links_drawn_where_the_robot_is(app)
    np.testing.assert_allclose(app.agents.anchors()[group].position, anchor + 0.02 * np.eye(m)[0])
    if robot_master:  # the master's joints follow its dragged end-effector
        assert app.scene.master_urdf is not None
        assert np.abs(app.agents.master_joints() - before).max() > 1e-3
    else:  # the group's ellipsoids moved with its handle, 2 cm along x
        idx = app.agents.groups[group]
        shift = app.agents.current_geometry()[0][idx] - before[idx]
        np.testing.assert_allclose(
            shift, np.broadcast_to(0.02 * np.eye(m)[0], shift.shape), atol=1e-9
        )


def _assert_links_drawn_where_the_robot_is(app: DemoApp) -> None:
    """The scene's link-ellipsoid frames sit at the link centres of the last logged state."""
    rec = app.sim.log.steps[-1]
    centers = app.sim.robot.link_state(rec.q, rec.qd).center
    drawn = np.array([node.position for node in app.scene.link_frames])
    np.testing.assert_allclose(drawn, lift(centers), atol=1e-6)


def test_serve_command_line() -> None:
    from app.cli.main import build_parser, main

    args = build_parser().parse_args(["serve"])
    assert (args.scenario, args.host, args.port) == ("two_link_hrc", "127.0.0.1", 8080)
    args = build_parser().parse_args(["serve", "--scenario", "itri_rrc", "--port", "0"])
    assert (args.scenario, args.port) == ("itri_rrc", 0)
    assert main(["serve", "--scenario", "no_such_scenario"]) == 2
    with pytest.raises(SystemExit):
        build_parser().parse_args(["serve", "--port", "70000"])


@pytest.mark.parametrize(
    ("fallback", "words"),
    [("brake", "Braking"), ("evade", "Evading"), ("kept_previous", "previous one"), (None, None)],
)
def test_status_explains_each_fallback(fresh: DemoApp, fallback: str | None, words: str) -> None:
    status = dict(fresh.status(), fallback=fallback)
    text = status_markdown(status)
    explained = [w for w in ("Braking", "Evading", "previous one") if w in text]
    assert explained == ([words] if words else [])


def test_sensor_controls_switch_noise_on_and_off(fresh: DemoApp) -> None:
    """The Sensor folder (Chapter 6): mode and σ take effect at the next replan and the robot
    keeps its state; the measurements are then noisy; the chance modes keep candidate 2 (the
    panel shows it); bad σ and α are refused with a message; "off" gives exact sensing back."""
    app = fresh
    app.advance(6)
    z = app.sim.z.copy()
    assert app.sim.sensor is None and "| sensor | exact |" in status_markdown(app.status())
    app.panel.sigma.value = 0.01
    app.panel.noise.value = noise_label("kf")
    assert app.sim.mode == "kf" and app.sim.sensor is not None and app.sim.sensor.sigma == 0.01
    np.testing.assert_array_equal(app.sim.z, z)
    assert "takes effect at the next replan" in app.messages[-1]
    app.advance(4 * app.scenario.Tc)
    measured = [s for s in app.sim.log.steps[-9:] if s.measured_centers is not None]
    error = np.concatenate([s.measured_centers - s.centers for s in measured])
    assert measured and 0 < np.abs(error).max() < 0.06  # σ = 1 cm
    assert "| sensor | kf, σ = 0.01 m |" in status_markdown(app.status())
    app.draw()  # the scene shows the last measurement
    assert app.scene.measured.visible
    np.testing.assert_allclose(app.scene.measured.points[:, :2], app.sim.measured, atol=2e-3)

    app.panel.noise.value = noise_label("chance")
    assert app.sim.config.safety.candidate == 2
    assert app.panel.candidate.value == candidate_label(2)
    app.panel.candidate.value = candidate_label(1)  # the chance constraints need candidate 2
    assert app.sim.config.safety.candidate == 2
    assert app.panel.candidate.value == candidate_label(2) and "candidate 2" in app.messages[-1]
    app.advance(app.scenario.Tc)
    assert app.sim.prediction is not None and app.sim.prediction.momentum_margin is not None

    app.panel.sigma.value = -0.01
    assert app.sim.sigma == 0.01 and "refused" in app.messages[-1]
    app.panel.alpha.value = "0.9"
    assert app.sim.alpha == 0.05 and "refused" in app.messages[-1]
    app.panel.alpha.value = "0.1"
    assert app.sim.alpha == 0.1 and "α = 0.1" in status_markdown(app.status())

    app.panel.noise.value = noise_label(None)
    assert app.sim.sensor is None and app.sim.noise is None
    app.advance(2 * app.scenario.Tc)
    last = [s for s in app.sim.log.steps[-6:] if s.measured_centers is not None][-1]
    np.testing.assert_array_equal(last.measured_centers, last.centers)
    app.draw()
    assert not app.scene.measured.visible


def test_sensor_units_follow_the_scenario(fresh: DemoApp) -> None:
    """A master robot's noise is on its joints: σ in rad; a switch brings exact sensing back."""
    app = fresh
    app.panel.noise.value = noise_label("kf")
    app.panel.scenario.value = "two_link_rrc"
    assert app.panel.sigma.label == "σ (rad)" and app.sim.mode is None
    assert app.panel.noise.value == noise_label(None)
    app.panel.noise.value = noise_label("kf")
    app.advance(2 * app.scenario.Tc)
    assert "rad" in status_markdown(app.status())
    app.panel.scenario.value = "two_link_hrc"
    assert app.panel.sigma.label == "σ (m)"


def test_a_noise_mode_the_dropdown_does_not_offer_is_shown_back(fresh: DemoApp) -> None:
    app = fresh
    app.panel.noise.value = noise_label("kf")
    app.panel.noise.value = "kalman"
    assert app.sim.mode == "kf" and app.messages[-1].startswith("**Error:**")
    assert "unknown noise handling 'kalman'" in app.messages[-1]
    assert app.panel.noise.value == noise_label("kf")  # the dropdown shows the mode in effect


def test_typed_numbers_settle_before_they_take_effect(fresh: DemoApp) -> None:
    """A browser sends every keystroke: typing "99" into S_a sends 9 and then 99. Only the
    settled value is decided on, so S_a = 9 never takes effect on the way to the refusal of
    99 (it did: a refused typo loosened the safety threshold), and the prefix "0" of "0.8" is
    never refused; a value being typed does not outlive a scenario switch."""
    app = fresh
    app.panel.settle_s = 0.3
    try:
        app.panel.S_a.value = "9"
        app.panel.S_a.value = "99"
        assert app.sim.config.safety.S_a == 1.0
        time.sleep(0.8)
        assert app.sim.config.safety.S_a == 1.0  # 9 never applied, 99 refused
        assert "S_a = 99 refused" in app.messages[-1] and "keeping 1" in app.messages[-1]
        assert app.panel.S_a.value == "1"
        app.messages.clear()
        app.panel.S_a.value = "0"
        app.panel.S_a.value = "0.8"
        time.sleep(0.8)
        assert app.sim.config.safety.S_a == 0.8
        assert not any("refused" in m for m in app.messages)  # "0" was only a prefix
        app.panel.k_msi.value = "40"
        app.panel.scenario.value = "two_link_rrc"
        time.sleep(0.8)
        assert app.sim.config.safety.k_msi == app.scenario.params["k_msi"] != 40.0
    finally:
        app.panel.settle_s = 0.0


def test_typed_numbers_are_read_from_the_text_as_typed(fresh: DemoApp) -> None:
    """The typed numbers are text fields read by the app: scientific notation and spaces read
    as numbers (a browser's number field turned 1e2 into 12), text that is no number is
    refused with a message and the field shows the value in effect (it stayed blank)."""
    app = fresh
    app.panel.alpha.value = " 1e-2 "
    assert app.sim.alpha == 0.01
    app.panel.k_msi.value = "4e1"
    assert app.sim.config.safety.k_msi == 40.0
    for text in ("abc", "", "1e9", "nan", "0x10"):
        app.panel.S_a.value = text
        assert app.sim.config.safety.S_a == 1.0
        assert "S_a" in app.messages[-1] and "refused" in app.messages[-1]
        assert app.panel.S_a.value == "1"  # shown again (settle_s = 0 here)
    assert "S_a = (empty) refused" in app.messages[-4]


def test_a_hand_dragged_ahead_of_the_robot_and_let_go_is_no_silent_violation(
    fresh: DemoApp,
) -> None:
    """The issue's new-user check: drag a hand ahead of the robot toward the goal and let go.
    With one predicted motion the robot, following the hand, is caught by its stop (SI over
    S_a under verified plans, the hand within its bounds); with the set no step is."""
    from planner.run_log import violation_counts

    app = fresh
    silent = {}
    for prediction in ("point", "set"):
        app.reset()
        app.panel.prediction.value = prediction_label(prediction)
        app.agents.limit_motion = True  # as while playing: the hand follows within its bounds
        app.advance(60)
        start = app.agents.anchors()["left_hand"].position
        path = start + np.linspace(0, 1, 40)[:, None] * (np.array([0.5, -0.2]) - start)
        _drag(app, "left_hand", path, steps_per_point=1)
        app.advance(150)
        counts = violation_counts(app.sim.log, app.sim.config.safety.S_a)
        assert counts["steps_outside_bounds"] == 0
        silent[prediction] = counts["silent_violations"]
        assert app.status()["binding"] is not None  # the status says what it slows for
        app.agents.resume()
    assert silent["point"] > 0 and silent["set"] == 0, silent


# -- looping, drags within a person's bounds, the description panel ----------------------------


def _run_to_goal(app: DemoApp, limit: int = 2000) -> int:
    """Steps until the robot is at its goal with the agents' script over."""
    for k in range(limit):
        if app.sim.at_goal(app.sim.z) and app.sim.t >= app.script_end():
            return k
        app.advance(1)
    raise AssertionError("never at the goal")


def test_the_loop_restarts_2_s_after_the_goal_and_the_plots_run_on(fresh: DemoApp) -> None:
    app = fresh
    app.panel.loop.value = True
    try:
        assert app.loop
        _run_to_goal(app)
        t_goal = app.sim.t
        hold = round(2.0 / app.scenario.dt)
        app.advance(hold - 2)
        assert app.loops == 0 and app.loop_countdown() is not None
        app.update_status()
        assert "starting again in" in app.panel.status.content
        app.advance(3)
        assert app.loops == 1
        assert app.sim.t < 0.05  # the robot back at its start, the script from t = 0
        np.testing.assert_allclose(app.sim.z[: app.sim.robot.n], app.scenario.q_start, atol=1e-2)
        si_t = app.plots.arrays()[0][0]
        assert np.all(np.diff(si_t) > 0) and si_t[-1] > t_goal + 1.9  # the plots run on
        app.update_status()
        assert "loop 2" in app.panel.status.content
        # off: at the goal it stays
        app.panel.loop.value = False
        _run_to_goal(app)
        app.advance(hold + 10)
        assert app.loops == 1
    finally:
        app.panel.loop.value = False


def test_the_loop_waits_while_a_handle_is_held(fresh: DemoApp) -> None:
    app = fresh
    app.set_loop(True)
    try:
        _run_to_goal(app)
        home = app.agents.anchors()["body"].position
        app.on_drag("body", "start", lift(home), QUAT_ID)  # a visitor holds the body's handle
        app.advance(round(3.0 / app.scenario.dt))
        assert app.loops == 0
        app.on_drag("body", "end", lift(home), QUAT_ID)
        app.advance(round(2.1 / app.scenario.dt))
        assert app.loops == 1 and app.agents.held == set()  # the restart undid the drag
    finally:
        app.set_loop(False)


def test_drag_bounds_come_from_the_scenario() -> None:
    from types import SimpleNamespace

    from app.web.session import drag_bounds

    bounds = SimpleNamespace(
        max_speed=np.array([2.0, 1.6, 1.6, 2.0]), max_acceleration=np.array([10.0, 8.0, 6.0, 9.0])
    )
    scenario: Any = SimpleNamespace(agent_bounds=bounds)
    assert drag_bounds(scenario, [0, 3]) == (2.0, 9.0)
    assert drag_bounds(scenario, [1, 2, 3]) == (1.6, 6.0)  # the smallest of the group


def test_a_flick_while_playing_is_followed_within_the_bounds(fresh: DemoApp) -> None:
    """Playing, a flick of the left hand in one pointer event: the hand follows within
    2 m/s and 2.5 m/s² (the estimator's input), the status says the pointer outruns it, and it
    reaches the pointer. Paused, the same drag places the hand at once (as before)."""
    app = fresh
    from app.web.session import drag_bounds

    max_speed, max_acc = drag_bounds(app.scenario, app.agents.groups["left_hand"])
    assert (max_speed, max_acc) == (2.0, 2.5)  # a person's declared defaults

    _park_hands(app)  # paused: placed at once
    np.testing.assert_allclose(app.agents.anchors()["left_hand"].position, (0.75, -0.5))
    app.advance(5)
    app.playing = True  # as play() does, without starting the paced loop
    app.agents.limit_motion = True
    try:
        idx = app.agents.groups["left_hand"]
        home = app.agents.anchors()["left_hand"].position.copy()
        follower_gap = max_speed**2 / (2 * max_acc)  # the pointer outruns it beyond this
        flick = follower_gap + 0.2
        target = home + np.array([flick, 0.0])  # away from the robot
        app.on_drag("left_hand", "start", lift(home), QUAT_ID)
        app.on_drag("left_hand", "update", lift(target), QUAT_ID)
        app.advance(1)
        app.update_status()
        assert "outruns the left_hand" in app.panel.status.content
        app.on_drag("left_hand", "end", lift(target), QUAT_ID)
        n = int(np.ceil((flick / max_speed + max_speed / max_acc) / app.scenario.dt)) + 40
        app.advance(n)  # the time-optimal follower: accelerate, cruise at max_speed, brake
        steps = app.sim.log.steps[-(n + 1) :]
        centers = np.array([rec.centers[idx] for rec in steps])  # (k, group, m)
        dt = app.scenario.dt
        vel = np.diff(centers, axis=0) / dt
        acc = np.diff(vel, axis=0) / dt
        assert np.linalg.norm(vel, axis=-1).max() <= max_speed * (1 + 1e-9)
        assert np.linalg.norm(acc, axis=-1).max() <= max_acc * (1 + 1e-9)
        speeds = np.linalg.norm(np.array([rec.velocities[idx] for rec in steps]), axis=-1)
        assert speeds.max() <= max_speed * (1 + 1e-9)  # what the MSI and sensor see
        np.testing.assert_allclose(centers[-1].mean(axis=0), target, atol=1e-9)  # arrived
        app.update_status()
        assert "outruns" not in app.panel.status.content
    finally:
        app.pause()


def test_the_panel_describes_each_scenario(fresh: DemoApp) -> None:
    app = fresh
    assert "two_link_hrc" in app.panel.description.content
    assert app.scenario.description.split()[0] in app.panel.description.content
    app.panel.scenario.value = "itri_rrc"
    assert "itri_rrc" in app.panel.description.content
    assert "ellipsafe" in app.panel.heading.content
    assert "Goal" in app.panel.legend.content


@pytest.mark.parametrize("name", ["SIGTERM", "SIGINT"])
def test_a_stop_signal_during_start_up_stops_serve_cleanly(
    monkeypatch: pytest.MonkeyPatch, name: str
) -> None:
    """A stop signal that arrives while the demo is still being built (loading the robot's
    meshes, in libraries that catch BaseException: trimesh does) stops ``serve`` once the build
    is done, without playing: it is not lost. (Seen in CI: SIGTERM during the URDF load, the
    KeyboardInterrupt swallowed by trimesh, a TypeError and exit 1.)"""
    import os
    import signal
    import threading

    import app.web.server as server_module

    sig = getattr(signal, name)
    events: list[str] = []

    class Starting:
        url = "http://127.0.0.1:0"

        def __init__(self, *args: object, **kwargs: object) -> None:
            try:
                os.kill(os.getpid(), sig)  # the signal arrives mid-build
                time.sleep(0.05)  # (delivered here, on the main thread)
            except BaseException:  # what trimesh does with it
                events.append("swallowed")

        def play(self) -> None:
            events.append("played")

        def stop(self) -> None:
            events.append("stopped")

    monkeypatch.setattr(server_module, "DemoApp", Starting)
    before = (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT))
    rescue = threading.Timer(5.0, os.kill, (os.getpid(), signal.SIGTERM))  # a lost signal
    rescue.start()
    try:
        server_module.serve("two_link_hrc")
    finally:
        rescue.cancel()
    assert events == ["stopped"]
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before
