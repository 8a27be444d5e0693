"""Chance constraints (6.5)–(6.44) in deterministic form: the inflated agent ellipsoids of the
DSI constraint (6.32), the momentum margin of the MSI constraint (6.44) and the estimator that
attaches both to a prediction (the ``chance`` and ``kf_chance`` modes of
:mod:`planner.agents.noise`). Every decision maker (QP, QPS, NLP) reads them from the prediction:
the inflated ellipsoids as the agents' planning matrices, the margin through ``evaluate(...,
p_margin=...)`` in the true and the linearised momentum rows alike.

Limitation of (6.31)–(6.32) (documented in docs/noise_sweep.md)
    The inflated ellipsoid covers a Gaussian *point* spread over the agent (6.15)–(6.19): with
    centre covariance C its radius in a direction n grows from r = √(nᵀP⁻¹n) to √(r² + ρ nᵀCn),
    i.e. by about ρ nᵀCn/(2r) ≪ √(nᵀCn) when the agent is large against the noise. For a rigid
    agent ellipsoid whose centre is uncertain this is not conservative; the guarantee
    P(SI ≤ S_a) ≥ 1 − α holds for the thesis's point model (tested), not for rigid agents.
    ``kf_chance`` uses the rigid-agent inflation instead (tested against sampled centres).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
from scipy.stats import chi2, norm

from planner.agents.estimators import AgentMeasurement, AgentPrediction, Estimator


def chi2_quantile(p: float, m: int) -> float:
    """ρ = F⁻¹_χ²_m(p), (6.16) and (6.30)."""
    return float(chi2.ppf(p, m))


def inflated_matrices(
    P: np.ndarray,
    position_cov: np.ndarray,
    alpha: float,
    p_d: float | None = None,
    *,
    model: str = "point",
) -> np.ndarray:
    """World matrices of the inflated agent ellipsoids of the DSI chance constraint, (..., m, m).

    ``model="point"`` (the dissertation, (6.15)–(6.31)): the agent ellipsoid is read as a
    Gaussian point r_i ~ N(x_oi, (ρ_s P_i)⁻¹) (6.15) with ρ_s = F⁻¹_χ²_m(p_d) (6.16); adding the
    centre's uncertainty C (6.4) gives Σ_ik = C + (ρ_s P_i)⁻¹ (6.18b), and the (1 − α)
    confidence ellipsoid E_ji(k) of that point has the matrix (ρ_ᾱ Σ_ik)⁻¹ (6.30)–(6.31). In
    world coordinates this is the ellipsoid the link must keep d² ≥ k_dsi/S_a from
    (6.32)–(6.33): the ellipsoid coordinate maps it by y = Λ⁻¹ Rᵀ (x − x_c) exactly as it maps
    agents (Q = R diag(λ⁻²) Rᵀ, (6.24)–(6.26)), so the distance of (3.6) to it is
    d²_ji(k),ell. With the default p_d = 1 − α, ρ_s = ρ_ᾱ = ρ and the matrix is (ρ C + P_i⁻¹)⁻¹:
    C = 0 (σ = 0) gives back P_i exactly.

    ``model="rigid"`` (an extension): the agent is the rigid ellipsoid P_i whose centre is
    N(x_oi, C). If the Minkowski sum of the agent and the centre's confidence ellipsoid
    {e | eᵀ C⁻¹ e ≤ z²}, z = Φ⁻¹(1 − α), keeps out of the DSI region, every failing centre lies
    beyond a hyperplane at Mahalanobis distance ≥ z, so P(fail) ≤ α. The sum is covered by the
    ellipsoid with shape (1 + 1/β) P_i⁻¹ + (1 + β) z² C, β = √(tr(P_i⁻¹)/tr(z² C)) (minimum
    trace; exact for spheres: radius r + z s); its matrix is returned (P_i where C = 0).

    Args:
        P: agent matrices P_i (..., m, m).
        position_cov: C, the centre covariance (..., m, m) (broadcast against P).
        alpha: α of (6.5).
        p_d: the probability of (6.15)–(6.16) (point model); default 1 − α.
        model: ``"point"`` or ``"rigid"``.
    """
    P = np.asarray(P, dtype=float)
    C = np.asarray(position_cov, dtype=float)
    m = P.shape[-1]
    if model == "rigid":
        shape = np.linalg.inv(P)
        B = norm.ppf(1.0 - alpha) ** 2 * C
        tr_a = np.trace(shape, axis1=-2, axis2=-1)[..., None, None]
        tr_b = np.trace(B, axis1=-2, axis2=-1)[..., None, None]
        noisy = tr_b > 0
        beta = np.sqrt(tr_a / np.where(noisy, tr_b, 1.0))
        out = np.linalg.inv(np.where(noisy, (1 + 1 / beta) * shape + (1 + beta) * B, shape))
    elif model == "point":
        rho_a = chi2_quantile(1.0 - alpha, m)
        rho_s = rho_a if p_d is None else chi2_quantile(p_d, m)
        sigma_ik = C + np.linalg.inv(rho_s * P)  # (6.18b)
        out = np.linalg.inv(rho_a * sigma_ik)  # (6.31)
    else:
        raise ValueError(f"inflation model must be 'point' or 'rigid', got {model!r}")
    return 0.5 * (out + np.swapaxes(out, -1, -2))


def chance_prediction(
    pred: AgentPrediction,
    velocity_cov: np.ndarray,
    dt: float,
    alpha: float,
    position_cov: np.ndarray | None = None,
    *,
    inflation: str = "point",
) -> AgentPrediction:
    """The prediction with the deterministic forms of the chance constraints (6.6).

    Stochastic agent model (6.2)/(6.4): x_oi(k) ~ N(x̂_oi(k), k Δt² Σ_i), k = 1..N, with Σ_i the
    velocity-noise covariance. Then

    * DSI (6.6a) → (6.32): ``chance_matrices`` = :func:`inflated_matrices` of P_i(k) with
      C = k Δt² Σ_i (or the given ``position_cov``) and the ``inflation`` model;
    * MSI (6.6b) → (6.44): p_ji ≤ c_msi − Φ⁻¹(1 − α) σ_pji with σ²_pji = x_uᵀ Σ_i x_u (6.39b);
      x_u (6.36) depends on the plan, so ``momentum_margin`` uses the bound
      σ_pji ≤ √λ_max(Σ_i) (exact for an isotropic Σ_i = s_v² I, conservative otherwise). It is
      per unit mass; the decision block multiplies it by M_j.

    Args:
        pred: the deterministic prediction (centres, P_i(k), velocities), N steps.
        velocity_cov: Σ_i, broadcastable to (N, N_o, m, m).
        dt: Δt.
        alpha: α of (6.5).
        position_cov: centre covariance C at each step, broadcastable to (N, N_o, m, m);
            default k Δt² Σ_i (6.4).
        inflation: ``"point"`` (the dissertation) or ``"rigid"``, see :func:`inflated_matrices`.
    """
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be within (0, 1), got {alpha!r}")
    N, n_o, m = pred.centers.shape
    sig = np.broadcast_to(np.asarray(velocity_cov, dtype=float), (N, n_o, m, m))
    if position_cov is None:
        k = np.arange(1, N + 1, dtype=float)[:, None, None, None]
        cov = k * dt * dt * sig  # (6.4)
    else:
        cov = np.broadcast_to(np.asarray(position_cov, dtype=float), (N, n_o, m, m))
    chance = inflated_matrices(pred.matrices, cov, alpha, model=inflation)
    lam_max = np.linalg.eigvalsh(0.5 * (sig + np.swapaxes(sig, -1, -2)))[..., -1]
    margin = norm.ppf(1.0 - alpha) * np.sqrt(np.maximum(lam_max, 0.0))  # (6.44)
    return dataclasses.replace(pred, chance_matrices=chance, momentum_margin=margin)


#: The covariances a :class:`ChanceEstimator` asks for after each prediction of N steps:
#: (position covariance or None for (6.4), velocity covariance Σ_i), broadcastable to
#: (N, N_o, m, m).
Covariances = Callable[[int], tuple[np.ndarray | None, np.ndarray]]


class ChanceEstimator:
    """Wraps an estimator; its predictions carry the chance-constraint data of (6.32), (6.44).

    Args:
        base: the estimator whose ``predict`` gives the mean prediction (6.18a); the wrapper
            measures the axes if it does (``wants_rotations``).
        covariances: see :data:`Covariances`, evaluated right after ``base.predict``.
        dt: Δt.
        alpha: α of (6.5).
        inflation: DSI inflation model of :func:`inflated_matrices`.
    """

    def __init__(
        self,
        base: Estimator,
        covariances: Covariances,
        dt: float,
        alpha: float,
        inflation: str = "point",
    ) -> None:
        self.base, self.covariances, self.dt, self.alpha = base, covariances, dt, alpha
        self.inflation = inflation
        self.wants_rotations: bool = base.wants_rotations

    def reset(self) -> None:
        self.base.reset()

    def predict(self, measurement: AgentMeasurement, N: int) -> AgentPrediction:
        """The base estimator's prediction of N steps with the chance-constraint data."""
        pred = self.base.predict(measurement, N)
        pos, vel = self.covariances(len(pred.centers))
        return chance_prediction(pred, vel, self.dt, self.alpha, pos, inflation=self.inflation)
