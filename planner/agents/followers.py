"""Followers of a dragged pointer within a person's motion bounds: :class:`MotionLimiter` (a
second-order follower of a point) and :class:`PoseFollower` (of a pose)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.exceptions import EllipsafeError

#: The pointer "outruns" a follower once it is farther ahead than the follower's steady lag at
#: full speed (v²/2a, the distance it needs to stop) plus this margin (m).
OUTRUN_MARGIN = 0.02
_REACHED = 1e-9  # m (or rad): closer than this, a follower slower than one step's Δv stops on it


class MotionLimiter:
    """A point following a target with bounded speed and acceleration (a second-order follower).

    Each :meth:`step` of Δt heads for the target at the highest speed from which it can still stop
    on it (decelerating by ``max_acceleration``·Δt per step: from distance d that is
    a·Δt·(√(1/4 + 2d/(aΔt²)) − 1/2), and never more than d/Δt or ``max_speed``), changing its
    velocity by at most ``max_acceleration``·Δt. So, at every step, with p_k its positions:
    ‖p_(k+1) − p_k‖/Δt ≤ max_speed and ‖p_(k+1) − 2p_k + p_(k−1)‖/Δt² ≤ max_acceleration; a target
    that stops is reached exactly, with zero velocity, without overshooting it.

    Args:
        max_speed: bound on the speed (m/s, or rad/s for an angle), > 0.
        max_acceleration: bound on the acceleration (m/s², rad/s²), > 0.
        dt: the step Δt (s), > 0.
        position: the start (any shape: a point (m,), an angle (1,), …); it starts at rest.

    Raises:
        EllipsafeError: a bound or Δt not a positive finite number, a non-finite start.
    """

    def __init__(
        self, max_speed: float, max_acceleration: float, dt: float, position: np.ndarray
    ) -> None:
        for name, value in (
            ("max_speed", max_speed),
            ("max_acceleration", max_acceleration),
            ("dt", dt),
        ):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise EllipsafeError(
                    f"motion limiter: {name} must be a positive number, got {value!r}"
                )
        self.max_speed = float(max_speed)
        self.max_acceleration = float(max_acceleration)
        self.dt = float(dt)
        self.outrun_distance = self.max_speed**2 / (2 * self.max_acceleration) + OUTRUN_MARGIN
        self.reset(position)

    def reset(self, position: np.ndarray, velocity: np.ndarray | None = None) -> None:
        """Put the follower at ``position``, at rest or moving at ``velocity`` (its speed capped
        at max_speed): a point grabbed while it moves keeps moving and slows down within the
        bounds instead of stopping dead."""
        p = np.array(position, dtype=float)
        if not np.all(np.isfinite(p)):
            raise EllipsafeError("motion limiter: the position must be finite")
        v = np.zeros_like(p) if velocity is None else np.array(velocity, dtype=float)
        if v.shape != p.shape or not np.all(np.isfinite(v)):
            raise EllipsafeError(f"motion limiter: the velocity must be {p.shape} finite numbers")
        speed = float(np.linalg.norm(v))
        if speed > self.max_speed:
            v *= self.max_speed / speed
        self.position = p
        self.velocity = v
        self.distance = 0.0  # to the target after the last step

    @property
    def outrun(self) -> bool:
        """The target is farther ahead than the follower can keep up with (after the last step)."""
        return self.distance > self.outrun_distance

    def stopping_speed(self, distance: float) -> float:
        """The highest speed from which the follower stops within ``distance`` (≥ 0)."""
        a_dt = self.max_acceleration * self.dt
        n = math.sqrt(0.25 + 2.0 * distance / (a_dt * self.dt)) - 0.5  # steps of braking
        return min(self.max_speed, a_dt * n, distance / self.dt)

    def step(self, target: np.ndarray) -> np.ndarray:
        """Advance one step Δt towards ``target`` (the position's shape); returns the new position.

        Raises:
            EllipsafeError: a target of another shape or not finite (the follower is unchanged).
        """
        target = np.asarray(target, dtype=float)
        if target.shape != self.position.shape or not np.all(np.isfinite(target)):
            raise EllipsafeError(
                f"motion limiter: the target must be {self.position.shape} finite numbers"
            )
        a_dt = self.max_acceleration * self.dt
        error = target - self.position
        d = float(np.linalg.norm(error))
        if d <= _REACHED and float(np.linalg.norm(self.velocity)) <= a_dt:
            self.position, self.velocity, self.distance = target.copy(), np.zeros_like(error), 0.0
            return self.position.copy()
        desired = error * (self.stopping_speed(d) / d) if d > 0 else np.zeros_like(error)
        dv = desired - self.velocity
        norm = float(np.linalg.norm(dv))
        if norm > a_dt:
            dv *= a_dt / norm
        self.velocity = self.velocity + dv  # between v and v_des: never above max_speed
        speed = float(np.linalg.norm(self.velocity))
        if speed > self.max_speed:  # guard against rounding
            self.velocity *= self.max_speed / speed
        self.position = self.position + self.velocity * self.dt
        self.distance = float(np.linalg.norm(target - self.position))
        return self.position.copy()


def _rotation_vector(r: np.ndarray) -> np.ndarray:
    """Angle (1,) of a 2-D rotation, or the rotation vector (3,) of a 3-D one (log map)."""
    if r.shape == (2, 2):
        return np.array([math.atan2(r[1, 0], r[0, 0])])
    cos = float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))
    angle = math.acos(cos)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle < 1e-9:
        return axis / 2.0
    if math.pi - angle < 1e-6:  # near a half turn: the axis from the symmetric part
        _, v = np.linalg.eigh((r + r.T) / 2.0)
        return v[:, -1] * angle
    return axis * (angle / (2.0 * math.sin(angle)))


def _rotation_matrix(w: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_rotation_vector` (Rodrigues)."""
    if w.shape == (1,):
        c, s = math.cos(w[0]), math.sin(w[0])
        return np.array([[c, -s], [s, c]])
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    k = w / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


class PoseFollower:
    """A dragged group's pose following the pointer's pose within a person's motion bounds.

    The position follows with a :class:`MotionLimiter` at (``max_speed``, ``max_acceleration``),
    starting at ``velocity`` (the group's, when it is grabbed mid-motion; default at rest);
    the rotation (relative to the grab) follows as a rotation vector with the bounds divided by
    the group's ``reach`` ρ (its farthest surface point from the pivot), so turning alone moves
    no point of the group faster than ``max_speed`` (a turn during a move adds at most that).
    """

    def __init__(
        self,
        max_speed: float,
        max_acceleration: float,
        dt: float,
        pose: Pose,
        reach: float,
        velocity: np.ndarray | None = None,
    ) -> None:
        rho = max(float(reach), 0.05)
        self.base = pose.rotation.copy()
        self.translation = MotionLimiter(max_speed, max_acceleration, dt, pose.position)
        if velocity is not None:  # grabbed while moving: the translation starts at its velocity
            self.translation.reset(pose.position, velocity)
        zero = _rotation_vector(np.eye(len(pose.position)))
        self.turn = MotionLimiter(max_speed / rho, max_acceleration / rho, dt, zero)

    def reset(self, pose: Pose) -> None:
        self.translation.reset(pose.position)
        self.turn.reset(_rotation_vector(pose.rotation @ self.base.T))

    def step(self, target: Pose) -> Pose:
        position = self.translation.step(target.position)
        w = self.turn.step(_rotation_vector(target.rotation @ self.base.T))
        return Pose(position, _rotation_matrix(w) @ self.base)

    @property
    def outrun(self) -> bool:
        return self.translation.outrun


@dataclass(frozen=True)
class Pose:
    """A rigid pose in task space (m = 2 or 3).

    Attributes:
        position: (m,).
        rotation: (m, m), a rotation matrix.
    """

    position: np.ndarray
    rotation: np.ndarray
