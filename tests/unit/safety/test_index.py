"""Safety index (3.10)–(3.16), constraints (4.16)/(4.19) and their analytic gradients."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.model.robot import Robot, load_robot
from planner.safety.geometry import ellipsoid_distance
from planner.safety.index import (
    SafetyParams,
    SafetyTerms,
    evaluate,
    safety_index,
)
from planner.safety.numerical import numerical_gradients

ROBOTS = ("two_link", "itri_7dof")


@pytest.fixture(scope="module", params=ROBOTS)
def robot(request: pytest.FixtureRequest) -> Robot:
    return load_robot(request.param)


def random_agents(rng: np.random.Generator, robot: Robot, state, n_o: int):
    """Agent ellipsoids scattered around the link ellipsoids, with velocities."""
    m = robot.task_dim
    batch = state.center.shape[:-2]
    axes, _ = np.linalg.qr(rng.normal(size=(*batch, n_o, m, m)))
    radii = rng.uniform(0.03, 0.15, (*batch, n_o, m))
    P = axes @ (radii[..., :, None] ** -2.0 * np.eye(m)) @ np.swapaxes(axes, -1, -2)
    anchor = state.center[..., rng.integers(0, robot.n_ell, n_o), :]
    centers = anchor + rng.normal(scale=0.3, size=(*batch, n_o, m))
    vel = rng.normal(scale=0.5, size=(*batch, n_o, m))
    return centers, P, vel


def random_state(rng: np.random.Generator, robot: Robot, batch: tuple[int, ...]):
    q = rng.uniform(robot.q_lower, robot.q_upper, (*batch, robot.n))
    qd = rng.uniform(-robot.qd_limit, robot.qd_limit, q.shape)
    return q, qd


@pytest.mark.parametrize("candidate", [1, 2])
def test_analytic_gradients_match_central_differences(robot: Robot, candidate: int) -> None:
    rng = np.random.default_rng(7 + candidate)
    params = SafetyParams(k_dsi=1.0, k_msi=25.0, candidate=candidate)
    q, qd = random_state(rng, robot, (6,))
    state = robot.link_state(q, qd)
    centers, P, vel = random_agents(rng, robot, state, 8)
    t = evaluate(robot, state, centers, P, vel, params, gradients=True)
    num_a, num_b = numerical_gradients(robot, q, qd, centers, P, vel, params, delta=1e-6)
    assert t.grad_a.shape == num_a.shape == (6, robot.n_ell, 8, 2 * robot.n)
    # away from non-smooth points: overlap (and d² near the floor), p changing sign
    smooth = (~t.overlap) & (t.d2 > 1e-3) & (np.abs(t.p) > 1e-4)
    assert smooth.sum() > 0.7 * smooth.size
    for ana, num in ((t.grad_a, num_a), (t.grad_b, num_b)):
        scale = np.maximum(np.abs(num).max(axis=-1, keepdims=True), 1e-8)
        err = np.abs(ana - num) / scale
        assert err[smooth].max() <= 1e-5


@pytest.mark.parametrize("candidate", [1, 2])
def test_a_momentum_margin_enters_g_b_and_its_gradient_only(robot: Robot, candidate: int) -> None:
    """``p_margin`` (6.44): g_b is (4.16b)/(4.19b) with s = p + margin in place of p, its
    gradient matches central differences of that formula on margin-free evaluations, and p,
    MSI, SI and g_a are unchanged."""
    rng = np.random.default_rng(30 + candidate)
    params = SafetyParams(k_dsi=1.0, k_msi=25.0, candidate=candidate)
    q, qd = random_state(rng, robot, (6,))
    n = robot.n
    state = robot.link_state(q, qd)
    centers, P, vel = random_agents(rng, robot, state, 8)
    margin = rng.uniform(0.0, 0.5, (6, robot.n_ell, 8))
    t = evaluate(robot, state, centers, P, vel, params, gradients=True, p_margin=margin)
    plain = evaluate(robot, state, centers, P, vel, params)
    for key in ("p", "msi", "si", "g_a", "d2"):
        np.testing.assert_array_equal(getattr(t, key), getattr(plain, key))

    def g_b(z: np.ndarray) -> np.ndarray:
        tz = evaluate(robot, robot.link_state(z[..., :n], z[..., n:]), centers, P, vel, params)
        s = tz.p + margin
        value = params.k_msi * s * np.abs(s) / np.maximum(tz.d2, params.d2_floor)
        return value + tz.g_a if candidate == 1 else value

    z = np.concatenate([q, qd], axis=-1)
    np.testing.assert_allclose(t.g_b, g_b(z), rtol=1e-12, atol=1e-12)
    delta = 1e-6
    num = np.stack(
        [(g_b(z + delta * e) - g_b(z - delta * e)) / (2 * delta) for e in np.eye(2 * n)], -1
    )
    smooth = (~t.overlap) & (t.d2 > 1e-3) & (np.abs(t.p + margin) > 1e-4)
    assert smooth.sum() > 0.7 * smooth.size
    scale = np.maximum(np.abs(num).max(axis=-1, keepdims=True), 1e-8)
    assert (np.abs(t.grad_b - num) / scale)[smooth].max() <= 1e-5


def test_numerical_reference_loop_equals_batch() -> None:
    robot = load_robot("itri_7dof")
    rng = np.random.default_rng(21)
    q, qd = random_state(rng, robot, (3,))
    centers, P, vel = random_agents(rng, robot, robot.link_state(q, qd), 4)
    params = SafetyParams()
    batch = numerical_gradients(robot, q, qd, centers, P, vel, params)
    loop = numerical_gradients(robot, q, qd, centers, P, vel, params, batched=False)
    for b, lo in zip(batch, loop, strict=True):
        np.testing.assert_allclose(b, lo, rtol=1e-9, atol=1e-9)


def test_d2_gradient_is_the_envelope_theorem(robot: Robot) -> None:
    """∂d²/∂q = −2 (Q(x_t − c))ᵀ J(x_t), J from Robot.jacobian_at at the tangent points."""
    rng = np.random.default_rng(3)
    params = SafetyParams()
    q, qd = random_state(rng, robot, (4,))
    state = robot.link_state(q, qd)
    centers, P, vel = random_agents(rng, robot, state, 5)
    t = evaluate(robot, state, centers, P, vel, params, gradients=True)
    res = ellipsoid_distance(
        state.center[..., :, None, :], state.Q[..., :, None, :, :], centers[..., None, :, :],
        P[..., None, :, :, :],
    )  # fmt: skip
    np.testing.assert_allclose(res.d2, t.d2, rtol=1e-10, atol=1e-14)
    n = robot.n
    for i in range(5):  # jacobian_at takes one point per ellipsoid coordinate
        x_t = res.x_t[..., i, :]
        jac = robot.jacobian_at(state, x_t)  # (4, N_e, m, n)
        normal = np.einsum("kjab,kjb->kja", state.Q, x_t - state.center)
        dd2 = -2.0 * np.einsum("kja,kjan->kjn", normal, jac)
        expected = -params.k_dsi * dd2 / np.maximum(t.d2[..., i], params.d2_floor)[..., None] ** 2
        ok = ~t.overlap[..., i]
        np.testing.assert_allclose(t.grad_a[..., i, :n][ok], expected[ok], rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(t.grad_a[..., i, n:], 0.0)


def _round_robot(name: str, radii: list[float], masses: list[float]) -> Robot:
    robot = load_robot(name)
    m = robot.task_dim
    return dataclasses.replace(
        robot,
        ell_radii=np.repeat(np.array(radii)[:, None], m, axis=1),
        mass=np.array(masses),
    )


def test_two_link_circles_closed_form() -> None:
    """Round link ellipsoids at q = 0 and one circular agent above link 1, all by hand."""
    lam1, lam2, r = 0.2, 0.1, 0.05
    robot = _round_robot("two_link", [lam1, lam2], [1.0, 2.0])
    c1, c2 = np.array([0.16, 0.0]), np.array([0.4275, 0.0])
    D = 0.3
    agent = c1 + np.array([0.0, D])
    v_o = np.array([0.1, -0.2])
    qd = np.array([0.5, -0.4])
    state = robot.link_state(np.zeros(2), qd)
    np.testing.assert_allclose(state.center, [c1, c2], atol=1e-12)
    # link-centre velocities at q = 0: ẋ_c1 = q̇1 (0, 0.16), ẋ_c2 = (0, 0.4275 q̇1 + 0.1075 q̇2)
    v1 = np.array([0.0, 0.16 * qd[0]])
    v2 = np.array([0.0, 0.4275 * qd[0] + 0.1075 * qd[1]])
    np.testing.assert_allclose(state.vel, [v1, v2], atol=1e-12)
    D2 = np.linalg.norm(agent - c2)
    d2 = np.array([((D - r) / lam1) ** 2, ((D2 - r) / lam2) ** 2])
    u = np.array([(agent - c1) / D, (agent - c2) / D2])
    p = np.array([1.0, 2.0]) * np.einsum("ja,ja->j", np.array([v1, v2]) - v_o, u)
    msi = np.maximum(p, 0.0) ** 2 / d2
    args = (agent[None], np.eye(2)[None] / r**2, v_o[None])
    for candidate in (1, 2):
        params = SafetyParams(k_dsi=0.7, k_msi=25.0, candidate=candidate)
        t = evaluate(robot, state, *args, params)
        np.testing.assert_allclose(t.d2[:, 0], d2, rtol=1e-12)
        np.testing.assert_allclose(t.dsi[:, 0], 1 / d2, rtol=1e-12)
        np.testing.assert_allclose(t.p[:, 0], p, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(t.msi[:, 0], msi, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(t.msi_bar[:, 0], np.sign(p) * p**2 / d2, rtol=1e-12)
        if candidate == 1:
            per_pair = 0.7 / d2 + 25.0 * msi
            np.testing.assert_allclose(t.g_b[:, 0], 0.7 / d2 + 25.0 * np.sign(p) * p**2 / d2)
        else:
            per_pair = np.maximum(0.7 / d2, 25.0 * msi)
            np.testing.assert_allclose(t.g_b[:, 0], 25.0 * np.sign(p) * p**2 / d2)
        np.testing.assert_allclose(t.g_a[:, 0], 0.7 / d2)
        worst = int(np.argmax(per_pair))
        np.testing.assert_allclose(t.si, per_pair[worst], rtol=1e-12)
        np.testing.assert_allclose(t.dsi_term, 0.7 / d2[worst], rtol=1e-12)
        np.testing.assert_allclose(t.msi_term, 25.0 * msi[worst], rtol=1e-12, atol=1e-15)
        si = safety_index(robot, np.zeros(2), qd, *args, params)
        np.testing.assert_allclose(si, t.si, rtol=1e-14)


def test_itri_spheres_closed_form() -> None:
    """Round ITRI ellipsoid coordinates and sphere agents at known distances and velocities."""
    lam = [0.12, 0.10, 0.08]
    robot = _round_robot("itri_7dof", lam, [1.0, 1.0, 1.0])
    rng = np.random.default_rng(11)
    q, qd = random_state(rng, robot, ())
    state = robot.link_state(q, qd)
    r = np.array([0.05, 0.1, 0.07, 0.2])
    direction = rng.normal(size=(4, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    centers = state.center[[0, 1, 2, 1]] + np.array([0.3, 0.5, 0.25, 0.6])[:, None] * direction
    vel = rng.normal(size=(4, 3))
    P = np.eye(3) / r[:, None, None] ** 2
    t = evaluate(robot, state, centers, P, vel, SafetyParams(), gradients=True)
    rel = centers[None, :, :] - state.center[:, None, :]
    dist = np.linalg.norm(rel, axis=-1)
    d2 = ((dist - r) / np.array(lam)[:, None]) ** 2
    np.testing.assert_allclose(t.d2, d2, rtol=1e-11)
    p = np.einsum("jia,jia->ji", state.vel[:, None, :] - vel[None], rel / dist[..., None])
    np.testing.assert_allclose(t.p, p, rtol=1e-11, atol=1e-14)
    total = 1.0 / d2 + 25.0 * np.maximum(p, 0.0) ** 2 / d2
    np.testing.assert_allclose(t.si, total.max(), rtol=1e-11)


def test_constraints_are_equivalent_to_si(robot: Robot) -> None:
    """(4.16)/(4.19): max(g_a, g_b) per pair is the pair's SI term, so SI = max of both."""
    rng = np.random.default_rng(5)
    q, qd = random_state(rng, robot, (5,))
    state = robot.link_state(q, qd)
    centers, P, vel = random_agents(rng, robot, state, 6)
    for candidate in (1, 2):
        params = SafetyParams(k_dsi=0.5, k_msi=25.0, candidate=candidate)
        t = evaluate(robot, state, centers, P, vel, params)
        dsi_w, msi_w = 0.5 * t.dsi, 25.0 * t.msi
        pair = dsi_w + msi_w if candidate == 1 else np.maximum(dsi_w, msi_w)
        np.testing.assert_allclose(np.maximum(t.g_a, t.g_b), pair, rtol=1e-12)
        np.testing.assert_allclose(t.si, pair.reshape(5, -1).max(axis=1), rtol=1e-12)
        idx = pair.reshape(5, -1).argmax(axis=1)
        np.testing.assert_allclose(t.dsi_term, dsi_w.reshape(5, -1)[np.arange(5), idx])
        np.testing.assert_allclose(t.msi_term, msi_w.reshape(5, -1)[np.arange(5), idx])


def test_msi_is_zero_moving_away_and_bar_is_signed(robot: Robot) -> None:
    rng = np.random.default_rng(9)
    q, qd = random_state(rng, robot, (3,))
    state = robot.link_state(q, qd)
    centers, P, vel = random_agents(rng, robot, state, 10)
    t = evaluate(robot, state, centers, P, vel, SafetyParams())
    away = t.p < 0
    assert away.any() and (~away).any()
    np.testing.assert_array_equal(t.msi[away], 0.0)
    assert np.all(t.msi_bar[away] < 0) and np.all(t.msi_bar[~away] >= 0)
    np.testing.assert_allclose(t.msi_bar[~away], t.msi[~away])


@pytest.mark.parametrize("shape", [(12,), (3, 4)])
def test_batched_equals_single(robot: Robot, shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(12)
    q, qd = random_state(rng, robot, shape)
    state = robot.link_state(q, qd)
    centers, P, vel = random_agents(rng, robot, state, 4)
    params = SafetyParams(candidate=2)
    t = evaluate(robot, state, centers, P, vel, params, gradients=True)
    for idx in np.ndindex(*shape):
        one = evaluate(
            robot, robot.link_state(q[idx], qd[idx]), centers[idx], P[idx], vel[idx], params,
            gradients=True,
        )  # fmt: skip
        for f in dataclasses.fields(SafetyTerms):
            np.testing.assert_allclose(getattr(t, f.name)[idx], getattr(one, f.name), rtol=1e-12)


def test_agents_broadcast_over_the_horizon(robot: Robot) -> None:
    """Agents without a batch axis apply to every step."""
    rng = np.random.default_rng(13)
    q, qd = random_state(rng, robot, (4,))
    state = robot.link_state(q, qd)
    centers, P, vel = random_agents(rng, robot, robot.link_state(q[0], qd[0]), 3)
    t = evaluate(robot, state, centers, P, vel, SafetyParams(), gradients=True)
    rep = evaluate(
        robot, state, *(np.broadcast_to(a, (4, *a.shape)) for a in (centers, P, vel)),
        SafetyParams(), gradients=True,
    )  # fmt: skip
    for f in dataclasses.fields(SafetyTerms):
        np.testing.assert_allclose(getattr(t, f.name), getattr(rep, f.name), rtol=1e-13)


def test_degenerate_pairs_are_finite(robot: Robot) -> None:
    """Overlap, agent centre at the link origin and thin agents: finite values and gradients."""
    rng = np.random.default_rng(14)
    m, n = robot.task_dim, robot.n
    q, qd = random_state(rng, robot, ())
    state = robot.link_state(q, qd)
    c = state.center
    thin = np.diag([1e8] + [1.0] * (m - 1))
    centers = np.stack([c[0], c[0] + 0.01, c[-1] + 0.5, c[-1] + 1e-3])
    P = np.stack([np.eye(m) * 100.0, np.eye(m) * 4.0, thin, thin])
    vel = rng.normal(size=(4, m))
    params = SafetyParams()
    t = evaluate(robot, state, centers, P, vel, params, gradients=True)
    for f in dataclasses.fields(SafetyTerms):
        assert np.all(np.isfinite(getattr(t, f.name))), f.name
    assert t.overlap[0, 0] and t.overlap[0, 1]
    assert t.d2[0, 0] == 0.0
    np.testing.assert_allclose(t.dsi[0, 0], 1.0 / params.d2_floor)
    assert t.p[0, 0] == 0.0 and t.msi[0, 0] == 0.0  # x_o = c: u := 0
    # at overlap the DSI gradient is the point-distance surrogate: it pushes the link origin
    # out of the agent, i.e. moving along −grad lowers the point distance's DSI proxy.
    g = t.grad_a[0, 1, :n]
    assert np.linalg.norm(g) > 0
    step = -1e-9 * g / np.linalg.norm(g)
    before = robot.link_state(q, qd).center[0]
    after = robot.link_state(q + step, qd).center[0]
    Q0 = state.Q[0]
    d_before = (centers[1] - before) @ Q0 @ (centers[1] - before)
    d_after = (centers[1] - after) @ robot.link_state(q + step, qd).Q[0] @ (centers[1] - after)
    assert d_after > d_before


def test_no_agents_gives_zero_si(robot: Robot) -> None:
    m = robot.task_dim
    state = robot.link_state(np.zeros((2, robot.n)), np.zeros((2, robot.n)))
    t = evaluate(
        robot, state, np.zeros((2, 0, m)), np.zeros((2, 0, m, m)), np.zeros((2, 0, m)),
        SafetyParams(), gradients=True,
    )  # fmt: skip
    assert t.d2.shape == (2, robot.n_ell, 0)
    assert t.grad_a.shape == (2, robot.n_ell, 0, 2 * robot.n)
    np.testing.assert_array_equal(t.si, 0.0)


def test_params_validation_and_bryson_rule() -> None:
    p = SafetyParams.from_acceptable(S_ad=2.0, S_am=0.04, S_a=1.5, candidate=2)
    assert p.k_dsi == 0.5 and p.k_msi == 25.0 and p.S_a == 1.5 and p.candidate == 2
    with pytest.raises(ValueError):
        SafetyParams(candidate=3)
    with pytest.raises(ValueError):
        SafetyParams(k_msi=-1.0)
    with pytest.raises(ValueError):
        SafetyParams(S_a=float("nan"))


@settings(max_examples=60, deadline=None)
@given(
    st.integers(0, 2**31 - 1),
    st.floats(1e-4, 1.0),
    st.floats(0.0, 3.0),
    st.sampled_from(ROBOTS),
)
def test_property_finite_everywhere(seed: int, thinness: float, spread: float, name: str) -> None:
    robot = load_robot(name)
    rng = np.random.default_rng(seed)
    m = robot.task_dim
    q, qd = random_state(rng, robot, (2,))
    state = robot.link_state(q, qd)
    axes, _ = np.linalg.qr(rng.normal(size=(2, 3, m, m)))
    radii = rng.uniform(thinness, 1.0, (2, 3, m)) * rng.uniform(0.01, 0.3)
    P = axes @ (radii[..., :, None] ** -2.0 * np.eye(m)) @ np.swapaxes(axes, -1, -2)
    centers = state.center[:, [0, -1, 0], :] + spread * rng.normal(size=(2, 3, m))
    centers[:, 2] = state.center[:, 0]  # one agent centred on a link origin
    vel = rng.normal(size=(2, 3, m))
    t = evaluate(robot, state, centers, P, vel, SafetyParams(), gradients=True)
    for f in dataclasses.fields(SafetyTerms):
        value = getattr(t, f.name)
        assert np.all(np.isfinite(value)), f.name
    assert np.all(t.d2 >= 0) and np.all(t.dsi > 0) and np.all(t.msi >= 0)
    np.testing.assert_array_equal(t.d2[t.overlap], 0.0)
    assert np.all(t.overlap[:, 0, 2])
