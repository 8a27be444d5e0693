"""Scenario files: loading, validation, stored configurations and the safety of the scene."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from planner.exceptions import SpecError
from planner.scenario.loader import Scenario, list_scenarios, load_scenario
from planner.scenario.paths import SCENARIOS_DIR

SCENARIOS = ["itri_hrc", "itri_rrc", "two_link_hrc", "two_link_rrc"]
# the real arms' scenarios (example-robot-data): checked in tests/integration/test_real_arms.py
ARM_SCENARIOS = ["panda_hrc", "panda_ur5_rrc", "ur5_hrc", "xarm7_hrc"]


@pytest.fixture(scope="module")
def scenarios() -> dict[str, Scenario]:
    return {name: load_scenario(name) for name in list_scenarios()}


def _directions(m: int, n: int) -> np.ndarray:
    if m == 2:
        th = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        return np.stack([np.cos(th), np.sin(th)], axis=-1)
    k = np.arange(n) + 0.5
    phi, th = np.arccos(1 - 2 * k / n), np.pi * (1 + 5**0.5) * k
    return np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], axis=-1)


def min_d2(scn: Scenario, q: np.ndarray, step: int) -> np.ndarray:
    """Independent check of (3.6): the sampled minimum over each agent surface of
    (x − x_cj)ᵀ Q_j (x − x_cj), per (link ellipsoid j, agent i); 0 if x_cj lies inside agent i.

    Surface points are x = c + L⁻ᵀ u (P = L Lᵀ, |u| = 1): only the snapshot's P is used.
    """
    snap = scn.agents.snapshot(step)
    m = snap.centers.shape[-1]
    u = _directions(m, 720 if m == 2 else 4000)
    linv = np.linalg.inv(np.linalg.cholesky(snap.matrices))
    pts = snap.centers[:, None] + np.einsum("iba,pb->ipa", linv, u)
    state = scn.robot.link_state(q, np.zeros_like(q))
    diff = pts[None] - state.center[:, None, None]
    d2 = np.einsum("jipa,jab,jipb->jip", diff, state.Q, diff).min(-1)
    inside = state.center[:, None] - snap.centers[None]
    contained = np.einsum("jia,iab,jib->ji", inside, snap.matrices, inside) < 1.0
    return np.where(contained, 0.0, d2)


# --------------------------------------------------------------------------------------------
# The shipped scenarios
# --------------------------------------------------------------------------------------------


def test_list_scenarios():
    assert list_scenarios() == sorted(SCENARIOS + ARM_SCENARIOS)


@pytest.mark.parametrize("name", SCENARIOS)
def test_scenario_loads_with_the_thesis_parameters(scenarios, name):
    scn = scenarios[name]
    two_link = name.startswith("two_link")
    human = name.endswith("hrc")
    assert scn.name == name
    assert scn.path == SCENARIOS_DIR / f"{name}.toml"
    assert scn.robot.name == ("two_link" if two_link else "itri_7dof")
    assert scn.dt == 0.01
    assert (scn.Tc, scn.N) == (3 if human else 1, 16 if two_link else 12)
    assert scn.max_steps > 0
    p = scn.params
    assert (p["k_dsi"], p["k_msi"], p["S_a"], p["k_u"], p["epsilon"]) == (1, 25, 1, 0.0025, 0.5)
    k_po, factor, k_pns = (0.36, 10, 0.0) if two_link else (0.605, 20, 0.04)
    assert (p["k_po"], p["k_p_factor"], p["k_pns"]) == (k_po, factor, k_pns)
    assert p["k_p"] == pytest.approx(factor * scn.N / k_po)
    assert scn.candidate == 1
    assert scn.noise_sigma == 0.0
    assert scn.agents.kind == ("human" if human else "robot")
    assert scn.agents.dim == scn.robot.task_dim
    assert scn.description
    with pytest.raises(dataclasses.FrozenInstanceError):
        scn.N = 3  # type: ignore[misc]


@pytest.mark.parametrize("name", SCENARIOS)
def test_stored_configurations_are_within_limits_and_reproduce_the_poses(scenarios, name):
    scn = scenarios[name]
    robot = scn.robot
    if robot.task_dim == 2:
        s_pos, g_pos = [0.4, 0.3], [0.4, -0.3]
    else:
        s_pos, g_pos = [0.4, -0.4, 0.15], [0.2, 0.35, 0.1]
    np.testing.assert_allclose(scn.start_pos, s_pos)
    np.testing.assert_allclose(scn.goal_pos, g_pos)
    for q, pos, n, s in (
        (scn.q_start, scn.start_pos, scn.start_normal, scn.start_sliding),
        (scn.q_goal, scn.goal_pos, scn.goal_normal, scn.goal_sliding),
    ):
        assert q.shape == (robot.n,)
        assert np.all(q >= robot.q_lower) and np.all(q <= robot.q_upper)
        ee = robot.end_effector(q)
        np.testing.assert_allclose(ee.pos, pos, atol=1e-6)
        m = robot.task_dim
        np.testing.assert_allclose(ee.rotation[:m, 0], n, atol=1e-6)
        np.testing.assert_allclose(ee.rotation[:m, 1], s, atol=1e-6)
        assert np.linalg.norm(n) == pytest.approx(1.0) and np.linalg.norm(s) == pytest.approx(1.0)
        assert abs(n @ s) < 1e-6
    if robot.task_dim == 3:  # the straight S-E path of section 2.3.4 is 0.7778 m long
        assert np.linalg.norm(scn.goal_pos - scn.start_pos) == pytest.approx(0.7778, abs=1e-4)
        assert scn.goal_normal @ scn.start_normal < 0.99  # the orientation changes


@pytest.mark.parametrize("name", SCENARIOS)
def test_start_and_goal_are_collision_free(scenarios, name):
    """d² ≥ 1 (with margin) for every link ellipsoid / agent pair at t = 0 and at rest after."""
    scn = scenarios[name]
    end = round(scn.agents.duration / scn.dt) + 10
    for q in (scn.q_start, scn.q_goal):
        for step in (0, end):
            assert min_d2(scn, q, step).min() >= 1.5


def test_two_link_goal_is_blocked_only_while_the_left_hand_is_out(scenarios):
    scn = scenarios["two_link_hrc"]
    steps = np.arange(0, round(scn.agents.duration / scn.dt) + 20, 10)
    d2 = np.array([min_d2(scn, scn.q_goal, int(k)).min() for k in steps])
    blocked = steps[d2 < 1.0] * scn.dt
    assert blocked.size  # the hand reaches into E: the robot has to back off and wait ...
    assert blocked.min() > 0.5 and blocked.max() < 3.9  # ... but only while it is out


def test_master_robots_release_the_goal(scenarios):
    for name in ("two_link_rrc", "itri_rrc"):
        scn = scenarios[name]
        last = round(scn.agents.duration / scn.dt)
        steps = np.arange(0, last + 20, 10)
        d2 = np.array([min_d2(scn, scn.q_goal, int(k)).min() for k in steps])
        free = d2 >= 1.0
        assert free[-1] and free[0]
        assert steps[~free].max() * scn.dt < scn.agents.duration - 0.5


def test_load_by_path(tmp_path):
    path = tmp_path / "copy.toml"
    path.write_text((SCENARIOS_DIR / "two_link_rrc.toml").read_text())
    scn = load_scenario(path)
    assert scn.path == path
    assert scn.name == "two_link_rrc"
    assert load_scenario(str(path)).path == path


@pytest.mark.parametrize("name", ["two_link_hrc", "itri_hrc"])
def test_a_pose_without_q_takes_its_ik_solution(tmp_path: Path, name: str) -> None:
    """A hand-written scenario for a new arm may leave out q: the loader solves the pose's IK
    within the joint limits (position and the stated axes reproduced), the same q each time."""
    import re

    text = (SCENARIOS_DIR / f"{name}.toml").read_text()
    path = tmp_path / "no_q.toml"
    path.write_text(re.sub(r"^q = \[.*\n", "", text, flags=re.M))
    assert "\nq = " not in path.read_text()
    scn, stored = load_scenario(path), load_scenario(name)
    robot = scn.robot
    m = robot.task_dim
    for q, ref in ((scn.q_start, "start"), (scn.q_goal, "goal")):
        assert np.all((q >= robot.q_lower) & (q <= robot.q_upper))
        ee = robot.end_effector(q)
        np.testing.assert_allclose(ee.pos, getattr(stored, f"{ref}_pos"), atol=1e-4)
        if m == 3:  # the file states the axes there (the 2-D files do not: any elbow will do)
            for k, axis in enumerate(("normal", "sliding")):
                want = getattr(stored, f"{ref}_{axis}")
                np.testing.assert_allclose(ee.rotation[:m, k], want, atol=1e-4)
    np.testing.assert_array_equal(load_scenario(path).q_start, scn.q_start)


def test_a_pose_without_q_out_of_reach_is_named(tmp_path: Path) -> None:
    text = (SCENARIOS_DIR / "two_link_hrc.toml").read_text()
    text = text.replace(
        "position = [0.4, 0.3]\nq = [0.348482992377, 0.742564503466]", "position = [3.0, 0.0]"
    )
    path = tmp_path / "far.toml"
    path.write_text(text)
    with pytest.raises(SpecError, match=r"far.toml: start.q: not given, and no IK solution"):
        load_scenario(path)


def test_unknown_scenario_names_the_known_ones():
    with pytest.raises(SpecError, match=r"unknown scenario 'nope'.*two_link_hrc"):
        load_scenario("nope")
    with pytest.raises(SpecError, match="no such scenario file"):
        load_scenario(Path("/nonexistent/x.toml"))


def test_an_empty_scenario_folder_is_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """ELLIPSAFE_ROOT pointing at a folder without scenarios: the message says so (it listed
    "known scenarios: " and nothing)."""
    import planner.scenario.loader as scenario_module

    monkeypatch.setattr(scenario_module, "SCENARIOS_DIR", tmp_path)
    with pytest.raises(SpecError, match=r"holds no scenario.*ELLIPSAFE_ROOT"):
        load_scenario("two_link_hrc")


# --------------------------------------------------------------------------------------------
# Bad files: one SpecError naming the file and the key
# --------------------------------------------------------------------------------------------


def _variant(tmp_path: Path, source: str, old: str, new: str) -> Path:
    text = (SCENARIOS_DIR / f"{source}.toml").read_text()
    assert old in text, old
    path = tmp_path / f"bad_{source}.toml"
    path.write_text(text.replace(old, new, 1))
    return path


HRC = "two_link_hrc"
BAD = [
    (HRC, "[params]", "[params", "TOML syntax error"),
    (HRC, "N = 16", "", "N: missing key"),
    (HRC, "N = 16", 'N = "16"', "N: must be an integer"),
    (HRC, "N = 16", "N = 16.0", "N: must be an integer"),
    (HRC, "N = 16", "N = -4", "N: must be a positive integer"),
    (HRC, "Tc = 3", "Tc = 0", "Tc: must be a positive integer"),
    (HRC, "dt = 0.01", "dt = nan", "dt: must be finite"),
    (HRC, "dt = 0.01", "dt = inf", "dt: must be finite"),
    (HRC, "dt = 0.01", "dt = -0.01", "dt: must be within [0.0001, 1]"),
    (HRC, "dt = 0.01", "dt = 1e300", "dt: must be within [0.0001, 1]"),
    (HRC, "dt = 0.01", "dt = 1e-300", "dt: must be within [0.0001, 1]"),
    (HRC, "N = 16", "N = 1", "N: must be within [2, 200], got 1"),
    (HRC, "N = 16", "N = 100000", "N: must be within [2, 200]"),
    (HRC, "max_steps = 800", "max_steps = 10000000000", "max_steps: must be at most 1000000"),
    (HRC, "dt = 0.01", "dt = true", "dt: must be a number"),
    (HRC, "max_steps = 800", "max_steps = 0", "max_steps: must be a positive integer"),
    (HRC, 'robot = "two_link"', 'robot = "scara9"', "robot: unknown robot 'scara9'"),
    (HRC, "k_u = 0.0025", "", "params.k_u: missing key"),
    (HRC, "k_u = 0.0025", "k_u = -1.0", "params.k_u: must be within [1e-06, 100]"),
    (HRC, "k_dsi = 1.0", "k_dsi = 1e300", "params.k_dsi: must be within [0.001, 10000]"),
    (HRC, "S_a = 1.0", "S_a = 1e-300", "params.S_a: must be within [0.01, 100]"),
    (HRC, "k_v = 0.5", "k_v = -5.0", "params.k_v: must be within [0, 1000]"),
    (HRC, "k_v = 0.5", "k_v = 0.5\nfoo = -1e300", "params.foo: unknown key"),
    (HRC, "k_msi = 25.0", "k_msi = nan", "params.k_msi: must be finite"),
    (HRC, "candidate = 1", "candidate = 3", "params.candidate: must be 1"),
    (HRC, "lookahead_steps = 0", "lookahead_steps = -2", "params.lookahead_steps: must be 0"),
    (HRC, "lookahead_steps = 0", "lookahead_steps = 1.5", "params.lookahead_steps: must be an int"),
    (HRC, "max_steps = 800", "max_steps = 800\nhorizon = 3", "horizon: unknown key"),
    (HRC, "position = [0.4, 0.3]", "position = [0.4, nan]", "start.position: must be finite"),
    (HRC, "position = [0.4, 0.3]", "position = [0.4]", "start.position: must have shape 2"),
    (HRC, "position = [0.4, 0.3]", 'position = "S"', "start.position: must be a 1-level list"),
    (HRC, "q = [0.348", "q = [4.348", "start.q: outside the joint limits"),
    (HRC, "position = [0.4, -0.3]", "position = [0.4, -0.31]", "goal.q: does not reproduce"),
    (HRC, "[goal]  # E\n", "[goal]  # E\nnormal = [1.0, 0.0]\n", "goal.normal: orientation"),
    (HRC, "sigma = 0.0", "sigma = -0.1", "noise.sigma: must be within [0, 1]"),
    (HRC, "sigma = 0.0", "sigma = 0.0\nmu = 1.0", "noise.mu: unknown key"),
    (HRC, "center = [0.82, -0.18]", "center = [1e300, -1e300]", "center: entries must be within"),
    (HRC, 'kind = "human"', 'kind = "alien"', 'agents.kind: must be "human" or "robot"'),
    (HRC, 'model = "ellipsoids"', 'model = "blobs"', "agents.model"),
    (HRC, "radii = [0.06, 0.06]", "radii = [0.0, 0.06]", "agents.ellipsoids[0].radii: must be "),
    (HRC, "radii = [0.06, 0.06]", "radii = [-0.06, 0.06]", "agents.ellipsoids[0].radii"),
    (HRC, "radii = [0.06, 0.06]", "radii = [0.06, inf]", "agents.ellipsoids[0].radii: must be f"),
    (HRC, "center = [0.82, -0.18]", "", "agents.ellipsoids[0].center: give exactly one"),
    (HRC, "[0.5, 0.65, -0.22]", "[0.0, 0.65, -0.22]", "agents.ellipsoids[7].keyframes: keyframe"),
    (HRC, 'name = "body_2"', 'name = "body_1"', "agents.ellipsoids: duplicate ellipsoid names"),
    (HRC, 'left_hand = ["left_hand"]', 'left_hand = ["left_paw"]', "agents.groups.left_hand"),
    ("itri_hrc", "forearm = 0.26", "forearm = 0.0", "agents.skeleton.forearm: must be positive"),
    ("itri_hrc", "forearm = 0.26", "", "agents.skeleton.forearm: missing key"),
    ("itri_hrc", "thigh = 0.44", "thigh = 1e300", "agents.skeleton.thigh: must be within"),
    ("itri_hrc", "time = [0.0, 0.4,", "time = [0.0, 0.0,", "agents.keyframes.time: keyframe"),
    ("itri_hrc", "lean = [0.05,", "lean = [nan,", "agents.keyframes.lean: must be finite"),
    ("itri_hrc", "lean = [", "leaning = [", "agents.keyframes.leaning: unknown key"),
    (
        "itri_hrc",
        'bone = ["left_hip", "left_knee"]',
        'bone = ["left_hip", "left_hip"]',
        "agents.ellipsoids: ellipsoid 'left_thigh': bone",
    ),
    (
        "itri_hrc",
        'bone = ["left_hip", "left_knee"]',
        'bone = ["left_hip", "tail"]',
        "agents.ellipsoids: ellipsoid 'left_thigh': unknown joint 'tail'",
    ),
    ("itri_hrc", "normal = [0.0, -1.0, 0.0]", "normal = [1.0, 0.0, 0.0]", "goal.q: does not repr"),
    (
        "itri_hrc",
        "normal = [0.0, -1.0, 0.0]",
        "normal = [0.0, -2.0, 0.0]",
        "goal.normal: must be a",
    ),
    ("itri_rrc", "waypoints = [[0.9,", "waypoints = [[0.95,", "agents.q_start: does not reproduce"),
    ("itri_rrc", "max_speed = 0.583", "max_speed = 0.0", "agents.max_speed: must be positive"),
    ("itri_rrc", "cycles = 1", "cycles = 0", "agents.cycles: must be a positive integer"),
    ("itri_rrc", "cycles = 1", "cycles = 1000000000", "agents.cycles: must be at most 1000"),
    (
        "itri_rrc",
        "waypoints = [[0.9, 0.4, 0.15], [0.15, 0.2, 0.1]]",
        "waypoints = [" + ", ".join(["[0.9, 0.4, 0.15], [0.15, 0.2, 0.1]"] * 51) + "]",
        "agents.waypoints: must list 2 to 100 positions, got 102",
    ),
    ("itri_rrc", 'robot = "itri_7dof"  #', 'robot = "two_link"  #', "agents.robot: task dim"),
    (
        "itri_rrc",
        "waypoints = [[0.9, 0.4, 0.15], [0.15, 0.2, 0.1]]",
        "waypoints = [[0.9, 0.4, 0.15], [1.5, 0.2, 0.1]]",
        "agents.waypoints: IK",
    ),
    ("itri_rrc", "base_yaw =", "base_yaw = nan #", "agents.base_yaw: must be finite"),
    ("two_link_rrc", "q_start = [", "q_start = [7.0, ", "agents.q_start: must have shape"),
    (HRC, 'name = "two_link_hrc"', 'name = "../../etc/x"', "name: must be letters"),
    (HRC, 'name = "two_link_hrc"', 'name = ""', "name: must be letters"),
]


@pytest.mark.parametrize(("source", "old", "new", "message"), BAD)
def test_bad_files_name_the_file_and_key(tmp_path, source, old, new, message):
    path = _variant(tmp_path, source, old, new)
    with pytest.raises(SpecError) as info:
        load_scenario(path)
    text = str(info.value)
    assert str(path) in text
    assert message in text


def test_a_bom_or_another_suffix_does_not_stop_a_good_file(tmp_path: Path) -> None:
    """Editors on Windows write a UTF-8 byte-order mark; a copy saved as .txt is still the file
    named. Both load as the original does; a folder is named as one."""
    text = (SCENARIOS_DIR / "two_link_hrc.toml").read_text()
    bom = tmp_path / "bom.toml"
    bom.write_bytes(b"\xef\xbb\xbf" + text.encode())
    other = tmp_path / "copy.txt"
    other.write_text(text)
    reference = load_scenario("two_link_hrc")
    for path in (bom, other):
        scn = load_scenario(path)
        assert scn.name == reference.name and scn.path == path
        np.testing.assert_array_equal(scn.q_goal, reference.q_goal)
    with pytest.raises(SpecError, match="is a folder"):
        load_scenario(tmp_path)


def test_a_local_folder_of_a_scenarios_name_does_not_hide_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``ellipsafe run itri_hrc --out itri_hrc`` leaves a folder ``itri_hrc``: the next
    ``ellipsafe run itri_hrc`` still means the shipped scenario."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "itri_hrc").mkdir()
    (tmp_path / "two_link_hrc").write_text("not a scenario")
    assert load_scenario("itri_hrc").path == SCENARIOS_DIR / "itri_hrc.toml"
    assert load_scenario("two_link_hrc").path == SCENARIOS_DIR / "two_link_hrc.toml"
