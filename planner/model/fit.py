"""Fitted ellipsoid coordinates: minimum-volume enclosing ellipsoids of a URDF's collision geometry.

``ellipsafe fit-robot URDF`` (app/cli/fit_robot.py) turns any serial arm into a robot spec
(:mod:`planner.model.fit_spec` writes it). Links that no joint of the chain moves relative to each
other (a link and everything fixed to it: the Panda's link 7, flange, hand and fingers) form one
*group*; each group gets one ellipsoid coordinate, attached to the group's first link, that
encloses every collision vertex of the group:

1. the collision geometry of each link (meshes, boxes, cylinders, spheres, each at its origin and
   mesh scale) as points in the group's link frame; cylinders and spheres as circumscribed
   polytopes, so that enclosing their vertices encloses the solid;
2. the convex hull of those points (only its vertices matter for an enclosing ellipsoid);
3. the minimum-volume enclosing ellipsoid (MVEE) of the hull vertices by Khachiyan's algorithm
   with the away steps of Todd and Yildirim, to a relative tolerance that makes its volume at
   most (1 + tol)^(3/2) times the optimum; then scaled by the largest (x − c)ᵀA(x − c) so that
   every vertex lies inside (and rounded outwards for the TOML file);
4. its axes R (a proper rotation) and radii from the eigen-decomposition A = R diag(r⁻²) Rᵀ, R as
   rpy in the link frame; the mass M_j of (3.11) is the sum of the URDF's inertial masses of the
   group (1 where none is given).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
import yourdfpy
from scipy.spatial import ConvexHull, QhullError

from planner.exceptions import SpecError
from planner.model import urdf_packages
from planner.model.kinematics import Chain, matrix_rpy, rpy_matrix

#: relative tolerance of Khachiyan's algorithm: volume ≤ (1 + tol)^(3/2) × the minimum
KHACHIYAN_TOL = 1e-5
KHACHIYAN_MAX_ITER = 100_000
#: smallest radius written (m): a flat link (a plate) still gets a proper ellipsoid
MIN_RADIUS = 0.005
#: decimals of the written spec; rounding is outwards (every vertex stays inside)
DECIMALS = 5
#: sides of the circumscribed polygon of a cylinder, subdivisions of a sphere's polytope
CYLINDER_SIDES = 32


@dataclass(frozen=True)
class Ellipsoid:
    """An ellipsoid {x : (x − c)ᵀ R diag(r⁻²) Rᵀ (x − c) ≤ 1} in a link frame."""

    center: np.ndarray  # (3,)
    radii: np.ndarray  # (3,)
    rotation: np.ndarray  # (3, 3), columns = axes, det +1

    @property
    def matrix(self) -> np.ndarray:
        return (self.rotation / self.radii**2) @ self.rotation.T

    @property
    def volume(self) -> float:
        return 4.0 / 3.0 * math.pi * float(np.prod(self.radii))

    def level(self, points: np.ndarray) -> np.ndarray:
        """(x − c)ᵀ A (x − c) of points (k, 3): ≤ 1 inside."""
        y = (points - self.center) @ self.rotation / self.radii
        return np.einsum("ka,ka->k", y, y)


@dataclass(frozen=True)
class FittedLink:
    """One ellipsoid coordinate of a fitted spec."""

    link: str  # the link it is attached to
    members: tuple[str, ...]  # the links whose geometry it encloses
    ellipsoid: Ellipsoid
    mass: float
    mass_from_urdf: bool
    n_points: int  # collision vertices enclosed
    points: np.ndarray  # hull vertices in the link frame (for checks)


def mvee(points: np.ndarray, tol: float = KHACHIYAN_TOL) -> Ellipsoid:
    """Minimum-volume enclosing ellipsoid of points (k, d), d = 3.

    Khachiyan's algorithm on the lifted points (x, 1) with Todd–Yildirim away steps; stops when
    max_i (x_i − c)ᵀ A (x_i − c) ≤ (1 + tol)·d, then scales A so that every point is inside.

    Raises:
        SpecError: fewer than d + 1 affinely independent points.
    """
    x = np.asarray(points, dtype=float)
    k, d = x.shape
    if k < d + 1 or np.linalg.matrix_rank(x - x.mean(0), tol=1e-9) < d:
        raise SpecError("the points span less than 3 dimensions (a flat or empty geometry)")
    lifted = np.hstack([x, np.ones((k, 1))])  # (k, d+1)
    n1 = d + 1
    u = np.full(k, 1.0 / k)
    minv = np.linalg.inv(lifted.T @ (u[:, None] * lifted))
    g = np.einsum("ka,ab,kb->k", lifted, minv, lifted)  # Σ u g = d + 1
    for it in range(KHACHIYAN_MAX_ITER):
        if it % 256 == 0 and it > 0:  # from scratch now and then; rank-one updates between
            minv = np.linalg.inv(lifted.T @ (u[:, None] * lifted))
            g = np.einsum("ka,ab,kb->k", lifted, minv, lifted)  # Σ u g = d + 1
        j_max = int(np.argmax(g))
        g_max = g[j_max]
        active = np.flatnonzero(u > 0)
        j_min = int(active[np.argmin(g[active])])
        g_min = g[j_min]
        if g_max <= (1.0 + tol) * n1:
            break
        if g_max - n1 >= n1 - g_min:  # toward the farthest point: X ← (1−β)X + β p pᵀ
            j, beta = j_max, (g_max - n1) / (n1 * (g_max - 1))
            a, b = 1.0 - beta, beta
            u *= a
            u[j] += beta
        else:  # away from the nearest supported point, capped so that u stays ≥ 0
            j = j_min
            beta = min((n1 - g_min) / (n1 * (g_min - 1)), u[j] / (1 - u[j]))
            a, b = 1.0 + beta, -beta
            u *= a
            u[j] = max(u[j] - beta, 0.0)
        # Sherman–Morrison for X' = a X + b p_j p_jᵀ, and g_i' = p_iᵀ X'⁻¹ p_i for every i
        mp = minv @ lifted[j]
        h = lifted @ mp
        c = (b / a) / (1.0 + (b / a) * g[j])
        minv = (minv - c * np.outer(mp, mp)) / a
        g = (g - c * h * h) / a
    center = u @ x
    cov = (x - center).T @ (u[:, None] * (x - center))
    a = np.linalg.inv(cov) / d
    lev = np.einsum("ka,ab,kb->k", x - center, a, x - center)
    a /= lev.max()  # every point inside
    w, v = np.linalg.eigh(a)
    if np.linalg.det(v) < 0:
        v[:, 0] = -v[:, 0]
    return Ellipsoid(center=center, radii=1.0 / np.sqrt(w), rotation=v)


def hull_vertices(points: np.ndarray) -> np.ndarray:
    """The convex hull's vertices (all points when they are too few or flat for Qhull)."""
    points = np.unique(np.round(np.asarray(points, dtype=float), 12), axis=0)
    if len(points) <= 4:
        return points
    try:
        return points[ConvexHull(points).vertices]
    except QhullError:
        return points


def _cylinder_points(radius: float, length: float) -> np.ndarray:
    """Vertices of a prism circumscribing a cylinder along z (centred at the origin)."""
    t = np.linspace(0.0, 2 * math.pi, CYLINDER_SIDES, endpoint=False)
    r = radius / math.cos(math.pi / CYLINDER_SIDES)
    ring = np.stack([r * np.cos(t), r * np.sin(t)], axis=1)
    return np.vstack(
        [np.hstack([ring, np.full((len(ring), 1), z)]) for z in (-length / 2, length / 2)]
    )


def _sphere_points(radius: float) -> np.ndarray:
    """Vertices of a polytope circumscribing a sphere (an icosphere scaled by 1/inradius)."""
    ico = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    # the faces' planes lie at distance ≥ min |centroid| … a face's inradius from the centre
    normals = ico.face_normals
    dist = np.einsum("fa,fa->f", normals, ico.vertices[ico.faces[:, 0]])
    return ico.vertices * (radius / dist.min())


def _load_mesh_vertices(filename: str, urdf_path: Path) -> np.ndarray:
    path = urdf_packages.resolve(filename, urdf_path.parent)
    if not path.exists():
        raise SpecError(f"{urdf_path}: collision mesh {filename} not found (looked at {path})")
    try:
        mesh = trimesh.load(str(path), force="mesh")
    except Exception as exc:  # trimesh raises many kinds on bad files
        raise SpecError(f"{urdf_path}: cannot read collision mesh {path} ({exc})") from exc
    return np.asarray(mesh.vertices, dtype=float)  # type: ignore[attr-defined]


def collision_points(urdf_path: Path, link: yourdfpy.Link, use_visual: bool) -> np.ndarray:
    """Every collision vertex of one URDF link in its frame, (k, 3) (k = 0 without geometry)."""
    out = []
    shapes = link.visuals if use_visual else link.collisions
    for shape in shapes:
        geom = shape.geometry
        if geom.mesh is not None:
            pts = _load_mesh_vertices(geom.mesh.filename, urdf_path)
            if geom.mesh.scale is not None:
                pts = pts * np.asarray(geom.mesh.scale, dtype=float)
        elif geom.box is not None:
            half = np.asarray(geom.box.size, dtype=float) / 2
            pts = np.array(np.meshgrid(*[[-h, h] for h in half])).reshape(3, -1).T
        elif geom.cylinder is not None:
            pts = _cylinder_points(float(geom.cylinder.radius), float(geom.cylinder.length))
        elif geom.sphere is not None:
            pts = _sphere_points(float(geom.sphere.radius))
        else:
            continue
        origin = np.eye(4) if shape.origin is None else np.asarray(shape.origin, dtype=float)
        out.append(pts @ origin[:3, :3].T + origin[:3, 3])
    return np.vstack(out) if out else np.zeros((0, 3))


def default_groups(chain: Chain, include_base: bool = False) -> list[list[str]]:
    """Links grouped by their nearest planned joint (rigidly attached together), chain order."""
    groups: dict[int, list[str]] = {}
    for name, anc in zip(chain.link_names, chain.link_joint, strict=True):
        if anc < 0 and not include_base:
            continue
        groups.setdefault(int(anc), []).append(name)
    return [groups[k] for k in sorted(groups)]


def _round_out(ell: Ellipsoid, points: np.ndarray) -> Ellipsoid:
    """The ellipsoid with rpy, centre and radii at DECIMALS, radii raised so that every point
    stays inside (the file's values are the ones checked)."""
    rpy = np.round(matrix_rpy(ell.rotation), DECIMALS)
    rot = rpy_matrix(rpy)
    center = np.round(ell.center, DECIMALS)
    radii = np.maximum(ell.radii, MIN_RADIUS)
    step = 10.0**-DECIMALS
    for _ in range(100):
        cand = Ellipsoid(center, np.ceil(radii / step) * step, rot)
        lev = cand.level(points) if len(points) else np.zeros(1)
        if lev.max() <= 1.0:
            return cand
        radii = radii * math.sqrt(lev.max()) * (1 + 1e-9)
    raise SpecError("cannot round the fitted ellipsoid outwards")  # pragma: no cover


def fit_robot(
    urdf_path: str | Path,
    *,
    hold: dict[str, float] | None = None,
    groups: list[list[str]] | None = None,
    include_base: bool = False,
    use_visual: bool = False,
) -> FitResult:
    """One fitted ellipsoid coordinate per link group of a URDF (see the module docstring).

    Args:
        urdf_path: the URDF (a path or ``package://example-robot-data/...``).
        hold: joint values of held joints (prismatic ones default to 0 within their limits).
        groups: lists of link names, each enclosed by one ellipsoid attached to its first link;
            links of one group must be rigidly attached (the same nearest planned joint).
            Default: every set of rigidly attached links except those fixed to the base.
        include_base: with the default groups, also fit the links fixed to the base.
        use_visual: enclose the visual geometry instead (for URDFs without collision geometry).

    Raises:
        SpecError: the URDF or a mesh cannot be read, an unknown link, a group spanning a joint,
            a group without geometry.
    """
    path = urdf_packages.resolve(str(urdf_path))
    if not path.exists():
        raise SpecError(f"{path}: no such URDF")
    chain = Chain.from_urdf(path, hold)
    try:
        urdf = yourdfpy.URDF.load(
            str(path), build_scene_graph=False, load_meshes=False,
            build_collision_scene_graph=False, load_collision_meshes=False,
        )  # fmt: skip
    except Exception as exc:
        raise SpecError(f"{path}: cannot parse URDF ({exc})") from exc
    links = {link.name: link for link in urdf.robot.links}
    if groups is None:
        groups = default_groups(chain, include_base)
    fitted = []
    for group in groups:
        idx = [chain.link_index(name) for name in group]
        anc = {int(chain.link_joint[i]) for i in idx}
        if len(anc) != 1:
            raise SpecError(
                f"link group {', '.join(group)}: its links are not rigidly attached (a joint "
                "moves one against another)"
            )
        base_inv = np.linalg.inv(chain.link_offset[idx[0]])
        pts, mass, has_mass = [], 0.0, False
        for i, name in zip(idx, group, strict=True):
            p = collision_points(path, links[name], use_visual)
            rel = base_inv @ chain.link_offset[i]
            pts.append(p @ rel[:3, :3].T + rel[:3, 3])
            inertial = links[name].inertial
            if inertial is not None and inertial.mass is not None and inertial.mass > 0:
                mass += float(inertial.mass)
                has_mass = True
        all_pts = np.vstack(pts)
        if len(all_pts) == 0:
            continue  # a group without geometry (e.g. a tool frame) gets no ellipsoid
        hull = hull_vertices(all_pts)
        ell = _round_out(mvee(hull), hull)
        fitted.append(
            FittedLink(
                link=group[0],
                members=tuple(group),
                ellipsoid=ell,
                mass=mass if has_mass else 1.0,
                mass_from_urdf=has_mass,
                n_points=len(all_pts),
                points=hull,
            )
        )
    if not fitted:
        raise SpecError(f"{path}: no link has collision geometry (try use_visual)")
    mimics = {j.name for j in urdf.robot.joints if j.mimic is not None}
    hold_written = {name: value for name, value in chain.held if name not in mimics}
    return FitResult(chain=chain, links=fitted, hold=hold_written)


@dataclass(frozen=True)
class FitResult:
    """The chain, one :class:`FittedLink` per group, and the held joints (mimics left out)."""

    chain: Chain
    links: list[FittedLink]
    hold: dict[str, float]
