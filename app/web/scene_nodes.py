"""The nodes of one scenario's scene, created once (:class:`SceneNodes`; the names are listed in
:mod:`app.web.scene`): the robots from their URDFs, the link ellipsoids with their contours, the
agents, the handles that drag them, the markers, the planned and past end-effector paths."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import viser
import yourdfpy
from viser.extras import ViserUrdf

from app.web.shapes import contour_rings, ellipse_loop, level_color, lift, node_name, wxyz
from planner.model.urdf_packages import filename_handler

FLAT = 0.004  # m: third radius of a planar ellipsoid
ELL_COLOR = (40, 170, 60)  # unit ellipsoid r_e² = 1 (green in Fig. 3.2)
R2_COLOR = (150, 95, 40)  # r_e² = 2 (brown)
R4_COLOR = (210, 40, 40)  # r_e² = 4 (red)
MASTER_COLOR = (0.55, 0.35, 0.85)  # the master robot: purple
PLAN_COLOR = (230, 120, 0)
TRACE_COLOR = (90, 90, 90)
MEASURED_COLOR = (20, 90, 230)  # the sensor's noisy agent centres (noise on)
TRACE_POINTS = 300  # about 3 s of control steps
GROUPS = ("ellipsoids", "agents", "handles", "markers")  # parent frames of the node sets
SET_COLOR = (70, 130, 230)  # the prediction set's grown ellipsoids
GRID_SIZE = 8.0  # m: the ground grid reaches past the panels at any zoom a visitor starts from

DragHandler = Callable[[str, str, np.ndarray, np.ndarray], None]
"""(group, phase "start" | "update" | "end", position (3,), wxyz (4,)) -> None."""


def _joint_order(urdf: ViserUrdf, chain: Any) -> np.ndarray:
    """Index map from (planned joints in chain order, then held joints) to the URDF's actuated
    joints (a real arm's gripper fingers are held, not planned: see :func:`urdf_cfg`)."""
    names = [*chain.joint_names, *(name for name, _ in chain.held)]
    return np.array([names.index(n) for n in urdf.get_actuated_joint_names()], dtype=int)


def urdf_cfg(chain: Any, q: np.ndarray, order: np.ndarray) -> np.ndarray:
    """The URDF configuration of planned joints ``q`` (held joints at their values)."""
    return np.concatenate([np.asarray(q, float), [v for _, v in chain.held]])[order]


def _load_urdf(robot: Any) -> Any:
    """The robot's URDF with its meshes, ``package://`` references resolved (example-robot-data)."""
    return yourdfpy.URDF.load(
        str(robot.urdf_path), filename_handler=filename_handler(robot.urdf_path)
    )


class SceneNodes:
    """The builders of the nodes of one scenario, under ``root`` (called by
    :class:`~app.web.scene.SceneView`, which sets the attributes below)."""

    server: viser.ViserServer
    root: str
    robot: Any
    planar: bool
    agents: Any
    _nodes: list[Any]
    _dragging: set[str]
    _agent_colors: list[tuple[int, int, int] | None]

    # -- construction -------------------------------------------------------------------------

    def n(self, name: str) -> str:
        """The full scene-node name of ``name`` (relative to this scenario's root)."""
        return f"{self.root}/{name}"

    def _add(self, handle: Any) -> Any:
        self._nodes.append(handle)
        return handle

    def _radii3(self, radii: np.ndarray) -> tuple[float, float, float]:
        r = [float(v) for v in radii]
        if self.planar:
            r.append(FLAT)
        return (r[0], r[1], r[2])

    def _build_robots(self, scenario: Any) -> None:
        """The planning robot and, in a robot–robot scenario, the master robot."""
        scene, server, agents = self.server.scene, self.server, self.agents
        self._add(scene.add_frame(self.n("robot"), show_axes=False))
        self.urdf = ViserUrdf(server, _load_urdf(self.robot), root_node_name=self.n("robot"))
        self._order = _joint_order(self.urdf, self.robot.chain)
        self.urdf.update_cfg(urdf_cfg(self.robot.chain, scenario.q_start, self._order))
        # master robot (robot–robot scenarios)
        self.master_urdf: ViserUrdf | None = None
        if agents.kind == "robot":
            master = agents.robot
            self._add(
                scene.add_frame(
                    self.n("master"),
                    show_axes=False,
                    position=lift(agents.base_position),
                    wxyz=wxyz(agents.base_rot),
                )
            )
            self.master_urdf = ViserUrdf(
                server, _load_urdf(master), root_node_name=self.n("master"),
                mesh_color_override=MASTER_COLOR,
            )  # fmt: skip
            self._master_order = _joint_order(self.master_urdf, master.chain)

    def _build_link_ellipsoids(self) -> None:
        scene = self.server.scene
        self.link_frames: list[Any] = []
        self.contours: list[Any] = []
        for j, radii in enumerate(self.robot.ell_radii):
            frame = self._add(scene.add_frame(f"{self.root}/ellipsoids/link{j}", show_axes=False))
            self.link_frames.append(frame)
            self._add(
                scene.add_icosphere(
                    f"{self.root}/ellipsoids/link{j}/unit",
                    radius=1.0,
                    color=ELL_COLOR,
                    subdivisions=3,
                    scale=self._radii3(radii),
                    opacity=0.3,
                    cast_shadow=False,
                    receive_shadow=False,
                )
            )
            for label, r2, color in (("r2", 2.0, R2_COLOR), ("r4", 4.0, R4_COLOR)):
                scale = float(np.sqrt(r2))
                node = scene.add_line_segments(
                    f"{self.root}/ellipsoids/link{j}/{label}",
                    contour_rings(np.asarray(radii) * scale),
                    color,
                    thickness=1.5,
                    thickness_units="screen",
                )
                self.contours.append(self._add(node))
            if self.planar:
                self._add(
                    scene.add_line_segments(
                        f"{self.root}/ellipsoids/link{j}/r1",
                        ellipse_loop(np.asarray(radii)),
                        ELL_COLOR,
                        thickness=2.0,
                        thickness_units="screen",
                    )
                )

    def _build_agents(self) -> None:
        scene = self.server.scene
        self.agent_frames: list[Any] = []
        self.agent_spheres: list[Any] = []
        radii = np.asarray(self.agents.radii, dtype=float)
        opacity = 0.45 if self.agents.kind == "robot" else 0.75
        for i in range(self.agents.n_agents):
            frame = self._add(scene.add_frame(f"{self.root}/agents/{i}", show_axes=False))
            sphere = self._add(
                scene.add_icosphere(
                    f"{self.root}/agents/{i}/body",
                    radius=1.0,
                    color=level_color(0.0),
                    subdivisions=3,
                    scale=self._radii3(np.sort(radii[i])[::-1]),  # eigh order: largest first
                    opacity=opacity,
                    cast_shadow=False,
                    receive_shadow=False,
                )
            )
            self.agent_frames.append(frame)
            self.agent_spheres.append(sphere)
            self._agent_colors.append(None)
        # the prediction set's grown ellipsoids, faint (shown with the set prediction only)
        self.set_frames: list[Any] = []
        self.set_spheres: list[Any] = []
        for i in range(self.agents.n_agents):
            frame = self._add(scene.add_frame(f"{self.root}/agent_sets/{i}", show_axes=False))
            frame.visible = False
            sphere = self._add(
                scene.add_icosphere(
                    f"{self.root}/agent_sets/{i}/body",
                    radius=1.0,
                    color=SET_COLOR,
                    subdivisions=2,
                    opacity=0.15,
                    cast_shadow=False,
                    receive_shadow=False,
                )
            )
            self.set_frames.append(frame)
            self.set_spheres.append(sphere)
        self._sets_shown = False

    def _build_handles(self, on_drag: DragHandler) -> None:
        scene = self.server.scene
        self.handles: dict[str, Any] = {}
        anchors = self.agents.anchors()
        size = 0.12 if self.planar else 0.2
        is_master = self.agents.kind == "robot"
        for name in self.agents.groups:
            pose = anchors[name]
            handle = self._add(
                scene.add_transform_controls(
                    f"{self.root}/handles/{node_name(name)}",
                    scale=size,
                    active_axes=(True, True, not self.planar),
                    disable_rotations=is_master,
                    depth_test=False,
                    position=lift(pose.position),
                    wxyz=wxyz(pose.rotation),
                )
            )
            label = "master end-effector target" if is_master else name
            self._add(
                scene.add_label(
                    f"{self.root}/handles/{node_name(name)}/label",
                    label,
                    position=(0.0, 0.0, 0.03),
                    font_screen_scale=0.8,
                )
            )
            self.handles[name] = handle

            def callback(event: Any, group: str = name) -> None:
                phase = event.phase
                if phase == "start":
                    self._dragging.add(group)
                elif phase == "end":
                    self._dragging.discard(group)
                on_drag(
                    group,
                    phase,
                    np.asarray(event.target.position, dtype=float),
                    np.asarray(event.target.wxyz, dtype=float),
                )

            handle.on_update(callback)
