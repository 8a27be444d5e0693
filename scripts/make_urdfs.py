"""Write robots/two_link.urdf and robots/itri_7dof.urdf from the dissertation's DH tables.

Standard DH (Tables 2.2 and 2.4): frame_i = frame_{i-1} · Rz(θ_i) · Tz(d_i) · Tx(a_i) · Rx(α_i).
A URDF joint rotates *after* its origin transform, so each DH row becomes two URDF joints:
the revolute ``joint{i}`` (parent ``link{i-1}``, identity origin, axis z) whose child
``link{i}_rz`` is frame_{i-1}·Rz(θ_i), and the fixed ``link{i}_dh`` with origin
Tz(d_i)·Tx(a_i)·Rx(α_i) whose child ``link{i}`` is DH frame i exactly. ``ee_link`` is DH frame N.

Run: ``python scripts/make_urdfs.py`` (the outputs are committed; rerun only to change them).
"""

from __future__ import annotations

import math
from pathlib import Path

ROBOTS = Path(__file__).resolve().parent.parent / "robots"

# (a, alpha, d, lower, upper, velocity, effort) per joint.
TWO_LINK = {
    "name": "two_link",
    "rows": [
        (0.320, 0.0, 0.0, -math.pi, math.pi, 1.2),
        (0.215, 0.0, 0.0, -math.pi, math.pi, 1.28),
    ],
    "radius": 0.025,
    "color": "0.85 0.55 0.15 1",
}
ITRI = {
    "name": "itri_7dof",
    "rows": [
        (0.0, -math.pi / 2, 0.0, -math.pi / 2, math.pi / 2, 1.0),
        (0.0, math.pi / 2, 0.0, -1.0, 1.0, 1.0),
        (0.04, -math.pi / 2, 0.33, -1.8, 1.8, 1.0),
        (-0.04, math.pi / 2, 0.0, -3.0, 3.0, 1.0),
        (0.0, -math.pi / 2, 0.29, -3.0, 3.0, 1.0),
        (0.0, math.pi / 2, 0.0, -math.pi / 2, math.pi / 2, 1.0),
        (0.0, 0.0, 0.16, -1.2, 1.2, 1.0),
    ],
    "radius": 0.04,
    "color": "0.75 0.78 0.82 1",
}


def _f(x: float) -> str:
    return f"{x:.12g}"


def _cylinder(name: str, length: float, radius: float, xyz: str, rpy: str, mat: str) -> str:
    return (
        f'    <visual name="{name}">\n'
        f'      <origin xyz="{xyz}" rpy="{rpy}"/>\n'
        f'      <geometry><cylinder radius="{_f(radius)}" length="{_f(length)}"/></geometry>\n'
        f'      <material name="{mat}"/>\n'
        f"    </visual>\n"
    )


def build(spec: dict) -> str:
    name, rows, r = spec["name"], spec["rows"], spec["radius"]
    out = [
        '<?xml version="1.0"?>\n',
        f'<robot name="{name}">\n',
        f'  <material name="body"><color rgba="{spec["color"]}"/></material>\n',
        '  <material name="joint"><color rgba="0.2 0.35 0.8 1"/></material>\n',
        '  <link name="base_link">\n',
        '    <visual name="base">\n'
        f'      <origin xyz="0 0 {_f(-0.03)}" rpy="0 0 0"/>\n'
        f'      <geometry><box size="{_f(4 * r)} {_f(4 * r)} 0.04"/></geometry>\n'
        '      <material name="joint"/>\n'
        "    </visual>\n",
        "  </link>\n",
    ]
    parent = "base_link"
    for i, (a, alpha, d, lo, hi, vel) in enumerate(rows, start=1):
        rz = f"link{i}_rz"
        # Motor of joint i: a short cylinder along the joint axis (z of frame i-1).
        vis = _cylinder(f"joint{i}_motor", 2.6 * r, 1.15 * r, "0 0 0", "0 0 0", "joint")
        if abs(d) > 1e-12:  # body along z from 0 to d
            vis += _cylinder(f"link{i}_d", abs(d), r, f"0 0 {_f(d / 2)}", "0 0 0", "body")
        if abs(a) > 1e-12:  # body along x from 0 to a, at height d
            vis += _cylinder(
                f"link{i}_a", abs(a), r, f"{_f(a / 2)} 0 {_f(d)}", f"0 {_f(math.pi / 2)} 0", "body"
            )
        out.append(f'  <link name="{rz}">\n{vis}  </link>\n')
        out.append(
            f'  <joint name="joint{i}" type="revolute">\n'
            f'    <parent link="{parent}"/>\n    <child link="{rz}"/>\n'
            '    <origin xyz="0 0 0" rpy="0 0 0"/>\n    <axis xyz="0 0 1"/>\n'
            f'    <limit lower="{_f(lo)}" upper="{_f(hi)}" velocity="{_f(vel)}" effort="100"/>\n'
            "  </joint>\n"
        )
        out.append(f'  <link name="link{i}"/>\n')
        out.append(
            f'  <joint name="link{i}_dh" type="fixed">\n'
            f'    <parent link="{rz}"/>\n    <child link="link{i}"/>\n'
            f'    <origin xyz="{_f(a)} 0 {_f(d)}" rpy="{_f(alpha)} 0 0"/>\n'
            "  </joint>\n"
        )
        parent = f"link{i}"
    out.append('  <link name="ee_link"/>\n')
    out.append(
        '  <joint name="ee_fixed" type="fixed">\n'
        f'    <parent link="{parent}"/>\n    <child link="ee_link"/>\n'
        '    <origin xyz="0 0 0" rpy="0 0 0"/>\n'
        "  </joint>\n"
    )
    out.append("</robot>\n")
    return "".join(out)


def main() -> None:
    for spec in (TWO_LINK, ITRI):
        (ROBOTS / f"{spec['name']}.urdf").write_text(build(spec))


if __name__ == "__main__":
    main()
