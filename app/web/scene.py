"""The 3-D scene of the browser demo: created once per scenario, then only moved and recoloured.

Every node of one scenario lives under a root of its own, ``/<scenario>_<k>`` (``k`` counts the
scenarios loaded), and a scenario switch removes that root and builds the next one under a new
name. Reusing names would leave the browser with stale nodes: viser coalesces a pending
"remove" with a later "add" of the same name (they share one slot of its message buffer), so a
page that stays open keeps the old node and its old pose, and a property equal to the server's
default (an identity orientation) is never sent again -- the two-link robot then showed a link
folded back and the agents kept the 3-D scenario's orientation.

Nodes under the root (names are the public handle of the browser test):

* ``robot`` — the planning robot from its URDF (``ViserUrdf``); ``master`` — a master robot at
  its base pose, in another colour (robot–robot scenarios);
* ``ellipsoids/link<j>`` — the unit ellipsoid of every link's ellipsoid coordinate, translucent,
  with the contour shells r_e² = 2 and 4 of Fig. 3.2 as children (``…/r2``, ``…/r4``);
* ``agents/<i>`` — the agent ellipsoids, coloured from green to red as their SI term nears S_a;
* ``handles/<group>`` — transform controls grabbing a group (a hand, an arm, the master's
  end-effector target);
* ``markers/start``, ``markers/goal`` (labelled Start and Goal), ``plan`` (the planned horizon of
  the end-effector), ``trace`` (its recent path) and ``measured`` (the sensor's noisy centres).

Planar scenarios lie on the XY plane (flat ellipsoids, a small third radius) under a top view.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import viser

from app.web.scene_nodes import (
    GRID_SIZE,
    GROUPS,
    MEASURED_COLOR,
    PLAN_COLOR,
    TRACE_COLOR,
    TRACE_POINTS,
    DragHandler,
    SceneNodes,
    urdf_cfg,
)
from app.web.shapes import ellipsoid_axes, level_color, lift, polyline, wxyz


@dataclass
class Frame:
    """What one drawing frame shows (copied from the simulation under its lock).

    Attributes:
        q: joints of the planning robot, (n,).
        link_centers: link ellipsoid origins, (N_e, m).
        link_rotations: their axes, (N_e, m, m).
        agent_centers: (N_o, m).
        agent_matrices: P_i, (N_o, m, m).
        agent_level: SI term of each agent relative to S_a, 0 (safe) … 1 (at S_a), (N_o,).
        plan_ee: planned end-effector positions over the horizon, (N + 1, m), or None.
        trace: recent end-effector positions, (K, m).
        master_q: joints of the master robot, or None.
        anchors: handle pose (position (m,), rotation (m, m)) of every group not being dragged.
        measured: the last noisy measurement of the agent centres, (N_o, m), or None (exact
            sensing, or a master robot, whose joints are measured).
        set_centers, set_matrices: the prediction set's grown ellipsoids at the end of the
            steps the plan executes (what the robot guards against), or None (point
            prediction).
    """

    q: np.ndarray
    link_centers: np.ndarray
    link_rotations: np.ndarray
    agent_centers: np.ndarray
    agent_matrices: np.ndarray
    agent_level: np.ndarray
    plan_ee: np.ndarray | None
    trace: np.ndarray
    master_q: np.ndarray | None = None
    anchors: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    measured: np.ndarray | None = None
    set_centers: np.ndarray | None = None
    set_matrices: np.ndarray | None = None


class SceneView(SceneNodes):
    """Every node of one scenario, moved to each drawing frame.

    Args:
        server: the viser server.
        scenario: the loaded scenario (robot, start and goal, agents).
        agents: the (interactive) agent model: ``groups``, ``kind``, ``dim``, ``radii``, the master.
        on_drag: called from viser's thread pool when a handle is moved.
        root: name of the frame every node of this scenario lives under (a name not used before
            in this server: see the module docstring).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        scenario: Any,
        agents: Any,
        on_drag: DragHandler,
        root: str = "/scene",
    ):
        self.server = server
        self.root = root
        self.robot = scenario.robot
        self.m = int(self.robot.task_dim)
        self.planar = self.m == 2
        self.agents = agents
        self._nodes: list[Any] = []
        self._dragging: set[str] = set()
        self._agent_colors: list[tuple[int, int, int] | None] = []
        self.show_ellipsoids = True
        self.show_contours = True
        scene = server.scene
        self.root_frame = self._add(scene.add_frame(root, show_axes=False))
        self._add(
            scene.add_grid(
                self.n("grid"),
                GRID_SIZE,
                GRID_SIZE,
                plane="xy",
                cell_size=0.1,
                section_size=0.5,
            )
        )
        for group in GROUPS:
            self._add(scene.add_frame(self.n(group), show_axes=False))
        self._build_robots(scenario)
        self._build_link_ellipsoids()
        self._build_agents()
        self._build_handles(on_drag)
        self._build_markers(scenario)

    def _build_markers(self, scenario: Any) -> None:
        scene = self.server.scene
        start = lift(self.robot.end_effector(np.asarray(scenario.q_start)).pos)
        goal = lift(np.asarray(scenario.goal_pos))
        for name, pos, color, text in (
            ("start", start, (220, 40, 40), "Start"),
            ("goal", goal, (40, 170, 60), "Goal"),
        ):
            self._add(
                scene.add_icosphere(
                    f"{self.root}/markers/{name}",
                    radius=0.012,
                    color=color,
                    position=pos,
                    cast_shadow=False,
                )
            )
            self._add(
                scene.add_label(
                    f"{self.root}/markers/{name}/label",
                    text,
                    position=(0.0, 0.0, 0.02),
                    font_screen_scale=0.9,
                )
            )
        n_plan = int(scenario.N) + 1
        self.plan = self._add(
            scene.add_line_segments(
                self.n("plan"),
                polyline(np.repeat(start[None], n_plan, 0), n_plan),
                PLAN_COLOR,
                thickness=4.0,
                thickness_units="screen",
            )
        )
        self.trace = self._add(
            scene.add_line_segments(
                self.n("trace"),
                polyline(start[None], TRACE_POINTS),
                TRACE_COLOR,
                thickness=2.0,
                thickness_units="screen",
            )
        )
        self._n_plan = n_plan
        n_o = max(int(self.agents.n_agents), 1)
        self.measured = self._add(
            scene.add_point_cloud(
                self.n("measured"),
                np.zeros((n_o, 3)),
                MEASURED_COLOR,
                point_size=0.012,
                point_shape="circle",
                visible=False,
            )
        )

    # -- camera -------------------------------------------------------------------------------

    def camera_pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, look-at, up) of the initial camera: a top view for planar scenarios."""
        if self.planar:
            look = np.array([0.42, 0.0, 0.0])
            return look + np.array([0.0, 0.0, 1.25]), look, np.array([0.0, 1.0, 0.0])
        look = np.array([0.35, 0.05, 0.15])
        return np.array([1.45, -1.05, 0.95]), look, np.array([0.0, 0.0, 1.0])

    # -- per frame ----------------------------------------------------------------------------

    @property
    def dragging(self) -> set[str]:
        """Handles held by a pointer in some browser right now."""
        return set(self._dragging)

    def set_ellipsoids_visible(self, visible: bool) -> None:
        self.show_ellipsoids = bool(visible)
        for frame in self.link_frames:
            frame.visible = self.show_ellipsoids

    def set_contours_visible(self, visible: bool) -> None:
        self.show_contours = bool(visible)
        for node in self.contours:
            node.visible = self.show_contours

    def update(self, frame: Frame) -> None:
        """Move every node to ``frame`` (call inside ``server.atomic()``)."""
        self.urdf.update_cfg(urdf_cfg(self.robot.chain, frame.q, self._order))
        if self.master_urdf is not None and frame.master_q is not None:
            master = self.agents.robot
            self.master_urdf.update_cfg(urdf_cfg(master.chain, frame.master_q, self._master_order))
        link_q = wxyz(frame.link_rotations)
        link_p = lift(frame.link_centers)
        for j, node in enumerate(self.link_frames):
            node.position = link_p[j]
            node.wxyz = link_q[j]
        _, axes = ellipsoid_axes(frame.agent_matrices)
        agent_q = wxyz(axes)
        agent_p = lift(frame.agent_centers)
        for i, node in enumerate(self.agent_frames):
            node.position = agent_p[i]
            node.wxyz = agent_q[i]
            color = level_color(float(frame.agent_level[i]))
            if color != self._agent_colors[i]:
                self.agent_spheres[i].color = color
                self._agent_colors[i] = color
        self._update_sets(frame)
        dragging = self.dragging
        for name, handle in self.handles.items():
            if name in dragging or name not in frame.anchors:
                continue  # the pointer owns it
            pos, rot = frame.anchors[name]
            _repair_pose(handle)
            handle.position = lift(pos)
            handle.wxyz = wxyz(rot)
        if frame.plan_ee is not None:
            self.plan.points = polyline(lift(frame.plan_ee), self._n_plan)
        self.trace.points = polyline(lift(frame.trace), TRACE_POINTS)
        if frame.measured is None or not len(frame.measured):
            self.measured.visible = False
        else:
            self.measured.points = lift(frame.measured).astype(np.float32)
            self.measured.visible = True

    def _update_sets(self, frame: Frame) -> None:
        """Show the grown ellipsoids of the prediction set faintly, or hide them."""
        if frame.set_centers is None or frame.set_matrices is None:
            if self._sets_shown:
                for node in self.set_frames:
                    node.visible = False
                self._sets_shown = False
            return
        radii, axes = ellipsoid_axes(frame.set_matrices)
        quat = wxyz(axes)
        pos = lift(frame.set_centers)
        for i, node in enumerate(self.set_frames):
            node.position = pos[i]
            node.wxyz = quat[i]
            self.set_spheres[i].scale = self._radii3(radii[i])
            if not self._sets_shown:
                node.visible = True
        self._sets_shown = True

    def remove(self) -> None:
        """Remove every node of this scenario (its root: viser removes the descendants too)."""
        self.root_frame.remove()
        self._nodes.clear()


def _repair_pose(handle: Any) -> None:
    """Reset a handle pose a browser sent with the wrong length.

    viser 1.1 stores a transform-control update of any length (with only a warning); its pose
    setters then fail on every later assignment. The stored vectors are put back to a valid
    shape so the next assignment goes through.
    """
    impl = handle._impl
    if np.shape(impl.position) != (3,):
        impl.position = np.zeros(3)
    if np.shape(impl.wxyz) != (4,):
        impl.wxyz = np.array([1.0, 0.0, 0.0, 0.0])
