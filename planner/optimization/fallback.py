"""The fallbacks (section 4.5, step 5): a plan that stays unsafe, or a failed solve, never ends
the run: the previous plan is kept if it is still safe, otherwise the safer of braking at the
largest deceleration the limits allow and the evasive plan of the soft-constrained QP."""

from __future__ import annotations

import numpy as np

from planner.agents.estimators import AgentPrediction
from planner.optimization.verification import Verification


def brake_inputs(
    qd: np.ndarray,
    acc_limit: np.ndarray,
    dt: float,
    N: int,
    u_prev: np.ndarray | None = None,
    jerk: float | None = None,
) -> np.ndarray:
    """Largest deceleration the limits allow, ending exactly at rest, (N, n): the speed falls by
    acc_limit·Δt per step, |q̇_(k)| = max(|q̇_(0)| − k Δt a, 0), and the last step takes what is
    left.

    With a jerk bound J and the input applied last, u_prev: the jerk-limited stop. Each step
    moves the input at most J Δt towards −sign(q̇) min(a, √(2 J |q̇|)), the deceleration from
    which ramping down at J ends at rest, and never past the input that stops the joint within
    the step."""
    if jerk is None or u_prev is None:
        steps = np.arange(N + 1, dtype=float)[:, None]
        v = np.sign(qd) * np.maximum(np.abs(qd) - steps * (dt * acc_limit), 0.0)  # q̇_(0..N)
        return np.clip(np.diff(v, axis=0) / dt, -acc_limit, acc_limit)
    out = np.zeros((N, len(qd)))
    v, u = (
        np.array(qd, dtype=float),
        np.clip(np.asarray(u_prev, dtype=float), -acc_limit, acc_limit),
    )
    dj = jerk * dt
    for k in range(N):  # each step depends on the last (N ≤ the horizon)
        target = -np.sign(v) * np.minimum(acc_limit, np.sqrt(2.0 * jerk * np.abs(v)))
        lo, hi = u - dj, u + dj
        u = np.clip(target, lo, hi)
        crosses = np.sign(v + dt * u) != np.sign(v)  # would pass through rest: stop there
        u = np.where(crosses, np.clip(-v / dt, lo, hi), u)
        u = np.clip(u, -acc_limit, acc_limit)
        out[k] = u
        v = v + dt * u
    return out


class Fallback(Verification):
    """What a replan returns when no plan passed the verification."""

    def _fallback(
        self,
        z0: np.ndarray,
        pred: AgentPrediction,
        u_prev: np.ndarray,
        *,
        evade: bool = True,
        time_limit: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray, float, str, np.ndarray]:
        """No verified plan: keep the previous plan if it is still safe; otherwise take the
        safer (by the predicted SI) of braking at the largest deceleration the limits allow
        and the evasive plan of the soft-constrained QP (least violation of the same rows;
        not tried when ``evade`` is False: the replan's time is up). Both keep the jerk within
        ``jerk_limit`` from u_prev, the input applied last.

        Returns:
            (z, u, worst predicted SI of the verified steps, the fallback's name, the true
            rows g (N, R) of z), as :meth:`_candidate` computed them.
        """
        cfg, n, acc = self.config, self.robot.n, self.robot.acc_limit
        S_a, J = cfg.safety.S_a, self._jerk_bound()
        if self.prev is not None:
            z_prev, u_planned = self.prev
            u = u_planned[cfg.Tc :]
            last = u[-1] if len(u) else u_prev
            tail = brake_inputs(z_prev[-1, n:], acc, cfg.dt, cfg.N - len(u), last, J)
            z, u, worst, g = self._candidate(z0, np.concatenate([u, tail]), pred)
            if worst <= S_a + cfg.violation_tol:
                return z, u, worst, "kept_previous", g
        z_b, u_b, worst_b, g_b = self._candidate(
            z0, brake_inputs(z0[n:], acc, cfg.dt, cfg.N, u_prev, J), pred
        )
        soft = self._evade(z0, pred, time_limit) if evade else None
        if soft is not None and soft[2] < worst_b:
            return soft[0], soft[1], soft[2], "evade", soft[3]
        return z_b, u_b, worst_b, "brake", g_b

    def _evade(
        self, z0: np.ndarray, pred: AgentPrediction, time_limit: float | None = None
    ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray] | None:
        """Solve the soft-constrained twin of the last QP (same parameter values), within
        ``time_limit`` seconds if given: (z, u, worst, g) as :meth:`_candidate`."""
        if self._soft is None or (self._soft.capacity, self._soft.q_only) != (
            self.qp.capacity,
            self.qp.q_only,
        ):
            self._soft = self._build_soft(self.qp.q_only, self.qp.capacity - self.qp.q_only)
        for key, param in self.qp.params.items():
            self._soft.params[key].save_value(np.asarray(param.value, dtype=float))
        for mine, theirs in zip(self._soft.safety_params, self.qp.safety_params, strict=True):
            mine.save_value(np.asarray(theirs.value, dtype=float))
        self._soft.solve(time_limit=time_limit)
        if self._soft.u.value is None:
            return None
        return self._candidate(z0, np.asarray(self._soft.u.value), pred)
