"""Safety index of Chapter 3 and the safety constraints (4.16)/(4.19) with analytic gradients.

For every ellipsoid coordinate j on the robot and agent ellipsoid i (and every horizon step k of
the batch), with d²_ji from (3.6) (:mod:`planner.safety.geometry`):

    DSI_ji = 1 / d²_ji                                                            (3.10)
    p_ji   = M_j (ẋ_cj − ẋ_oi)ᵀ u_ji,   u_ji = (x_oi − x_cj) / ‖x_oi − x_cj‖          (3.11)
    MSI_ji = max(p_ji, 0)² / d²_ji                                                (3.12)
    MSI‾_ji = sign(p_ji) p_ji² / d²_ji                                            (4.17)
    SI = max_ji { k_dsi DSI_ji + k_msi MSI_ji }                    candidate 1    (3.14)
    SI = max_ji max{ k_dsi DSI_ji, k_msi MSI_ji }                  candidate 2    (3.16)

with k_dsi = 1/S_ad, k_msi = 1/S_am (3.15). SI ≤ S_a is equivalent to the pairwise constraints

    g_a = k_dsi DSI ≤ S_a,   g_b = k_dsi DSI + k_msi MSI‾ ≤ S_a    (candidate 1, (4.16))
    g_a = k_dsi DSI ≤ S_a,   g_b = k_msi MSI‾ ≤ S_a                (candidate 2, (4.19))

whose gradients m_a, m_b with respect to z = (q, q̇) (4.21)/(4.22) are computed analytically:

* d²: envelope theorem on (3.6): with x_t fixed in the world and the link moving,
  ∂d²/∂q = −2 (Q (x_t − c))ᵀ J(x_t), J(x_t) the Jacobian of the point x_t rigidly attached to
  the link; ∂d²/∂q̇ = 0. With x_t − c = R Λ y_t and Q (x_t − c) = R Λ⁻¹ y_t (y_t the tangent
  point in the ellipsoid coordinate, Λ = diag(λ)) and J(x_t) = J(c) + [z_k × (x_t − c)]_k,
  this is −2 [(Λ⁻¹ y_t)ᵀ Rᵀ J_c + ((Λ y_t) × (Λ⁻¹ y_t))ᵀ Rᵀ z_k], all small per-link products.
* p: ∂p/∂q = M [(∂ẋ_c/∂q)ᵀ u + (ẋ_c − ẋ_o)ᵀ ∂u/∂q], ∂u/∂q = −(I − u uᵀ) J_c / ‖x_o − c‖,
  ∂p/∂q̇ = M J_cᵀ u.
* MSI‾: ∂MSI‾ = 2 |p| ∂p / d² − p |p| ∂d² / d⁴ (smooth through p = 0).

Degenerate cases (finite values by definition):
* d² is floored at ``SafetyParams.d2_floor`` (default 1e-6) wherever it is divided by: DSI, MSI
  and MSI‾ use d²_e = max(d², d2_floor), so DSI ≤ 1/d2_floor is large but finite at overlap.
  Their gradients use the same d²_e (−∂d²/d²_e² for DSI), so for d² below the floor the
  gradient still points away from the agent instead of vanishing.
* Overlap (the agent contains the link origin, d² = 0): ∂d²/∂q is replaced by the gradient of
  the point distance (x_o − c)ᵀ Q (x_o − c), i.e. the formula above with y_t := y_o, which pushes
  the link origin out of the agent; it is 0 when x_o = c.
* x_o = c: u := 0, so p := 0 and ∂p := 0.

Everything is vectorised over the batch (e.g. the horizon), links and agents.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.model.robot import LinkState, Robot
from planner.safety.geometry import SYMMETRIC_ENTRIES, distance_in_link_frame


@dataclass(frozen=True)
class SafetyParams:
    """Weights and threshold of the safety index.

    Attributes:
        k_dsi: 1/S_ad, weight of the DSI (3.15).
        k_msi: 1/S_am, weight of the MSI (3.15); 25 = 1/0.2² (S_am = 0.2 m/s at DSI = 1, M_j = 1).
        S_a: the safety threshold of (4.10c).
        candidate: 1 for (3.14)/(4.16), 2 for (3.16)/(4.19).
        d2_floor: floor of d² in every division (finite DSI at overlap).
    """

    k_dsi: float = 1.0
    k_msi: float = 25.0
    S_a: float = 1.0
    candidate: int = 1
    d2_floor: float = 1e-6

    def __post_init__(self) -> None:
        if self.candidate not in (1, 2):
            raise ValueError(f"SafetyParams.candidate must be 1 or 2, got {self.candidate!r}")
        for name in ("k_dsi", "k_msi", "S_a", "d2_floor"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"SafetyParams.{name} must be positive and finite, got {value!r}")

    @classmethod
    def from_acceptable(
        cls, S_ad: float, S_am: float, S_a: float = 1.0, candidate: int = 1
    ) -> SafetyParams:
        """Weights by the Bryson-like rule (3.15): k_dsi = 1/S_ad, k_msi = 1/S_am."""
        return cls(k_dsi=1.0 / S_ad, k_msi=1.0 / S_am, S_a=S_a, candidate=candidate)


@dataclass(frozen=True)
class SafetyTerms:
    """Safety quantities of every (ellipsoid coordinate j, agent ellipsoid i) pair.

    Shapes are (..., N_e, N_o) unless noted; ``...`` is the broadcast batch (e.g. the horizon).

    Attributes:
        d2: d²_ji (3.6), 0 at overlap.
        dsi: DSI_ji = 1/max(d², d2_floor) (3.10).
        p: p_ji, the momentum towards the agent (3.11).
        msi: MSI_ji (3.12).
        msi_bar: MSI‾_ji (4.17).
        g_a, g_b: left-hand sides of (4.16a)/(4.16b) (candidate 1) or (4.19a)/(4.19b).
        si: overall SI of the chosen candidate (3.14)/(3.16), (...,); 0 without agents.
        dsi_term, msi_term: k_dsi·DSI and k_msi·MSI of the worst pair (the one giving SI), (...,).
        overlap: the agent contains the link origin.
        grad_a, grad_b: ∂g_a/∂z and ∂g_b/∂z with z = (q, q̇), (..., N_e, N_o, 2n); None unless
            ``gradients=True``.
        grad_p: ∂p_ji/∂z of (3.11), (..., N_e, N_o, 2n); None unless ``gradients=True``.
    """

    d2: np.ndarray
    dsi: np.ndarray
    p: np.ndarray
    msi: np.ndarray
    msi_bar: np.ndarray
    g_a: np.ndarray
    g_b: np.ndarray
    si: np.ndarray
    dsi_term: np.ndarray
    msi_term: np.ndarray
    overlap: np.ndarray
    grad_a: np.ndarray | None = None
    grad_b: np.ndarray | None = None
    grad_p: np.ndarray | None = None


def evaluate(
    robot: Robot,
    state: LinkState,
    agent_centers: np.ndarray,
    agent_P: np.ndarray,
    agent_vel: np.ndarray,
    params: SafetyParams,
    *,
    gradients: bool = False,
    p_margin: np.ndarray | float = 0.0,
) -> SafetyTerms:
    """Safety index terms and constraints (4.16)/(4.19), optionally with their gradients.

    Args:
        robot: the robot (ellipsoid radii λ and masses M_j).
        state: :meth:`Robot.link_state` at a batch of configurations (...,).
        agent_centers: x_oi, (..., N_o, m), batch broadcast against the state's.
        agent_P: agent ellipsoid matrices P_i, (..., N_o, m, m).
        agent_vel: agent centre velocities ẋ_oi, (..., N_o, m).
        params: weights, threshold and candidate.
        gradients: also compute grad_a, grad_b and grad_p (analytic, see the module
            docstring; grad_p shares their per-link rows, so it costs one more small product).
        p_margin: M_j Φ⁻¹(1 − α) σ_p of the momentum chance constraint (6.44), broadcast to
            (..., N_e, N_o): MSI‾, g_b and grad_b use s = p + p_margin in place of p, so that
            g_b ≤ S_a reads s ≤ c_msi (6.41)–(6.44). p, MSI and the SI stay without it.

    Returns:
        :class:`SafetyTerms` with the broadcast batch of the state and the agents.
    """
    m, n, n_e = robot.task_dim, robot.n, robot.n_ell
    xo = np.asarray(agent_centers, dtype=float)
    P = np.asarray(agent_P, dtype=float)
    vo = np.asarray(agent_vel, dtype=float)
    n_o = xo.shape[-2]
    batch = _batch(state.center.shape[:-2], xo.shape[:-2], P.shape[:-3], vo.shape[:-2])
    nb = math.prod(batch)
    # Flat batch b; per-pair scalars (b, N_e, N_o), vectors component-first (m, b, N_e, N_o).
    c = _flat(state.center, batch, nb, 2)  # (b, N_e, m)
    rot = _flat(state.rotation, batch, nb, 3)  # (b, N_e, m, m)
    xo, P, vo = _flat(xo, batch, nb, 2), _flat(P, batch, nb, 3), _flat(vo, batch, nb, 2)
    lam = robot.ell_radii  # (N_e, m)

    rel = xo.transpose(2, 0, 1)[:, :, None, :] - c.transpose(2, 0, 1)[:, :, :, None]  # x_o − c
    # Agent centre in each ellipsoid coordinate, y = Λ⁻¹ Rᵀ (x_o − c), one product per link.
    rs_t = np.swapaxes(rot, -1, -2) / lam[:, :, None]  # Λ⁻¹ Rᵀ
    y = np.ascontiguousarray((rs_t @ rel.transpose(1, 2, 0, 3)).transpose(2, 0, 1, 3))
    # A = Λ Rᵀ P R Λ, unique entries by one product per link: G[(ab), (cd)] = RL_ca RL_db.
    rl = rot * lam[:, None, :]  # W⁻¹ = R Λ
    ia, ib = SYMMETRIC_ENTRIES[m]
    nsym = len(ia)
    g = rl[..., :, None, ia] * rl[..., None, :, ib]  # (b, N_e, c, d, nsym)
    g = g.transpose(0, 1, 4, 2, 3).reshape(nb, n_e * nsym, m * m)
    a_sym = g @ np.swapaxes(P.reshape(nb, n_o, m * m), -1, -2)  # (b, N_e·nsym, N_o)
    a_sym = np.ascontiguousarray(a_sym.reshape(nb, n_e, nsym, n_o).transpose(2, 0, 1, 3))
    _, y_t, overlap = distance_in_link_frame(list(y), list(a_sym))
    d2 = y_t[0] * y_t[0]
    for comp in y_t[1:]:
        d2 += comp * comp

    # DSI (3.10), p (3.11), MSI (3.12), MSI‾ (4.17).
    d2e = np.maximum(d2, params.d2_floor)
    inv = 1.0 / d2e
    dist2 = rel[0] * rel[0]
    for k in range(1, m):
        dist2 += rel[k] * rel[k]
    far = dist2 > 0.0
    inv_dist = np.where(far, 1.0 / np.sqrt(np.where(far, dist2, 1.0)), 0.0)
    u = rel * inv_dist  # 0 where x_o = c
    vc = _flat(state.vel, batch, nb, 2)
    dv = vc.transpose(2, 0, 1)[:, :, :, None] - vo.transpose(2, 0, 1)[:, :, None, :]
    dvu = dv[0] * u[0]
    for k in range(1, m):
        dvu += dv[k] * u[k]
    p = robot.mass[:, None] * dvu
    msi = np.square(np.maximum(p, 0.0)) * inv
    no_margin = np.ndim(p_margin) == 0 and p_margin == 0
    s = p if no_margin else p + _flat_pairs(p_margin, batch, nb, n_e, n_o)  # (6.44)
    msi_bar = s * np.abs(s) * inv
    k_dsi, k_msi = params.k_dsi, params.k_msi
    g_a = k_dsi * inv
    g_b = g_a + k_msi * msi_bar if params.candidate == 1 else k_msi * msi_bar
    si, dsi_term, msi_term = _overall(g_a, k_msi * msi, params.candidate)

    grad_a = grad_b = grad_p = None
    if gradients:
        yg = np.where(overlap, y, np.stack(y_t))  # x_o stands in for x_t at overlap
        pieces = (yg, u, dv, dvu, inv_dist, s, d2e)  # s: ∂s/∂z = ∂p/∂z
        grads = _gradients(robot, state, params, batch, nb, pieces, momentum=True)
        grad_a, grad_b, grad_p = (gr.reshape(*batch, n_e, n_o, 2 * n) for gr in grads)
    pair = (*batch, n_e, n_o)
    return SafetyTerms(
        d2=d2.reshape(pair),
        dsi=inv.reshape(pair),
        p=p.reshape(pair),
        msi=msi.reshape(pair),
        msi_bar=msi_bar.reshape(pair),
        g_a=g_a.reshape(pair),
        g_b=g_b.reshape(pair),
        si=si.reshape(batch),
        dsi_term=dsi_term.reshape(batch),
        msi_term=msi_term.reshape(batch),
        overlap=overlap.reshape(pair),
        grad_a=grad_a,
        grad_b=grad_b,
        grad_p=grad_p,
    )


def _flat_pairs(
    a: np.ndarray | float, batch: tuple[int, ...], nb: int, n_e: int, n_o: int
) -> np.ndarray:
    """A per-pair array that broadcasts (numpy's rules) to (*batch, N_e, N_o), as (b, N_e, N_o)."""
    a = np.asarray(a, dtype=float)
    if a.ndim == 0:
        return a
    return np.broadcast_to(a, (*batch, n_e, n_o)).reshape(nb, n_e, n_o)


def _batch(*shapes: tuple[int, ...]) -> tuple[int, ...]:
    """Broadcast batch shape (fast path when all agree)."""
    first = shapes[0]
    if all(sh == first for sh in shapes[1:]):
        return tuple(first)
    return tuple(np.broadcast_shapes(*shapes))


def _flat(a: np.ndarray, batch: tuple[int, ...], nb: int, tail: int) -> np.ndarray:
    """``a`` (batch', *item), ``tail`` item axes, broadcast to the batch, as (nb, *item)."""
    item = a.shape[a.ndim - tail :]
    if a.shape[: a.ndim - tail] != batch:
        a = np.broadcast_to(a, (*batch, *item))
    return a.reshape(nb, *item)


def _overall(
    dsi_w: np.ndarray, msi_w: np.ndarray, candidate: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SI (3.14)/(3.16) per batch row of (b, N_e, N_o) and the weighted terms of the worst pair."""
    nb = dsi_w.shape[0]
    if dsi_w[0].size == 0:
        zero = np.zeros(nb)
        return zero, zero.copy(), zero.copy()
    total = dsi_w + msi_w if candidate == 1 else np.maximum(dsi_w, msi_w)
    flat = total.reshape(nb, -1)
    idx = flat.argmax(axis=1)
    rows = np.arange(nb)
    return flat[rows, idx], dsi_w.reshape(nb, -1)[rows, idx], msi_w.reshape(nb, -1)[rows, idx]


def _gradients(
    robot: Robot,
    state: LinkState,
    params: SafetyParams,
    batch: tuple[int, ...],
    nb: int,
    pieces: tuple,
    *,
    momentum: bool = False,
) -> np.ndarray:
    """Analytic ∂g_a/∂z and ∂g_b/∂z as one array (2, b, N_e, N_o, 2n); with ``momentum`` also
    ∂p/∂z as a third entry, (3, b, N_e, N_o, 2n).

    Every gradient row is a per-pair combination of per-link rows (J_c, ∂ẋ_c/∂q, Rᵀ J_c and the
    masked Rᵀ z_k), so both are one batched product left (2, b, N_e, N_o, K) @ right
    (b, N_e, K, 2n) with the chain-rule coefficients folded into ``left``:

        ∂p/M = [wᵀ J_c + uᵀ ∂ẋ_c/∂q,  uᵀ J_c],   w = −(Δv − (Δv·u) u)/‖x_o − c‖
        −½ ∂d²/∂q = (Λ⁻¹ y_t)ᵀ Rᵀ J_c + ((Λ y_t) × (Λ⁻¹ y_t))ᵀ Rᵀ z_k
        ∂(k_dsi DSI) = c_a (−½ ∂d²),  c_a = 2 k_dsi / d⁴
        ∂(k_msi MSI‾) = c_p ∂p/M + c_d (−½ ∂d²),  c_p = 2 k_msi M |p| / d²,  c_d = 2 k_msi p|p| / d⁴
    """
    yg, u, dv, dvu, inv_dist, p, d2e = pieces
    m, n, n_e = robot.task_dim, robot.n, robot.n_ell
    n_o = p.shape[-1]
    lam = robot.ell_radii  # (N_e, m)
    rot = _flat(state.rotation, batch, nb, 3)
    jac = _flat(state.jac, batch, nb, 3)  # (b, N_e, m, n)
    z = _flat(state.z, batch, nb, 2)  # (b, n, 3)
    moves = robot.chain.moves[robot.ell_link]  # (N_e, n)
    rt = np.swapaxes(rot, -1, -2)
    # (Λ y) × (Λ⁻¹ y) in the ellipsoid coordinate; R of it is (x_t − c) × Q (x_t − c).
    if m == 3:
        kap = lam[:, [1, 2, 0]] / lam[:, [2, 0, 1]]
        kap = (kap - 1.0 / kap).T[:, None, :, None]  # (3, 1, N_e, 1): λ1/λ2 − λ2/λ1, ...
        omega = yg[[1, 2, 0]] * yg[[2, 0, 1]] * kap
        rtz = (rt @ np.swapaxes(z, -1, -2)[:, None, :, :]) * moves[:, None, :]  # Rᵀ z_k
    else:  # planar: joint axes ∥ world z, the cross product along z
        kap = (lam[:, 0] / lam[:, 1] - lam[:, 1] / lam[:, 0])[None, None, :, None]
        omega = yg[0:1] * yg[1:2] * kap
        rtz = np.broadcast_to(z[:, None, None, :, 2] * moves[:, None, :], (nb, n_e, 1, n))
    r = omega.shape[0]
    k_rows = 4 * m + r
    # right rows: [J_c | 0], [∂ẋ_c/∂q | 0], [Rᵀ J_c | 0], [Rᵀ z_k | 0], [0 | J_c]
    right = np.zeros((nb, n_e, k_rows, 2 * n))
    right[:, :, :m, :n] = jac
    right[:, :, m : 2 * m, :n] = _flat(state.dvel_dq, batch, nb, 3)
    right[:, :, 2 * m : 3 * m, :n] = rt @ jac
    right[:, :, 3 * m : 3 * m + r, :n] = rtz
    right[:, :, 3 * m + r :, n:] = jac

    k_dsi, k_msi = params.k_dsi, params.k_msi
    inv2 = 1.0 / (d2e * d2e)
    p_abs = np.abs(p)
    c_a = (2.0 * k_dsi) * inv2
    c_p = (2.0 * k_msi) * p_abs * robot.mass[:, None] / d2e
    c_d = (2.0 * k_msi) * p * p_abs * inv2
    if params.candidate == 1:
        c_d = c_d + c_a
    v = np.concatenate([yg / lam.T[:, None, :, None], omega])  # rows 2m … 3m + r
    cpu = c_p * u
    left = np.zeros((3 if momentum else 2, k_rows, nb, n_e, n_o))  # component-first
    w = (dvu * u - dv) * inv_dist
    left[0, 2 * m : 3 * m + r] = c_a * v
    left[1, :m] = c_p * w
    left[1, m : 2 * m] = cpu
    left[1, 2 * m : 3 * m + r] = c_d * v
    left[1, 3 * m + r :] = cpu
    if momentum:  # ∂p = M [wᵀ J_c + uᵀ ∂ẋ_c/∂q, uᵀ J_c]
        mu = robot.mass[:, None] * u
        left[2, :m] = robot.mass[:, None] * w
        left[2, m : 2 * m] = mu
        left[2, 3 * m + r :] = mu
    return np.ascontiguousarray(left.transpose(0, 2, 3, 4, 1)) @ right


def safety_index(
    robot: Robot,
    q: np.ndarray,
    qd: np.ndarray,
    agent_centers: np.ndarray,
    agent_P: np.ndarray,
    agent_vel: np.ndarray,
    params: SafetyParams,
) -> np.ndarray:
    """The overall SI (3.14)/(3.16) at configurations q, q̇ (..., n), shape (...,)."""
    state = robot.link_state(q, qd)
    return evaluate(robot, state, agent_centers, agent_P, agent_vel, params).si
