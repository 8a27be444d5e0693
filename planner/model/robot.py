"""Robot specs (``robots/<name>.toml``) and the kinematic quantities the safety index needs.

A :class:`Robot` couples the URDF chain with the spec: acceleration limits, the link ellipsoid
coordinates (Tables 3.1 and 3.2) and the link masses M_j of (3.11). Task space has dimension
m = ``task_dim`` (2 for the planar robot, whose joint axes are parallel to world z, 3 otherwise).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from planner.exceptions import SpecError
from planner.model import urdf_packages
from planner.model.fit_spec import robot_fields
from planner.model.jacobians import jacobian_columns, skew
from planner.model.kinematics import Chain, rpy_matrix
from planner.model.spec_checks import (
    SPEC_KEYS,
    SPEC_MAX_MAGNITUDE,
    check_chain,
    check_spec_keys,
    check_urdf_xml,
    number_list,
)
from planner.scenario.paths import ROBOTS_DIR
from planner.scenario.tomlio import read_toml


@dataclass(frozen=True)
class LinkState:
    """Ellipsoid coordinates at a batch of configurations (shapes after the batch ``...``).

    Attributes:
        center: origins x_cj, (..., N_e, m).
        rotation: world axes of each ellipsoid coordinate (columns), (..., N_e, m, m).
        Q: ellipsoid matrices Q_j = R diag(λ⁻²) Rᵀ, (..., N_e, m, m).
        jac: position Jacobians of the origins, (..., N_e, m, n).
        vel: origin velocities ẋ_cj = J q̇, (..., N_e, m).
        dvel_dq: ∂ẋ_cj/∂q, (..., N_e, m, n).
        z, o: joint axes and origins in world, (..., n, 3), for Jacobians at other points.
    """

    center: np.ndarray
    rotation: np.ndarray
    Q: np.ndarray
    jac: np.ndarray
    vel: np.ndarray
    dvel_dq: np.ndarray
    z: np.ndarray
    o: np.ndarray


@dataclass(frozen=True)
class EndEffector:
    """End-effector point and its normal (x) and sliding (y) unit points, for J_p (4.11).

    Attributes:
        pos: x_e, (..., m).
        normal_pt, sliding_pt: x_n = x_e + n̂ and x_s = x_e + ŝ, (..., m) (3-D robots only; the
            planar robot returns the same shapes for uniformity).
        jac, jac_n, jac_s: their position Jacobians, (..., m, n).
        rotation: the end-effector frame, (..., 3, 3).
    """

    pos: np.ndarray
    normal_pt: np.ndarray
    sliding_pt: np.ndarray
    jac: np.ndarray
    jac_n: np.ndarray
    jac_s: np.ndarray
    rotation: np.ndarray


@dataclass(frozen=True)
class Robot:
    """A robot model: chain, limits, ellipsoid coordinates and masses.

    Attributes:
        name: robot name (``two_link`` or ``itri_7dof``).
        urdf_path: path of its URDF.
        chain: parsed kinematic chain.
        task_dim: m, the dimension of task space.
        acc_limit: |q̈| bound per joint (rad/s²).
        ee_link: index of ``ee_link``.
        ell_link: link index of each ellipsoid coordinate, (N_e,).
        ell_origin: ellipsoid origins in their link frames, (N_e, 3).
        ell_radii: unit-ellipsoid radii λ, (N_e, m).
        mass: link masses M_j, (N_e,).
        ell_rpy: orientation of each ellipsoid coordinate in its link frame (roll, pitch, yaw,
            the URDF convention), (N_e, 3); ``None``: every ellipsoid along its link's axes.
    """

    name: str
    urdf_path: Path
    chain: Chain
    task_dim: int
    acc_limit: np.ndarray
    ee_link: int
    ell_link: np.ndarray
    ell_origin: np.ndarray
    ell_radii: np.ndarray
    mass: np.ndarray
    ell_rpy: np.ndarray | None = None  # (below: caches set in __post_init__, not init args)
    _pose_frame: np.ndarray = field(init=False, repr=False, compare=False)
    _pose_on_base: bool = field(init=False, repr=False, compare=False)
    _pose_offset: np.ndarray = field(init=False, repr=False, compare=False)
    _ee_h: np.ndarray = field(init=False, repr=False, compare=False)
    _pt_moves: np.ndarray = field(init=False, repr=False, compare=False)
    _ell_moves: np.ndarray = field(init=False, repr=False, compare=False)
    _inv_l2: np.ndarray = field(init=False, repr=False, compare=False)

    @classmethod
    def from_urdf(cls, urdf: str | Path, **fit: Any) -> Robot:
        """What ``ellipsafe fit-robot`` writes, without the file (``fit``: see robot_fields)."""
        return cls(**robot_fields(urdf, **fit))

    @property
    def n(self) -> int:
        """Number of joints N_j."""
        return self.chain.n

    @property
    def n_ell(self) -> int:
        """Number of ellipsoid coordinates N_e."""
        return len(self.ell_link)

    @property
    def q_lower(self) -> np.ndarray:
        return self.chain.lower

    @property
    def q_upper(self) -> np.ndarray:
        return self.chain.upper

    @property
    def qd_limit(self) -> np.ndarray:
        return self.chain.velocity

    def __post_init__(self) -> None:
        # Caches (not constructor arguments). The poses of the ellipsoid coordinates and of
        # ee_link are one gather of joint frames times one fixed offset each; the points whose
        # Jacobians are needed are the N_e ellipsoid origins, then x_e, x_n, x_s of ee_link.
        chain = self.chain
        ne = len(self.ell_link)
        shift = np.broadcast_to(np.eye(4), (ne, 4, 4)).copy()
        shift[:, :3, 3] = self.ell_origin
        if self.ell_rpy is not None:  # only rotated ones: the others keep an exact identity
            turned = np.any(self.ell_rpy != 0.0, axis=1)
            shift[turned, :3, :3] = rpy_matrix(self.ell_rpy[turned])
        links = np.append(self.ell_link, self.ee_link)
        offsets = np.concatenate(
            [chain.link_offset[self.ell_link] @ shift, chain.link_offset[[self.ee_link]]]
        )
        moves = np.concatenate(
            [chain.moves[self.ell_link], np.repeat(chain.moves[[self.ee_link]], 3, 0)]
        )
        # x_e, x_e + n̂, x_e + ŝ as homogeneous columns in the ee_link frame.
        ee_h = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
        object.__setattr__(self, "_pose_frame", chain.link_joint[links])
        object.__setattr__(self, "_pose_on_base", bool(chain.link_joint[links].min() < 0))
        object.__setattr__(self, "_pose_offset", offsets)
        object.__setattr__(self, "_ee_h", ee_h)
        object.__setattr__(self, "_pt_moves", moves.T[:, None, :].astype(float))  # (n, 1, P)
        object.__setattr__(self, "_ell_moves", chain.moves[self.ell_link].astype(float))
        object.__setattr__(self, "_inv_l2", 1.0 / self.ell_radii**2)

    def _kinematics(
        self, q: np.ndarray, qd: np.ndarray | None
    ) -> tuple[LinkState | None, EndEffector]:
        """One forward-kinematics pass for the ellipsoid coordinates and the end-effector.

        Internally the Jacobian columns of all P = N_e + 3 points are held joint-major,
        (..., n, 3, P), so that J = Z_k x_p − z_k × o_k (Z_k the skew matrix of z_k), the
        suffix sums S_k and ∂ẋ/∂q of :func:`~planner.model.jacobians.velocity_columns` are single
        matrix products over all points.
        """
        chain, m, ne, n = self.chain, self.task_dim, self.n_ell, self.n
        q = np.asarray(q, dtype=float)
        batch = q.shape[:-1]
        frames = chain.joint_frames(q)
        z, o = chain.axes_origins(frames)
        if self._pose_on_base:  # some pose is fixed to the base
            frames = np.concatenate([np.broadcast_to(np.eye(4), (*batch, 1, 4, 4)), frames], -3)
            poses = frames[..., self._pose_frame + 1, :, :] @ self._pose_offset
        else:
            poses = frames[..., self._pose_frame, :, :] @ self._pose_offset  # (..., N_e+1, 4, 4)
        pts = np.concatenate(
            [np.swapaxes(poses[..., :ne, :3, 3], -1, -2), poses[..., ne, :3, :] @ self._ee_h],
            axis=-1,
        )  # (..., 3, P)
        npts = pts.shape[-1]
        zs = skew(z)  # (..., n, 3, 3)
        zxo = zs @ o[..., None]  # (..., n, 3, 1)
        cols = (zs.reshape(*batch, 3 * n, 3) @ pts).reshape(*batch, n, 3, npts)
        cols = (cols - zxo) * self._pt_moves  # (..., n, 3, P)
        jac = np.swapaxes(cols, -1, -3)  # (..., P, 3, n)
        rot = poses[..., ne, :3, :3]
        ee = EndEffector(
            pos=pts[..., :m, ne],
            normal_pt=pts[..., :m, ne + 1],
            sliding_pt=pts[..., :m, ne + 2],
            jac=jac[..., ne, :m, :],
            jac_n=jac[..., ne + 1, :m, :],
            jac_s=jac[..., ne + 2, :m, :],
            rotation=rot,
        )
        if qd is None:
            return None, ee
        if not chain._serial:
            raise SpecError(f"{self.urdf_path}: ∂ẋ/∂q is implemented for serial chains only")
        qd = np.asarray(qd, dtype=float)
        up = qd[..., None, :] * chain._upper_tri  # [k, j] = q̇_j for j ≥ k
        lo = qd[..., None, :] * chain._strict_lower  # [k, j] = q̇_j for j < k
        s = (up @ cols.reshape(*batch, n, 3 * npts)).reshape(*batch, n, 3, npts)  # S_k
        omega = (lo @ zs.reshape(*batch, n, 9)).reshape(*batch, n, 3, 3)  # skew(ω_k)
        dcols = zs @ s + omega @ cols  # (..., n, 3, P)
        rot_e = poses[..., :ne, :m, :m]
        state = LinkState(
            center=np.swapaxes(pts[..., :m, :ne], -1, -2),
            rotation=rot_e,
            Q=(rot_e * self._inv_l2[..., None, :]) @ np.swapaxes(rot_e, -1, -2),
            jac=jac[..., :ne, :m, :],
            vel=np.swapaxes(s[..., 0, :m, :ne], -1, -2),
            dvel_dq=np.swapaxes(dcols[..., :m, :ne], -1, -3),
            z=z,
            o=o,
        )
        return state, ee

    def link_state(self, q: np.ndarray, qd: np.ndarray) -> LinkState:
        """Ellipsoid coordinates and their derivatives at configurations ``q``, ``qd`` (..., n)."""
        state, _ = self._kinematics(q, _like(qd, q))
        return state  # type: ignore[return-value]

    def kinematics(self, q: np.ndarray, qd: np.ndarray) -> tuple[LinkState, EndEffector]:
        """:meth:`link_state` and :meth:`end_effector` from one forward-kinematics pass."""
        state, ee = self._kinematics(q, _like(qd, q))
        return state, ee  # type: ignore[return-value]

    def jacobian_at(self, state: LinkState, x: np.ndarray) -> np.ndarray:
        """Position Jacobians at world points x (..., N_e, m) fixed to each ellipsoid's link.

        Used by the envelope-theorem gradient of d² (the tangent point x_t moves with the link).
        Returns (..., N_e, m, n).
        """
        m = self.task_dim
        if m == 2:  # lift planar points into the plane of the links (z = the origin's height)
            x = np.concatenate([x, np.zeros((*x.shape[:-1], 1))], axis=-1)
        cols = jacobian_columns(
            state.z[..., None, :, :], state.o[..., None, :, :], self._ell_moves, x
        )
        return np.swapaxes(cols[..., :m], -1, -2)

    def end_effector(self, q: np.ndarray) -> EndEffector:
        """End-effector position, frame and the Jacobians of (4.23)–(4.36)."""
        return self._kinematics(q, None)[1]


def _like(qd: np.ndarray, q: np.ndarray) -> np.ndarray:
    """q̇ as float, broadcast to the shape of q when it differs."""
    qd = np.asarray(qd, dtype=float)
    return qd if qd.shape == np.shape(q) else np.broadcast_to(qd, np.shape(q))


def load_robot(name_or_path: str | Path) -> Robot:
    """Load ``robots/<name>.toml`` (or a spec file path) and its URDF.

    Raises:
        SpecError: a missing, unreadable or non-UTF-8 file, a missing key, a wrong type, a
            non-finite or non-positive value, URDF joint limits with lower ≥ upper or a
            non-positive velocity, a zero joint axis; the message names the file and the key.
    """
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = ROBOTS_DIR / f"{name_or_path}.toml"
        if not path.exists():
            known = ", ".join(sorted(p.stem for p in ROBOTS_DIR.glob("*.toml")))
            raise SpecError(f"unknown robot {str(name_or_path)!r}; known robots: {known}")
    data = read_toml(path, "robot spec")
    check_spec_keys(path, data, "", SPEC_KEYS[""])

    def get(
        key: str, kind: type | tuple[type, ...], table: dict = data, prefix: str = ""
    ) -> Any:  # a value of type ``kind`` (checked here)
        if key not in table:
            raise SpecError(f"{path}: missing key {prefix}{key}")
        value = table[key]
        if not isinstance(value, kind) or isinstance(value, bool):
            raise SpecError(f"{path}: {prefix}{key} has the wrong type ({type(value).__name__})")
        return value

    name = str(get("name", str))
    try:  # a path relative to the spec, or package://example-robot-data/... (ellipsafe[robots])
        urdf_path = urdf_packages.resolve(str(get("urdf", str)), path.parent)
    except SpecError as exc:
        raise SpecError(f"{path}: urdf: {exc}") from None
    if not urdf_path.exists():
        raise SpecError(f"{path}: urdf: no such file {urdf_path}")
    check_urdf_xml(urdf_path)
    hold_table = data.get("hold", {})
    if not isinstance(hold_table, dict) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in hold_table.values()
    ):
        raise SpecError(f"{path}: hold must be a table of joint = value (numbers)")
    with np.errstate(invalid="ignore", divide="ignore"):  # a zero axis is reported below
        try:
            chain = Chain.from_urdf(urdf_path, {str(k): float(v) for k, v in hold_table.items()})
        except SpecError as exc:
            raise SpecError(f"{path}: {exc}") from None
    check_chain(urdf_path, chain)
    task_dim = int(get("task_dim", int))
    if task_dim not in (2, 3):
        raise SpecError(f"{path}: task_dim must be 2 or 3, got {task_dim}")
    try:
        ee_link = chain.link_index(str(get("ee_link", str)))
    except SpecError as exc:
        if str(exc).startswith(str(path)):
            raise
        raise SpecError(f"{path}: ee_link: {exc}") from None
    limits = get("limits", dict)
    check_spec_keys(path, limits, "limits.", SPEC_KEYS["limits."])
    acc = number_list(path, "limits.acceleration", limits.get("acceleration"), chain.n)
    if np.any(acc <= 0):
        raise SpecError(f"{path}: limits.acceleration must be positive")
    ells = get("ellipsoids", list)
    if not ells:
        raise SpecError(f"{path}: ellipsoids must list at least one ellipsoid coordinate")
    links, origins, radii, masses, rpys = [], [], [], [], []
    for k, ell in enumerate(ells):
        pre = f"ellipsoids[{k}]."
        if not isinstance(ell, dict):
            raise SpecError(f"{path}: ellipsoids[{k}] must be a table")
        check_spec_keys(path, ell, pre, SPEC_KEYS["ellipsoids[]."])
        try:
            links.append(chain.link_index(str(get("link", str, ell, pre))))
        except SpecError as exc:
            raise SpecError(f"{path}: {pre}link: {exc}") from None
        origins.append(number_list(path, pre + "origin", ell.get("origin"), 3))
        r = number_list(path, pre + "radii", ell.get("radii"), task_dim)
        if np.any(r <= 0):
            raise SpecError(f"{path}: {pre}radii must be positive, got {r.tolist()}")
        with np.errstate(over="ignore", divide="ignore"):
            inv_l2 = 1.0 / r**2
        if not np.all(np.isfinite(inv_l2) & (inv_l2 > 0)):
            raise SpecError(f"{path}: {pre}radii out of range (1/r² must be finite and non-zero)")
        radii.append(r)
        rpy = number_list(path, pre + "rpy", ell.get("rpy", [0.0, 0.0, 0.0]), 3)
        if task_dim == 2 and np.any(rpy[:2] != 0.0):
            raise SpecError(f"{path}: {pre}rpy: a planar robot's ellipsoid turns about z only")
        rpys.append(rpy)
        mass = get("mass", (int, float), ell, pre)
        if not (np.isfinite(mass) and 0 < mass <= SPEC_MAX_MAGNITUDE):
            raise SpecError(f"{path}: {pre}mass must be within (0, {SPEC_MAX_MAGNITUDE:g}]")
        masses.append(float(mass))
    return Robot(
        name=name,
        urdf_path=urdf_path,
        chain=chain,
        task_dim=task_dim,
        acc_limit=acc,
        ee_link=ee_link,
        ell_link=np.array(links, dtype=int),
        ell_origin=np.array(origins),
        ell_radii=np.array(radii),
        mass=np.array(masses),
        ell_rpy=np.array(rpys) if np.any(np.array(rpys) != 0.0) else None,
    )
