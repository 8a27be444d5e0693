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

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import viser
import viser.transforms as vtf
from viser.extras import ViserUrdf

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


def _joint_order(urdf: ViserUrdf, chain: Any) -> np.ndarray:
    """Index map from (planned joints in chain order, then held joints) to the URDF's actuated
    joints (a real arm's gripper fingers are held, not planned: see :func:`_urdf_cfg`)."""
    names = [*chain.joint_names, *(name for name, _ in chain.held)]
    return np.array([names.index(n) for n in urdf.get_actuated_joint_names()], dtype=int)


def _urdf_cfg(chain: Any, q: np.ndarray, order: np.ndarray) -> np.ndarray:
    """The URDF configuration of planned joints ``q`` (held joints at their values)."""
    return np.concatenate([np.asarray(q, float), [v for _, v in chain.held]])[order]


def _load_urdf(robot: Any) -> Any:
    """The robot's URDF with its meshes, ``package://`` references resolved (example-robot-data)."""
    import yourdfpy

    from planner.urdf_packages import filename_handler

    return yourdfpy.URDF.load(
        str(robot.urdf_path), filename_handler=filename_handler(robot.urdf_path)
    )


class SceneView:
    """Every node of one scenario.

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
        # planning robot
        self._add(scene.add_frame(self.n("robot"), show_axes=False))
        self.urdf = ViserUrdf(server, _load_urdf(self.robot), root_node_name=self.n("robot"))
        self._order = _joint_order(self.urdf, self.robot.chain)
        self.urdf.update_cfg(_urdf_cfg(self.robot.chain, scenario.q_start, self._order))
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
        self._build_link_ellipsoids()
        self._build_agents()
        self._build_handles(on_drag)
        self._build_markers(scenario)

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
        self.urdf.update_cfg(_urdf_cfg(self.robot.chain, frame.q, self._order))
        if self.master_urdf is not None and frame.master_q is not None:
            master = self.agents.robot
            self.master_urdf.update_cfg(_urdf_cfg(master.chain, frame.master_q, self._master_order))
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


def node_name(group: str) -> str:
    """A scene-tree-safe name for a group ("left hand" -> "left_hand")."""
    return "".join(c if c.isalnum() else "_" for c in group)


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
