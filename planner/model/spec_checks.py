"""The checks of a robot spec (``robots/<name>.toml``) and of its URDF, for
:func:`~planner.model.robot.load_robot`: number lists, the spec's keys, the URDF's XML and the
joint limits and geometry of its parsed chain. Each raises one SpecError naming the file and the
key or joint."""

from __future__ import annotations

from pathlib import Path
from xml.etree import ElementTree

import numpy as np

from planner.exceptions import SpecError
from planner.model.kinematics import Chain


def number_list(path: Path, key: str, value: object, length: int | None = None) -> np.ndarray:
    """``value`` as an array: a list of finite numbers within ±SPEC_MAX_MAGNITUDE (``length`` of
    them when given)."""
    if not isinstance(value, list) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in value
    ):
        raise SpecError(f"{path}: {key} must be a list of numbers, got {value!r}")
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise SpecError(f"{path}: {key} must be finite, got {value!r}")
    if np.any(np.abs(arr) > SPEC_MAX_MAGNITUDE):
        raise SpecError(f"{path}: {key} entries must be within ±{SPEC_MAX_MAGNITUDE:g}")
    if length is not None and len(arr) != length:
        raise SpecError(f"{path}: {key} must have {length} entries, got {len(arr)}")
    return arr


def check_urdf_xml(urdf_path: Path) -> None:
    """Well-formed XML, and a complete <limit> on every revolute joint.

    Checked before :meth:`Chain.from_urdf` (whose parser logs its own errors to stderr and reads a
    missing <limit> or velocity="0" as "unbounded"; the URDF spec requires both for revolute
    joints).
    """
    try:
        root = ElementTree.parse(urdf_path).getroot()
    except (ElementTree.ParseError, OSError) as exc:
        raise SpecError(f"{urdf_path}: cannot parse URDF ({exc})") from None
    for joint in root.iter("joint"):
        if joint.get("type") != "revolute":
            continue
        name = joint.get("name")
        limit = joint.find("limit")
        if limit is None:
            raise SpecError(
                f"{urdf_path}: joint {name!r} limit: missing (a revolute joint needs one)"
            )
        for key in ("lower", "upper", "velocity"):
            if limit.get(key) is None:
                raise SpecError(f"{urdf_path}: joint {name!r} limit: missing {key}")
        try:
            velocity = float(limit.get("velocity", ""))
        except ValueError:
            raise SpecError(
                f"{urdf_path}: joint {name!r} limit: velocity must be a number"
            ) from None
        if not velocity > 0:
            raise SpecError(f"{urdf_path}: joint {name!r} limit: velocity must be positive")


def check_chain(urdf_path: Path, chain: Chain) -> None:
    """Joint limits and geometry of a parsed URDF: one SpecError naming the joint."""
    if chain.n == 0:
        raise SpecError(f"{urdf_path}: no revolute joint")
    for j, name in enumerate(chain.joint_names):
        lo, hi, vel = chain.lower[j], chain.upper[j], chain.velocity[j]
        if not lo < hi:  # also NaN
            raise SpecError(
                f"{urdf_path}: joint {name!r} limit: lower ({lo:g}) must be below upper ({hi:g})"
            )
        if not vel > 0:  # also NaN
            raise SpecError(f"{urdf_path}: joint {name!r} limit: velocity must be positive")
        if not np.all(np.isfinite(chain.joint_axis[j])):
            raise SpecError(f"{urdf_path}: joint {name!r} axis: must be a non-zero finite vector")
    if not np.all(np.isfinite(chain.joint_offset)) or not np.all(np.isfinite(chain.link_offset)):
        raise SpecError(f"{urdf_path}: origin: every xyz and rpy must be finite")


#: Largest |value| of a list in a robot spec (m, m/s², …): 1e300 overflowed the safety index.
SPEC_MAX_MAGNITUDE = 1e4
#: The keys a robot spec may have, per table (a misspelt key is an error, not ignored).
SPEC_KEYS = {
    "": {"name", "urdf", "task_dim", "ee_link", "limits", "ellipsoids", "hold"},
    "limits.": {"acceleration"},
    "ellipsoids[].": {"link", "origin", "radii", "mass", "rpy"},
}


def check_spec_keys(path: Path, table: dict, prefix: str, allowed: set[str]) -> None:
    """No key of ``table`` outside ``allowed`` (the first unknown one is named)."""
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise SpecError(
            f"{path}: {prefix}{unknown[0]}: unknown key (expected one of: "
            f"{', '.join(sorted(allowed))})"
        )
