"""Inverse kinematics within joint limits: end-effector position and, for 3-D robots, the normal (x)
and sliding (y) axes of ``ee_link``.

Two solvers share one residual,

    r(q) = [x_e(q) − x_g;  w (n̂(q) − n̂_g);  w (ŝ(q) − ŝ_g)],

the position and unit-axis deviations that J_p penalises in (4.11) (n̂ = x_n − x_e, ŝ = x_s − x_e):

* :func:`solve_ik` — a global solve: bounded least squares (scipy's trust-region reflective method
  with the analytic Jacobians of :meth:`Robot.end_effector`) from the seed and from seeded random
  restarts inside the limits; the best converged solution is returned. Deterministic.
* :func:`track_path` — continuation along a sampled task-space path by damped least-squares
  (Levenberg–Marquardt) Newton steps from the previous solution, i.e. minimum-norm joint increments
  (resolved-rate IK), for joint trajectories without branch jumps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from planner.exceptions import SpecError
from planner.model.robot import Robot

_INTERIOR = 1e-9  # keep seeds strictly inside the bounds (required by the reflective method)


@dataclass(frozen=True)
class IKResult:
    """An inverse-kinematics solution.

    Attributes:
        q: joint configuration within the limits, (n,).
        residual: ‖r(q)‖ of the weighted residual (position in m, axes weighted).
        position_error: ‖x_e(q) − x_g‖ (m).
        axis_error: max(‖n̂ − n̂_g‖, ‖ŝ − ŝ_g‖), 0 when no axes were asked for.
    """

    q: np.ndarray
    residual: float
    position_error: float
    axis_error: float


def _unit(v: np.ndarray | None, m: int, what: str) -> np.ndarray | None:
    if v is None:
        return None
    v = np.asarray(v, dtype=float)
    if m != 3:
        raise SpecError(f"IK: target {what} axis is only defined for 3-D robots (task_dim = {m})")
    norm = float(np.linalg.norm(v))
    if v.shape != (3,) or not np.isfinite(norm) or norm < 1e-9:
        raise SpecError(f"IK: target {what} axis must be a finite non-zero 3-vector, got {v}")
    return v / norm


class _Residual:
    """r(q) and ∂r/∂q for one target (see the module docstring)."""

    def __init__(
        self,
        robot: Robot,
        position: np.ndarray,
        normal: np.ndarray | None,
        sliding: np.ndarray | None,
        weight: float,
    ) -> None:
        self.robot = robot
        self.position = position
        self.normal = normal
        self.sliding = sliding
        self.weight = weight

    def __call__(self, q: np.ndarray) -> np.ndarray:
        return self.evaluate(q)[0]

    def jac(self, q: np.ndarray) -> np.ndarray:
        return self.evaluate(q)[1]

    def evaluate(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ee = self.robot.end_effector(q)
        res = [ee.pos - self.position]
        jac = [ee.jac]
        if self.normal is not None:
            res.append(self.weight * (ee.normal_pt - ee.pos - self.normal))
            jac.append(self.weight * (ee.jac_n - ee.jac))
        if self.sliding is not None:
            res.append(self.weight * (ee.sliding_pt - ee.pos - self.sliding))
            jac.append(self.weight * (ee.jac_s - ee.jac))
        return np.concatenate(res), np.concatenate(jac, axis=0)

    def errors(self, q: np.ndarray) -> tuple[float, float, float]:
        """(‖r‖, position error, axis error) at q."""
        r = self(q)
        m = self.robot.task_dim
        pos = float(np.linalg.norm(r[:m]))
        axes = [float(np.linalg.norm(r[m + 3 * k : m + 3 * k + 3])) / self.weight for k in range(2)]
        return float(np.linalg.norm(r)), pos, max(axes) if len(r) > m else 0.0


def _targets(
    robot: Robot, position: np.ndarray, normal: np.ndarray | None, sliding: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    m = robot.task_dim
    position = np.asarray(position, dtype=float)
    if position.shape != (m,) or not np.all(np.isfinite(position)):
        raise SpecError(f"IK: target position must be {m} finite numbers, got {position}")
    return position, _unit(normal, m, "normal"), _unit(sliding, m, "sliding")


def _limit_margin(robot: Robot, q: np.ndarray) -> float:
    """Smallest distance to a joint limit, normalised by the joint range (0 … 0.5)."""
    span = robot.q_upper - robot.q_lower
    return float(np.min(np.minimum(q - robot.q_lower, robot.q_upper - q) / span))


def solve_ik(
    robot: Robot,
    position: np.ndarray,
    *,
    normal: np.ndarray | None = None,
    sliding: np.ndarray | None = None,
    q_seed: np.ndarray | None = None,
    restarts: int = 24,
    tol: float = 1e-6,
    axis_weight: float = 1.0,
    seed: int = 0,
) -> IKResult:
    """Joint configuration reaching a target pose within the joint limits.

    Starts from ``q_seed`` (if given) and from ``restarts`` uniform random configurations drawn
    with ``numpy.random.default_rng(seed)``. Among the solutions whose residual is at most ``tol``
    the one closest to ``q_seed`` is returned, or, without a seed, the one farthest from the joint
    limits (smallest normalised margin largest).

    Args:
        robot: the robot model.
        position: target x_g, (m,).
        normal: target normal (x) axis of ``ee_link``, (3,); 3-D robots only.
        sliding: target sliding (y) axis of ``ee_link``, (3,); 3-D robots only.
        q_seed: preferred configuration (branch selection), (n,).
        restarts: number of random restarts.
        tol: residual tolerance ‖r‖.
        axis_weight: weight w of the axis residuals.
        seed: seed of the restart generator.

    Raises:
        SpecError: the target is unreachable (best residual above ``tol``) or malformed.
    """
    position, normal, sliding = _targets(robot, position, normal, sliding)
    fun = _Residual(robot, position, normal, sliding, axis_weight)
    lo, hi = robot.q_lower, robot.q_upper
    inner_lo = lo + _INTERIOR * (hi - lo)
    inner_hi = hi - _INTERIOR * (hi - lo)
    rng = np.random.default_rng(seed)
    starts = [] if q_seed is None else [np.clip(np.asarray(q_seed, float), inner_lo, inner_hi)]
    starts += list(rng.uniform(inner_lo, inner_hi, size=(restarts, robot.n)))
    if not starts:
        raise ValueError("solve_ik needs q_seed or restarts > 0")

    best: tuple[float, np.ndarray] | None = None
    good: list[np.ndarray] = []
    for q0 in starts:
        sol = least_squares(
            fun, q0, jac=fun.jac, bounds=(lo, hi), method="trf", xtol=1e-12, ftol=1e-12, gtol=1e-12
        )
        q = np.clip(sol.x, lo, hi)
        res = fun.errors(q)[0]
        if best is None or res < best[0]:
            best = (res, q)
        if res <= tol:
            good.append(q)
    assert best is not None
    if not good:
        raise SpecError(
            f"IK: target position {position.tolist()} (normal {normal}, sliding {sliding}) is "
            f"unreachable within the joint limits of {robot.name}: best residual {best[0]:.3g} "
            f"> tolerance {tol:g}"
        )
    if q_seed is not None:
        ref = np.asarray(q_seed, float)
        q = min(good, key=lambda g: float(np.linalg.norm(g - ref)))
    else:
        q = max(good, key=lambda g: _limit_margin(robot, g))
    res, pos, ax = fun.errors(q)
    return IKResult(q=q, residual=res, position_error=pos, axis_error=ax)


def track_path(
    robot: Robot,
    positions: np.ndarray,
    q_start: np.ndarray,
    *,
    normals: np.ndarray | None = None,
    slidings: np.ndarray | None = None,
    tol: float = 1e-9,
    damping: float = 1e-4,
    max_iter: int = 50,
    axis_weight: float = 1.0,
) -> np.ndarray:
    """Joint configurations along a densely sampled task-space path by continuation.

    Each sample is solved by damped least-squares Newton steps from the previous solution,
    Δq = Jᵀ (J Jᵀ + μ² I)⁻¹ r (Levenberg–Marquardt with a small μ), so the joint path is the
    minimum-norm (resolved-rate) one and never jumps between IK branches.

    Args:
        robot: the robot model.
        positions: path samples, (K, m); ``positions[0]`` should be reached by ``q_start``.
        q_start: configuration at the first sample, (n,).
        normals, slidings: optional axis targets per sample, (K, 3).
        tol: residual tolerance ‖r‖ per sample.
        damping: μ.
        max_iter: Newton iterations per sample.
        axis_weight: weight w of the axis residuals.

    Returns:
        q at every sample, (K, n).

    Raises:
        SpecError: a sample is not reached within ``tol`` or the path leaves the joint limits.
    """
    positions = np.asarray(positions, dtype=float)
    q = np.asarray(q_start, dtype=float).copy()
    out = np.empty((len(positions), robot.n))
    for k, p in enumerate(positions):
        n_k = None if normals is None else normals[k]
        s_k = None if slidings is None else slidings[k]
        fun = _Residual(robot, *_targets(robot, p, n_k, s_k), axis_weight)
        for _ in range(max_iter):
            r, jac = fun.evaluate(q)
            if np.linalg.norm(r) <= tol:
                break
            gram = jac @ jac.T + damping**2 * np.eye(len(r))
            q = q - jac.T @ np.linalg.solve(gram, r)
        res = float(np.linalg.norm(fun(q)))
        if res > tol:
            raise SpecError(
                f"IK: path sample {k} at {p.tolist()} is unreachable from the previous "
                f"configuration (residual {res:.3g} > {tol:g})"
            )
        if np.any(q < robot.q_lower) or np.any(q > robot.q_upper):
            bad = [
                robot.chain.joint_names[j]
                for j in np.flatnonzero((q < robot.q_lower) | (q > robot.q_upper))
            ]
            raise SpecError(
                f"IK: the path leaves the joint limits of {robot.name} at sample {k} "
                f"({p.tolist()}): joints {', '.join(bad)}"
            )
        out[k] = q
    return out
