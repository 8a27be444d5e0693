"""Verification of a plan (section 4.5, step 4): its inputs rolled out exactly within the
robot's limits and the true, nonlinear SI evaluated along it against the prediction."""

from __future__ import annotations

import numpy as np

from planner.agents.estimators import AgentPrediction
from planner.optimization.linearization import BOUND_INSET, LinearizedQP

ROUNDING_MARGIN = 1e-9  # rad: how far inside a joint stop the saturated rollout stays


def rollout(z0: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """States z_(1..N) of (4.8) from z_(0) and inputs u_(0..N−1)."""
    n = u.shape[-1]
    # the double integrator in closed form: q̇_(k+1) = q̇_(k) + Δt u_(k) and
    # q_(k+1) = q_(k) + Δt q̇_(k) + Δt²/2 u_(k), summed over the horizon at once
    qd = z0[n:] + dt * np.cumsum(u, axis=0)
    qd_before = np.concatenate([z0[None, n:], qd[:-1]])
    q = z0[:n] + np.cumsum(dt * qd_before + 0.5 * dt**2 * u, axis=0)
    return np.concatenate([q, qd], axis=1)


def saturate_inputs(
    z0: np.ndarray,
    u: np.ndarray,
    dt: float,
    qd_limit: np.ndarray,
    acc_limit: np.ndarray,
    q_bounds: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Inputs u (N, n) changed as little as possible so that every q̇_(k+1) = q̇_(k) + Δt u_(k)
    stays within ±qd_limit, u within ±acc_limit and, with ``q_bounds`` = (q_lo, q_hi), every
    q_(k+1) = q_(k) + Δt q̇_(k) + Δt²/2 u_(k) within them, one step at a time.

    A QP solution that rides a velocity or position limit (a robot fleeing at full speed, an
    arm parked against a joint stop) overshoots it by the solver's tolerance; without this the
    exact rollout would leave the bounds and the whole plan be thrown away. Where a limit cannot
    be kept within the acceleration bounds the state stays outside and the caller rejects the
    plan.
    """
    n = u.shape[-1]
    out = np.clip(u, -acc_limit, acc_limit)
    q, qd = np.array(z0[:n], dtype=float), np.array(z0[n:], dtype=float)
    # the usual case first, vectorised: a rollout that stays within every limit is left alone
    qd_next = qd + dt * np.cumsum(out, axis=0)
    qd_prev = np.vstack([qd, qd_next[:-1]])
    q_next = q + np.cumsum(dt * qd_prev + 0.5 * dt**2 * out, axis=0)
    inside = np.all(np.abs(qd_next) <= qd_limit)
    if q_bounds is not None:
        inside = inside and np.all((q_next >= q_bounds[0]) & (q_next <= q_bounds[1]))
    if inside:
        return out
    for k in range(len(out)):  # N ≤ 16 steps, each depending on the last
        lo, hi = (-qd_limit - qd) / dt, (qd_limit - qd) / dt
        if q_bounds is not None:
            lo = np.maximum(lo, 2.0 * (q_bounds[0] - q - dt * qd) / dt**2)
            hi = np.minimum(hi, 2.0 * (q_bounds[1] - q - dt * qd) / dt**2)
        hi = np.clip(hi, -acc_limit, acc_limit)
        lo = np.minimum(np.clip(lo, -acc_limit, acc_limit), hi)
        out[k] = np.clip(out[k], lo, hi)
        q = q + dt * qd + 0.5 * dt**2 * out[k]
        qd = qd + dt * out[k]
    return out


class Verification(LinearizedQP):
    """The exact states of a solution and its worst true SI row; the row a plan is binding on."""

    def _binding(self, g: np.ndarray) -> tuple[str, int, int, float] | None:
        """The row of g (N, R) nearest to S_a, as (term, link ellipsoid, agent ellipsoid, g)."""
        if g.size == 0:
            return None
        k, r = np.unravel_index(int(np.argmax(g)), g.shape)
        pair = int(r) % self.n_pairs
        term = "distance" if r < self.n_pairs else "momentum"
        return term, pair // self.n_agents, pair % self.n_agents, float(g[k, r])

    def _candidate(
        self, z0: np.ndarray, u: np.ndarray, pred: AgentPrediction
    ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
        """Exact states of inputs u (kept within the acceleration, velocity and position limits
        by :func:`saturate_inputs`), the worst true SI row and g.

        A plan leaving the state bounds counts as infinitely unsafe.
        """
        r = self.robot
        qd_limit = r.qd_limit - BOUND_INSET  # the limits the QP itself was given
        # the joint stops themselves (a hair inside, for rounding): the QP's inset bounds keep
        # its plans BOUND_INSET inside, this only takes back a solver's overshoot past the stop
        q_bounds = (r.q_lower + ROUNDING_MARGIN, r.q_upper - ROUNDING_MARGIN)
        u = saturate_inputs(z0, u, self.config.dt, qd_limit, r.acc_limit, q_bounds)
        z = rollout(z0, u, self.config.dt)  # exact states of the inputs (no solver tolerance)
        g = self.true_rows(z, pred)
        inside = np.all((z >= self.z_lo) & (z <= self.z_hi)) and np.all(np.isfinite(g))
        hard = g[: self._hard_steps()]  # a soft tail (hard_steps < N) is not verified
        worst = (float(hard.max()) if hard.size else 0.0) if inside else float("inf")
        return z, u, worst, g
