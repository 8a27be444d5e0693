"""Jacobians of points and velocities on a serial chain, batched over any leading shape.

For a revolute joint k with world axis z_k through o_k, a point p rigidly attached to a link
moved by joint k has dp/dq_k = z_k × (p − o_k); joints that do not move the link contribute 0.
World axes ``z`` and origins ``o`` have shape ``(..., n, 3)``; position Jacobians ``(..., 3, n)``
(:class:`planner.model.kinematics.Chain` gives z and o).
"""

from __future__ import annotations

import numpy as np

# skew(v) = v @ _SKEW reshaped to 3×3: [[0, −v2, v1], [v2, 0, −v0], [−v1, v0, 0]].
_SKEW = np.zeros((3, 9))
_SKEW[2, 1], _SKEW[1, 2], _SKEW[2, 3] = -1.0, 1.0, 1.0
_SKEW[0, 5], _SKEW[1, 6], _SKEW[0, 7] = -1.0, -1.0, 1.0


def skew(v: np.ndarray) -> np.ndarray:
    """Skew matrices [v]× with [v]× w = v × w, shape (..., 3, 3) from (..., 3)."""
    return (v @ _SKEW).reshape(*v.shape[:-1], 3, 3)


# Index permutations for a × b = a[P1] b[P2] − a[P2] b[P1] (np.cross is slow on small arrays).
_P1 = np.array([1, 2, 0])
_P2 = np.array([2, 0, 1])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b over the last axis (length 3), broadcasting; a fast np.cross for small arrays."""
    return a[..., _P1] * b[..., _P2] - a[..., _P2] * b[..., _P1]


def jacobian_columns(z: np.ndarray, o: np.ndarray, moves: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Columns z_k × (x − o_k) of the position Jacobian of points x, shape (..., n, 3).

    The transpose of :func:`point_jacobian` (joints on the second-to-last axis), the layout the
    kinematics works in internally.

    Args:
        z, o: joint axes and origins, (..., n, 3), broadcast against x's batch.
        moves: (..., n) boolean or 0/1, which joints move the link of each point.
        x: world points, (..., 3).
    """
    return cross(z, x[..., None, :] - o) * moves[..., None]


def point_jacobian(z: np.ndarray, o: np.ndarray, moves: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Position Jacobian of world points x rigidly attached to links, shape (..., 3, n).

    Args:
        z, o: joint axes and origins, (..., n, 3), broadcast against x's batch.
        moves: (..., n) boolean, which joints move the link of each point.
        x: world points, (..., 3).
    """
    return np.swapaxes(jacobian_columns(z, o, moves, x), -1, -2)


def velocity_columns(
    z: np.ndarray, cols: np.ndarray, qd: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Velocity ẋ = J q̇ and the columns of ∂ẋ/∂q of points rigidly attached to links.

    With J_j = z_j × (p − o_j): ∂J_j/∂q_k = z_k × J_j for k ≤ j (joint k precedes j in the chain)
    and z_j × J_k for k > j, so column k of ∂(J q̇)/∂q is

        z_k × S_k + ω_k × J_k,   S_k = Σ_{j≥k} q̇_j J_j,   ω_k = Σ_{j<k} q̇_j z_j,

    O(n) cross products instead of O(n²). Serial chains only (joint order = chain order).

    Args:
        z: joint axes (..., n, 3), broadcast against the points' batch.
        cols: Jacobian columns (..., n, 3) (zero for joints not moving the point), as from
            :func:`jacobian_columns`.
        qd: joint velocities (..., n), broadcast against z's batch (without the points' axes).

    Returns:
        ``(vel, dcols)``: ẋ (..., 3) and the columns of ∂ẋ/∂q (..., n, 3).
    """
    n = z.shape[-2]
    up = qd[..., None, :] * np.triu(np.ones((n, n)))  # [k, j] = q̇_j for j ≥ k
    lo = qd[..., None, :] * np.tril(np.ones((n, n)), -1)  # [k, j] = q̇_j for j < k
    s = up @ cols  # (..., n, 3): S_k
    omega = lo @ z  # (..., n, 3): ω_k
    return s[..., 0, :], cross(z, s) + cross(omega, cols)


def velocity_jacobian_dq(z: np.ndarray, jac: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """∂(J(q) q̇)/∂q for a point rigidly attached to a link, shape (..., 3, n).

    See :func:`velocity_columns` for the formula. Serial chains only (joint order = chain order).

    Args:
        z: joint axes (..., n, 3).
        jac: the point's position Jacobian (..., 3, n) (zero columns for joints not moving it).
        qd: joint velocities (..., n).
    """
    return np.swapaxes(velocity_columns(z, np.swapaxes(jac, -1, -2), qd)[1], -1, -2)
