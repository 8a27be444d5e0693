"""A fitted robot as a spec: the fields of ``Robot.from_urdf`` (:mod:`planner.model.robot`) and
the TOML that ``ellipsafe fit-robot`` writes, with their default end-effector link and
acceleration limits (the fit itself is :mod:`planner.model.fit`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from planner.exceptions import SpecError
from planner.model import urdf_packages
from planner.model.fit import DECIMALS, FitResult, fit_robot
from planner.model.kinematics import Chain, matrix_rpy

#: how a spec written without explicit accelerations states its rule
ACC_RULE_DOC = "{k:g}/s x the URDF velocity limits (not in the URDF; fit-robot's default rule)"
ACC_PER_VELOCITY = 10.0  # 1/s: the default acceleration limits, this times the velocity limits


def _rounded(values: np.ndarray) -> list[float]:
    """The values a spec holds: rounded to DECIMALS (the fit's own values already are)."""
    return [round(float(v), DECIMALS) + 0.0 for v in values]


def _fmt(values: np.ndarray) -> str:
    """Exactly the rounded values that were checked (repr of the rounded float)."""
    return "[" + ", ".join(repr(v) for v in _rounded(values)) + "]"


def _mass(value: float) -> float:  # as the spec writes it
    return float(f"{value:.4g}")


def default_acceleration(chain: Chain) -> np.ndarray:
    """ACC_PER_VELOCITY × the URDF velocity limits (1 rad/s where a URDF gives none)."""
    return ACC_PER_VELOCITY * np.where(np.isfinite(chain.velocity), chain.velocity, 1.0)


def robot_fields(
    urdf: str | Path,
    *,
    name: str | None = None,
    ee_link: str | None = None,
    acceleration: np.ndarray | None = None,
    hold: dict[str, float] | None = None,
    groups: list[list[str]] | None = None,
    include_base: bool = False,
    use_visual: bool = False,
) -> dict[str, Any]:
    """The fields of the :class:`~planner.model.robot.Robot` (``Robot.from_urdf``) that
    ``ellipsafe fit-robot`` writes as a spec: the same fit and rounding, without the file.

    Args:
        urdf: the URDF (a path or ``package://example-robot-data/...``).
        name, ee_link, acceleration: default the URDF's stem, :func:`default_ee_link` and
            :func:`default_acceleration`.
        hold, groups, include_base, use_visual: as for :func:`fit_robot`.

    Raises:
        SpecError: as :func:`fit_robot`; an unknown ``ee_link``; a wrong ``acceleration``.
    """
    fit = fit_robot(urdf, hold=hold, groups=groups, include_base=include_base,
                    use_visual=use_visual)  # fmt: skip
    chain = fit.chain
    ee = chain.link_index(ee_link or default_ee_link(chain))
    acc = default_acceleration(chain) if acceleration is None else np.asarray(acceleration, float)
    if acc.shape != (chain.n,) or not np.all(acc > 0):
        raise SpecError(f"acceleration: {chain.n} positive values expected, got {acc.tolist()}")
    rpy = np.array([_rounded(matrix_rpy(f.ellipsoid.rotation)) for f in fit.links])
    path = urdf_packages.resolve(str(urdf))
    return {
        "name": name or path.stem,
        "urdf_path": path,
        "chain": chain,
        "task_dim": 3,
        "acc_limit": np.array(_rounded(acc)),
        "ee_link": ee,
        "ell_link": np.array([chain.link_index(f.link) for f in fit.links], dtype=int),
        "ell_origin": np.array([_rounded(f.ellipsoid.center) for f in fit.links]),
        "ell_radii": np.array([_rounded(f.ellipsoid.radii) for f in fit.links]),
        "mass": np.array([_mass(f.mass) for f in fit.links]),
        "ell_rpy": rpy if np.any(rpy != 0.0) else None,
    }


def spec_toml(
    name: str,
    urdf: str,
    fit: FitResult,
    ee_link: str,
    acceleration: np.ndarray,
    acc_rule: str,
) -> str:
    """The robot spec as commented TOML (the format of robots/itri_7dof.toml)."""
    lines = [
        f"# {name}: fitted by `ellipsafe fit-robot` from {urdf}.",
        "# One ellipsoid coordinate per set of rigidly attached links: the minimum-volume",
        "# enclosing ellipsoid of their collision vertices (Khachiyan, planner/model/fit.py), "
        "origin",
        "# and rpy (URDF convention) in the frame of the set's first link. Position and",
        "# velocity limits are read from the URDF; accelerations are not expressible there.",
        f'name = "{name}"',
        f'urdf = "{urdf}"',
        "task_dim = 3",
        f'ee_link = "{ee_link}"',
        "",
    ]
    if fit.hold:
        lines.append(
            "# joints held at a fixed value (not planned; a <mimic> joint follows its own)"
        )
        lines.append("[hold]")
        lines += [f"{jname} = {value:g}" for jname, value in fit.hold.items()]
        lines.append("")
    lines += [
        "[limits]",
        f"acceleration = {_fmt(acceleration)}  # rad/s^2, {acc_rule}",
    ]
    for f in fit.links:
        e = f.ellipsoid
        lines += [
            "",
            f"# {' + '.join(f.members)}: {f.n_points} vertices, volume {e.volume * 1e3:.2f} L;"
            + (" mass from the URDF inertials (kg)" if f.mass_from_urdf else " no inertial: M = 1"),
            "[[ellipsoids]]",
            f'link = "{f.link}"',
            f"origin = {_fmt(e.center)}",
            f"rpy = {_fmt(matrix_rpy(e.rotation))}",
            f"radii = {_fmt(e.radii)}",
            f"mass = {_mass(f.mass):.4g}",
        ]
    return "\n".join(lines) + "\n"


def default_ee_link(chain: Chain) -> str:
    """The link farthest down the chain (most planned joints above it), preferring a name with
    tcp / tool / eef / ee in it."""
    depth = chain.moves.sum(axis=1)
    deepest = [n for n, d in zip(chain.link_names, depth, strict=True) if d == depth.max()]
    for key in ("tcp", "tool", "eef", "ee"):
        for name in deepest:
            if key in name.lower():
                return name
    return deepest[-1]
