"""Prediction sets: every motion an agent can make, given its last measurements and declared
bounds on its motion (an extension of section 4.2; derivations in docs/prediction_set.md).

The dissertation plans against one predicted motion (4.1)–(4.5). Here each agent ellipsoid i and
horizon step l (t_l = l Δt after the measurement) gets a set that contains the agent whatever it
does within its declared bounds, every point of it with |ẋ| ≤ v_max,i and |ẍ| ≤ a_max,i:

* position: the grown ellipsoid E⁺_il ⊇ E_i(t_l), a bounding ellipsoid of the Minkowski sum of the
  nominal ellipsoid (every point extrapolated at its estimated velocity) and a ball of radius
  r_il = e_v t_l + a_max t_l²/2, e_v = a_max h/2 the error of the backward-difference velocity
  over h = T_c Δt (:func:`velocity_error_bound`); or E_i(0) ⊕ ball(v_max t_l) where that is
  smaller (:func:`minkowski_ball`);
* centre: ‖x_oi(t_l) − x̂_oi(l)‖ ≤ r_il (``center_radius``);
* velocity: ‖ẋ_oi(t_l) − v̂_i‖ ≤ e_v + a_max t_l and ‖ẋ_oi‖ ≤ v_max (``velocity_radius``).

A master robot is bounded by its own joint limits: every joint within a box around the
constant-velocity prediction (4.5) that grows with acc_limit, mapped to each ellipsoid by the
configuration-independent lever arms of the chain (:func:`lever_arms`).

The safety rows then use E⁺ for the DSI and the worst approach speed over the velocity ball for
the MSI (:func:`momentum_set_margin`), so the verification checks the worst case over the set.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.agents.estimators import AgentPrediction, PredictionSet, velocity_estimate

#: Declared motion bounds of a person (every point of every body ellipsoid), used where the
#: scenario declares none. Speeds: ISO 13855 (the hand/arm approach speed K = 2000 mm/s, which
#: ISO/TS 15066 takes over for speed and separation monitoring); the body's 1600 mm/s (walking)
#: is lower, so one bound serves every ellipsoid. Acceleration: see docs/prediction_set.md.
PERSON_MAX_SPEED = 2.0  # m/s
PERSON_MAX_ACCELERATION = 2.5  # m/s²
SPD_FLOOR = 1e-15  # relative floor of the eigenvalues in spd_inverse (double precision)
# spd_inverse's closed form (adjugate over determinant) for a 2×2 or 3×3 matrix whose condition
# number, bounded by tr^m / det, is at most this: relative error about 1e8 × 2.2e-16 ≈ 2e-8
ADJUGATE_CONDITION = 1e8


@dataclass(frozen=True)
class MotionBounds:
    """Declared bounds on every point of each agent ellipsoid (task space), or on each joint of
    a master robot (joint space).

    Attributes:
        max_speed: v_max per agent ellipsoid (m/s) or per master joint (rad/s), (K,).
        max_acceleration: a_max per agent ellipsoid (m/s²) or per master joint (rad/s²), (K,).
        joint_space: the bounds are a master robot's joint limits.
    """

    max_speed: np.ndarray
    max_acceleration: np.ndarray
    joint_space: bool = False


def per_agent(values: np.ndarray, n: int) -> np.ndarray:
    """Declared bounds for n agent ellipsoids: as declared when there is one per ellipsoid,
    else (a model with other ellipsoids than the scenario declared) the tightest for all."""
    values = np.asarray(values, dtype=float).reshape(-1)
    return values.copy() if values.size == n else np.full(n, float(values.min()))


def velocity_error_bound(a_max: np.ndarray, h: float) -> np.ndarray:
    """e_v = a_max h/2: |(x(0) − x(−h))/h − ẋ(0)| for any motion with |ẍ| ≤ a_max (the mean
    velocity over the last interval lags by at most the acceleration times half of it)."""
    return 0.5 * np.asarray(a_max, dtype=float) * h


def _eigen_inverse(S: np.ndarray) -> np.ndarray:
    """Inverse of symmetric matrices S (k, m, m) through their eigenvalues, floored at
    SPD_FLOOR times the largest."""
    w, v = np.linalg.eigh(S)
    w = np.maximum(w, SPD_FLOOR * np.max(np.abs(w), axis=-1, keepdims=True))
    return np.einsum("...ab,...b,...cb->...ac", v, 1.0 / w, v)


def _adjugate(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Adjugate and determinant of symmetric 2×2 or 3×3 matrices S (k, m, m)."""
    if S.shape[-1] == 2:
        a, b, d = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]
        adj = np.stack([np.stack([d, -b], -1), np.stack([-b, a], -1)], -2)
        return adj, a * d - b * b
    a, b, c = S[:, 0, 0], S[:, 0, 1], S[:, 0, 2]
    d, e, f = S[:, 1, 1], S[:, 1, 2], S[:, 2, 2]
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    adj = np.stack([np.stack([A, B, C], -1), np.stack([B, D, E], -1), np.stack([C, E, F], -1)], -2)
    return adj, a * A + b * B + c * C


def spd_inverse(M: np.ndarray) -> np.ndarray:
    """Inverse of symmetric positive definite matrices (..., m, m), floored at SPD_FLOOR times
    the largest eigenvalue: an ellipsoid of radii 1e-6 and 1e3 (condition 1e18) has no usable
    ``np.linalg.inv``, whose result there had a negative trace.

    2×2 and 3×3 matrices that are positive definite (Sylvester's leading minors) with a
    condition number at most ADJUGATE_CONDITION (bounded by tr^m / det) are inverted in closed
    form, adj(M)/det(M), relative error about that condition times the machine epsilon; every
    other one through its eigenvalues. The closed form is 5–9× faster than ``eigh`` on the
    stacks of the prediction set (N·N_o matrices, several per replan; docs/scaling.md).
    """
    M = np.asarray(M, dtype=float)
    S = 0.5 * (M + np.swapaxes(M, -1, -2))
    m = S.shape[-1]
    if m not in (2, 3) or S.size == 0:
        return _eigen_inverse(S)
    flat = S.reshape(-1, m, m)
    adj, det = _adjugate(flat)
    trace = np.trace(flat, axis1=-2, axis2=-1)
    minor2 = flat[:, 0, 0] * flat[:, 1, 1] - flat[:, 0, 1] ** 2
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        fast = (
            (flat[:, 0, 0] > 0) & (minor2 > 0) & (det > 0) & (trace**m <= ADJUGATE_CONDITION * det)
        )
        out = adj / np.where(fast, det, 1.0)[:, None, None]
    if not fast.all():
        slow = ~fast
        out[slow] = _eigen_inverse(flat[slow])
    return out.reshape(S.shape)


def minkowski_ball(P: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Matrix of the minimum-trace ellipsoid containing E(P) ⊕ ball(r), (..., m, m).

    E(P) = {x | xᵀPx ≤ 1} has shape matrix S = P⁻¹; the family (1 + 1/β) S + (1 + β) r² I
    contains the sum for every β > 0 and β = √(tr S/(m r²)) minimises its trace (exact for a
    sphere: radius λ + r). r = 0 gives P back.
    """
    P = np.asarray(P, dtype=float)
    r = np.asarray(radius, dtype=float)[..., None, None]
    m = P.shape[-1]
    S = spd_inverse(P)
    grow = r > 0
    beta = np.sqrt(
        np.trace(S, axis1=-2, axis2=-1)[..., None, None] / (m * np.where(grow, r, 1) ** 2)
    )
    beta = np.where(grow, beta, 1.0)
    shape = np.where(grow, (1 + 1 / beta) * S + (1 + beta) * r**2 * np.eye(m), S)
    return spd_inverse(shape)


def minkowski_ellipsoid(P: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Matrix of the minimum-trace ellipsoid containing E(P) ⊕ {e | eᵀC⁻¹e ≤ 1}, C ⪰ 0 a shape
    matrix (..., m, m): (1 + 1/β) P⁻¹ + (1 + β) C with β = √(tr P⁻¹ / tr C)."""
    S = spd_inverse(np.asarray(P, dtype=float))
    C = np.asarray(C, dtype=float)
    tr_c = np.trace(C, axis1=-2, axis2=-1)[..., None, None]
    some = tr_c > 0
    beta = np.sqrt(np.trace(S, axis1=-2, axis2=-1)[..., None, None] / np.where(some, tr_c, 1))
    shape = np.where(some, (1 + 1 / beta) * S + (1 + beta) * C, S)
    return spd_inverse(shape)


def _shape_trace(P: np.ndarray) -> np.ndarray:
    return np.trace(spd_inverse(P), axis1=-2, axis2=-1)


def extrapolated_matrices(
    P0: np.ndarray, R1: np.ndarray | None, R0: np.ndarray | None, t: np.ndarray, h: float
) -> np.ndarray:
    """Every point of each ellipsoid E(P0) extrapolated at its own estimated velocity, (N, N_o,
    m, m) for the times t (N, 1).

    A point x at time 0 was at c₋₁ + R₋₁R₀ᵀ(x − c₀) h earlier (axes R₋₁, R₀, (N_o, m, m)), so its
    velocity estimate is affine, v̂(x) = v̂_c + (I − R₋₁R₀ᵀ)(x − c₀)/h, and the extrapolated
    ellipsoid is the image of E(P0) under A_l = I + (t_l/h)(I − R₋₁R₀ᵀ). Without both axes: P0.
    """
    n_o, m = P0.shape[0], P0.shape[-1]
    if R0 is None or R1 is None:
        return np.broadcast_to(P0, (len(t), n_o, m, m)).copy()
    spin = (np.eye(m) - R1 @ np.swapaxes(R0, -1, -2)) / h  # (N_o, m, m)
    A = np.eye(m) + t[:, :, None, None] * spin[None]  # (N, N_o, m, m)
    return spd_inverse(A @ spd_inverse(P0)[None] @ np.swapaxes(A, -1, -2))


def task_space_set(
    history: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]],
    bounds: MotionBounds,
    dt: float,
    Tc: int,
    N: int,
    growth: str = "next_measurement",
) -> tuple[AgentPrediction, PredictionSet]:
    """The nominal prediction and its set from the last two measurements of every ellipsoid.

    Args:
        history: (centres (N_o, m), matrices (N_o, m, m), axes (N_o, m, m) or None), oldest
            first, h = T_c Δt apart; the axes identify the ellipsoid's material frame (a
            skeleton tracker's bone frames), which lets every point be extrapolated.
        bounds: v_max and a_max per ellipsoid.
        dt, Tc, N: control period, sensor period (steps) and horizon.

    Returns:
        The nominal prediction (every point at its estimated velocity) and the set.
    """
    h = Tc * dt
    c0, P0, R0 = history[-1]
    n_o, m = c0.shape
    v_max = per_agent(bounds.max_speed, n_o)
    a_max = per_agent(bounds.max_acceleration, n_o)
    t = dt * np.arange(1, N + 1, dtype=float)[:, None]  # (N, 1)
    t_grow = h if growth == "next_measurement" else np.inf
    tg = np.minimum(t, t_grow)  # the uncertainty grows until t_grow, then moves along
    if len(history) >= 2:
        c1, _, R1 = history[-2]
        v_hat = velocity_estimate([c1, c0], h, 1)  # (4.1): the centre's mean velocity
        e_v = np.broadcast_to(velocity_error_bound(a_max, h), (n_o,))
        P_nom = extrapolated_matrices(P0, R1, R0, t, h)
        radius = e_v[None] * tg + 0.5 * a_max[None] * tg * tg
    else:  # one measurement: the velocity is only known to be at most v_max
        v_hat = np.zeros((n_o, m))
        e_v = v_max.copy()
        P_nom = np.broadcast_to(P0, (N, n_o, m, m))
        radius = v_max[None] * tg
    centers = c0[None] + t[:, :, None] * v_hat[None]
    grown = minkowski_ball(P_nom, radius)
    # every point also stays within v_max t of where it is now: E(0) ⊕ ball(v_max t)
    still = minkowski_ball(np.broadcast_to(P0, (N, n_o, m, m)), v_max[None] * t)
    use_still = (_shape_trace(still) < _shape_trace(grown)) & (t <= t_grow)
    matrices = np.where(use_still[..., None, None], still, grown)
    centers = np.where(use_still[..., None], c0[None], centers)
    center_radius = np.where(use_still, v_max[None] * t, radius)
    velocity_radius = np.minimum(
        e_v[None] + a_max[None] * tg, v_max[None] + np.linalg.norm(v_hat, axis=-1)
    )
    nominal = AgentPrediction(
        centers=centers,
        matrices=np.ascontiguousarray(np.broadcast_to(P_nom, (N, n_o, m, m))),
        velocities=np.broadcast_to(v_hat, (N, n_o, m)).copy(),
    )
    pset = PredictionSet(
        matrices=matrices,
        center_radius=center_radius,
        velocity_radius=velocity_radius,
        max_speed=v_max.copy(),
    )
    return nominal, pset


# --------------------------------------------------------------------------------------------
# A master robot: joint-space bounds through the chain's lever arms
# --------------------------------------------------------------------------------------------


def lever_arms(robot: object) -> tuple[np.ndarray, np.ndarray]:
    """Configuration-independent bounds of the distance from each joint's origin to each
    ellipsoid's centre, and to any point of it, (n, N_e) each (0 where the joint does not move
    the ellipsoid).

    The distance between a joint's origin and its parent's is the length of the fixed offset
    between them, whatever the joint angles; so ‖c_e − o_j‖ ≤ Σ of those lengths along the chain
    from j to the link's joint a, plus ‖c_e − o_a‖ (fixed). A rotation δ of joint j moves a
    point at distance ≤ R from its origin by ≤ R |δ|.
    """
    chain = robot.chain  # type: ignore[attr-defined]
    n, n_e = chain.n, robot.n_ell  # type: ignore[attr-defined]
    state = robot.link_state(np.zeros(n), np.zeros(n))  # type: ignore[attr-defined]
    m = state.center.shape[-1]
    offset_len = np.linalg.norm(chain.joint_offset[:, :3, 3], axis=-1)
    centre = np.zeros((n, n_e))
    ell_joint = chain.link_joint[robot.ell_link]  # type: ignore[attr-defined]
    for e in range(n_e):  # a handful of ellipsoids and joints, once per robot
        a = int(ell_joint[e])
        if a < 0:
            continue
        reach = float(np.linalg.norm(state.center[e] - state.o[a, :m]))
        j = a
        while j >= 0:
            centre[j, e] = reach
            reach += offset_len[j]
            j = int(chain.joint_parent[j])
    point = np.where(centre > 0, centre + robot.ell_radii.max(axis=1)[None], 0.0)  # type: ignore[attr-defined]
    moves = chain.moves[robot.ell_link].T  # type: ignore[attr-defined]
    return centre * moves, point * moves


def joint_space_set(
    history: list[np.ndarray],
    bounds: MotionBounds,
    arms: tuple[np.ndarray, np.ndarray],
    ellipsoids: object,
    dt: float,
    Tc: int,
    N: int,
    growth: str = "next_measurement",
    jac: np.ndarray | None = None,
) -> tuple[AgentPrediction, PredictionSet]:
    """The constant-velocity prediction (4.4)–(4.5) of a master robot and its set.

    Every joint lies within δq_l = e t_l + a t_l²/2 of q̂(l) (e = a h/2,
    :func:`velocity_error_bound`),
    its speed within δq̇_l = e + a t_l of the estimate, both also bounded through
    |q̇| ≤ q̇_max. Each Jacobian column z_j × (c − o_j) turns with the joints before j and
    changes with those after it, so ‖J_j(q) − J_j(q̂)‖ ≤ ΔJ_j = R_jc Σ_i δq_i + Σ_i R_ic δq_i
    (R: :func:`lever_arms`). A point of ellipsoid e then lies within
    Σ_j (‖J_j(q̂)‖ + λ_max + ΔJ_j) δq_j of its predicted place and the centre velocity J(q) q̇
    within Σ_j (‖J_j(q̂)‖ + ΔJ_j) δq̇_j + Σ_j |q̂̇_j| ΔJ_j of J(q̂) q̂̇.

    With the centre Jacobians ``jac`` at the predicted joints, the first sum is kept as a
    zonotope: J(q̂)(q̇ − q̂̇) lies in {Σ_j J_j(q̂) δq̇_j w_j : |w_j| ≤ 1}, whose worst approach
    speed along u is Σ_j |uᵀJ_j| δq̇_j instead of Σ_j ‖J_j‖ δq̇_j (about half of it, measured on
    itri_rrc). The generators are ``velocity_generators``; ``velocity_radius`` is then the rest.

    Args:
        jac: centre Jacobians J_j(q̂(l)) of the ellipsoids, (N, N_e, m, n); None: the lever arms
            R_jc stand for ‖J_j‖ and the velocity set is a ball (looser).
    """
    h = Tc * dt
    q0 = history[-1]
    qd_max = np.asarray(bounds.max_speed, dtype=float)
    acc = np.asarray(bounds.max_acceleration, dtype=float)
    t = dt * np.arange(1, N + 1, dtype=float)[:, None]
    if len(history) >= 2:
        qd_hat = velocity_estimate(history[-2:], h, 1)
        e = velocity_error_bound(acc, h)
    else:
        qd_hat = np.zeros_like(q0)
        e = qd_max.copy()
    cap = qd_max + np.abs(qd_hat)
    tg = np.minimum(t, h if growth == "next_measurement" else np.inf)
    dq = np.minimum(e * tg + 0.5 * acc * tg * tg, cap * tg)  # (N, n)
    dqd = np.minimum(e + acc * tg, cap)
    qs = q0[None] + t * qd_hat[None]
    centers, matrices, vel = ellipsoids(qs, np.broadcast_to(qd_hat, qs.shape))  # type: ignore[operator]
    r_c, r_p = arms
    lam = r_p - r_c  # λ_max of each ellipsoid where the joint moves it, (n, N_e)
    # ‖J_j(q) − J_j(q̂)‖ ≤ R_jc Σ_i δq_i + Σ_i R_ic δq_i, (N, N_e, n)
    dJ = r_c.T[None] * dq.sum(axis=1)[:, None, None] + (dq @ r_c)[:, :, None]
    # ‖J_j(q̂(l))‖ (the centre's distance from axis j at the predicted joints), or the lever
    # arms themselves (configuration-independent)
    moves = r_c.T[None] > 0
    col = r_c.T[None] + 0 * dJ if jac is None else np.linalg.norm(jac, axis=-2) * moves
    # a point: ‖Δx‖ ≤ Σ_j (‖J_j(q̂)‖ + λ_max + ΔJ_j) δq_j along the path from q̂ to q
    radius = np.einsum("kej,kj->ke", (col + lam.T[None] + dJ) * moves, dq)
    # the centre velocity: J(q) q̇ − J(q̂) q̂̇ = J(q̂)(q̇ − q̂̇) + (J(q) − J(q̂)) q̇, so
    # ‖·‖ ≤ Σ_j ‖J_j(q̂)‖ δq̇_j + Σ_j ΔJ_j (δq̇_j + |q̂̇_j|); the first sum as a zonotope with jac
    rest = np.einsum("kej,kj->ke", dJ * moves, dqd) + np.einsum(
        "kej,j->ke", dJ * moves, np.abs(qd_hat)
    )
    generators = None
    if jac is None:
        vel_radius = rest + np.einsum("kej,kj->ke", col * moves, dqd)
    else:
        generators = jac * (moves * dqd[:, None, :])[:, :, None, :]  # (N, N_e, m, n)
        vel_radius = rest
    center_radius = np.einsum("kej,kj->ke", (col + dJ) * moves, dq)
    nominal = AgentPrediction(centers=centers, matrices=matrices, velocities=vel)
    pset = PredictionSet(
        matrices=minkowski_ball(matrices, radius),
        center_radius=center_radius,
        velocity_radius=vel_radius,
        max_speed=np.full(centers.shape[1], np.inf),
        velocity_generators=generators,
    )
    return nominal, pset
