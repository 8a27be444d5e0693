"""End-to-end: every scenario × {QP, QPS} × {candidate 1, 2}, headless, through the CLI's own
pipeline.

Safety is judged on ground truth, independently of the planner: the SI of every logged state is
recomputed from ``q``/``qd`` and the logged ground-truth agents by dense sampling of each agent's
surface (the distance (3.6) as a minimum over sampled points, which can only overestimate d²,
so the recomputed DSI can only underestimate; the tolerance covers the sampling error), and the
momentum index from (3.11)–(3.12). The logged ``si`` is not used.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.cli.main import main
from planner.model.robot import load_robot
from planner.scenario.loader import load_scenario

SCENARIOS = ["two_link_hrc", "two_link_rrc", "itri_hrc", "itri_rrc"]
S_A_TOL = 1e-3


def _directions(n: int, m: int) -> np.ndarray:
    """``n`` seeded unit directions in R^m: the sample points' places on the unit sphere."""
    dirs = np.random.default_rng(0).normal(size=(n, m))
    return dirs / np.linalg.norm(dirs, axis=1, keepdims=True)


def sampled_distance_sq(
    center: np.ndarray, Q: np.ndarray, xo: np.ndarray, P: np.ndarray, dirs: np.ndarray
) -> np.ndarray:
    """min over sampled points x of each agent surface (x−c_o)ᵀP(x−c_o) = 1 of (x−c)ᵀQ(x−c).

    center (T, Ne, m), Q (T, Ne, m, m): the link ellipsoids; xo (T, No, m), P (T, No, m, m): the
    agents; dirs (n, m): unit directions. Returns (T, Ne, No). The surface points are
    x = c_o + S s with S = V diag(w^-1/2) (P = V diag(w) Vᵀ) and s a direction, so with
    δ = c_o − c the quadratic form is δᵀQδ + 2 (SᵀQδ)·s + sᵀ(SᵀQS)s: evaluated for every point
    as two matrix products (the same values as forming every point, ~30× faster).
    """
    w, v = np.linalg.eigh(P)
    S = v / np.sqrt(w)[..., None, :]  # (T, No, m, m)
    delta = xo[:, None] - center[:, :, None]  # (T, Ne, No, m)
    QS = np.einsum("teab,tnbc->tenac", Q, S)
    a = np.einsum("tena,teab,tenb->ten", delta, Q, delta)
    b = 2.0 * np.einsum("tena,tenab->tenb", delta, QS)
    C = np.einsum("tnab,tenac->tenbc", S, QS)
    m = dirs.shape[1]
    outer = (dirs[:, :, None] * dirs[:, None, :]).reshape(len(dirs), m * m)
    a, b, C = a.reshape(-1), b.reshape(-1, m), C.reshape(-1, m * m)
    out = np.empty(len(a))
    chunk = 2048  # rows of (chunk, n) at a time: ~65 MB with 4000 points
    for k in range(0, len(a), chunk):
        sl = slice(k, k + chunk)
        out[sl] = (a[sl, None] + b[sl] @ dirs.T + C[sl] @ outer.T).min(axis=1)
    return out.reshape(delta.shape[:3])


def recomputed_si(doc: dict) -> np.ndarray:
    """SI per step from the logged state and ground-truth agents (candidate of the run)."""
    robot = load_robot(doc["robot"])
    q = np.array([s["q"] for s in doc["steps"]])
    qd = np.array([s["qd"] for s in doc["steps"]])
    xo = np.array(doc["agents"]["centers"])
    P = np.array(doc["agents"]["matrices"])
    vo = np.array(doc["agents"]["velocities"])
    k_dsi, k_msi = doc["params"]["k_dsi"], doc["params"]["k_msi"]
    state = robot.link_state(q, qd)
    dirs = _directions(4000 if robot.task_dim == 3 else 720, xo.shape[-1])
    d2 = sampled_distance_sq(state.center, state.Q, xo, P, dirs)
    inside = np.einsum(
        "tena,tnab,tenb->ten",
        state.center[:, :, None, :] - xo[:, None],
        P,
        state.center[:, :, None, :] - xo[:, None],
    )
    d2 = np.where(inside <= 1.0, 0.0, d2)
    dsi = 1.0 / np.maximum(d2, 1e-9)
    r = xo[:, None] - state.center[:, :, None, :]
    u = r / np.linalg.norm(r, axis=-1, keepdims=True)
    p = robot.mass[None, :, None] * np.sum((state.vel[:, :, None, :] - vo[:, None]) * u, axis=-1)
    msi = np.maximum(p, 0.0) ** 2 * dsi
    if doc["candidate"] == 1:
        return (k_dsi * dsi + k_msi * msi).reshape(len(q), -1).max(axis=1)
    return np.maximum(k_dsi * dsi, k_msi * msi).reshape(len(q), -1).max(axis=1)


def _assert_safe_run_to_goal(out: Path) -> None:
    """Goal reached (1 cm, at rest), ground-truth SI ≤ S_a + 1e-3 at every step, limits kept."""
    doc = json.loads((out / "log.json").read_text())
    summary = doc["summary"]
    assert summary["reached_goal"], summary
    last = doc["steps"][-1]
    assert np.linalg.norm(np.array(last["ee"]) - np.array(doc["goal"]["position"])) <= 0.01
    assert np.max(np.abs(last["qd"])) <= 0.01
    si = recomputed_si(doc)
    assert si.max() <= doc["params"]["S_a"] + S_A_TOL, (int(si.argmax()), float(si.max()))
    robot = load_robot(doc["robot"])
    q = np.array([s["q"] for s in doc["steps"]])
    qd = np.array([s["qd"] for s in doc["steps"]])
    qdd = np.array([s["qdd"] for s in doc["steps"]])
    assert np.all(q >= robot.q_lower - 1e-9) and np.all(q <= robot.q_upper + 1e-9)
    assert np.all(np.abs(qd) <= robot.qd_limit + 1e-9)
    assert np.all(np.abs(qdd) <= robot.acc_limit + 1e-9)
    assert (out / "summary.json").exists()


@pytest.mark.slow
@pytest.mark.parametrize("candidate", [1, 2])
@pytest.mark.parametrize("formulation", ["qps", "qp"])
@pytest.mark.parametrize("name", SCENARIOS)
def test_scenario_reaches_goal_safely(
    name: str, formulation: str, candidate: int, tmp_path: Path
) -> None:
    """Every scenario × {QPS, QP} × {candidate 1, 2} (the planner issue's matrix). Among them
    two_link_rrc QP candidate 2: the master sweeps across the slave's path faster than the
    slave's joints can retreat once a 0.16 s plan has led it into the sweep (without the
    scenario's look-ahead rows the QP turned infeasible for ~50 replans, SI up to 2.4)."""
    out = tmp_path / f"{name}_{formulation}_c{candidate}"
    args = ["run", name, "--formulation", formulation, "--candidate", str(candidate)]
    assert main([*args, "--out", str(out)]) == 0
    doc = json.loads((out / "log.json").read_text())
    assert (doc["formulation"], doc["candidate"]) == (formulation, candidate)  # the run asked for
    assert doc["params"]["S_a"] == load_scenario(name).params["S_a"]  # the file's threshold
    if formulation == "qp":  # every row of (4.37) in every replan
        robot, n_agents = load_robot(doc["robot"]), len(doc["agents"]["centers"][0])
        rows = {r["n_safety_constraints"] for r in doc["replans"]}
        assert rows == {doc["N"] * 2 * robot.n_ell * n_agents}, rows
    _assert_safe_run_to_goal(out)


def test_recomputed_si_agrees_with_the_planner_on_a_short_run(tmp_path: Path) -> None:
    """The independent recomputation and the planner's own (logged) SI agree closely."""
    out = tmp_path / "short"
    assert main(["run", "itri_hrc", "--steps", "40", "--out", str(out)]) == 0
    doc = json.loads((out / "log.json").read_text())
    logged = np.array([s["si"] for s in doc["steps"]])
    np.testing.assert_allclose(recomputed_si(doc), logged, rtol=2e-3, atol=1e-6)


@pytest.mark.parametrize("m", [2, 3])
def test_sampled_distance_equals_forming_every_surface_point(m: int) -> None:
    """The reference's two matrix products give the values of the sample points themselves."""
    rng = np.random.default_rng(m)
    T, Ne, No = 3, 2, 4

    def spd(k: int) -> np.ndarray:
        a = rng.normal(size=(T, k, m, m))
        return a @ np.swapaxes(a, -1, -2) + 0.1 * np.eye(m)

    center, Q = rng.normal(size=(T, Ne, m)), spd(Ne)
    xo, P = 3.0 * rng.normal(size=(T, No, m)), spd(No)
    dirs = _directions(500, m)
    w, v = np.linalg.eigh(P)
    points = xo[..., None, :] + np.einsum("tnab,pb->tnpa", v / np.sqrt(w)[..., None, :], dirs)
    on_surface = np.einsum(
        "tnpa,tnab,tnpb->tnp", points - xo[..., None, :], P, points - xo[..., None, :]
    )
    assert np.allclose(on_surface, 1.0)
    rel = points[:, None] - center[:, :, None, None]
    want = np.einsum("tenpa,teab,tenpb->tenp", rel, Q, rel).min(axis=-1)
    got = sampled_distance_sq(center, Q, xo, P, dirs)
    assert np.allclose(got, want, rtol=1e-10, atol=1e-12)
