"""The reference of the analytic gradients of :mod:`planner.safety.index`: ∂g_a/∂z and ∂g_b/∂z
by central differences, Algorithm 1 of Appendix A."""

from __future__ import annotations

import numpy as np

from planner.model.robot import Robot
from planner.safety.index import SafetyParams, SafetyTerms, evaluate


def numerical_gradients(
    robot: Robot,
    q: np.ndarray,
    qd: np.ndarray,
    agent_centers: np.ndarray,
    agent_P: np.ndarray,
    agent_vel: np.ndarray,
    params: SafetyParams,
    delta: float = 1e-6,
    *,
    batched: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """∂g_a/∂z, ∂g_b/∂z by central differences, Algorithm 1 of Appendix A (the reference).

    Each of the 2n coordinates of z = (q, q̇) is perturbed by ±δ and every constraint is
    re-evaluated, g_i ≈ (f(z + δe_i) − f(z − δe_i)) / (2δ). With ``batched`` the 4n evaluations
    run as one batch; otherwise coordinate by coordinate as in Algorithm 1 (each evaluation
    still covers all constraints at once).

    Returns:
        ``(grad_a, grad_b)``, each (..., N_e, N_o, 2n) like :func:`evaluate`.
    """
    q = np.asarray(q, dtype=float)
    qd = np.broadcast_to(np.asarray(qd, dtype=float), q.shape)
    n = robot.n
    z = np.concatenate([q, qd], axis=-1)  # (..., 2n)
    e = np.eye(2 * n) * delta
    if not batched:

        def f(zv: np.ndarray) -> SafetyTerms:
            state = robot.link_state(zv[..., :n], zv[..., n:])
            return evaluate(robot, state, agent_centers, agent_P, agent_vel, params)

        cols_a, cols_b = [], []
        for i in range(2 * n):
            tp, tm = f(z + e[i]), f(z - e[i])
            cols_a.append((tp.g_a - tm.g_a) / (2.0 * delta))
            cols_b.append((tp.g_b - tm.g_b) / (2.0 * delta))
        return np.stack(cols_a, axis=-1), np.stack(cols_b, axis=-1)
    zz = np.stack([z[..., None, :] + e, z[..., None, :] - e], axis=-3)  # (..., 2, 2n, 2n)
    state = robot.link_state(zz[..., :n], zz[..., n:])

    def lift(a: np.ndarray, tail: int) -> np.ndarray:
        a = np.asarray(a, dtype=float)
        return np.expand_dims(a, (a.ndim - tail, a.ndim - tail + 1))

    t = evaluate(robot, state, lift(agent_centers, 2), lift(agent_P, 3), lift(agent_vel, 2), params)

    def diff(g: np.ndarray) -> np.ndarray:  # (..., 2, 2n, N_e, N_o) -> (..., N_e, N_o, 2n)
        return np.moveaxis((g[..., 0, :, :, :] - g[..., 1, :, :, :]) / (2.0 * delta), -3, -1)

    return diff(t.g_a), diff(t.g_b)
