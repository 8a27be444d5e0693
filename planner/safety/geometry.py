"""Squared distance in a link's ellipsoid coordinate to an agent ellipsoid, (3.6)–(3.9).

For a link ellipsoid coordinate with origin c and matrix Q (3.1)–(3.3) and an agent ellipsoid
{x | (x − x_o)ᵀ P (x − x_o) = 1}, the shortest squared distance in the ellipsoid coordinate is

    d² = min_x (x − c)ᵀ Q (x − c)   s.t.   (x − x_o)ᵀ P (x − x_o) = 1.          (3.6)

Method. In the link's ellipsoid coordinate y = W (x − c), WᵀW = Q (W = diag(1/λ) Rᵀ for
Q = R diag(λ⁻²) Rᵀ), the contours of (3.4) are spheres |y|² = d², the agent centre is
y_o = W (x_o − c) and the agent matrix is A = W⁻ᵀ P W⁻¹. With A = V diag(μ) Vᵀ and b = Vᵀ y_o the
normal alignment (3.7) Q (x_t − c) = t P (x_t − x_o) is solved by (3.8) at t = −s, and (3.9)
becomes the secular equation

    f(s) = Σ_i μ_i b_i² / (1 + s μ_i)² = 1,   s > 0,

whose positive root is the thesis's negative root t = −s (external tangency). Then
y_t = s A (I + s A)⁻¹ y_o and d² = |y_t|² = Σ_i (s μ_i b_i / (1 + s μ_i))².

The eigen-decomposition is never formed: by Cayley–Hamilton (I + sA)⁻¹ = adj(I + sA) / det(I + sA)
with adj(I + sA) = I + s (tr(A) I − A) + s² adj(A) (m = 3) or I + s adj(A) (m = 2), so

    f(s) = N(s) / D(s)²,   D(s) = det(I + sA) = Π_i (1 + s μ_i),

with N a polynomial of degree 2(m − 1) whose coefficients are quadratic forms of y_o. All
coefficients of N and D are non-negative (they are sums of products of μ_i b_i² and μ_i), so
evaluating them at s > 0 involves no cancellation, and every pair costs a fixed number of
elementwise operations, vectorised over any batch.

The root is found by Newton's method on φ(s) = 1/√f(s) − 1 = D(s)/√N(s) − 1, which is increasing
and concave for s > −1/μ_max (the Moré–Sorensen function of the trust-region secular equation).
Started from a lower bound of the root, the iterates increase monotonically to it (quadratic
convergence), so the iteration always converges. The root lies in the bracket

    [(√F0 − 1)/μ_max, (√F0 − 1)/μ_min],   F0 = f(0) = y_oᵀ A y_o = (c − x_o)ᵀ P (c − x_o),

which is used with μ_max ≤ tr(A) and μ_min ≥ det(A)/tr(adj A) (m = 3) or det(A)/tr(A) (m = 2)
as start and safeguard.

Degenerate cases (all finite, never NaN, no exception):
  * overlap: the agent contains the link origin, F0 ≤ 1 (also the agent centre at the link origin
    and coincident ellipsoids): d² = 0, s = 0, x_t = c, ``overlap`` True;
  * very thin ellipsoids (radius ratios to 1e-4 or below): handled by the same formulas, with
    relative accuracy of about machine precision times the condition number of A.

Layout of the core (:func:`distance_in_link_frame`): components first, batch last, so that the
per-pair arithmetic is elementwise on contiguous batch arrays.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

_TOL = 1e-7  # relative Newton step after which s counts as converged (error then O(_TOL²))
_MAX_ITER = 60  # never reached in practice (4–5 iterations typically, ≤ ~12 for radius ratios 1e-4)
_MIN_ITER = 3  # iterations before the first convergence check


@dataclass(frozen=True)
class EllipsoidDistance:
    """Solution of (3.6) for a batch of (link ellipsoid coordinate, agent ellipsoid) pairs.

    Attributes:
        d2: shortest squared distance d² in the ellipsoid coordinate, (...,); 0 at overlap.
        x_t: tangent point on the agent surface, (..., m); the link origin c at overlap.
        overlap: the agent contains the link origin (F0 = (c − x_o)ᵀP(c − x_o) ≤ 1), (...,).
        s: the multiplier of (3.7) with t = −s, (...,); 0 at overlap.
    """

    d2: np.ndarray
    x_t: np.ndarray
    overlap: np.ndarray
    s: np.ndarray


def link_frame(rotation: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ellipsoid coordinate transform y = W (x − c) of a link and its inverse.

    Args:
        rotation: R, world axes of the ellipsoid coordinate as columns, (..., m, m).
        radii: λ, (..., m).

    Returns:
        ``(W, W_inv)`` with W = diag(1/λ) Rᵀ (so WᵀW = Q = R diag(λ⁻²) Rᵀ) and W⁻¹ = R diag(λ),
        each (..., m, m).
    """
    radii = np.asarray(radii, dtype=float)
    w = np.swapaxes(rotation, -1, -2) / radii[..., :, None]
    return w, rotation * radii[..., None, :]


def frame_from_matrix(Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(W, W_inv)`` with WᵀW = Q for symmetric positive definite Q (..., m, m), via eigh."""
    w, v = np.linalg.eigh(np.asarray(Q, dtype=float))
    root = np.sqrt(w)
    return np.swapaxes(v * root[..., None, :], -1, -2), v / root[..., None, :]


def ellipsoid_distance(
    center: np.ndarray,
    Q: np.ndarray | None,
    agent_center: np.ndarray,
    agent_P: np.ndarray,
    *,
    frame: tuple[np.ndarray, np.ndarray] | None = None,
) -> EllipsoidDistance:
    """Solve (3.6): d², the tangent point x_t and the overlap mask, batched.

    Args:
        center: link ellipsoid origins c, (..., m), m = 2 or 3.
        Q: link ellipsoid matrices, (..., m, m) (ignored when ``frame`` is given).
        agent_center: agent ellipsoid centres x_o, (..., m).
        agent_P: agent ellipsoid matrices P, (..., m, m).
        frame: optional ``(W, W_inv)`` of :func:`link_frame` (WᵀW = Q), which saves the
            eigen-decomposition of Q.

    Returns:
        :class:`EllipsoidDistance` with the broadcast batch shape of the inputs.
    """
    center = np.asarray(center, dtype=float)
    agent_center = np.asarray(agent_center, dtype=float)
    agent_P = np.asarray(agent_P, dtype=float)
    m = center.shape[-1]
    if m not in (2, 3):
        raise ValueError(f"ellipsoid_distance: dimension m must be 2 or 3, got {m}")
    w, w_inv = frame if frame is not None else frame_from_matrix(Q)  # type: ignore[arg-type]
    y = (w @ (agent_center - center)[..., None])[..., 0]  # (..., m)
    a = np.swapaxes(w_inv, -1, -2) @ agent_P @ w_inv  # W⁻ᵀ P W⁻¹
    ii, jj = SYMMETRIC_ENTRIES[m]
    a_sym = [a[..., i, j] for i, j in zip(ii, jj, strict=True)]
    y_c = [y[..., i] for i in range(m)]
    s, y_parts, overlap = distance_in_link_frame(y_c, a_sym)
    y_t = np.stack(y_parts, axis=-1)
    d2 = np.sum(y_t * y_t, axis=-1)
    x_t = center + (w_inv @ y_t[..., None])[..., 0]
    return EllipsoidDistance(d2=d2, x_t=x_t, overlap=overlap, s=s)


def ellipsoid_distance_sq(
    center: np.ndarray, Q: np.ndarray, agent_center: np.ndarray, agent_P: np.ndarray
) -> np.ndarray:
    """Shortest squared distance d² of (3.6) in the link's ellipsoid coordinate, batched.

    Args:
        center: link ellipsoid origins c, (..., m), m = 2 or 3.
        Q: link ellipsoid matrices (..., m, m), (x − c)ᵀQ(x − c) = 1 on the unit ellipsoid.
        agent_center: agent ellipsoid centres x_o, (..., m).
        agent_P: agent ellipsoid matrices P, (..., m, m).

    Returns:
        d² (...,) over the broadcast batch; 0 when the agent contains the link origin (overlap).
    """
    return ellipsoid_distance(center, Q, agent_center, agent_P).d2


# (rows, columns) of the unique entries of a symmetric m×m matrix, in the order
# :func:`distance_in_link_frame` expects: the diagonal, then (1, 2), (0, 2), (0, 1) for m = 3 and
# (0, 1) for m = 2.
SYMMETRIC_ENTRIES = {2: ((0, 1, 0), (0, 1, 1)), 3: ((0, 1, 2, 1, 0, 0), (0, 1, 2, 2, 2, 1))}


def distance_in_link_frame(
    y: Sequence[np.ndarray], a: Sequence[np.ndarray]
) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """Solve the secular equation of (3.9) in the link's ellipsoid coordinate.

    Args:
        y: the agent centre y_o = W (x_o − c) as m component arrays (each of the batch shape,
            broadcastable).
        a: the unique entries of A = W⁻ᵀ P W⁻¹: ``(a00, a11, a01)`` for m = 2 or
            ``(a00, a11, a22, a12, a02, a01)`` for m = 3, each of the batch shape.

    Returns:
        ``(s, y_t, overlap)``: the root s (batch; 0 at overlap), the tangent point in the
        ellipsoid coordinate y_t = s A (I + sA)⁻¹ y_o as m component arrays (0 at overlap, so
        d² = |y_t|²), and the overlap mask F0 ≤ 1.
    """
    m = len(y)
    if m not in (2, 3) or len(a) != m * (m + 1) // 2:
        raise ValueError(f"distance_in_link_frame: m must be 2 or 3, got {m} components")
    y = [np.asarray(c, dtype=float) for c in y]
    a = [np.asarray(c, dtype=float) for c in a]
    shape = y[0].shape
    if any(c.shape != shape for c in (*y, *a)):
        shape = np.broadcast_shapes(*(c.shape for c in y), *(c.shape for c in a))
        y = [np.broadcast_to(c, shape) for c in y]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        poly = _coefficients_3(y, a) if m == 3 else _coefficients_2(y, a)
        f0, tr, mu_min = poly.f0, poly.d[0], poly.mu_min
        overlap = f0 <= 1.0
        root = np.sqrt(np.maximum(f0, 1.0)) - 1.0  # √F0 − 1, 0 at overlap
        lo = root / tr  # μ_max ≤ tr(A)
        hi = np.minimum(root / np.fmax(mu_min, tr * 1e-30), lo * 1e30)
        n0 = np.where(overlap, 4.0, f0)  # a harmless stand-in problem at overlap (lo = hi = 0)
        s = _newton((n0, *poly.n), poly.d, lo, hi)
        y_t = poly.finish(s)
    keep = ~overlap
    return s, [c * keep for c in y_t], overlap


@dataclass(frozen=True)
class _Poly:
    """f(s) = N(s)/D(s)²: N = f0 + Σ_k n[k−1] s^k, D = 1 + Σ_k d[k−1] s^k; y_t(s) by ``finish``."""

    f0: np.ndarray
    n: tuple[np.ndarray, ...]
    d: tuple[np.ndarray, ...]
    mu_min: np.ndarray
    finish: Callable[[np.ndarray], list[np.ndarray]]


def _newton(
    n: tuple[np.ndarray, ...], d: tuple[np.ndarray, ...], lo: np.ndarray, hi: np.ndarray
) -> np.ndarray:
    """Monotone Newton iteration on φ(s) = D/√N − 1 from the lower bound, clipped to [lo, hi].

    From the left, steps are positive and shrink quadratically; a step that is not positive
    means φ(s) ≥ 0 to rounding, i.e. the root is reached, so the convergence test is one-sided.
    A non-positive φ' (rounding in extreme cases) gives a NaN step, which fmax/fmin replace by
    the bracket end, so the iterate stays finite.
    """
    deg_n, deg_d = len(n) - 1, len(d)
    nh = [0.5 * k * n[k] for k in range(1, deg_n + 1)]  # N'/2
    dp = [float(k) * d[k - 1] for k in range(2, deg_d + 1)]  # D' − tr
    s = lo.copy()
    for it in range(_MAX_ITER):
        nv = n[deg_n] * s
        for k in range(deg_n - 1, 0, -1):
            nv += n[k]
            nv *= s
        nv += n[0]
        hv = nh[-1] * s
        for k in range(len(nh) - 2, -1, -1):
            hv += nh[k]
            if k:
                hv *= s
        dv = d[-1] * s
        for k in range(deg_d - 2, -1, -1):
            dv += d[k]
            dv *= s
        dv += 1.0
        pv = dp[-1] * s
        for k in range(len(dp) - 2, -1, -1):
            pv += dp[k]
            pv *= s
        pv += d[0]
        # φ/φ' = (D − √N) N / (D' N − D N'/2), the denominator positive (φ increasing).
        step = (np.sqrt(nv) - dv) * nv / (pv * nv - dv * hv)
        s_new = np.fmin(np.fmax(s + step, lo), hi)
        if it + 1 >= _MIN_ITER and (s_new - s <= _TOL * s_new).all():
            return s_new
        s = s_new
    return s


def _coefficients_3(y: list[np.ndarray], a: list[np.ndarray]) -> _Poly:
    """N, D of f = N/D² for m = 3, and y_t(s).

    With g = A y, u1 = (tr(A) I − A) y and u2 = adj(A) y, n(s) = adj(I + sA) y = y + s u1 + s² u2
    and N = nᵀ A n; A u2 = det(A) y gives the coefficients below.
    """
    y0, y1, y2 = y
    a00, a11, a22, a12, a02, a01 = a
    g0 = a00 * y0 + a01 * y1 + a02 * y2
    g1 = a01 * y0 + a11 * y1 + a12 * y2
    g2 = a02 * y0 + a12 * y1 + a22 * y2
    # u1 = (tr(A) I − A) y with its diagonal formed without cancellation.
    u0 = (a11 + a22) * y0 - a01 * y1 - a02 * y2
    u1 = (a00 + a22) * y1 - a01 * y0 - a12 * y2
    u2 = (a00 + a11) * y2 - a02 * y0 - a12 * y1
    # adj(A), symmetric
    m00 = a11 * a22 - a12 * a12
    m11 = a00 * a22 - a02 * a02
    m22 = a00 * a11 - a01 * a01
    m12 = a01 * a02 - a00 * a12
    m02 = a01 * a12 - a02 * a11
    m01 = a02 * a12 - a01 * a22
    tr = a00 + a11 + a22
    c2 = np.maximum(m00 + m11 + m22, 0.0)
    c3 = np.maximum(a00 * m00 + a01 * m01 + a02 * m02, 0.0)
    # h = A u1
    h0 = a00 * u0 + a01 * u1 + a02 * u2
    h1 = a01 * u0 + a11 * u1 + a12 * u2
    h2 = a02 * u0 + a12 * u1 + a22 * u2
    f0 = y0 * g0 + y1 * g1 + y2 * g2
    yadj = (m00 * y0 + 2.0 * (m01 * y1 + m02 * y2)) * y0 + (m11 * y1 + 2.0 * m12 * y2) * y1
    yadj += m22 * y2 * y2
    al1 = np.maximum(2.0 * (u0 * g0 + u1 * g1 + u2 * g2), 0.0)
    al2 = np.maximum(u0 * h0 + u1 * h1 + u2 * h2 + 2.0 * c3 * (y0 * y0 + y1 * y1 + y2 * y2), 0.0)
    al3 = np.maximum(2.0 * c3 * (u0 * y0 + u1 * y1 + u2 * y2), 0.0)
    al4 = np.maximum(c3 * yadj, 0.0)

    def finish(s: np.ndarray) -> list[np.ndarray]:
        # y_t = s A n(s) / D(s), A n = g + s h + s² det(A) y
        k = s / (1.0 + s * (tr + s * (c2 + s * c3)))
        s2c3 = s * s * c3
        return [
            k * (g0 + s * h0 + s2c3 * y0),
            k * (g1 + s * h1 + s2c3 * y1),
            k * (g2 + s * h2 + s2c3 * y2),
        ]

    return _Poly(f0=f0, n=(al1, al2, al3, al4), d=(tr, c2, c3), mu_min=c3 / c2, finish=finish)


def _coefficients_2(y: list[np.ndarray], a: list[np.ndarray]) -> _Poly:
    """N, D of f = N/D² for m = 2, and y_t(s).

    n(s) = adj(I + sA) y = y + s adj(A) y, N = nᵀAn = F0 + 2 s det(A) |y|² + s² det(A) yᵀadj(A)y.
    """
    y0, y1 = y
    a00, a11, a01 = a
    g0 = a00 * y0 + a01 * y1
    g1 = a01 * y0 + a11 * y1
    tr = a00 + a11
    det = np.maximum(a00 * a11 - a01 * a01, 0.0)
    f0 = y0 * g0 + y1 * g1
    al1 = 2.0 * det * (y0 * y0 + y1 * y1)
    al2 = np.maximum(det * (a11 * y0 * y0 + a00 * y1 * y1 - 2.0 * a01 * y0 * y1), 0.0)

    def finish(s: np.ndarray) -> list[np.ndarray]:
        # y_t = s A n(s) / D(s), A n = g + s det(A) y
        k = s / (1.0 + s * (tr + s * det))
        sdet = s * det
        return [k * (g0 + sdet * y0), k * (g1 + sdet * y1)]

    return _Poly(f0=f0, n=(al1, al2), d=(tr, det), mu_min=det / tr, finish=finish)
