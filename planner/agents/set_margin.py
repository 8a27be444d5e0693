"""A prediction set in the safety rows and on ground truth: the worst approach speed over the
set's velocities (the momentum margin of the MSI rows) and whether the true agents are inside it."""

from __future__ import annotations

import numpy as np
from scipy.optimize import lsq_linear

from planner.agents.estimators import AgentPrediction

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
