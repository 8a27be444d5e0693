"""Independent reference implementations used by several tests."""

from __future__ import annotations

import numpy as np

from planner.model.robot import LinkState, Robot


def momentum_gradient(
    robot: Robot, state: LinkState, centers: np.ndarray, velocities: np.ndarray
) -> np.ndarray:
    """∂p_ji/∂z of (3.11) with z = (q, q̇), shape (..., N_e, N_o, 2n).

    ∂p/∂q̇ = M J_cᵀ u and ∂p/∂q = M [(∂ẋ_c/∂q)ᵀ u + J_cᵀ w], w = −(Δv − (Δv·u) u)/‖x_o − c‖,
    Δv = ẋ_c − ẋ_o; u := 0 where x_o = c (p := 0 there).
    """
    rel = centers[..., None, :, :] - state.center[..., :, None, :]  # (..., N_e, N_o, m)
    dist = np.linalg.norm(rel, axis=-1, keepdims=True)
    safe = np.where(dist > 0, dist, 1.0)
    u = np.where(dist > 0, rel / safe, 0.0)
    dv = state.vel[..., :, None, :] - velocities[..., None, :, :]
    w = -(dv - np.sum(dv * u, axis=-1, keepdims=True) * u) / safe
    w = np.where(dist > 0, w, 0.0)
    mass = robot.mass[:, None, None]
    dq = np.einsum("...eom,...emn->...eon", u, state.dvel_dq) + np.einsum(
        "...eom,...emn->...eon", w, state.jac
    )
    dqd = np.einsum("...eom,...emn->...eon", u, state.jac)
    return mass * np.concatenate([dq, dqd], axis=-1)
