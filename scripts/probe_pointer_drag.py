#!/usr/bin/env python3
"""A new user's drag with a real pointer (issue #16): pick the Panda scenario in the page, press
Play, watch the arm avoid the worker, then drag the worker's left hand into the arm's way with
Playwright's mouse, so the whole path browser → viser → server is exercised.

    .venv/bin/python scripts/probe_pointer_drag.py [--out /tmp/probe_drag] [--speed 1]
        [--no-loop] [--grab-after SECONDS] [--steps 30] [--seconds 1.5] [--hold 3]
        [--observe 3]

The demo runs in this process as ``ellipsafe serve`` runs it (paced, Loop on), started on
two_link_hrc; a headless Chromium page (1400×900) picks "panda_hrc" in its Scenario dropdown
(``--speed`` is typed into its Speed box, ``--no-loop`` unticks Loop) and presses Play.

The drag control: viser draws each group's handle as a transform control (drei's PivotControls);
its three plane sliders are read from the page's three.js objects. Once ``--grab-after`` seconds
of simulated time have passed (default: the end of the worker's scripted reach) and the page
draws the hand's handle where the server has it, at rest, the script takes the slider and the
target that bring the hand closest to the arm: the plane through the handle that passes nearest
a link ellipsoid's centre (the end-effector's among them), the target that centre's projection
into the plane, followed live. A pixel on the slider is pressed only when three.js's raycaster,
cast as the page's pointer events cast it, hits that slider first (no other handle in front)
and no HTML element covers the canvas there; the screen positions come from the page's camera
(read once: it does not move while a handle is held). The pick counts once the server reports
the hand grabbed and, after a first 1 cm mouse move, the server's hand has moved.

The hand is then dragged in ``--steps`` mouse moves over about ``--seconds`` (a slow page takes
longer: each move waits for the page), held ``--hold`` s with the button down (still following
the link), released, and observed ``--observe`` s of simulated time more.

Recorded from the server: the true SI of every control step (``app.sim.log``) with the summary of
:func:`planner.run_log.summarize` per run (max SI, steps over S_a, silent or agent-caused), the
fallbacks, the outrun flag (the pointer ahead of the hand's motion bounds), what the status panel
said (server side, and as the page shows it), and errors (the demo's messages, uncaught thread
exceptions, the page's errors). Screenshots before, while watching, during and after the drag go
to ``--out``; a short report is printed and written to ``--out``/report.json (the samples to
samples.json). Exits 1 when the pick failed or an error was seen.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests import browser_scene  # noqa: E402
from tests.browser_scene import (  # noqa: E402
    ARGS,
    CHROMIUM,
    drawn_poses,
    find_viewer,
    page_frames,
    scene_errors,
    top_level_nodes,
    wait,
    wait_drawn,
)

START_SCENARIO = "two_link_hrc"  # what a visitor finds open
SCENARIO = "panda_hrc"
GROUP = "left_hand"
TIMEOUT_MS = 120_000  # one Playwright action on a software-rendered page beside benchmarks
CONNECT_S = 300.0
PICK_TRIES = 8
MIN_ALIGN = 0.3  # |normal · view direction| of a slider plane the mouse can drag along
AT_REST_M = 0.001  # the server's hand moved less than this in 0.3 s: at rest
DRAWN_M = 0.003  # the page draws the handle within this of the server's
FIRST_MOVE_M = 0.02  # the first mouse move: 2 cm in the slider's plane, toward the link
FIRST_MOVE_TOL_M = 0.005  # the server's hand ends this near where that move puts it: verified

_PICK = """
(name) => {
  // the hand's plane sliders (drei PivotControls), a clear pixel on each, and the camera
  const v = window.__ellipsafeViewer.mutable.current;
  const h = v.nodeRefFromName[name];
  const root = v.nodeRefFromName[''];
  const canvas = v.canvas || document.querySelector('canvas');
  if (!h || !root || !v.camera || !canvas || !h.__r3f) return null;
  root.updateMatrixWorld(true);
  const cam = v.camera;
  cam.updateMatrixWorld();
  const V3 = cam.position.constructor;
  const st = h.__r3f.root.getState();
  const V2 = st.pointer.constructor;
  const rect = canvas.getBoundingClientRect();
  const screen = (p) => {
    const q = p.clone().project(cam);
    return [rect.left + (q.x + 1) / 2 * rect.width, rect.top + (1 - q.y) / 2 * rect.height];
  };
  const firstHit = ([px, py]) => {  // what R3F's pointer events would reach first
    const top = document.elementFromPoint(px, py);
    if (top !== canvas) return { covered: top ? top.tagName : 'nothing' };
    const ndc = new V2((px - rect.left) / rect.width * 2 - 1,
                       -(py - rect.top) / rect.height * 2 + 1);
    st.raycaster.setFromCamera(ndc, st.camera);
    const hits = st.raycaster.intersectObjects(st.internal.interaction, true);
    hits.sort((a, b) => a.distance - b.distance);
    for (const hit of hits) {
      for (let o = hit.object; o; o = o.parent) {
        if (o.__r3f && o.__r3f.eventCount) return { uuid: o.uuid, point: hit.point.toArray() };
      }
    }
    return { uuid: null };
  };
  const sliders = [];
  h.traverse((o) => {
    if (!o.isMesh || !o.geometry || o.geometry.type !== 'PlaneGeometry') return;
    if (!o.__r3f || !o.__r3f.eventCount) return;
    const c = new V3().setFromMatrixPosition(o.matrixWorld);
    const e = o.matrixWorld.elements;
    const ax = new V3(e[0], e[1], e[2]), ay = new V3(e[4], e[5], e[6]);
    const w = (o.geometry.parameters.width || 0) * ax.length();
    const hh = (o.geometry.parameters.height || 0) * ay.length();
    ax.normalize(); ay.normalize();
    const n = new V3().crossVectors(ax, ay).normalize();
    const view = c.clone().sub(cam.position).normalize();
    let pick = null;
    const tried = [];
    for (const [a, b] of [[0, 0], [0.25, 0.25], [-0.25, 0.25], [0.25, -0.25], [-0.25, -0.25]]) {
      const p = c.clone().addScaledVector(ax, a * w).addScaledVector(ay, b * hh);
      const px = screen(p);
      const hit = firstHit(px);
      tried.push(hit);
      if (hit.uuid === o.uuid) { pick = { pixel: px, point: hit.point }; break; }
    }
    sliders.push({ uuid: o.uuid, normal: n.toArray(), align: Math.abs(n.dot(view)), pick, tried });
  });
  return {
    sliders,
    root: Array.from(root.matrixWorld.elements),
    proj: Array.from(cam.projectionMatrix.elements),
    view: Array.from(cam.matrixWorldInverse.elements),
    rect: [rect.left, rect.top, rect.width, rect.height],
  };
}
"""

_STATUS = """
() => {
  // the status panel as the page shows it (the markdown block holding "slowing for")
  const cell = Array.from(document.querySelectorAll('td'))
    .find(td => td.textContent.trim() === 'slowing for');
  if (!cell) return null;
  const table = cell.closest('table');
  const box = table && table.parentElement;
  return box ? box.innerText : null;
}
"""


# -- what the server saw ----------------------------------------------------------------------


@dataclass
class Sample:
    """One look at the server (the recorder takes one every 50 ms)."""

    wall: float
    scenario: str
    loops: int
    t: float
    si: float | None
    hand: list[float] | None
    ee: list[float] | None
    dragging: list[str]
    held: list[str]
    outrun: list[str]
    fallbacks: int
    fallback: str | None
    slowing_for: str | None


@dataclass
class Run:
    """One run of the demo (a loop restart or a scenario switch starts another): every control
    step and replan of its log, kept as they come (the demo keeps only the last KEEP_STEPS)."""

    scenario: str
    log: Any
    S_a: float
    dt: float
    steps: list[Any] = field(default_factory=list)
    replans: list[dict[str, Any]] = field(default_factory=list)
    gap: bool = False  # some entries were trimmed before they were taken

    def take(self) -> None:
        """Append what the log got since the last call (under the demo's state lock)."""
        for mine, theirs in ((self.steps, self.log.steps), (self.replans, self.log.replans)):
            if not mine:
                mine.extend(theirs)
                continue
            k = len(theirs)
            while k > 0 and theirs[k - 1] is not mine[-1]:
                k -= 1
            if k == 0:  # the last entry kept was trimmed away before this call
                self.gap = True
                kept = {id(e) for e in mine[-len(theirs) :]}
                mine.extend(e for e in theirs if id(e) not in kept)
            else:
                mine.extend(theirs[k:])

    def full_log(self) -> Any:
        from planner.run_log import RunLog

        return RunLog(
            steps=list(self.steps),
            replans=list(self.replans),
            steps_to_goal=self.log.steps_to_goal,
            stall=self.log.stall,
        )


@dataclass
class Recorder:
    """Samples the demo from a thread of this process; keeps every run's log (a loop restart
    gives the simulation a new one) and every distinct text of the status panel."""

    app: Any
    every: float = 0.05
    samples: list[Sample] = field(default_factory=list)
    runs: list[Run] = field(default_factory=list)
    statuses: list[tuple[float, str]] = field(default_factory=list)
    t0: float = field(default_factory=time.monotonic)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="probe-recorder", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def now(self) -> float:
        return time.monotonic() - self.t0

    def _run(self) -> None:
        while not self._stop.wait(self.every):
            with contextlib.suppress(Exception):  # a scenario switch under way: next time
                self.samples.append(self._sample())

    def _sample(self) -> Sample:
        app = self.app
        with app.state_lock:
            sim, agents = app.sim, app.agents
            log = sim.log
            run = next((r for r in self.runs[-3:] if r.log is log), None)
            if run is None:
                run = Run(app.scenario.name, log, sim.config.safety.S_a, app.scenario.dt)
                self.runs.append(run)
            run.take()
            last = log.steps[-1] if log.steps else None
            idx = agents.groups.get(GROUP)
            hand = None
            if idx is not None:
                centers, _ = agents.current_geometry()
                hand = np.asarray(centers)[np.asarray(idx)].mean(axis=0).tolist()
            status = str(app.panel.status.content)
            sample = Sample(
                wall=self.now(),
                scenario=app.scenario.name,
                loops=app.loops,
                t=float(sim.t),
                si=None if last is None else float(last.si),
                hand=hand,
                ee=None if last is None else np.asarray(last.ee, float).tolist(),
                dragging=sorted(app.scene.dragging),
                held=sorted(agents.held),
                outrun=sorted(agents.outrun),
                fallbacks=int(app.fallbacks),
                fallback=app.last_fallback,
                slowing_for=_row(status, "slowing for"),
            )
        if not self.statuses or self.statuses[-1][1] != status:
            self.statuses.append((sample.wall, status))
        return sample


def _row(markdown: str, key: str) -> str | None:
    """The value of the status table's row ``key``."""
    for line in markdown.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 2 and cells[0] == key:
            return cells[1]
    return None


def _notes(markdown: str) -> list[str]:
    """The status panel's paragraphs below its table (braking, evading, held, outrun, loop),
    countdown figures dropped."""
    import re

    lines = markdown.splitlines()[1:]  # the first is the title line
    return [
        re.sub(r"\d+\.\d s", "… s", ln.strip())
        for ln in lines
        if ln.strip() and not ln.lstrip().startswith("|")
    ]


# -- the page ---------------------------------------------------------------------------------


def press(page: Any, locator: Any) -> None:
    browser_scene.press(page, locator, TIMEOUT_MS)


def click_until(page: Any, locator: Any, done: Callable[[], Any], what: str) -> None:
    browser_scene.click_until(page, locator, done, what, timeout=60.0, timeout_ms=TIMEOUT_MS)


def choose(page: Any, label: str, option: str, done: Callable[[], Any]) -> None:
    """Pick ``option`` of the dropdown ``label`` as a visitor does (mouse), until ``done()``."""
    browser_scene.choose(page, label, option, done, timeout=60.0, timeout_ms=TIMEOUT_MS)


def close_notifications(page: Any) -> None:
    browser_scene.close_notifications(page, timeout=30.0, timeout_ms=TIMEOUT_MS)


def screenshot(page: Any, path: Path, shots: list[str]) -> None:
    for k in range(3):
        try:
            page.screenshot(path=str(path), timeout=TIMEOUT_MS)
            shots.append(str(path))
            print(f"  screenshot {path}", flush=True)
            return
        except Exception as exc:
            if k == 2:
                print(f"  screenshot {path} failed: {str(exc).splitlines()[0]}", flush=True)


def page_status(page: Any) -> str | None:
    with contextlib.suppress(Exception):
        return page.evaluate(_STATUS)
    return None


def set_speed(page: Any, app: Any, speed: float) -> None:
    """Type the speed into the number box of the "Speed ×" slider."""
    box = page.locator(
        "xpath=//label[normalize-space()='Speed ×']/ancestor::*[.//input[not(@type='hidden')]][1]"
        "//input[not(@type='hidden')]"
    ).first
    for k in range(4):
        try:
            box.fill(f"{speed:g}", timeout=TIMEOUT_MS)
            box.press("Enter", timeout=TIMEOUT_MS)
            wait(lambda: abs(app.speed - speed) < 1e-9, 60.0, f"speed {speed:g} on the server")
            return
        except Exception:
            if k == 3:
                raise


# -- the drag ---------------------------------------------------------------------------------


@dataclass
class Stroke:
    """One press-move-release of the hand's slider."""

    plane_normal: list[float]
    target_link: int  # the link ellipsoid aimed at (the end-effector's is the last)
    plane_miss_m: float  # how far the plane passes from that link's centre
    start: list[float]  # the handle (server coordinates, m)
    aim: list[float] | None = None  # the target at the last move
    end: list[float] | None = None  # the server's hand at release
    closest_m: float | None = None  # least distance hand centroid – link centre while held
    pixels: list[list[float]] = field(default_factory=list)
    tries: int = 0
    wall: tuple[float, float] = (0.0, 0.0)
    t_sim: tuple[float, float] = (0.0, 0.0)
    page_fps: float | None = None
    moves_s: float | None = None  # wall time of the stroke's mouse moves
    verified: bool = False
    note: str = ""


@dataclass
class Grab:
    """A verified press on a slider: what maps the mouse to the handle."""

    slider: dict[str, Any]
    link: int
    miss: float
    n: np.ndarray  # the slider plane's normal (server coordinates)
    root: np.ndarray  # server world → three world (4×4)
    proj: np.ndarray  # three world → clip space (the page's camera)
    rect: tuple[float, float, float, float]  # the canvas (left, top, width, height) px
    point: np.ndarray  # the point pressed (three world)
    start: np.ndarray  # the handle when grabbed (server coordinates)
    tries: int
    t_sim: float
    wall: float
    pixels: list[list[float]] = field(default_factory=list)


class Dragger:
    """Finds the hand's drag control in the page and moves it with the real mouse."""

    def __init__(self, page: Any, app: Any, rec: Recorder, rest_from: float = 0.0) -> None:
        self.page, self.app, self.rec = page, app, rec
        self.rest_from = rest_from  # simulated s from which the script keeps the hand still
        self.log: list[str] = []  # what each try of the pick found

    @property
    def handle(self) -> str:
        from app.web.shapes import node_name

        return f"{self.app.scene.root}/handles/{node_name(GROUP)}"

    def hand(self) -> np.ndarray:
        """Centroid of the hand's ellipsoids on the server."""
        with self.app.state_lock:
            centers, _ = self.app.agents.current_geometry()
            return np.asarray(centers)[np.asarray(self.app.agents.groups[GROUP])].mean(axis=0)

    def anchor(self) -> np.ndarray:
        """Where the server puts the hand's handle."""
        with self.app.state_lock:
            return np.asarray(self.app.agents.anchors()[GROUP].position, float)

    def links(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres (N_e, 3) and largest radius (N_e,) of the robot's link ellipsoids now."""
        with self.app.state_lock:
            sim = self.app.sim
            n = sim.robot.n
            q = sim.z[:n].copy()
            robot = sim.robot
        state = robot.link_state(q, np.zeros(n))
        return np.asarray(state.center, float), np.asarray(robot.ell_radii, float).max(axis=-1)

    def drawn_handle(self) -> np.ndarray | None:
        """The handle's position as the page draws it (server coordinates)."""
        node = drawn_poses(self.page, [self.handle]).get(self.handle)
        m = None if node is None else node["m"]
        return None if m is None else m[:3, 3]

    def _ready(self) -> bool:
        """The hand at rest on the server (held, or its script still until the run restarts)
        and drawn there by the page."""
        app = self.app
        if not (GROUP in app.agents.held or app.sim.t >= self.rest_from):
            return False
        a = self.anchor()
        time.sleep(0.3)
        b = self.anchor()
        if float(np.linalg.norm(b - a)) > AT_REST_M:
            return False
        drawn = self.drawn_handle()
        return drawn is not None and float(np.linalg.norm(drawn - b)) < DRAWN_M

    def _choose(self, got: dict[str, Any]) -> tuple[dict[str, Any], int, float] | None:
        """The slider (with a clear pixel) and link of the arm's outer half (the links that
        move out of the way) whose centre its plane passes nearest."""
        rot = np.array(got["root"]).reshape(4, 4).T[:3, :3]  # server world → three world
        start = self.anchor()
        centers, radii = self.links()
        best: tuple[dict[str, Any], int, float] | None = None
        score = np.inf
        for s in got["sliders"]:
            if s["pick"] is None or s["align"] < MIN_ALIGN:
                continue
            n = rot.T @ np.array(s["normal"])
            s["n_server"] = n
            for j in range(len(centers) // 2, len(centers)):
                miss = abs(float(n @ (centers[j] - start)))
                sc = miss - radii[j] + 1e-3 * float(np.linalg.norm(centers[j] - start))
                if sc < score:
                    best, score = (s, j, miss), sc
        return best

    def _grab(self) -> Grab | None:
        """Press the mouse on a slider of the hand and make a first 2 cm move toward the chosen
        link; verified when the server grabbed the hand and put it where that move says (a
        press that lands elsewhere, on an axis arrow or on a handle the page drew late, is
        released and tried again). None after PICK_TRIES."""
        app, page = self.app, self.page
        for k in range(1, PICK_TRIES + 1):
            wait(self._ready, 900.0, "the hand at rest, drawn where the server has it", 0.2)
            got = page.evaluate(_PICK, self.handle)
            chosen = self._choose(got) if got else None
            if chosen is None:
                self.log.append(f"try {k}: no clear pixel on a slider: {got and got['sliders']}")
                continue
            slider, link, miss = chosen
            px = slider["pick"]["pixel"]
            page.mouse.move(px[0], px[1])
            page.mouse.down()
            try:
                wait(lambda: GROUP in app.scene.dragging, 120.0, "the server's drag start")
            except AssertionError:
                self.log.append(f"try {k}: the press at {px} did not grab the hand")
                page.mouse.up()
                continue
            g = Grab(
                slider=slider,
                link=link,
                miss=miss,
                n=np.asarray(slider["n_server"]),
                root=np.array(got["root"]).reshape(4, 4).T,
                proj=np.array(got["proj"]).reshape(4, 4).T @ np.array(got["view"]).reshape(4, 4).T,
                rect=tuple(got["rect"]),
                point=np.array(slider["pick"]["point"]),
                start=self.anchor(),
                tries=k,
                t_sim=float(app.sim.t),
                wall=self.rec.now(),
            )
            d = self.aim(g) - g.start
            step = FIRST_MOVE_M * d / max(float(np.linalg.norm(d)), 1e-9)
            want = self.hand() + step  # the group follows its handle rigidly
            x, y = self.screen(g, g.start + step)
            page.mouse.move(x, y)
            g.pixels = [[round(v, 1) for v in px], [round(x, 1), round(y, 1)]]

            def there(want: np.ndarray = want) -> bool:
                return float(np.linalg.norm(self.hand() - want)) < FIRST_MOVE_TOL_M

            try:
                wait(there, 120.0, "the server's hand where the first mouse move puts it")
                return g
            except AssertionError:
                off = np.round(self.hand() - want, 3).tolist()
                self.log.append(f"try {k}: after the first move the hand is off by {off} m")
                page.mouse.up()
                with contextlib.suppress(AssertionError):
                    wait(lambda: GROUP not in app.scene.dragging, 120.0, "the drag end")
        return None

    def screen(self, g: Grab, goal: np.ndarray) -> tuple[float, float]:
        """The pixel whose ray meets the slider's plane where the handle is to go."""
        three = g.point + g.root[:3, :3] @ (goal - g.start)
        clip = g.proj @ np.append(three, 1.0)
        x, y = clip[:2] / clip[3]
        left, top, width, height = g.rect
        return left + (x + 1) / 2 * width, top + (1 - y) / 2 * height

    def aim(self, g: Grab) -> np.ndarray:
        """The link's centre now, projected into the slider's plane through the handle."""
        d = self.links()[0][g.link] - g.start
        return g.start + d - (d @ g.n) * g.n

    def stroke(
        self,
        steps: int,
        seconds: float,
        hold: float,
        during: Callable[[], None] | None = None,
    ) -> Stroke | None:
        """Grab the hand (:meth:`_grab`), drag it toward the chosen link (read at every move),
        hold, release. None when no slider could be picked."""
        app, page = self.app, self.page
        g = self._grab()
        if g is None:
            return None
        s = Stroke(
            plane_normal=g.n.round(3).tolist(),
            target_link=g.link,
            plane_miss_m=round(g.miss, 4),
            start=g.start.round(4).tolist(),
            pixels=g.pixels,
            tries=g.tries,
            wall=(g.wall, 0.0),
            t_sim=(g.t_sim, 0.0),
            verified=True,
            note="; ".join(self.log),
        )
        frames0, f_wall = page_frames(page), self.rec.now()

        def move(goal: np.ndarray) -> None:
            x, y = self.screen(g, goal)
            page.mouse.move(x, y)
            s.pixels.append([round(x, 1), round(y, 1)])
            dist = float(np.linalg.norm(self.hand() - self.links()[0][g.link]))
            s.closest_m = dist if s.closest_m is None else min(s.closest_m, dist)

        t_begin = time.monotonic()
        for k in range(1, steps + 1):
            move(g.start + (k / steps) * (self.aim(g) - g.start))
            lag = t_begin + k * seconds / steps - time.monotonic()
            if lag > 0:
                time.sleep(lag)
        s.moves_s = round(time.monotonic() - t_begin, 1)
        if during is not None:
            during()
        t_hold = time.monotonic()
        while time.monotonic() - t_hold < hold:  # held at the link, following it
            s.aim = self.aim(g).round(4).tolist()
            move(np.asarray(s.aim))
            time.sleep(0.2)
        s.end = self.hand().round(4).tolist()
        page.mouse.up()
        with contextlib.suppress(AssertionError):
            wait(lambda: GROUP not in app.scene.dragging, 120.0, "the server's drag end")
        s.wall = (s.wall[0], self.rec.now())
        s.t_sim = (s.t_sim[0], float(app.sim.t))
        s.page_fps = round((page_frames(page) - frames0) / max(self.rec.now() - f_wall, 1e-9), 2)
        if s.closest_m is not None:
            s.closest_m = round(s.closest_m, 4)
        return s


# -- the report ---------------------------------------------------------------------------------


def summaries(rec: Recorder) -> list[dict[str, Any]]:
    """summarize() of every panda_hrc run the recorder saw (a loop restart starts a new one),
    over every step it took (the demo's own log keeps only the last KEEP_STEPS)."""
    from planner.run_log import VIOLATION_TOL, summarize

    out = []
    for run in rec.runs:
        if run.scenario != SCENARIO or not run.steps:
            continue
        log = run.full_log()
        entry: dict[str, Any] = {
            "t": [round(float(log.steps[0].t), 2), round(float(log.steps[-1].t), 2)],
            "steps": len(log.steps),
            "gap": run.gap,
        }
        try:
            summary = summarize(log, run.dt, run.S_a)
            keys = (
                "status",
                "max_si",
                "silent_violations",
                "agent_caused_violations",
                "fallback_violations_inside",
                "steps_outside_bounds",
                "fallbacks",
                "n_replans",
            )
            entry.update({k: summary[k] for k in keys})
        except Exception as exc:
            entry["summarize_error"] = f"{type(exc).__name__}: {exc}"
        si = np.array([st.si for st in log.steps])
        entry["steps_over_S_a"] = int((si > run.S_a + VIOLATION_TOL).sum())
        worst = log.steps[int(si.argmax())]
        entry["worst_step"] = {
            "t": round(float(worst.t), 3),
            "si": round(float(worst.si), 4),
            "dsi_term": round(float(worst.dsi_term), 4),
            "msi_term": round(float(worst.msi_term), 4),
        }
        kinds: dict[str, int] = {}
        for r in log.replans:
            if r["fallback"] is not None:
                kinds[r["fallback"]] = kinds.get(r["fallback"], 0) + 1
        entry["fallback_kinds"] = kinds
        out.append(entry)
    return out


def phase_stats(rec: Recorder, t_from: float, t_to: float) -> dict[str, Any]:
    """Max SI, the hand's least distance to the end-effector, flags over a wall-clock window."""
    win = [s for s in rec.samples if t_from <= s.wall <= t_to and s.scenario == SCENARIO]
    sis = [s.si for s in win if s.si is not None]
    dist = [
        float(np.linalg.norm(np.array(s.hand) - np.array(s.ee)))
        for s in win
        if s.hand is not None and s.ee is not None
    ]
    return {
        "wall_s": [round(t_from, 1), round(t_to, 1)],
        "t_sim": [round(win[0].t, 2), round(win[-1].t, 2)] if win else None,
        "max_si_sampled": round(max(sis), 4) if sis else None,
        "min_hand_ee_m": round(min(dist), 4) if dist else None,
        "outrun_seen": sorted({g for s in win for g in s.outrun}),
        "slowing_for": _kinds(s.slowing_for for s in win),
        "held_at_end": win[-1].held if win else None,
        "loops": sorted({s.loops for s in win}),
        "fallbacks": [win[0].fallbacks, win[-1].fallbacks] if win else None,
    }


def _kinds(texts: Any) -> dict[str, float | None]:
    """The status's "slowing for" texts, by what they name, with the highest planned SI."""
    import re

    out: dict[str, float | None] = {}
    for text in texts:
        m = re.match(r"(.*), SI ([0-9.]+) in the plan$", text or "nothing near")
        what, si = (m.group(1), float(m.group(2))) if m else (text or "nothing near", None)
        prev = out.get(what)
        out[what] = si if prev is None else max(prev, si or prev)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("/tmp/probe_drag"))
    p.add_argument("--speed", type=float, default=1.0, help="Speed × typed in the page")
    p.add_argument("--no-loop", action="store_true", help="untick Loop in the page first")
    p.add_argument(
        "--grab-after",
        type=float,
        default=None,
        help="simulated seconds after Play before the drag (default: the worker's script end)",
    )
    p.add_argument("--steps", type=int, default=30, help="mouse moves of the stroke")
    p.add_argument("--seconds", type=float, default=1.5, help="intended duration of the stroke")
    p.add_argument("--hold", type=float, default=3.0, help="s the button stays down at the end")
    p.add_argument("--observe", type=float, default=3.0, help="simulated s after the release")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    from playwright.sync_api import expect, sync_playwright

    from app.web.server import DemoApp

    thread_errors: list[str] = []
    old_hook = threading.excepthook

    def hook(a: Any) -> None:
        where = a.thread.name if a.thread else "?"
        thread_errors.append(f"thread {where}: {a.exc_type.__name__}: {a.exc_value}")
        old_hook(a)

    threading.excepthook = hook
    page_errors: list[str] = []
    shots: list[str] = []
    strokes: list[Stroke] = []
    marks: dict[str, float] = {}
    page_texts: dict[str, str | None] = {}
    scene_mismatch: list[str] = ["not checked"]
    t_start = time.monotonic()

    app = DemoApp(START_SCENARIO, host="127.0.0.1", port=0, paced=True, loop=True)  # as serve
    rec = Recorder(app)
    rec.start()
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS, timeout=60_000)
            try:
                page = browser.new_page(viewport={"width": 1400, "height": 900})
                page.set_default_timeout(TIMEOUT_MS)
                page.on("pageerror", lambda e: page_errors.append(f"pageerror: {e}"))
                page.on(
                    "console",
                    lambda m: (
                        page_errors.append(f"console.error: {m.text}")
                        if m.type == "error"
                        else None
                    ),
                )
                print(f"opening {app.url}", flush=True)
                page.goto(app.url)
                expect(page.get_by_text("Connected", exact=True)).to_be_visible(
                    timeout=CONNECT_S * 1e3
                )
                find_viewer(page, CONNECT_S)
                wait(lambda: app.scene.root in top_level_nodes(page), CONNECT_S, "the scene")

                print(f"picking {SCENARIO} in the Scenario dropdown", flush=True)
                choose(page, "Scenario", SCENARIO, lambda: app.scenario.name == SCENARIO)
                marks["scenario_loaded"] = rec.now()
                wait_drawn(page, lambda: not scene_errors(page, app), "the Panda scene drawn", 60)
                print(f"  drawn after {rec.now():.0f} s", flush=True)
                close_notifications(page)
                if args.speed != 1.0:
                    set_speed(page, app, args.speed)
                if args.no_loop:
                    click_until(page, page.get_by_label("Loop"), lambda: not app.loop, "Loop off")
                page.mouse.move(700, 880)
                screenshot(page, args.out / "1_before.png", shots)
                page_texts["before"] = page_status(page)

                print("pressing Play", flush=True)
                play = page.get_by_role("button", name="Play", exact=True)
                click_until(page, play, lambda: app.playing, "Play")
                marks["play"] = rec.now()
                grab_after = app.script_end() if args.grab_after is None else args.grab_after
                if grab_after > 1.0:  # watch the worker's scripted reach first
                    reach = min(1.2, 0.45 * grab_after)
                    wait(lambda: app.sim.t >= reach or app.loops > 0, 900, "the worker's reach")
                    screenshot(page, args.out / "2_watching.png", shots)
                    page_texts["watching"] = page_status(page)
                wait(
                    lambda: app.sim.t >= grab_after or app.loops > 0,
                    900,
                    f"{grab_after:g} s of simulated time",
                )
                marks["drag_begin"] = rec.now()
                print(f"dragging {GROUP} from t = {app.sim.t:.2f} s (simulated)", flush=True)
                rest_from = app.script_end() if grab_after >= app.script_end() else 0.0
                dragger = Dragger(page, app, rec, rest_from)

                def during() -> None:
                    screenshot(page, args.out / "3_during.png", shots)
                    page_texts["during"] = page_status(page)

                stroke = dragger.stroke(args.steps, args.seconds, args.hold, during)
                if stroke is not None:
                    strokes.append(stroke)
                else:
                    print("  no verified pick:", *dragger.log, sep="\n    ", flush=True)
                marks["drag_end"] = rec.now()
                screenshot(page, args.out / "4_after.png", shots)
                page_texts["after"] = page_status(page)
                t_rel, loops_rel = app.sim.t, app.loops
                wait(
                    lambda: app.sim.t >= t_rel + args.observe or app.loops != loops_rel,
                    900,
                    f"{args.observe:g} s of simulated time after the release",
                )
                page_texts["end"] = page_status(page)
                marks["end"] = rec.now()
                app.pause()
                found: list[str] = []  # the page draws the paused run where the server has it

                def drawn() -> bool:
                    found[:] = scene_errors(page, app)
                    return not found

                with contextlib.suppress(AssertionError):
                    wait_drawn(page, drawn, "the paused scene drawn", 60)
                scene_mismatch = found
                page.close()
            finally:
                browser.close()
    finally:
        rec.stop()
        messages = list(app.messages)
        app.stop()
        threading.excepthook = old_hook

    # -- report -----------------------------------------------------------------------------
    picked = bool(strokes) and all(s.verified for s in strokes)
    play_at, d0 = marks.get("play", 0.0), marks.get("drag_begin", 0.0)
    d1, end = marks.get("drag_end", 0.0), marks.get("end", rec.now())
    notes = sorted({n for _, st in rec.statuses for n in _notes(st)})
    errors = [m for m in messages if m.startswith("**Error:**")] + thread_errors + page_errors
    report = {
        "wall_s": round(time.monotonic() - t_start, 1),
        "speed": args.speed,
        "loop": not args.no_loop,
        "pick_verified": picked,
        "strokes": [asdict(s) for s in strokes],
        "phases": {
            "watching (Play → drag)": phase_stats(rec, play_at, d0),
            "dragging": phase_stats(rec, d0, d1),
            "after release": phase_stats(rec, d1, end),
        },
        "runs": summaries(rec),
        "status_notes_seen": notes,
        "page_status": page_texts,
        "messages": messages,
        "scene_mismatch_at_end": scene_mismatch,
        "errors": errors,
        "screenshots": shots,
    }
    (args.out / "report.json").write_text(json.dumps(report, indent=2, default=str))
    series = [asdict(s) for s in rec.samples if s.scenario == SCENARIO]
    (args.out / "samples.json").write_text(json.dumps(series, default=str))
    _print_report(report)
    return 0 if picked and not errors else 1


def _print_report(r: dict[str, Any]) -> None:
    print("\n== probe_pointer_drag report ==")
    print(
        f"wall time {r['wall_s']} s, speed × {r['speed']:g}, loop {r['loop']}, "
        f"pick verified: {r['pick_verified']}"
    )
    for s in r["strokes"]:
        print(
            f"stroke: plane normal {s['plane_normal']} toward link {s['target_link']} (plane "
            f"misses its centre by {s['plane_miss_m']} m), {len(s['pixels'])} mouse positions, "
            f"wall {s['wall'][0]:.0f}–{s['wall'][1]:.0f} s, t_sim {s['t_sim'][0]:.2f}–"
            f"{s['t_sim'][1]:.2f} s, page {s['page_fps']} frames/s, hand {s['start']} → "
            f"{s['end']} (aim {s['aim']}), closest to the link {s['closest_m']} m, "
            f"tries {s['tries']}" + (f" ({s['note']})" if s["note"] else "")
        )
    for name, ph in r["phases"].items():
        print(f"{name}: {ph}")
    for run in r["runs"]:
        print(f"run: {run}")
    print("status notes seen:", *r["status_notes_seen"], sep="\n  ")
    for k, v in r["page_status"].items():
        print(f"page status ({k}):\n    " + (v or "–").replace("\n", "\n    "))
    print("drawn scene vs server at the end:", r["scene_mismatch_at_end"] or "matches")
    print("errors:", r["errors"] or "none")
    print("screenshots:", *r["screenshots"], sep="\n  ")


if __name__ == "__main__":
    raise SystemExit(main())
