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


def spd_inverse(M: np.ndarray) -> np.ndarray:
    """Inverse of symmetric positive definite matrices (..., m, m) through their eigenvalues,
    floored at SPD_FLOOR times the largest: an ellipsoid of radii 1e-6 and 1e3 (condition
    1e18) has no usable ``np.linalg.inv``, whose result there had a negative trace."""
    w, v = np.linalg.eigh(0.5 * (M + np.swapaxes(M, -1, -2)))
    w = np.maximum(w, SPD_FLOOR * np.max(np.abs(w), axis=-1, keepdims=True))
    return np.einsum("...ab,...b,...cb->...ac", v, 1.0 / w, v)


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


# --------------------------------------------------------------------------------------------
# Estimators
# --------------------------------------------------------------------------------------------


def with_set(pred: AgentPrediction, pset: PredictionSet) -> AgentPrediction:
    """``pred`` planned against ``pset``: its grown ellipsoids and its approach margin."""
    from dataclasses import replace

    return replace(pred, set=pset)


class TaskSpaceSetEstimator:
    """Prediction sets of agent ellipsoids from exact measurements of their poses.

    Args:
        dt, Tc: control period and sensor period (steps).
        bounds: declared bounds per ellipsoid.
    """

    wants_rotations = True

    def __init__(self, dt: float, Tc: int, bounds: MotionBounds) -> None:
        self.dt, self.Tc, self.bounds = dt, Tc, bounds
        self._history: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]] = []

    def reset(self) -> None:
        self._history = []

    def predict(
        self,
        centers: np.ndarray,
        matrices: np.ndarray,
        N: int,
        rotations: np.ndarray | None = None,
    ) -> AgentPrediction:
        """Take this replan's measurement (centres, matrices and, if known, axes)."""
        centers = np.asarray(centers, dtype=float)
        if self._history and self._history[-1][0].shape != centers.shape:
            self._history = []
        rot = None if rotations is None else np.asarray(rotations, dtype=float)
        self._history = [*self._history[-1:], (centers.copy(), np.asarray(matrices, float), rot)]
        nominal, pset = task_space_set(self._history, self.bounds, self.dt, self.Tc, N)
        return with_set(nominal, pset)


class JointSpaceSetEstimator:
    """Prediction sets of a master robot from exact measurements of its joints.

    Args:
        robot: the master's model; ``ellipsoids`` maps its joints to world ellipsoids.
        base_rot: R_b, the rotation of the master's base in world, (m, m) (its Jacobians are
            in the base frame); None: the identity.
    """

    def __init__(
        self,
        dt: float,
        Tc: int,
        bounds: MotionBounds,
        robot: object,
        ellipsoids: object,
        base_rot: np.ndarray | None = None,
    ) -> None:
        self.dt, self.Tc, self.bounds, self.ellipsoids = dt, Tc, bounds, ellipsoids
        self.robot = robot
        self.base_rot = None if base_rot is None else np.asarray(base_rot, dtype=float)
        self.arms = lever_arms(robot)
        self._history: list[np.ndarray] = []

    def reset(self) -> None:
        self._history = []

    def predict(self, q_m: np.ndarray, N: int) -> AgentPrediction:
        self._history = [*self._history[-1:], np.asarray(q_m, dtype=float).copy()]
        hist, h = self._history, self.Tc * self.dt
        qd_hat = velocity_estimate(hist, h, 1) if len(hist) >= 2 else np.zeros_like(hist[-1])
        qs = hist[-1][None] + self.dt * np.arange(1, N + 1)[:, None] * qd_hat[None]
        jac = self.robot.link_state(qs, np.zeros_like(qs)).jac  # type: ignore[attr-defined]
        if self.base_rot is not None:  # base frame → world
            jac = np.einsum("ab,kebn->kean", self.base_rot, jac)
        nominal, pset = joint_space_set(
            hist, self.bounds, self.arms, self.ellipsoids, self.dt, self.Tc, N, jac=jac
        )
        return with_set(nominal, pset)


# --------------------------------------------------------------------------------------------
# The momentum rows against the set, and the ground-truth check
# --------------------------------------------------------------------------------------------


def momentum_set_margin(
    pred: AgentPrediction,
    link_center: np.ndarray,
    link_vel: np.ndarray,
    link_jac: np.ndarray | None = None,
    link_dvel_dq: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Worst-case excess of p_ji/M_j over the set (3.11), per (k, j, i), and its gradient.

    p/M = (ẋ_c − ẋ_o)ᵀu with u = (x_o − x_c)/‖x_o − x_c‖. Over ‖ẋ_o − v̂‖ ≤ ρ the worst is
    (ẋ_c − v̂)ᵀu + ρ; over centres within r of x̂_o, ‖u − û‖ ≤ 2r/D̂ (D̂ = ‖x̂_o − x_c‖), so

        p/M ≤ (ẋ_c − v̂)ᵀû + ρ + ‖ẋ_c − v̂‖ κ,   κ = min(2r/D̂, 2).

    With velocity generators G_g (a zonotope Z ⊕ ball(ρ)), the worst of −δᵀu over the set is
    Σ_g |uᵀG_g| + ρ, and over the uncertain direction Σ_g |uᵀG_g| ≤ Σ_g |ûᵀG_g| + κ Σ_g ‖G_g‖:

        p/M ≤ (ẋ_c − v̂)ᵀû + ρ + Σ_g |ûᵀG_g| + (‖ẋ_c − v̂‖ + Σ_g ‖G_g‖) κ.

    Returns that excess over (ẋ_c − v̂)ᵀû, (N, N_e, N_o), and with the link Jacobians J_c (N,
    N_e, m, n) and ∂ẋ_c/∂q its gradient with respect to z = (q, q̇), (N, N_e, N_o, 2n).
    """
    pset = pred.set
    assert pset is not None
    rho = pset.velocity_radius[:, None, :]  # (N, 1, N_o)
    rel = pred.centers[:, None, :, :] - link_center[:, :, None, :]  # (N, N_e, N_o, m)
    D = np.linalg.norm(rel, axis=-1)
    Dc = np.maximum(D, 1e-12)
    u = rel / Dc[..., None]
    w = link_vel[:, :, None, :] - pred.velocities[:, None, :, :]
    wn = np.linalg.norm(w, axis=-1)
    r = pset.center_radius[:, None, :]
    ratio = 2.0 * r / Dc
    capped = ratio >= 2.0
    kappa = np.minimum(ratio, 2.0)
    gens = pset.velocity_generators
    if gens is None:
        spread = wn
        margin = rho + wn * kappa
    else:
        proj = np.einsum("kjim,kimg->kjig", u, gens)  # ûᵀG_g, (N, N_e, N_o, G)
        spread = wn + np.linalg.norm(gens, axis=-2).sum(-1)[:, None, :]
        margin = rho + np.abs(proj).sum(-1) + spread * kappa
    if link_jac is None:
        return margin, None
    assert link_dvel_dq is not None
    what = w / np.maximum(wn, 1e-12)[..., None]  # ∂‖w‖/∂ẋ_c
    # ∂‖w‖/∂q = ŵᵀ ∂ẋ_c/∂q, ∂‖w‖/∂q̇ = ŵᵀ J_c; ∂κ/∂q = (2r/D²) ûᵀ J_c (∂D/∂x_c = −û)
    d_wn_q = np.einsum("kjim,kjmn->kjin", what, link_dvel_dq)
    d_wn_qd = np.einsum("kjim,kjmn->kjin", what, link_jac)
    d_kappa_q = np.where(capped, 0.0, 2.0 * r / Dc**2)[..., None] * np.einsum(
        "kjim,kjmn->kjin", u, link_jac
    )
    grad_q = kappa[..., None] * d_wn_q + spread[..., None] * d_kappa_q
    if gens is not None:
        # ∂/∂x_c Σ_g |ûᵀG_g| = −(a − (ûᵀa) û)ᵀ/D with a = Σ_g sign(ûᵀG_g) G_g
        a = np.einsum("kjig,kimg->kjim", np.sign(proj), gens)
        tangent = a - np.sum(u * a, axis=-1, keepdims=True) * u
        grad_q = grad_q - np.einsum("kjim,kjmn->kjin", tangent / Dc[..., None], link_jac)
    grad = np.concatenate([grad_q, kappa[..., None] * d_wn_qd], axis=-1)
    return margin, grad


#: Directions on which the containment of a true ellipsoid in its grown set is checked: the
#: axis end points and the diagonals of the ellipsoid's own frame.
def _unit_directions(m: int) -> np.ndarray:
    axes = np.eye(m)
    diag = np.array(np.meshgrid(*[[-1.0, 1.0]] * m)).reshape(m, -1).T / np.sqrt(m)
    return np.concatenate([axes, -axes, diag])


def zonotope_distance(points: np.ndarray, generators: np.ndarray) -> np.ndarray:
    """Distance of each point from the zonotope {G w : |w|∞ ≤ 1} about the origin, (K,), for
    points (K, m) and generators (K, m, G): the bounded least squares min_w ‖G w − x‖."""
    from scipy.optimize import lsq_linear

    out = np.linalg.norm(points, axis=-1)
    for i, (x, G) in enumerate(zip(points, generators, strict=True)):
        if out[i] > 0.0 and np.any(G):
            out[i] = float(np.linalg.norm(G @ lsq_linear(G, x, bounds=(-1.0, 1.0)).x - x))
    return out


def inside_set(
    pred: AgentPrediction,
    l: int,
    centers: np.ndarray,
    matrices: np.ndarray,
    velocities: np.ndarray,
    rotations: np.ndarray | None = None,
    tol: float = 1e-6,
) -> np.ndarray:
    """Whether each true agent ellipsoid (centre, matrix, centre velocity) lies in the set of
    step l (1-based) of ``pred``, (N_o,) bools: centre within center_radius, velocity within
    velocity_radius, and the ellipsoid's axis end points and diagonals inside E⁺."""
    pset = pred.set
    assert pset is not None
    k = l - 1
    c_ok = np.linalg.norm(centers - pred.centers[k], axis=-1) <= pset.center_radius[k] + tol
    dv = velocities - pred.velocities[k]
    if pset.velocity_generators is None:
        v_ok = np.linalg.norm(dv, axis=-1) <= pset.velocity_radius[k] + tol
    else:
        v_ok = zonotope_distance(dv, pset.velocity_generators[k]) <= pset.velocity_radius[k] + tol
    m = centers.shape[-1]
    if rotations is None:
        w, rot = np.linalg.eigh(matrices)
        rot, radii = rot, 1.0 / np.sqrt(w)
    else:
        rot = rotations
        radii = 1.0 / np.sqrt(np.einsum("iab,iac,icb->ib", rot, matrices, rot))
    dirs = _unit_directions(m)  # (D, m)
    pts = centers[:, None, :] + np.einsum("iab,ib,db->ida", rot, radii, dirs)
    rel = pts - pred.centers[k][:, None, :]
    q = np.einsum("ida,iab,idb->id", rel, pset.matrices[k], rel)
    e_ok = np.all(q <= 1.0 + 1e-6, axis=1)
    return c_ok & v_ok & e_ok
