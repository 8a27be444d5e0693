"""Geometry of the demo's scene: task-space points and rotations as 3-D ones (planar scenarios lie
on the XY plane), quaternions, ellipsoid axes, the SI colour scale and line segments."""

from __future__ import annotations

import numpy as np
import viser.transforms as vtf


def lift(x: np.ndarray) -> np.ndarray:
    """Task-space points (..., m) as 3-D points (planar: z = 0)."""
    x = np.asarray(x, dtype=float)
    if x.shape[-1] == 3:
        return x
    return np.concatenate([x, np.zeros((*x.shape[:-1], 3 - x.shape[-1]))], axis=-1)


def lift_rotation(r: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., m, m) as 3-D rotations (planar: about z)."""
    r = np.asarray(r, dtype=float)
    if r.shape[-1] == 3:
        return r
    out = np.zeros((*r.shape[:-2], 3, 3))
    out[..., :2, :2] = r
    out[..., 2, 2] = 1.0
    return out


def wxyz(r: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) (w, x, y, z) of rotation matrices (..., m, m)."""
    return vtf.SO3.from_matrix(lift_rotation(r)).wxyz


def task_pose(position: np.ndarray, quat: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """A handle's 3-D pose as a task-space pose: position (m,), rotation (m, m).

    Planar: the XY position and the rotation about z (its yaw).
    """
    p = np.asarray(position, dtype=float)
    r = vtf.SO3(np.asarray(quat, dtype=float)).as_matrix()
    if m == 3:
        return p, r
    yaw = np.arctan2(r[1, 0], r[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    return p[:2].copy(), np.array([[c, -s], [s, c]])


def ellipsoid_axes(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Radii (..., m) and axes (..., m, m) of P = R diag(r⁻²) Rᵀ (a proper rotation)."""
    w, v = np.linalg.eigh(p)
    radii = 1.0 / np.sqrt(np.maximum(w, 1e-12))
    det = np.linalg.det(v)
    v[..., :, -1] *= np.sign(det)[..., None]
    return radii, v


def level_color(level: float) -> tuple[int, int, int]:
    """Green (0) → yellow (0.5) → red (1) for the SI term relative to S_a."""
    x = float(np.clip(level, 0.0, 1.0)) if np.isfinite(level) else 1.0
    if x < 0.5:
        return (int(60 + 390 * x), 190, 60)
    return (235, int(190 - 300 * (x - 0.5)), 50)


def ellipse_loop(radii: np.ndarray, n: int = 72) -> np.ndarray:
    """Line segments (n, 2, 3) of the ellipse with radii (2,) in its own XY plane."""
    a = np.linspace(0.0, 2 * np.pi, n + 1)
    pts = np.stack([radii[0] * np.cos(a), radii[1] * np.sin(a), np.zeros_like(a)], axis=-1)
    return np.stack([pts[:-1], pts[1:]], axis=1)


def contour_rings(radii: np.ndarray, n: int = 72) -> np.ndarray:
    """A contour shell as line segments: its ellipse (planar) or its three principal ellipses."""
    if len(radii) == 2:
        return ellipse_loop(radii, n)
    a, b, c = (float(r) for r in radii)
    xy = ellipse_loop(np.array([a, b]), n)
    yz = ellipse_loop(np.array([b, c]), n)[..., [2, 0, 1]]  # (y, z) plane
    zx = ellipse_loop(np.array([c, a]), n)[..., [1, 2, 0]]  # (z, x) plane
    return np.concatenate([xy, yz, zx])


def polyline(points: np.ndarray, count: int) -> np.ndarray:
    """Line segments (count − 1, 2, 3) through 3-D points, padded with the last point."""
    pts = np.asarray(points, dtype=float)
    if len(pts) == 0:
        pts = np.zeros((1, 3))
    if len(pts) < count:
        pts = np.concatenate([pts, np.repeat(pts[-1:], count - len(pts), axis=0)])
    pts = pts[-count:]
    return np.stack([pts[:-1], pts[1:]], axis=1)


def node_name(group: str) -> str:
    """A scene-tree-safe name for a group ("left hand" -> "left_hand")."""
    return "".join(c if c.isalnum() else "_" for c in group)
