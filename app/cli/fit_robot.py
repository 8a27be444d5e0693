"""``ellipsafe fit-robot URDF --out robots/NAME.toml``: a robot spec with fitted ellipsoids.

The numerics are in :mod:`planner.model.fit` and the spec's text in :mod:`planner.model.fit_spec`;
this module reads the arguments, writes the spec, loads it back as the planner would (so a spec
that cannot be used is never left looking valid) and prints one line per ellipsoid coordinate.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

import planner
from planner.exceptions import EllipsafeError, SpecError
from planner.model import urdf_packages

#: default acceleration limit per joint: this many times its URDF velocity limit (1/s), for the
#: help text without importing the fit (planner.model.fit_spec.ACC_PER_VELOCITY, checked equal in
#: tests/integration/test_real_arms.py)
ACC_PER_VELOCITY = 10.0


def _hold(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        if not sep or not name:
            raise ValueError
        return name.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected JOINT=VALUE, got {text!r}") from None


def _group(text: str) -> list[str]:
    links = [s.strip() for s in text.split(",") if s.strip()]
    if not links:
        raise argparse.ArgumentTypeError(f"expected LINK[,LINK...], got {text!r}")
    return links


def _numbers(text: str) -> list[float]:
    try:
        values = [float(s) for s in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected numbers separated by commas: {text!r}"
        ) from None
    if not all(np.isfinite(v) and v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive numbers: {text!r}")
    return values


def _positive(text: str) -> float:
    return _numbers(text)[0]


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``fit-robot`` sub-command to the ``ellipsafe`` parser."""
    p = sub.add_parser(
        "fit-robot",
        help="fit one ellipsoid coordinate per link (group) of a URDF and write a robot spec",
    )
    p.add_argument(
        "urdf",
        help="URDF file, or package://example-robot-data/robots/... "
        "(pip install 'ellipsafe[robots]')",
    )
    p.add_argument("--out", required=True, help="spec file to write, e.g. robots/ur10.toml")
    p.add_argument("--name", help="robot name (default: the file name of --out)")
    p.add_argument(
        "--ee-link", help="end-effector link (default: the deepest, e.g. a tcp/tool link)"
    )
    p.add_argument(
        "--hold", type=_hold, action="append", default=[], metavar="JOINT=VALUE",
        help="hold a joint at a value instead of planning it (prismatic joints: 0 by default)",
    )  # fmt: skip
    p.add_argument(
        "--group", type=_group, action="append", metavar="LINK,LINK,...",
        help="one ellipsoid enclosing these rigidly attached links (repeat; default: every set "
        "of rigidly attached links that a joint moves)",
    )  # fmt: skip
    p.add_argument(
        "--include-base", action="store_true", help="also fit the links fixed to the base"
    )
    p.add_argument("--visual", action="store_true", help="enclose the visual geometry instead")
    p.add_argument(
        "--acceleration", type=_numbers, metavar="A1,A2,...",
        help=f"acceleration limits (rad/s²; default {ACC_PER_VELOCITY:g}/s × the velocity limits)",
    )  # fmt: skip
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    p.set_defaults(func=cmd_fit_robot)


def _urdf_reference(urdf: str, out: Path) -> str:
    """How the spec names its URDF: a package:// URI as given (or for a file inside an installed
    package), otherwise the path relative to the spec's folder."""
    if urdf.startswith("package://"):
        return urdf
    path = Path(urdf).resolve()
    try:
        root = urdf_packages.package_dir("example-robot-data").resolve()
        return "package://example-robot-data/" + str(path.relative_to(root))
    except (SpecError, ValueError):
        return os.path.relpath(path, out.resolve().parent)


def cmd_fit_robot(args: argparse.Namespace) -> int:
    """Fit the URDF's links, write the spec (checked by loading it) and print the fit."""
    from planner.model.fit import fit_robot
    from planner.model.fit_spec import ACC_PER_VELOCITY as fit_acc_per_velocity
    from planner.model.fit_spec import (
        ACC_RULE_DOC,
        default_acceleration,
        default_ee_link,
        spec_toml,
    )

    out = Path(args.out)
    if out.suffix != ".toml":
        raise EllipsafeError(f"--out {out}: the spec must be a .toml file")
    if out.exists() and not args.force:
        raise EllipsafeError(f"--out {out}: exists already (--force overwrites it)")
    if not out.parent.is_dir():
        raise EllipsafeError(f"--out {out}: no such folder {out.parent}")
    urdf_ref = _urdf_reference(args.urdf, out)
    fit = fit_robot(
        args.urdf, hold=dict(args.hold), groups=args.group, include_base=args.include_base,
        use_visual=args.visual,
    )  # fmt: skip
    chain = fit.chain
    ee_link = args.ee_link or default_ee_link(chain)
    chain.link_index(ee_link)  # an unknown link fails here, with the list of links
    if args.acceleration is not None:
        if len(args.acceleration) != chain.n:
            raise EllipsafeError(
                f"--acceleration: {chain.n} values expected (joints {', '.join(chain.joint_names)})"
            )
        acc, rule = np.array(args.acceleration), "given to fit-robot"
    else:
        acc, rule = default_acceleration(chain), ACC_RULE_DOC.format(k=fit_acc_per_velocity)
    name = args.name or out.stem
    text = spec_toml(name, urdf_ref, fit, ee_link, acc, rule)
    tmp = out.with_name(f".{out.stem}.fit-robot.toml")  # checked before it replaces --out
    tmp.write_text(text, encoding="utf-8")
    try:
        planner.load_robot(tmp)
    except SpecError:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(out)
    print(f"{name}: {chain.n} planned joints ({', '.join(chain.joint_names)}), ee_link {ee_link}")
    for f in fit.links:
        e = f.ellipsoid
        worst = float(e.level(f.points).max())
        print(
            f"  {f.link:<22} radii {np.array2string(e.radii, precision=3)} m, "
            f"{f.n_points:5d} vertices (max level {worst:.5f} ≤ 1), M = {f.mass:.4g}"
        )
    print(f"→ {out}")
    return 0
