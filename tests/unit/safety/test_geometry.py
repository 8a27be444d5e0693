"""Distance in a link's ellipsoid coordinate to an agent ellipsoid, (3.6)–(3.9)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

from planner.safety.geometry import (
    distance_in_link_frame,
    ellipsoid_distance,
    ellipsoid_distance_sq,
    frame_from_matrix,
    link_frame,
)


def rotation(rng: np.random.Generator, m: int) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(m, m)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def ellipsoid(rng: np.random.Generator, m: int, lo: float, hi: float) -> np.ndarray:
    """A random ellipsoid matrix R diag(λ⁻²) Rᵀ with radii λ in [lo, hi]."""
    r = rotation(rng, m)
    return r @ np.diag(rng.uniform(lo, hi, m) ** -2.0) @ r.T


def surface_points(o: np.ndarray, P: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Points o + L⁻ᵀ v of {(x − o)ᵀ P (x − o) = 1} for unit directions v (P = L Lᵀ)."""
    lt_inv = np.linalg.inv(np.linalg.cholesky(P).T)
    return o + dirs @ lt_inv.T


def unit_directions(m: int, k: int, center: np.ndarray | None = None, width: float = np.pi):
    """k unit vectors: the whole circle/sphere, or a cap of half-angle ``width`` around center."""
    if m == 2:
        base = 0.0 if center is None else np.arctan2(center[1], center[0])
        t = base + np.linspace(-width, width, k)
        return np.stack([np.cos(t), np.sin(t)], axis=-1)
    # Fibonacci lattice on the cap (uniform in area).
    i = np.arange(k) + 0.5
    z = 1.0 - (1.0 - np.cos(width)) * i / k
    phi = np.pi * (1.0 + 5.0**0.5) * i
    rr = np.sqrt(1.0 - z * z)
    v = np.stack([rr * np.cos(phi), rr * np.sin(phi), z], axis=-1)
    if center is None:
        return v
    # rotate the cap's pole (0, 0, 1) onto center
    a = np.cross([0.0, 0.0, 1.0], center)
    s, c = np.linalg.norm(a), center[2]
    if s < 1e-12:
        return v if c > 0 else -v
    k_ = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]]) / s
    rot = np.eye(3) + s * k_ + (1 - c) * k_ @ k_
    return v @ rot.T


def sampled_min(c, Q, o, P, m: int) -> float:
    """min over a dense sampling of the agent surface of (x − c)ᵀ Q (x − c), refined locally.

    The whole surface first, then three ever smaller patches around the best sample so far; every
    sample lies on the surface, so the result is never below the true minimum.
    """
    k = 4000 if m == 2 else 20000
    spacing = 2 * np.pi / k if m == 2 else np.sqrt(4 * np.pi / k)
    dirs = unit_directions(m, k)
    lt = np.linalg.cholesky(P).T
    best = np.inf
    for _ in range(4):
        x = surface_points(o, P, dirs)
        d2 = np.einsum("ka,ab,kb->k", x - c, Q, x - c)
        i = int(np.argmin(d2))
        best = min(best, float(d2[i]))
        v = lt @ (x[i] - o)
        width = 3 * spacing
        dirs = unit_directions(m, k, v / np.linalg.norm(v), width)
        spacing = 2 * width / k if m == 2 else width * np.sqrt(np.pi / k)
    return best


def reference_d2(c, Q, o, P) -> float:
    """Independent solution by eigen-decomposition and bracketed root finding (brentq)."""
    w, v = np.linalg.eigh(Q)
    W = (v * np.sqrt(w)).T
    W_inv = v / np.sqrt(w)
    y = W @ (o - c)
    mu, U = np.linalg.eigh(W_inv.T @ P @ W_inv)
    b = U.T @ y
    f0 = float(np.sum(mu * b * b))
    if f0 <= 1:
        return 0.0

    def f(s: float) -> float:
        return float(np.sum(mu * b**2 / (1 + s * mu) ** 2)) - 1.0

    hi = (np.sqrt(f0) - 1) / mu.min()
    s = brentq(f, 0.0, hi * (1 + 1e-12), xtol=1e-300, rtol=1e-15, maxiter=500)
    return float(np.sum((s * mu * b / (1 + s * mu)) ** 2))


def random_scene(rng: np.random.Generator, m: int, lo: float = 0.05, hi: float = 0.4):
    """Link ellipsoid and an agent ellipsoid that does not contain the link origin."""
    while True:
        c = rng.normal(size=m) * 0.3
        Q = ellipsoid(rng, m, lo, hi)
        o = c + rng.normal(size=m) * 0.5
        P = ellipsoid(rng, m, lo, hi)
        if (c - o) @ P @ (c - o) > 1.05:
            return c, Q, o, P


@pytest.mark.parametrize("m", [2, 3])
def test_against_dense_sampling(m: int) -> None:
    rng = np.random.default_rng(10 + m)
    for _ in range(15):
        c, Q, o, P = random_scene(rng, m)
        d2 = float(ellipsoid_distance_sq(c, Q, o, P))
        best = sampled_min(c, Q, o, P, m)
        assert d2 <= best + 1e-12
        assert d2 >= best * (1 - 1e-3)


@pytest.mark.parametrize("m", [2, 3])
def test_against_independent_reference(m: int) -> None:
    rng = np.random.default_rng(20 + m)
    scenes = [random_scene(rng, m) for _ in range(40)]
    c, Q, o, P = (np.array(a) for a in zip(*scenes, strict=True))
    res = ellipsoid_distance(c, Q, o, P)
    ref = np.array([reference_d2(*s) for s in scenes])
    np.testing.assert_allclose(res.d2, ref, rtol=1e-9)
    assert not res.overlap.any()
    # The tangent point lies on the agent surface and realises d².
    on_agent = np.einsum("ka,kab,kb->k", res.x_t - o, P, res.x_t - o)
    np.testing.assert_allclose(on_agent, 1.0, rtol=1e-9)
    realised = np.einsum("ka,kab,kb->k", res.x_t - c, Q, res.x_t - c)
    np.testing.assert_allclose(realised, res.d2, rtol=1e-9)
    # Normal alignment (3.7): Q (x_t − c) = t P (x_t − x_o) with t = −s < 0.
    lhs = np.einsum("kab,kb->ka", Q, res.x_t - c)
    rhs = -res.s[:, None] * np.einsum("kab,kb->ka", P, res.x_t - o)
    np.testing.assert_allclose(lhs, rhs, rtol=1e-7, atol=1e-9 * np.abs(lhs).max())


@pytest.mark.parametrize("m", [2, 3])
def test_rigid_motion_invariance(m: int) -> None:
    rng = np.random.default_rng(30 + m)
    scenes = [random_scene(rng, m) for _ in range(30)]
    c, Q, o, P = (np.array(a) for a in zip(*scenes, strict=True))
    R, t = rotation(rng, m), rng.normal(size=m)
    res = ellipsoid_distance(c, Q, o, P)
    moved = ellipsoid_distance(c @ R.T + t, R @ Q @ R.T, o @ R.T + t, R @ P @ R.T)
    np.testing.assert_allclose(moved.d2, res.d2, rtol=1e-10)
    np.testing.assert_allclose(moved.x_t, res.x_t @ R.T + t, atol=1e-10)


@pytest.mark.parametrize("m", [2, 3])
def test_circles_and_spheres_closed_form(m: int) -> None:
    """Circle/sphere agent of radius r at distance D from a round link of radius λ."""
    rng = np.random.default_rng(40 + m)
    lam = rng.uniform(0.05, 0.5, 50)
    r = rng.uniform(0.05, 0.5, 50)
    D = r + rng.uniform(0.01, 2.0, 50)
    direction = rng.normal(size=(50, m))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    c = rng.normal(size=(50, m))
    o = c + D[:, None] * direction
    Q = np.eye(m) / lam[:, None, None] ** 2
    P = np.eye(m) / r[:, None, None] ** 2
    res = ellipsoid_distance(c, Q, o, P)
    np.testing.assert_allclose(res.d2, ((D - r) / lam) ** 2, rtol=1e-12)
    np.testing.assert_allclose(res.x_t, o - r[:, None] * direction, atol=1e-12)


def test_degenerate_cases_are_finite() -> None:
    Q = np.diag([1 / 0.1**2, 1 / 0.2**2, 1 / 0.3**2])
    c = np.array([0.1, -0.2, 0.3])
    # agent centre at the link origin; coincident ellipsoids; agent containing the origin
    cases = [(c, np.eye(3) * 4.0), (c, Q), (c + 0.05, np.eye(3) * 25.0)]
    for o, P in cases:
        res = ellipsoid_distance(c, Q, o, P)
        assert res.overlap
        assert res.d2 == 0.0 and res.s == 0.0
        np.testing.assert_array_equal(res.x_t, c)
    # very thin link and agent ellipsoids (radius ratio 1e-4), touching-close and far
    thin_q = np.diag([1.0, 1.0, 1e8])
    thin_p = np.diag([1e8, 1.0, 1.0])
    for o in ([0.0, 0.0, 1.5], [2.0, 0.0, 0.0], [0.0, 3.0, 1e-3], [1.0 + 1e-5, 0.0, 0.0]):
        for P in (thin_p, np.eye(3), thin_q):
            res = ellipsoid_distance(np.zeros(3), thin_q, np.array(o), P)
            assert np.all(np.isfinite(res.d2)) and res.d2 >= 0.0
            assert np.all(np.isfinite(res.x_t))


def test_thin_link_closed_form() -> None:
    """A needle link (radius ratio 1e-4) and a sphere straight above it: d² = ((D − r)/λ_z)²."""
    lam = np.array([1.0, 1.0, 1e-4])
    Q = np.diag(lam**-2.0)
    for D, r in [(1e-3, 5e-4), (0.5, 0.2), (3.0, 1.0)]:
        d2 = ellipsoid_distance_sq(np.zeros(3), Q, np.array([0.0, 0.0, D]), np.eye(3) / r**2)
        np.testing.assert_allclose(d2, ((D - r) / 1e-4) ** 2, rtol=1e-8)


def test_batching_and_frames() -> None:
    rng = np.random.default_rng(50)
    m = 3
    c = rng.normal(size=(4, 1, m)) * 0.2
    R = np.stack([rotation(rng, m) for _ in range(4)])[:, None]
    lam = rng.uniform(0.1, 0.3, (4, 1, m))
    Q = R @ (lam[..., :, None] ** -2.0 * np.eye(m)) @ np.swapaxes(R, -1, -2)
    o = rng.normal(size=(1, 5, m))
    P = np.stack([ellipsoid(rng, m, 0.05, 0.2) for _ in range(5)])[None]
    res = ellipsoid_distance(c, Q, o, P)
    assert res.d2.shape == (4, 5) and res.x_t.shape == (4, 5, m)
    for i in range(4):
        for j in range(5):
            one = ellipsoid_distance(c[i, 0], Q[i, 0], o[0, j], P[0, j])
            np.testing.assert_allclose(res.d2[i, j], one.d2, rtol=1e-12)
            np.testing.assert_allclose(res.x_t[i, j], one.x_t, atol=1e-12)
    framed = ellipsoid_distance(c, None, o, P, frame=link_frame(R, lam))
    np.testing.assert_allclose(framed.d2, res.d2, rtol=1e-10)
    w, w_inv = frame_from_matrix(Q)
    np.testing.assert_allclose(np.swapaxes(w, -1, -2) @ w, np.broadcast_to(Q, w.shape), rtol=1e-12)
    np.testing.assert_allclose(w @ w_inv, np.broadcast_to(np.eye(m), w.shape), atol=1e-12)
    with pytest.raises(ValueError):
        ellipsoid_distance_sq(np.zeros(4), np.eye(4), np.ones(4), np.eye(4))


def test_core_layout_two_dimensional() -> None:
    """distance_in_link_frame works on component arrays (batch last) and broadcasts."""
    y = [np.array([2.0, 0.0, 0.5]), np.array(0.0)]
    a = [np.array(1.0), np.array(1.0), np.array(0.0)]  # unit circle agent
    s, y_t, overlap = distance_in_link_frame(y, a)
    np.testing.assert_array_equal(overlap, [False, True, True])
    np.testing.assert_allclose(y_t[0], [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(s, [1.0, 0.0, 0.0], atol=1e-12)


radius = st.floats(1e-4, 1.0)
angle = st.floats(-np.pi, np.pi)
coord = st.floats(-2.0, 2.0)


def _rot3(a: float, b: float, c: float) -> np.ndarray:
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    rz = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rx = np.array([[1, 0, 0], [0, cc, -sc], [0, sc, cc]])
    return rz @ ry @ rx


@settings(max_examples=100, deadline=None)
@given(
    st.lists(radius, min_size=3, max_size=3),
    st.lists(radius, min_size=3, max_size=3),
    st.lists(angle, min_size=6, max_size=6),
    st.lists(coord, min_size=3, max_size=3),
)
# found by hypothesis in CI: the link's origin on the agent's surface (f0 = 1), a link of radii
# 1e-4 (Q ≈ 1e8·I): d² = 1.0e-10 against a bound of 0 (x_t 1e-9 m from the origin)
@example([1e-4] * 3, [1.0, 1.0, 1e-4], [0.0, 0.201171875, 0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0])
def test_property_near_degenerate_3d(lq, lp, angles, offset) -> None:
    rq, rp = _rot3(*angles[:3]), _rot3(*angles[3:])
    Q = rq @ np.diag(np.array(lq) ** -2.0) @ rq.T
    P = rp @ np.diag(np.array(lp) ** -2.0) @ rp.T
    c, o = np.zeros(3), np.array(offset)
    res = ellipsoid_distance(c, Q, o, P)
    assert np.isfinite(res.d2) and res.d2 >= 0.0
    assert np.all(np.isfinite(res.x_t)) and np.isfinite(res.s)
    f0 = (c - o) @ P @ (c - o)
    if res.overlap:
        assert f0 <= 1.0 + 1e-9 and res.d2 == 0.0
    else:
        # the surface point on the segment c–x_o is a feasible point: d² ≤ its distance. d² is
        # in the link's ellipsoid metric (1: its surface), so 1e-9 of slack is far below what
        # the SI resolves; the solver's point may sit 1e-9 m off, which a link of radius 1e-4
        # (Q ≈ 1e8) reads as d² ≈ 1e-10
        assert res.d2 <= (o - c) @ Q @ (o - c) * (1 + 1e-9)
        assert res.d2 <= (1 - 1 / np.sqrt(f0)) ** 2 * ((o - c) @ Q @ (o - c)) * (1 + 1e-6) + 1e-9


@settings(max_examples=100, deadline=None)
@given(
    st.lists(radius, min_size=2, max_size=2),
    st.lists(radius, min_size=2, max_size=2),
    st.lists(angle, min_size=2, max_size=2),
    st.lists(coord, min_size=2, max_size=2),
)
def test_property_near_degenerate_2d(lq, lp, angles, offset) -> None:
    def rot(t: float) -> np.ndarray:
        return np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])

    Q = rot(angles[0]) @ np.diag(np.array(lq) ** -2.0) @ rot(angles[0]).T
    P = rot(angles[1]) @ np.diag(np.array(lp) ** -2.0) @ rot(angles[1]).T
    o = np.array(offset)
    res = ellipsoid_distance(np.zeros(2), Q, o, P)
    assert np.isfinite(res.d2) and res.d2 >= 0.0 and np.all(np.isfinite(res.x_t))
    f0 = o @ P @ o
    if abs(f0 - 1.0) > 1e-9:  # at touching the decision is up to rounding (and d² ≈ 0 anyway)
        assert bool(res.overlap) == (f0 <= 1.0)
    if res.overlap:
        assert res.d2 == 0.0
    else:
        assert res.d2 <= (1 - 1 / np.sqrt(f0)) ** 2 * (o @ Q @ o) * (1 + 1e-6) + 1e-12
