"""The chance constraints (6.32)/(6.44) against sampled probabilities (planner/safety/chance.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.stats import norm

from planner.agents.estimators import AgentPrediction
from planner.agents.noise import (
    make_noisy_simulation,
)
from planner.safety.chance import (
    chance_prediction,
    chi2_quantile,
    inflated_matrices,
)
from planner.safety.geometry import ellipsoid_distance_sq
from planner.scenario.loader import load_scenario
from planner.simulation import RunOptions


def _rotation(rng: np.random.Generator, m: int) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((m, m)))
    return q * np.sign(np.diag(r))


def _spd(rng: np.random.Generator, m: int, lo: float, hi: float) -> np.ndarray:
    """R diag(s²) Rᵀ with s uniform in [lo, hi] (a covariance-form ellipsoid)."""
    rot = _rotation(rng, m)
    return rot @ np.diag(rng.uniform(lo, hi, m) ** 2) @ rot.T


@pytest.fixture(scope="module")
def two_link_hrc():
    return load_scenario("two_link_hrc")


def test_inflation_gives_back_the_agent_without_noise() -> None:
    rng = np.random.default_rng(0)
    for m in (2, 3):
        P = np.linalg.inv(_spd(rng, m, 0.05, 0.3))
        np.testing.assert_allclose(inflated_matrices(P, np.zeros((m, m)), 0.05), P, rtol=1e-10)
        big = inflated_matrices(P, 1e-3 * np.eye(m), 0.05)
        assert np.all(np.linalg.eigvalsh(np.linalg.inv(big) - np.linalg.inv(P)) > 0)  # larger


def _mean_on_boundary(
    Q: np.ndarray, P_ell: np.ndarray, direction: np.ndarray, bound: float
) -> np.ndarray:
    """A centre along ``direction`` where d² (3.6) to the ellipsoid P_ell equals ``bound``."""
    lo, hi = 0.0, 10.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        d2 = ellipsoid_distance_sq(np.zeros(len(Q)), Q, mid * direction, P_ell)
        lo, hi = (mid, hi) if d2 < bound else (lo, mid)
    return hi * direction


@pytest.mark.parametrize("m", [2, 3])
def test_dsi_chance_constraint_holds_on_sampled_agents(m: int) -> None:
    """(6.32) with equality ⇒ P(k_dsi DSI ≤ S_a) ≥ 1 − α for the Gaussian agent point of
    (6.17)–(6.18): x ~ N(μ, C + (ρ_s P)⁻¹), d² = (x − c)ᵀ Q (x − c) of (6.20) (the thesis's
    model; for a rigid agent with an uncertain centre this inflation is not conservative)."""
    rng = np.random.default_rng(m)
    alpha, k_dsi, S_a, samples = 0.05, 1.0, 1.0, 40000
    rho = chi2_quantile(1 - alpha, m)
    worst = 1.0
    for _ in range(12):
        Q = np.linalg.inv(_spd(rng, m, 0.1, 0.4))  # link: radii λ in [0.1, 0.4]
        P = np.linalg.inv(_spd(rng, m, 0.05, 0.3))  # agent
        C = _spd(rng, m, 0.005, 0.08)  # centre covariance k Δt² Σ
        d = rng.standard_normal(m)
        mu = _mean_on_boundary(
            Q, inflated_matrices(P, C, alpha), d / np.linalg.norm(d), k_dsi / S_a
        )
        cov = C + np.linalg.inv(rho * P)  # (6.18b)
        x = rng.multivariate_normal(mu, cov, samples)
        d2 = np.einsum("si,ij,sj->s", x, Q, x)
        safe = np.mean(k_dsi / d2 <= S_a)
        worst = min(worst, safe)
    assert worst >= 1 - alpha - 3 * np.sqrt(alpha * (1 - alpha) / samples)


@pytest.mark.parametrize("m", [2, 3])
def test_rigid_dsi_chance_constraint_holds_on_sampled_agent_centres(m: int) -> None:
    """The rigid-agent inflation (kf_chance) with equality in (6.32) ⇒ P(k_dsi DSI ≤ S_a) ≥ 1 − α
    for the rigid agent ellipsoid P whose centre is sampled from N(μ, C); d² by (3.6)."""
    rng = np.random.default_rng(10 + m)
    alpha, samples = 0.05, 20000
    c = np.zeros(m)
    for _ in range(10):
        Q = np.linalg.inv(_spd(rng, m, 0.1, 0.4))
        P = np.linalg.inv(_spd(rng, m, 0.05, 0.3))
        C = _spd(rng, m, 0.003, 0.05)
        d = rng.standard_normal(m)
        d /= np.linalg.norm(d)
        mu = _mean_on_boundary(Q, inflated_matrices(P, C, alpha, model="rigid"), d, 1.0)
        centres = rng.multivariate_normal(mu, C, samples)
        d2 = ellipsoid_distance_sq(c, Q, centres, np.broadcast_to(P, (samples, m, m)))
        assert np.mean(d2 >= 1.0) >= 1 - alpha - 3 * np.sqrt(alpha * (1 - alpha) / samples)
    # spheres: the covering ellipsoid is exact, radius r + z s
    r, s2 = 0.06, 1e-5
    out = inflated_matrices(np.eye(m) / r**2, s2 * np.eye(m), alpha, model="rigid")
    np.testing.assert_allclose(out, np.eye(m) / (r + norm.ppf(1 - alpha) * np.sqrt(s2)) ** 2)
    np.testing.assert_allclose(inflated_matrices(P, 0 * C, alpha, model="rigid"), P)


@pytest.mark.parametrize("isotropic", [True, False])
def test_msi_chance_constraint_holds_on_sampled_velocities(isotropic: bool) -> None:
    """(6.44) with equality ⇒ P(p ≤ c_msi) ≥ 1 − α for ẋ_oi ~ N(v̂, Σ) (6.37)–(6.43); exact
    (= 1 − α) for an isotropic Σ, conservative for the λ_max bound otherwise."""
    rng = np.random.default_rng(21 + isotropic)
    alpha, samples, m, N, n_o = 0.05, 200000, 3, 4, 2
    se = 3 * np.sqrt(alpha * (1 - alpha) / samples)
    for _ in range(8):
        sig = (rng.uniform(0.05, 0.3) ** 2) * np.eye(m) if isotropic else _spd(rng, m, 0.02, 0.3)
        centers = rng.standard_normal((N, n_o, m))
        pred = AgentPrediction(
            centers=centers,
            matrices=np.broadcast_to(np.eye(m) * 25.0, (N, n_o, m, m)).copy(),
            velocities=rng.normal(0, 0.2, (N, n_o, m)),
        )
        out = chance_prediction(pred, sig, 0.01, alpha)
        assert out.momentum_margin.shape == (N, n_o)
        u = rng.standard_normal(m)
        u /= np.linalg.norm(u)
        xc_dot = rng.normal(0, 0.3, m)
        v_hat = pred.velocities[1, 0]
        c_msi = (xc_dot - v_hat) @ u + out.momentum_margin[1, 0]  # (6.44) with equality, M = 1
        v = rng.multivariate_normal(v_hat, sig, samples)
        safe = np.mean((xc_dot - v) @ u <= c_msi)
        assert safe >= 1 - alpha - se
        if isotropic:
            assert safe == pytest.approx(1 - alpha, abs=se)
    assert out.momentum_margin[0, 0] == pytest.approx(
        norm.ppf(1 - alpha) * np.sqrt(np.linalg.eigvalsh(sig)[-1])
    )


def test_chance_prediction_follows_the_thesis_model() -> None:
    """C_k = k Δt² Σ (6.4) in (6.18b); σ = 0 leaves the agents as they are."""
    m, N, dt, alpha = 2, 5, 0.01, 0.1
    P = np.broadcast_to(np.diag([50.0, 10.0]), (N, 1, m, m)).copy()
    pred = AgentPrediction(np.zeros((N, 1, m)), P, np.zeros((N, 1, m)))
    sig = 0.04 * np.eye(m)
    out = chance_prediction(pred, sig, dt, alpha)
    rho = chi2_quantile(1 - alpha, m)
    for k in range(1, N + 1):
        expect = np.linalg.inv(rho * (k * dt * dt * sig + np.linalg.inv(rho * P[0, 0])))
        np.testing.assert_allclose(out.chance_matrices[k - 1, 0], expect, rtol=1e-10)
    zero = chance_prediction(pred, np.zeros((m, m)), dt, alpha)
    np.testing.assert_allclose(zero.chance_matrices, P, rtol=1e-10)
    np.testing.assert_allclose(zero.momentum_margin, 0.0)
    with pytest.raises(ValueError):
        chance_prediction(pred, sig, dt, 1.5)


def test_chance_true_rows_include_the_momentum_margin(two_link_hrc) -> None:
    """The true rows g_b ≤ S_a of the chance modes ⇔ p + M·margin ≤ c_msi (6.41)–(6.44)."""
    sim = make_noisy_simulation(two_link_hrc, RunOptions(), mode="chance", sigma=0.005)
    assert sim.config.safety.candidate == 2
    sim.run(4)
    pred, dec = sim.prediction, sim.decision
    assert pred is not None and pred.momentum_margin is not None
    rng = np.random.default_rng(2)
    n, N = sim.robot.n, sim.config.N
    z = np.concatenate([sim.z[:n] + rng.normal(0, 0.3, (N, n)), rng.normal(0, 1.0, (N, n))], 1)
    g = dec.true_rows(z, pred)
    dec.config = dataclasses.replace(dec.config, backoff=0.0)  # the equivalence is without it
    c, _, bound = dec._safety_rows_values(z, pred)
    rows_b = slice(g.shape[1] // 2, None)
    S_a = sim.config.safety.S_a
    np.testing.assert_array_equal(g[:, rows_b] <= S_a, c[:, rows_b] <= bound[:, rows_b])


def _margin_free_rows(sim, z: np.ndarray, pred: AgentPrediction) -> np.ndarray:
    from planner.optimization.safety_rows import rows_from_terms
    from planner.safety.index import evaluate

    n, N = sim.robot.n, len(z)
    state = sim.robot.link_state(z[:, :n], z[:, n:])
    terms = evaluate(
        sim.robot, state, pred.centers[:N], pred.planning_matrices[:N], pred.velocities[:N],
        sim.config.safety,
    )  # fmt: skip
    return rows_from_terms(terms, N)


def test_the_thesis_rows_and_the_nlp_carry_the_momentum_margin_too(two_link_hrc) -> None:
    """The margin (6.44) is not only in the scaled QP rows: the literal (4.21)/(4.22) rows
    (``rows="thesis"``) linearise the margin's g_b, and the NLP's constraints S_a − g are those
    of the true rows with the margin (both used the margin-free g_b before)."""
    sim = make_noisy_simulation(two_link_hrc, RunOptions(), mode="chance", sigma=0.01)
    sim.run(4)
    pred, dec = sim.prediction, sim.decision
    assert pred is not None and pred.momentum_margin is not None
    rng = np.random.default_rng(3)
    n, N = sim.robot.n, sim.config.N
    z = np.concatenate([sim.z[:n] + rng.normal(0, 0.2, (N, n)), rng.normal(0, 1.0, (N, n))], 1)
    g = dec.true_rows(z, pred)
    free = _margin_free_rows(sim, z, pred)
    rows_b = slice(g.shape[1] // 2, None)
    assert np.abs(g[:, rows_b] - free[:, rows_b]).max() > 0.1  # the margin is there
    np.testing.assert_array_equal(g[:, : g.shape[1] // 2], free[:, : g.shape[1] // 2])
    dec.config = dataclasses.replace(dec.config, rows="thesis")
    c, _, bound, g_lin = dec._safety_rows(z, pred)
    assert (bound == dec.config.safety.S_a).all()
    np.testing.assert_allclose(c, g, rtol=1e-12)  # the linearisation's constant is g itself
    np.testing.assert_allclose(g_lin, g, rtol=1e-12)

    nlp = make_noisy_simulation(
        two_link_hrc, RunOptions(formulation="nlp"), mode="chance", sigma=0.01
    )
    nlp.run(4)
    pred, dec = nlp.prediction, nlp.decision
    assert pred is not None and pred.momentum_margin is not None
    U = rng.normal(0, 2.0, N * n)
    values, _ = dec._safety(U, nlp.z, pred)
    z = (dec.Phi @ nlp.z + dec.Gam @ U).reshape(N, 2 * n)
    S_a = nlp.config.safety.S_a
    np.testing.assert_allclose(values, S_a - dec.true_rows(z, pred).reshape(-1), rtol=1e-10)
    assert np.abs(values - (S_a - _margin_free_rows(nlp, z, pred).reshape(-1))).max() > 0.1
