"""Nothing a browser sends can crash the demo (complements tests/system/test_server.py).

* Through the app's own API (GUI handles, the drag handler, the run buttons) with the loops off:
  non-finite and out-of-range numbers, options that are not in a dropdown, scenario names that are
  paths, drags with NaN / huge / wrongly shaped poses, unknown groups and phases, a storm of
  toggles and scenario switches between steps. The panel refuses, reports, keeps the planner's
  options and the robot within its limits.
* An agent dragged into the moving 3-D robot: the planner falls back (brake or evasive plan)
  within its limits, the status says so, and the run recovers when the agent is taken away (the
  planar case is in tests/system/test_server.py).
* Over a real websocket, with the control and drawing loops running: malformed frames, unknown
  message types and GUI / transform-control messages with nonsense values. The server keeps
  answering, both loops keep running and the robot keeps a finite state within its limits.
"""

from __future__ import annotations

import math
import threading
import time
import urllib.request
from collections.abc import Iterator
from typing import Any

import msgspec
import numpy as np
import pytest
import viser
from websockets.sync.client import ClientConnection, connect

from app.web.labels import NOISE_MODES
from app.web.server import DemoApp
from app.web.shapes import lift
from app.web.status import status_markdown
from planner.scenario.loader import list_scenarios

QUAT_ID = np.array([1.0, 0.0, 0.0, 0.0])
TOL = 1e-9


@pytest.fixture(scope="module")
def app() -> Iterator[DemoApp]:
    demo = DemoApp("two_link_hrc", host="127.0.0.1", port=0, paced=False)
    demo.panel.revert_delay_s = 0.0  # refused numbers go back at once (no typing to wait for)
    demo.panel.settle_s = 0.0
    yield demo
    demo.stop()


@pytest.fixture()
def fresh(app: DemoApp) -> DemoApp:
    app.pause()
    if app.scenario.name != "two_link_hrc":
        app.panel.scenario.value = "two_link_hrc"
    app.panel.noise.value = "off (exact sensing)"
    app.panel.sigma.value = 0.005
    app.panel.alpha.value = "0.05"
    app.panel.candidate.value = "1 (3.14)"
    app.panel.formulation.value = "QPS"
    app.panel.S_a.value = "1"
    app.panel.k_msi.value = "25"
    app.panel.speed.value = 1.0
    app.reset()
    app.errors = 0
    return app


def assert_sane(app: DemoApp) -> None:
    """Every logged step finite and within the joint position / velocity / acceleration limits."""
    sim = app.sim
    robot = sim.robot
    assert np.all(np.isfinite(sim.z))
    for rec in sim.log.steps:
        assert np.all(np.isfinite(rec.q)) and np.all(np.isfinite(rec.qd))
        assert np.all(rec.q >= robot.q_lower - TOL) and np.all(rec.q <= robot.q_upper + TOL)
        assert np.all(np.abs(rec.qd) <= robot.qd_limit + TOL)
        assert np.all(np.abs(rec.qdd) <= robot.acc_limit + TOL)


def options(app: DemoApp) -> tuple:
    cfg = app.sim.config
    return (app.scenario.name, cfg.safety.candidate, cfg.formulation, cfg.safety.S_a,
            cfg.safety.k_msi, app.speed, app.sim.mode, app.sim.sigma, app.sim.alpha)  # fmt: skip


# --------------------------------------------------------------------------------------------
# GUI values
# --------------------------------------------------------------------------------------------

BAD_NUMBERS = [
    *(("S_a", v) for v in (-math.inf, -1.0, 0.0, 0.05, 10.5, 1e308, math.inf)),  # 0.1 … 10
    *(("k_msi", v) for v in (-math.inf, -1.0, 0.0, 0.05, 501.0, 1e308, math.inf)),  # 0.1 … 500
    *(("sigma", v) for v in (-math.inf, -1e-3, 0.051, 1e308, math.inf)),  # 0 … 0.05
    *(("alpha", v) for v in (-1.0, 0.0, 0.0005, 0.51, 1.0, math.inf)),  # 0.001 … 0.5
]


@pytest.mark.parametrize(("key", "value"), BAD_NUMBERS)
def test_numbers_outside_the_range_are_refused_and_shown_back(
    fresh: DemoApp, key: str, value: float
) -> None:
    app = fresh
    before = options(app)
    handle = getattr(app.panel, key)
    accepted = handle.value
    handle.value = value
    assert options(app) == before  # the planner did not change
    assert "refused" in app.messages[-1] and key in app.messages[-1]
    assert handle.value == accepted  # the field shows the value in effect again
    app.advance(app.scenario.Tc)
    assert app.sim.decision.config.safety.S_a == before[3]
    assert_sane(app)


def test_a_nan_number_is_shown_back(fresh: DemoApp) -> None:
    app = fresh
    before = options(app)
    app.panel.S_a.value = math.nan
    assert options(app) == before and "refused" in app.messages[-1]
    assert app.panel.S_a.value == "1"


def test_a_nan_number_is_refused(fresh: DemoApp) -> None:
    app = fresh
    before = options(app)
    for key in ("S_a", "k_msi", "sigma", "alpha"):
        getattr(app.panel, key).value = math.nan
        assert options(app) == before and "refused" in app.messages[-1]
    app.advance(app.scenario.Tc)
    assert_sane(app)


@pytest.mark.parametrize("value", [0.0, 0.05, 2.5, 1e9, math.inf, math.nan], ids=str)
def test_speed_outside_its_range_is_refused(fresh: DemoApp, value: float) -> None:
    app = fresh
    app.panel.speed.value = value
    assert app.speed == 1.0
    assert "speed" in app.messages[-1] and app.messages[-1].startswith("**Error:**")


@pytest.mark.parametrize(
    ("control", "value"),
    [
        ("candidate", "3 (3.99)"),
        ("candidate", ""),
        ("formulation", "NLP"),  # offline only
        ("noise", "kalman"),
        ("noise", ""),
        ("formulation", "qps; rm -rf /"),
        ("run", "Explode"),
        ("scenario", "no_such_scenario"),
        ("scenario", "../../etc/passwd"),
        ("scenario", "/nonexistent/evil.toml"),
    ],
)
def test_values_a_dropdown_does_not_offer_are_refused(
    fresh: DemoApp, control: str, value: str
) -> None:
    app = fresh
    before = options(app)
    getattr(app.panel, control).value = value
    assert options(app) == before
    assert app.messages[-1].startswith("**Error:**")
    app.advance(2 * app.scenario.Tc)
    assert_sane(app)
    assert app.sim.step_index == 2 * app.scenario.Tc


def test_a_scenario_path_from_the_browser_is_refused(fresh: DemoApp, tmp_path) -> None:
    from planner.scenario.paths import SCENARIOS_DIR

    path = tmp_path / "elsewhere.toml"
    path.write_text((SCENARIOS_DIR / "two_link_rrc.toml").read_text())
    app = fresh
    app.panel.scenario.value = str(path)
    assert app.scenario.name == "two_link_hrc"


# --------------------------------------------------------------------------------------------
# Drags
# --------------------------------------------------------------------------------------------

BAD_POSES = [
    (np.array([np.nan, 0.0, 0.0]), QUAT_ID),
    (np.array([0.0, np.inf, 0.0]), QUAT_ID),
    (np.array([1e12, -1e12, 1e12]), QUAT_ID),
    (np.array([0.5, 0.0]), QUAT_ID),  # too short for 3-D
    (np.zeros(5), QUAT_ID),
    (np.zeros(0), QUAT_ID),
    (np.array([0.5, 0.0, 0.1]), np.zeros(4)),  # not a rotation
    (np.array([0.5, 0.0, 0.1]), np.full(4, np.nan)),
    (np.array([0.5, 0.0, 0.1]), np.array([3.0, 0.0, 0.0, 0.0])),  # not normalised
    (np.array([0.5, 0.0, 0.1]), np.ones(3)),
]


@pytest.mark.parametrize("name", ["two_link_hrc", "itri_hrc", "two_link_rrc"])
def test_nonsense_drags_are_refused_and_the_run_goes_on(app: DemoApp, name: str) -> None:
    app.pause()
    app.panel.scenario.value = name
    app.reset()
    assert app.scenario.name == name
    Tc = app.scenario.Tc
    group = next(iter(app.agents.groups))
    reported: list[str] = []
    report = app.report

    def counting(message: str, *, error: bool = False) -> None:
        reported.append(message)
        report(message, error=error)

    app.report = counting  # type: ignore[method-assign]
    try:
        app.on_drag("no_such_group", "start", np.zeros(3), QUAT_ID)
        assert "no_such_group" in reported[-1]
        app.on_drag(group, "sideways", np.zeros(3), QUAT_ID)  # unknown phase: taken as a move
        app.on_drag(group, "end", np.zeros(3), QUAT_ID)  # an end without a start
        app.advance(Tc)
        app.agents.resume()
        for phase in ("start", "update", "end"):
            for position, quat in BAD_POSES:
                app.on_drag(group, phase, position, quat)
                app.advance(1)
                app.draw()
    finally:
        del app.report
    assert sum("drag of" in m for m in reported) >= 10  # reported ...
    assert_sane(app)  # ... and the robot is none the worse
    app.agents.resume()
    app.advance(3 * Tc)
    assert app.sim.plan is not None and not str(app.sim.plan.status).startswith("error")
    app.update_status()
    assert status_markdown(app.status())


def test_a_drag_in_flight_during_a_scenario_switch_is_dropped(app: DemoApp) -> None:
    app.pause()
    if app.scenario.name != "two_link_hrc":
        app.panel.scenario.value = "two_link_hrc"
    app.paced = True  # queue drags as the paced server does (applied at the next step or frame)
    try:
        home = app.agents.anchors()["left_hand"].position
        app.on_drag("left_hand", "start", lift(home), QUAT_ID)
        app.on_drag("left_hand", "update", lift(home + 0.05), QUAT_ID)
        app.report("-- mark --")
        app.panel.scenario.value = "two_link_rrc"  # a switch overtakes them
        app.advance(1)
        assert app.scenario.name == "two_link_rrc"
        after = list(app.messages)[list(app.messages).index("-- mark --") + 1 :]
        assert not any(m.startswith("**Error:**") for m in after), after
    finally:
        app.paced = False
        app._drag_events.clear()


def test_a_master_target_out_of_reach_is_reported(app: DemoApp) -> None:
    app.pause()
    app.panel.scenario.value = "two_link_rrc"
    app.reset()
    far = np.array([25.0, -40.0, 0.0])
    app.on_drag("master", "start", far, QUAT_ID)
    app.on_drag("master", "end", far, QUAT_ID)
    app.advance(5)
    assert not app.agents.target_reachable
    app.update_status()
    assert "out of its reach" in app.panel.status.content
    assert_sane(app)
    app.agents.resume()


def test_an_agent_dragged_into_the_3d_robot_is_escaped_safely_and_the_run_recovers(
    app: DemoApp,
) -> None:
    """A hand dropped onto the moving arm's forearm: a violation no plan can undo at once. The
    decision block falls back -- it brakes when braking is safe, otherwise it takes the evasive
    plan --, the status says so, every step stays within the limits, the SI comes back below S_a
    (or the robot stands still), and the run goes on normally when the hand is taken away."""
    app.pause()
    app.panel.scenario.value = "itri_hrc"
    app.reset()
    sim, Tc = app.sim, app.scenario.Tc
    robot = sim.robot
    n, S_a = robot.n, sim.config.safety.S_a
    # out of the way, the robot gets going
    for group, where in (("left_arm", (-0.6, 0.8, 0.5)), ("right_arm", (-0.6, -0.8, 0.5))):
        app.on_drag(group, "start", app.agents.anchors()[group].position, QUAT_ID)
        app.on_drag(group, "end", np.array(where), QUAT_ID)
    app.advance(25)
    assert np.abs(sim.z[n:]).max() > 0.05  # moving
    # the right hand jumps onto the forearm ellipsoid
    centers = robot.link_state(sim.z[:n], sim.z[n:]).center
    home = app.agents.anchors()["right_hand"].position
    app.on_drag("right_hand", "start", home, QUAT_ID)
    app.on_drag("right_hand", "end", lift(centers[-1]), QUAT_ID)
    fallbacks: list[str | None] = []
    si: list[float] = []
    statuses: list[str] = []
    for _ in range(4 * sim.config.N):
        app.advance(1)
        fallbacks.append(sim.plan.fallback)
        si.append(sim.log.steps[-1].si)
        app.update_status()
        statuses.append(app.panel.status.content)
    assert si[0] > 1e3 * S_a  # the hand is inside the forearm's ellipsoid coordinate
    # The jump is measured at the next replan; the estimator first reads it as a hand flying past
    # at ~10 m/s (a finite difference over one sensor period), so the planner reacts a few
    # replans later.
    first = next(k for k, f in enumerate(fallbacks) if f in ("brake", "evade"))
    print(f"\nfirst fallback {fallbacks[first]} {first} steps after the drag; SI {si[::4]}")
    assert first < 5 * Tc
    shown = statuses[first]
    assert ("Braking" if fallbacks[first] == "brake" else "evade") in shown
    assert_sane(app)  # within the limits all along
    back = next((k for k in range(first, len(si)) if si[k] <= S_a), None)
    stopped = float(np.abs(sim.z[n:]).max()) < 1e-6
    assert back is not None or stopped, si[-5:]  # escaped, or standing still
    # taken away again (and the scripted motion resumed): the run goes on
    app.on_drag("right_hand", "start", lift(centers[-1]), QUAT_ID)
    app.on_drag("right_hand", "end", np.array([-0.6, -0.8, 0.2]), QUAT_ID)
    app.advance(40)
    assert sim.plan.fallback is None
    assert max(np.abs(r.qd).max() for r in sim.log.steps[-20:]) > 0.05
    app.update_status()
    assert "Braking" not in app.panel.status.content
    assert_sane(app)
    app.agents.resume()


def test_a_storm_of_toggles_switches_and_drags(app: DemoApp) -> None:
    """Random GUI actions between steps (seeded): nothing escapes, the planner keeps going."""
    rng = np.random.default_rng(20140)
    app.pause()
    panel = app.panel
    names = list_scenarios()
    actions = [
        lambda: setattr(panel.candidate, "value", str(rng.choice(["1 (3.14)", "2 (3.16)"]))),
        lambda: setattr(panel.formulation, "value", str(rng.choice(["QP", "QPS"]))),
        lambda: setattr(panel.S_a, "value", float(rng.choice([0.5, 1.0, 2.0, -1.0, 99.0]))),
        lambda: setattr(panel.k_msi, "value", float(rng.choice([5.0, 25.0, 0.0, 1e6]))),
        lambda: setattr(panel.speed, "value", float(rng.choice([0.5, 1.0, 7.0]))),
        lambda: setattr(panel.noise, "value", str(rng.choice([*NOISE_MODES, "bogus"]))),
        lambda: setattr(panel.sigma, "value", float(rng.choice([0.0, 0.005, 0.02, -1.0]))),
        lambda: setattr(panel.alpha, "value", float(rng.choice([0.01, 0.05, 0.2, 2.0]))),
        lambda: setattr(panel.show_ellipsoids, "value", bool(rng.integers(2))),
        lambda: setattr(panel.show_contours, "value", bool(rng.integers(2))),
        lambda: setattr(panel.run, "value", str(rng.choice(["Step", "Reset", "Pause"]))),
        lambda: setattr(panel.resume, "value", True),
        lambda: setattr(panel.scenario, "value", str(rng.choice(names))),
        lambda: app.on_drag(
            str(rng.choice(list(app.agents.groups))),
            str(rng.choice(["start", "update", "end"])),
            rng.uniform(-1.0, 1.0, 3),
            QUAT_ID,
        ),
    ]
    switches = 0
    for _ in range(150):
        k = int(rng.integers(len(actions)))
        switches += k == len(actions) - 2
        actions[k]()  # a GUI callback never raises (reported instead)
        app.advance(int(rng.integers(0, 3)))
        if rng.random() < 0.2:
            app.draw()
            app.draw_plots()
            app.update_status()
        assert_sane(app)
    assert switches > 5
    app.agents.resume()
    app.advance(3 * app.scenario.Tc)
    assert not str(app.sim.plan.status).startswith("error")
    assert not any("Traceback" in m for m in app.messages)


# --------------------------------------------------------------------------------------------
# Over the websocket, with the loops running
# --------------------------------------------------------------------------------------------


def _encode(kind: str, **fields: Any) -> bytes:
    """A client -> server message as a browser encodes it (msgpack of a dict with ``type``)."""
    return msgspec.msgpack.encode({"type": kind, **fields})


def camera(**changes: Any) -> bytes:
    """The browser's camera message (sent first, then whenever the view moves)."""
    fields: dict[str, Any] = {
        "wxyz": [1.0, 0.0, 0.0, 0.0],
        "position": [1.0, 1.0, 1.0],
        "fov": 1.0,
        "near": 0.01,
        "far": 100.0,
        "image_height": 480,
        "image_width": 640,
        "look_at": [0.0, 0.0, 0.0],
        "up_direction": [0.0, 0.0, 1.0],
    }
    return _encode("ViewerCameraMessage", **(fields | changes))


CAMERA = camera()


class Client:
    """A minimal viser websocket client that reads (and drops) whatever the server sends."""

    def __init__(self, url: str) -> None:
        self.url = url.replace("http://", "ws://")
        self.ws: ClientConnection | None = None
        self._reader: threading.Thread | None = None
        self.received = 0
        self.open()

    def open(self) -> None:
        self.ws = connect(
            self.url,
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            max_size=None,
            open_timeout=10,
        )
        ws = self.ws
        ws.send(CAMERA)  # viser counts a client as connected from its first camera message

        def read() -> None:
            try:
                for _ in ws:
                    self.received += 1
            except Exception:  # closed (maybe by the server, after garbage)
                return

        self._reader = threading.Thread(target=read, daemon=True)
        self._reader.start()

    def send(self, data: bytes | str) -> None:
        """Send; reconnect first if the server dropped us after an earlier message."""
        for _ in range(2):
            try:
                assert self.ws is not None
                self.ws.send(data)
                return
            except Exception:
                self.close()
                self.open()
        raise AssertionError("could not send")

    def close(self) -> None:
        if self.ws is not None:
            self.ws.close()
        if self._reader is not None:
            self._reader.join(timeout=5)


@pytest.fixture()
def paced() -> Iterator[DemoApp]:
    demo = DemoApp("two_link_hrc", host="127.0.0.1", port=0, paced=True)
    demo.play()
    try:
        yield demo
    finally:
        demo.stop()


def _wait_for_client(app: DemoApp, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not app.server.get_clients() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert app.server.get_clients(), "the websocket client did not register"


def test_garbage_over_the_websocket_never_stops_the_server(paced: DemoApp) -> None:
    app = paced
    client = Client(app.url)
    try:
        _wait_for_client(app)
        panel = app.panel
        uuids = {k: getattr(panel, k)._impl.uuid for k in ("S_a", "k_msi", "speed", "scenario")}
        uuids |= {"candidate": panel.candidate._impl.uuid, "run": panel.run._impl.uuid}
        handle = next(iter(app.scene.handles.values())).name  # the node's name, "/handles/…"
        garbage: list[bytes | str] = [
            b"",
            b"\x00\x01\x02 not msgpack",
            "a text frame",
            msgspec.msgpack.encode([1, 2, 3]),
            _encode("NoSuchMessage", x=1),
            camera(wxyz=[0.0] * 4, position=[math.nan] * 3, fov=-1.0, image_height=-5),
            _encode("ViewerCameraMessage", wxyz=[math.nan] * 4),  # incomplete
            _encode("GuiUpdateMessage"),  # missing fields
            _encode("GuiUpdateMessage", uuid="no-such-uuid", updates={"value": 1}),
            _encode("GuiUpdateMessage", uuid=uuids["S_a"], updates={"value": "abc"}),
            _encode("GuiUpdateMessage", uuid=uuids["S_a"], updates={"value": math.nan}),
            _encode("GuiUpdateMessage", uuid=uuids["S_a"], updates={"value": 1e300}),
            _encode("GuiUpdateMessage", uuid=uuids["S_a"], updates={"no_such_prop": 1}),
            _encode("GuiUpdateMessage", uuid=uuids["k_msi"], updates={"value": -math.inf}),
            _encode("GuiUpdateMessage", uuid=uuids["speed"], updates={"value": 1e9}),
            _encode("GuiUpdateMessage", uuid=uuids["candidate"], updates={"value": "9"}),
            _encode("GuiUpdateMessage", uuid=uuids["scenario"], updates={"value": "../x"}),
            _encode("GuiUpdateMessage", uuid=uuids["run"], updates={"value": "Explode"}),
            _encode("TransformControlsDragStartMessage", name=handle, owner=""),
            _encode(
                "TransformControlsUpdateMessage",
                name=handle,
                wxyz=[1.0, 0.0, 0.0, 0.0],
                position=[math.nan, 0.0, 0.0],
                owner="",
            ),
            _encode(
                "TransformControlsUpdateMessage",
                name=handle,
                wxyz=[0.0, 0.0, 0.0, 0.0],
                position=[1e300, -1e300, 0.0],
                owner="",
            ),
            _encode("TransformControlsDragEndMessage", name=handle, owner=""),
            _encode("TransformControlsDragEndMessage", name="/no/such/handle", owner=""),
            # (poses of the wrong length: see the next test)
        ]
        before = options(app)
        for frame in garbage:
            client.send(frame)
            time.sleep(0.05)
        time.sleep(1.0)  # let the callbacks run
        # the loops are alive and the simulation moves on
        assert all(th.is_alive() for th in app._threads)
        step = app.sim.step_index
        deadline = time.monotonic() + 20.0  # (a loaded machine runs slower than real time)
        while app.sim.step_index <= step + 20 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert app.sim.step_index > step + 20
        with urllib.request.urlopen(app.url, timeout=10) as resp:
            assert resp.status == 200
        with app.state_lock:
            assert_sane(app)
        assert options(app)[:5] == before[:5]  # no bad value got through
        # the values reached the panel (typed numbers settle first: a wait for the messages,
        # not a fixed time; 1 s was short with the suite on both cores)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and not (
            sum("refused" in m for m in app.messages) >= 3
            and any("drag of" in m for m in app.messages)
        ):
            time.sleep(0.1)
        assert sum("refused" in m for m in app.messages) >= 3, app.messages
        assert any("drag of" in m for m in app.messages)  # and the poses the drag handler
        assert options(app)[:5] == before[:5]  # still none got through
        # a well-formed change from the client still works
        client.send(_encode("GuiUpdateMessage", uuid=uuids["S_a"], updates={"value": 0.8}))
        deadline = time.monotonic() + 5
        while app.sim.config.safety.S_a != 0.8 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert app.sim.config.safety.S_a == 0.8
        assert client.received > 0
    finally:
        client.close()


@pytest.mark.parametrize(
    ("wxyz", "position"),
    [([1.0, 0.0, 0.0, 0.0], [0.1, 0.2, 0.3, 0.4, 0.5]), ([1.0], [0.1, 0.2, 0.3])],
    ids=["position-5", "wxyz-1"],
)
def test_a_wrong_length_handle_pose_does_not_break_the_drawing(
    paced: DemoApp, wxyz: list[float], position: list[float]
) -> None:
    app = paced
    client = Client(app.url)
    try:
        _wait_for_client(app)
        handle = next(iter(app.scene.handles.values())).name
        for frame in (
            _encode("TransformControlsDragStartMessage", name=handle, owner=""),
            _encode(
                "TransformControlsUpdateMessage",
                name=handle,
                wxyz=wxyz,
                position=position,
                owner="",
            ),
            _encode("TransformControlsDragEndMessage", name=handle, owner=""),
        ):
            client.send(frame)
            time.sleep(0.05)
        time.sleep(1.0)
        assert all(th.is_alive() for th in app._threads)  # (this part holds)
        app.report("-- mark --")
        time.sleep(1.0)
        after = list(app.messages)[list(app.messages).index("-- mark --") + 1 :]
        assert not any(m.startswith("**Error:** drawing") for m in after), after[:3]
    finally:
        client.close()
