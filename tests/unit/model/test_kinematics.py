"""Forward kinematics and Jacobians of both robots against independent references.

The references are written here from the dissertation's DH tables (Table 2.2 for the two-link
robot, Table 2.4 for the ITRI arm; standard DH,
frame_i = frame_{i-1}·Rz(θ_i)·Tz(d_i)·Tx(a_i)·Rx(α_i)) and from yourdfpy's own forward
kinematics; Jacobians are checked against central differences.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import yourdfpy

from planner.model.robot import Robot, load_robot

# (a_i, α_i, d_i) per row; θ_i is the joint angle.
DH_TABLES = {
    "two_link": [(0.320, 0.0, 0.0), (0.215, 0.0, 0.0)],  # Table 2.2
    "itri_7dof": [  # Table 2.4
        (0.0, -math.pi / 2, 0.0),
        (0.0, math.pi / 2, 0.0),
        (0.04, -math.pi / 2, 0.33),
        (-0.04, math.pi / 2, 0.0),
        (0.0, -math.pi / 2, 0.29),
        (0.0, math.pi / 2, 0.0),
        (0.0, 0.0, 0.16),
    ],
}
ROBOTS = tuple(DH_TABLES)


def dh_frames(name: str, q: np.ndarray) -> list[np.ndarray]:
    """DH frames 0..N (world poses, 4×4) by the plain product of elementary transforms."""

    def rz(t: float) -> np.ndarray:
        c, s = math.cos(t), math.sin(t)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def rx(t: float) -> np.ndarray:
        c, s = math.cos(t), math.sin(t)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])

    def tz(d: float) -> np.ndarray:
        t = np.eye(4)
        t[2, 3] = d
        return t

    def tx(a: float) -> np.ndarray:
        t = np.eye(4)
        t[0, 3] = a
        return t

    frames = [np.eye(4)]
    for (a, alpha, d), theta in zip(DH_TABLES[name], q, strict=True):
        frames.append(frames[-1] @ rz(theta) @ tz(d) @ tx(a) @ rx(alpha))
    return frames


@pytest.fixture(scope="module", params=ROBOTS)
def robot(request: pytest.FixtureRequest) -> Robot:
    return load_robot(request.param)


def random_q(robot: Robot, rng: np.random.Generator, shape: tuple[int, ...] = ()) -> np.ndarray:
    return rng.uniform(robot.q_lower, robot.q_upper, (*shape, robot.n))


def test_fk_matches_dh_tables(robot: Robot) -> None:
    rng = np.random.default_rng(1)
    chain = robot.chain
    names = [f"link{i}" for i in range(1, robot.n + 1)]
    idx = [chain.link_index(nm) for nm in names]
    ee = chain.link_index("ee_link")
    for _ in range(20):
        q = random_q(robot, rng)
        frames = dh_frames(robot.name, q)
        poses = chain.fk(q)
        for i, li in enumerate(idx, start=1):
            np.testing.assert_allclose(poses[li], frames[i], atol=1e-9)
        np.testing.assert_allclose(poses[ee], frames[-1], atol=1e-9)
        eff = robot.end_effector(q)
        m = robot.task_dim
        np.testing.assert_allclose(eff.pos, frames[-1][:m, 3], atol=1e-9)
        np.testing.assert_allclose(eff.rotation, frames[-1][:3, :3], atol=1e-9)
        np.testing.assert_allclose(eff.normal_pt, (frames[-1][:3, 3] + frames[-1][:3, 0])[:m])
        np.testing.assert_allclose(eff.sliding_pt, (frames[-1][:3, 3] + frames[-1][:3, 1])[:m])


def test_link_state_centres_and_axes_match_dh(robot: Robot) -> None:
    rng = np.random.default_rng(2)
    m = robot.task_dim
    for _ in range(10):
        q = random_q(robot, rng)
        frames = dh_frames(robot.name, q)
        st = robot.link_state(q, np.zeros(robot.n))
        for j, (link, origin) in enumerate(zip(robot.ell_link, robot.ell_origin, strict=True)):
            i = int(robot.chain.link_names[link].removeprefix("link"))
            ref = frames[i][:3, :3] @ origin + frames[i][:3, 3]
            np.testing.assert_allclose(st.center[j], ref[:m], atol=1e-9)
            np.testing.assert_allclose(st.rotation[j], frames[i][:m, :m], atol=1e-9)
            lam = robot.ell_radii[j]
            q_ref = frames[i][:m, :m] @ np.diag(lam**-2.0) @ frames[i][:m, :m].T
            np.testing.assert_allclose(st.Q[j], q_ref, atol=1e-9)
        # Joint k rotates about z of DH frame k-1 through its origin.
        for k in range(robot.n):
            np.testing.assert_allclose(st.z[k], frames[k][:3, 2], atol=1e-9)
            np.testing.assert_allclose(st.o[k], frames[k][:3, 3], atol=1e-9)


def test_yourdfpy_loads_and_agrees(robot: Robot) -> None:
    urdf = yourdfpy.URDF.load(str(robot.urdf_path))
    assert list(urdf.actuated_joint_names) == list(robot.chain.joint_names)
    rng = np.random.default_rng(3)
    for _ in range(10):
        q = random_q(robot, rng)
        urdf.update_cfg(q)
        poses = robot.chain.fk(q)
        for li, name in enumerate(robot.chain.link_names):
            np.testing.assert_allclose(urdf.get_transform(name), poses[li], atol=1e-9)


def test_two_link_centres_at_zero() -> None:
    robot = load_robot("two_link")
    st = robot.link_state(np.zeros(2), np.zeros(2))
    np.testing.assert_allclose(st.center, [[0.16, 0.0], [0.4275, 0.0]], atol=1e-12)
    np.testing.assert_allclose(robot.end_effector(np.zeros(2)).pos, [0.535, 0.0], atol=1e-12)


def _central(f, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Central differences of f: R^n -> R^(shape), stacked on a last axis of length n."""
    cols = []
    for k in range(x.size):
        e = np.zeros_like(x)
        e[k] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return np.stack(cols, axis=-1)


def test_jacobians_match_central_differences(robot: Robot) -> None:
    rng = np.random.default_rng(4)
    for _ in range(5):
        q = random_q(robot, rng)
        qd = rng.uniform(-1, 1, robot.n)
        _check_jacobians(robot, q, qd)


def _check_jacobians(robot: Robot, q: np.ndarray, qd: np.ndarray) -> None:
    st = robot.link_state(q, qd)
    np.testing.assert_allclose(
        st.jac, _central(lambda x: robot.link_state(x, qd).center, q), atol=1e-6
    )
    np.testing.assert_allclose(st.vel, st.jac @ qd, atol=1e-12)
    num = _central(lambda x: robot.link_state(x, qd).jac @ qd, q)
    np.testing.assert_allclose(st.dvel_dq, num, atol=1e-6)
    eff = robot.end_effector(q)
    np.testing.assert_allclose(eff.jac, _central(lambda x: robot.end_effector(x).pos, q), atol=1e-6)
    np.testing.assert_allclose(
        eff.jac_n, _central(lambda x: robot.end_effector(x).normal_pt, q), atol=1e-6
    )
    np.testing.assert_allclose(
        eff.jac_s, _central(lambda x: robot.end_effector(x).sliding_pt, q), atol=1e-6
    )


def test_jacobian_at_attached_points(robot: Robot) -> None:
    """jacobian_at: points fixed in each ellipsoid's link frame, moved by central differences."""
    rng = np.random.default_rng(5)
    m = robot.task_dim
    q = random_q(robot, rng)
    st = robot.link_state(q, np.zeros(robot.n))
    x = st.center + rng.normal(scale=0.3, size=st.center.shape)  # (N_e, m)
    # Coordinates of x in the ellipsoid frames, then re-expressed at perturbed q.
    local = np.einsum("jba,jb->ja", st.rotation, x - st.center)

    def world(qq: np.ndarray) -> np.ndarray:
        s = robot.link_state(qq, np.zeros(robot.n))
        return s.center + np.einsum("jab,jb->ja", s.rotation, local)

    jac = robot.jacobian_at(st, x)
    assert jac.shape == (robot.n_ell, m, robot.n)
    np.testing.assert_allclose(jac, _central(world, q), atol=1e-6)


@pytest.mark.parametrize("shape", [(12,), (3, 4)])
def test_batched_equals_single(robot: Robot, shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(6)
    q = random_q(robot, rng, shape)
    qd = rng.uniform(-1, 1, q.shape)
    st = robot.link_state(q, qd)
    eff = robot.end_effector(q)
    fk = robot.chain.fk(q)
    x = st.center + 0.1
    jat = robot.jacobian_at(st, x)
    for idx in np.ndindex(*shape):
        one = robot.link_state(q[idx], qd[idx])
        for field in ("center", "rotation", "Q", "jac", "vel", "dvel_dq", "z", "o"):
            np.testing.assert_allclose(getattr(st, field)[idx], getattr(one, field), atol=1e-14)
        e1 = robot.end_effector(q[idx])
        for field in ("pos", "normal_pt", "sliding_pt", "jac", "jac_n", "jac_s", "rotation"):
            np.testing.assert_allclose(getattr(eff, field)[idx], getattr(e1, field), atol=1e-14)
        np.testing.assert_allclose(fk[idx], robot.chain.fk(q[idx]), atol=1e-14)
        np.testing.assert_allclose(jat[idx], robot.jacobian_at(one, x[idx]), atol=1e-14)


def test_shared_kinematics_and_free_functions(robot: Robot) -> None:
    """Robot.kinematics (one FK pass) equals link_state + end_effector; the free functions agree."""
    from planner.model.jacobians import point_jacobian, velocity_jacobian_dq

    rng = np.random.default_rng(7)
    q = random_q(robot, rng, (5,))
    qd = rng.uniform(-1, 1, q.shape)
    st, eff = robot.kinematics(q, qd)
    st1, eff1 = robot.link_state(q, qd), robot.end_effector(q)
    for field in ("center", "rotation", "Q", "jac", "vel", "dvel_dq", "z", "o"):
        np.testing.assert_allclose(getattr(st, field), getattr(st1, field), atol=1e-14)
    for field in ("pos", "normal_pt", "sliding_pt", "jac", "jac_n", "jac_s", "rotation"):
        np.testing.assert_allclose(getattr(eff, field), getattr(eff1, field), atol=1e-14)
    m = robot.task_dim
    moves = robot.chain.moves[robot.ell_link]
    center3 = np.concatenate([st.center, np.zeros((*st.center.shape[:-1], 3 - m))], axis=-1)
    jac3 = point_jacobian(st.z[..., None, :, :], st.o[..., None, :, :], moves, center3)
    np.testing.assert_allclose(jac3[..., :m, :], st.jac, atol=1e-14)
    dvel3 = velocity_jacobian_dq(st.z[..., None, :, :], jac3, qd[..., None, :])
    np.testing.assert_allclose(dvel3[..., :m, :], st.dvel_dq, atol=1e-13)
