"""Real arms of ``example-robot-data`` (the ``robots`` extra): kinematics, fitted ellipsoids and
rotated ellipsoid coordinates.

References are independent of the code under test: yourdfpy's own forward kinematics, central
differences, and a minimum-volume enclosing ellipsoid solved here with CVXPY's ``log_det``.
Outside CI the module is skipped when the package is not installed; in CI it must be.
"""

from __future__ import annotations

import os
from pathlib import Path

import cvxpy as cp
import numpy as np
import pytest
import yourdfpy

from planner.exceptions import SpecError
from planner.model import urdf_packages
from planner.model.fit import collision_points, default_groups, fit_robot, hull_vertices, mvee
from planner.model.kinematics import Chain, rpy_matrix
from planner.model.robot import Robot, load_robot
from planner.safety.index import SafetyParams, evaluate
from planner.safety.numerical import numerical_gradients

try:
    urdf_packages.package_dir("example-robot-data")
except SpecError:
    if os.environ.get("CI"):
        raise
    pytest.skip("example-robot-data is not installed (pip install 'ellipsafe[robots]')",
                allow_module_level=True)  # fmt: skip

ARMS = ("panda", "ur5", "xarm7")
N_CONFIGS = 100


@pytest.fixture(scope="module", params=ARMS)
def arm(request: pytest.FixtureRequest) -> Robot:
    return load_robot(request.param)


def random_q(robot: Robot, rng: np.random.Generator, k: int) -> np.ndarray:
    lo = np.maximum(robot.q_lower, -np.pi)
    hi = np.minimum(robot.q_upper, np.pi)
    return rng.uniform(lo, hi, (k, robot.n))


def test_fk_matches_yourdfpy(arm: Robot) -> None:
    """Every link pose of 100 random configurations, held joints (Panda fingers) included."""
    ref = yourdfpy.URDF.load(str(arm.urdf_path), load_meshes=False,
                             build_collision_scene_graph=False)  # fmt: skip
    rng = np.random.default_rng(11)
    qs = random_q(arm, rng, N_CONFIGS)
    poses = arm.chain.fk(qs)  # one batched call, (100, L, 4, 4)
    err = 0.0
    for q, pose in zip(qs, poses, strict=True):
        cfg = arm.chain.full_configuration(q)
        ref.update_cfg({name: cfg[name] for name in ref.actuated_joint_names})
        for li, name in enumerate(arm.chain.link_names):
            err = max(err, float(np.abs(ref.get_transform(name, ref.base_link) - pose[li]).max()))
    assert err < 1e-9


def _central(f, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Batched central differences: f(q) (B, ...) for q (B, n) -> (B, ..., n)."""
    n = q.shape[-1]
    e = np.eye(n) * h
    plus = f((q[:, None, :] + e).reshape(-1, n))
    minus = f((q[:, None, :] - e).reshape(-1, n))
    d = (plus - minus).reshape(q.shape[0], n, *plus.shape[1:]) / (2 * h)
    return np.moveaxis(d, 1, -1)


def test_batched_jacobians_match_central_differences(arm: Robot) -> None:
    rng = np.random.default_rng(12)
    q = random_q(arm, rng, N_CONFIGS)
    qd = rng.uniform(-1.0, 1.0, q.shape)
    st = arm.link_state(q, qd)
    ee = arm.end_effector(q)
    np.testing.assert_allclose(st.jac, _central(lambda x: arm.link_state(x, 0 * x).center, q),
                               atol=1e-7)  # fmt: skip
    qd_rep = np.repeat(qd, arm.n, axis=0)
    num = _central(lambda x: arm.link_state(x, qd_rep).jac @ qd_rep[:, None, :, None], q)
    np.testing.assert_allclose(st.dvel_dq, num[..., 0, :], atol=1e-6)
    np.testing.assert_allclose(st.vel, (st.jac @ qd[:, None, :, None])[..., 0], atol=1e-12)
    for field in ("pos", "normal_pt", "sliding_pt"):
        jac = {"pos": ee.jac, "normal_pt": ee.jac_n, "sliding_pt": ee.jac_s}[field]
        np.testing.assert_allclose(
            jac, _central(lambda x, f=field: getattr(arm.end_effector(x), f), q), atol=1e-7
        )
    # rotated ellipsoid axes: the world axes are the link's rotated by the spec's rpy
    poses = arm.chain.fk(q)[:, arm.ell_link]
    assert arm.ell_rpy is not None
    np.testing.assert_allclose(st.rotation, poses[..., :3, :3] @ rpy_matrix(arm.ell_rpy),
                               atol=1e-12)  # fmt: skip


def test_prismatic_joint_held_and_its_mimic(tmp_path: Path) -> None:
    """The Panda's fingers: held at the spec's value (and its mimic with it); a value outside
    the limits and a held mimic of a planned joint are refused."""
    path = urdf_packages.resolve(
        "package://example-robot-data/robots/panda_description/urdf/panda.urdf"
    )
    chain = Chain.from_urdf(path, {"panda_finger_joint1": 0.03})
    assert dict(chain.held) == {"panda_finger_joint1": 0.03, "panda_finger_joint2": 0.03}
    left, right = chain.link_index("panda_leftfinger"), chain.link_index("panda_rightfinger")
    pose = chain.fk(np.zeros(chain.n))
    assert np.linalg.norm(pose[left, :3, 3] - pose[right, :3, 3]) == pytest.approx(0.06)
    with pytest.raises(SpecError, match="outside"):
        Chain.from_urdf(path, {"panda_finger_joint1": 0.5})
    with pytest.raises(SpecError, match="not a movable joint"):
        Chain.from_urdf(path, {"nope": 0.0})
    # a held revolute joint leaves the chain and moves what follows it
    held = Chain.from_urdf(path, {"panda_joint7": 0.7, "panda_finger_joint1": 0.03})
    assert held.n == 6 and "panda_joint7" not in held.joint_names
    full = chain.fk(np.r_[np.zeros(6), 0.7])
    np.testing.assert_allclose(held.fk(np.zeros(6)), full, atol=1e-12)


def _cvxpy_mvee_volume(points: np.ndarray) -> float:
    """Volume of the minimum-volume enclosing ellipsoid {x : ‖A x + b‖ ≤ 1}, by CVXPY (on the
    points centred and scaled to unit size, for the solver's sake)."""
    scale = float(np.abs(points - points.mean(0)).max())
    points = (points - points.mean(0)) / scale
    a = cp.Variable((3, 3), PSD=True)
    b = cp.Variable(3)
    cons = [cp.norm(points @ a.T + np.ones((len(points), 1)) @ b[None, :], axis=1) <= 1]
    problem = cp.Problem(cp.Maximize(cp.log_det(a)), cons)
    try:
        problem.solve(solver="CLARABEL")
    except cp.error.SolverError:
        problem.solve(solver="SCS", eps=1e-9, max_iters=200_000)
    assert problem.status in ("optimal", "optimal_inaccurate")
    return float(4.0 / 3.0 * np.pi / np.linalg.det(a.value)) * scale**3


@pytest.mark.parametrize("name", ARMS)
def test_committed_spec_encloses_every_vertex_with_near_minimum_volume(name: str) -> None:
    """robots/NAME.toml as committed: every collision vertex of each group inside its unit
    ellipsoid (in the link frame), volume ≤ 1.02 × the CVXPY MVEE of those vertices."""
    robot = load_robot(name)
    chain = robot.chain
    urdf = yourdfpy.URDF.load(str(robot.urdf_path), load_meshes=False,
                              build_collision_scene_graph=False)  # fmt: skip
    links = {link.name: link for link in urdf.robot.links}
    groups = {g[0]: g for g in default_groups(chain)}
    rpy = robot.ell_rpy if robot.ell_rpy is not None else np.zeros((robot.n_ell, 3))
    assert robot.n_ell == len(groups)
    for j in range(robot.n_ell):
        attach = chain.link_names[robot.ell_link[j]]
        inv = np.linalg.inv(chain.link_offset[robot.ell_link[j]])
        pts = []
        for member in groups[attach]:
            rel = inv @ chain.link_offset[chain.link_index(member)]
            p = collision_points(robot.urdf_path, links[member], use_visual=False)
            pts.append(p @ rel[:3, :3].T + rel[:3, 3])
        pts = np.vstack(pts)
        rot = rpy_matrix(rpy[j])
        y = (pts - robot.ell_origin[j]) @ rot / robot.ell_radii[j]
        assert np.einsum("ka,ka->k", y, y).max() <= 1.0 + 1e-12, (name, attach)
        volume = 4.0 / 3.0 * np.pi * np.prod(robot.ell_radii[j])
        ref = _cvxpy_mvee_volume(hull_vertices(pts))
        assert volume <= 1.02 * ref, (name, attach, volume / ref)


def test_mvee_of_a_known_ellipsoid() -> None:
    """Points on a known ellipsoid's surface: the MVEE is that ellipsoid (volume within 0.1 %)."""
    rng = np.random.default_rng(3)
    u = rng.normal(size=(400, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    rot = rpy_matrix(np.array([0.3, -0.7, 1.1]))
    radii = np.array([0.3, 0.1, 0.05])
    pts = (u * radii) @ rot.T + [0.1, -0.2, 0.3]
    ell = mvee(pts)
    assert ell.level(pts).max() <= 1.0 + 1e-12
    assert ell.volume == pytest.approx(4 / 3 * np.pi * radii.prod(), rel=1e-3)
    np.testing.assert_allclose(np.sort(ell.radii), np.sort(radii), rtol=2e-3)
    with pytest.raises(SpecError, match="less than 3"):
        mvee(pts[:, :2] @ np.eye(2, 3))


def test_fit_of_primitives_encloses_the_solids(tmp_path: Path) -> None:
    """Boxes, cylinders and spheres: the fitted ellipsoid contains dense samples of the solid."""
    urdf = tmp_path / "prim.urdf"
    urdf.write_text(
        """<robot name="prim">
  <link name="base"/>
  <link name="a">
    <collision><origin xyz="0 0 0.2" rpy="0.3 0 0"/>
      <geometry><cylinder radius="0.05" length="0.3"/></geometry></collision>
    <collision><origin xyz="0.1 0 0.4"/><geometry><sphere radius="0.07"/></geometry></collision>
    <collision><origin xyz="0 0.05 0"/><geometry><box size="0.1 0.08 0.06"/></geometry></collision>
    <inertial><mass value="2.5"/>
      <inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial>
  </link>
  <joint name="j" type="revolute"><parent link="base"/><child link="a"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" velocity="1" effort="1"/></joint>
</robot>"""
    )
    fit = fit_robot(urdf)
    (f,) = fit.links
    assert f.mass == 2.5 and f.mass_from_urdf
    rng = np.random.default_rng(0)
    u = rng.normal(size=(4000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    rx = rpy_matrix(np.array([0.3, 0.0, 0.0]))
    t = rng.uniform(0, 2 * np.pi, 4000)
    cyl = np.stack([0.05 * np.cos(t), 0.05 * np.sin(t), rng.uniform(-0.15, 0.15, 4000)], 1)
    samples = np.vstack([0.07 * u + [0.1, 0, 0.4], cyl @ rx.T + [0, 0, 0.2]])
    assert f.ellipsoid.level(samples).max() <= 1.0


def test_rotated_ellipsoid_gradients_match_central_differences(tmp_path: Path) -> None:
    """A spec whose ellipsoids are turned in their link frames: the analytic ∂g_a/∂z, ∂g_b/∂z
    of (4.21)/(4.22) agree with central differences (Algorithm 1)."""
    src = (Path(__file__).resolve().parents[2] / "robots" / "itri_7dof.toml").read_text()
    turned = src.replace(
        "radii = [0.12, 0.12, 0.25]", "radii = [0.12, 0.08, 0.25]\nrpy = [0.4, -0.3, 0.9]"
    )
    turned = turned.replace(
        "radii = [0.10, 0.10, 0.20]", "radii = [0.06, 0.10, 0.20]\nrpy = [1.2, 0.5, -0.2]"
    )
    itri_urdf = Path(__file__).resolve().parents[2] / "robots" / "itri_7dof.urdf"
    turned = turned.replace('urdf = "itri_7dof.urdf"', f'urdf = "{itri_urdf}"')
    spec = tmp_path / "itri_turned.toml"
    spec.write_text(turned)
    robot = load_robot(spec)
    assert robot.ell_rpy is not None and np.count_nonzero(robot.ell_rpy.any(axis=1)) == 2
    rng = np.random.default_rng(5)
    for candidate in (1, 2):
        params = SafetyParams(k_dsi=1.0, k_msi=25.0, candidate=candidate)
        q = rng.uniform(robot.q_lower, robot.q_upper, (6, robot.n))
        qd = rng.uniform(-robot.qd_limit, robot.qd_limit, q.shape)
        state = robot.link_state(q, qd)
        axes, _ = np.linalg.qr(rng.normal(size=(6, 8, 3, 3)))
        radii = rng.uniform(0.03, 0.15, (6, 8, 3))
        P = axes @ (radii[..., :, None] ** -2.0 * np.eye(3)) @ np.swapaxes(axes, -1, -2)
        centers = state.center[:, rng.integers(0, robot.n_ell, 8)] + rng.normal(
            scale=0.3, size=(6, 8, 3)
        )
        vel = rng.normal(scale=0.5, size=(6, 8, 3))
        t = evaluate(robot, state, centers, P, vel, params, gradients=True)
        num_a, num_b = numerical_gradients(robot, q, qd, centers, P, vel, params)
        smooth = (~t.overlap) & (t.d2 > 1e-3) & (np.abs(t.p) > 1e-4)
        assert smooth.sum() > 0.7 * smooth.size
        for ana, num in ((t.grad_a, num_a), (t.grad_b, num_b)):
            scale = np.maximum(np.abs(num).max(axis=-1, keepdims=True), 1e-8)
            assert (np.abs(ana - num) / scale)[smooth].max() <= 1e-5
        # and the rotation really enters: the same radii without rpy give other distances
        flat = tmp_path / "itri_flat.toml"
        flat.write_text("\n".join(x for x in turned.splitlines() if not x.startswith("rpy")))
        plain = load_robot(flat)
        assert plain.ell_rpy is None
        assert not np.allclose(
            evaluate(plain, plain.link_state(q, qd), centers, P, vel, params).d2[:, :2], t.d2[:, :2]
        )


ARM_SCENARIOS = ("panda_hrc", "ur5_hrc", "xarm7_hrc", "panda_ur5_rrc")


@pytest.mark.parametrize("name", ARM_SCENARIOS)
def test_arm_scenarios_store_their_ik_and_follow_the_scaling_rule(name: str) -> None:
    """Stored start/goal configurations within the limits reproduce the stored poses; k_po is
    the squared S–E distance; both configurations are clear of the agents at rest (d² ≥ 1.5)."""
    from planner.safety.geometry import ellipsoid_distance_sq
    from planner.scenario.loader import load_scenario

    scn = load_scenario(name)
    robot = scn.robot
    assert robot.name == name.split("_")[0]
    for q, pos, normal in ((scn.q_start, scn.start_pos, scn.start_normal),
                           (scn.q_goal, scn.goal_pos, scn.goal_normal)):  # fmt: skip
        assert np.all(q >= robot.q_lower) and np.all(q <= robot.q_upper)
        ee = robot.end_effector(q)
        np.testing.assert_allclose(ee.pos, pos, atol=1e-6)
        np.testing.assert_allclose(ee.rotation[:, 0], normal, atol=1e-6)
        state = robot.link_state(q, np.zeros_like(q))
        end = round(scn.agents.duration / scn.dt) + 10
        for step in (0, end):
            snap = scn.agents.snapshot(step)
            d2 = ellipsoid_distance_sq(
                state.center[:, None], state.Q[:, None], snap.centers[None], snap.matrices[None]
            )
            assert d2.min() >= 1.5
    assert scn.params["k_po"] == pytest.approx(np.sum((scn.goal_pos - scn.start_pos) ** 2), 1e-5)


@pytest.mark.slow
def test_panda_avoids_the_worker_and_reaches_its_goal(tmp_path: Path) -> None:
    """panda_hrc headless with QPS: the goal is reached, safe on ground truth, with no stall."""
    from planner.run_log import summarize
    from planner.scenario.loader import load_scenario
    from planner.simulation import RunOptions, Simulation

    scn = load_scenario("panda_hrc")
    sim = Simulation(scn, RunOptions(formulation="qps"))
    summary = summarize(sim.run(), scn.dt, scn.params["S_a"])
    assert summary["status"] == "reached"
    assert summary["max_si"] <= scn.params["S_a"] + 1e-3
    assert summary["fallbacks"] == 0


def test_fit_robot_cli_on_an_arm_that_is_not_shipped(tmp_path: Path, capsys) -> None:
    """``ellipsafe fit-robot`` on the UR10: a spec that loads, one ellipsoid per moving link
    group, every vertex inside; bad arguments give one line and exit code 2."""
    from app.cli.main import main

    out = tmp_path / "ur10.toml"
    urdf = "package://example-robot-data/robots/ur_description/urdf/ur10_robot.urdf"
    assert main(["fit-robot", urdf, "--out", str(out)]) == 0
    robot = load_robot(out)
    assert robot.n == 6 and robot.n_ell == 6 and robot.ell_rpy is not None
    assert "max level" in capsys.readouterr().out
    assert main(["fit-robot", urdf, "--out", str(out)]) == 2  # exists: needs --force
    assert "exists already" in capsys.readouterr().err
    assert main(["fit-robot", str(tmp_path / "nope.urdf"), "--out", str(tmp_path / "x.toml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nope.urdf" in err
    assert main(["fit-robot", urdf, "--out", str(tmp_path / "y.toml"), "--ee-link", "nope"]) == 2
    assert "unknown link" in capsys.readouterr().err
    assert not (tmp_path / "y.toml").exists()


@pytest.mark.parametrize(
    ("name", "urdf", "fit"),
    [
        ("ur5", "package://example-robot-data/robots/ur_description/urdf/ur5_robot.urdf", {}),
        (
            "panda",
            "package://example-robot-data/robots/panda_description/urdf/panda.urdf",
            {"hold": {"panda_finger_joint1": 0.04}},
        ),
    ],
)
def test_robot_from_urdf_equals_the_committed_spec(name: str, urdf: str, fit: dict) -> None:
    """``Robot.from_urdf`` (no file) gives the robot that ``fit-robot``'s committed spec loads
    as, field for field, and the same forward kinematics."""
    from app.cli.fit_robot import ACC_PER_VELOCITY as cli_rule
    from planner.model.fit_spec import ACC_PER_VELOCITY

    assert cli_rule == ACC_PER_VELOCITY  # the help text's rule is the fit's
    spec = load_robot(name)
    robot = Robot.from_urdf(urdf, name=name, **fit)
    assert robot.name == spec.name and robot.urdf_path == spec.urdf_path
    assert robot.chain.joint_names == spec.chain.joint_names
    assert robot.chain.held == spec.chain.held
    assert (robot.ee_link, robot.task_dim) == (spec.ee_link, spec.task_dim)
    for key in ("acc_limit", "ell_link", "ell_origin", "ell_radii", "mass", "ell_rpy"):
        assert np.array_equal(getattr(robot, key), getattr(spec, key)), key
    q = np.random.default_rng(7).uniform(robot.q_lower, robot.q_upper, (20, robot.n))
    assert np.array_equal(robot.link_state(q, 0 * q).center, spec.link_state(q, 0 * q).center)
    with pytest.raises(SpecError, match="no_such_link"):
        Robot.from_urdf(urdf, ee_link="no_such_link", **fit)
