"""End to end in a real browser: Debian's Chromium, driven by Playwright (sync API).

The demo runs paced in this process. In the page:

* it connects and draws the robot, its ellipsoids and the agents where the simulation has them,
  and a click on the SI candidate control or the Sensor dropdown changes the server's planner,
  which a second browser connecting later also shows; "Play" starts the shared run;
* a page that stays open switches every scenario to every other one: after each switch the
  drawn robot's link frames equal the simulation's forward kinematics within 1 mm, every agent
  ellipsoid's drawn shape and orientation match the ground truth, and no node of an earlier
  scenario is left (:mod:`tests.browser_scene` reads the page's three.js objects);
* looping: the run starts again within 5 s of reaching its goal, and the page draws the robot
  back at its start;
* it explains itself (tab title, heading, the scenario's description, the legend, labels linked
  to their fields) and fits an 800 px window (the plot panel starts minimised); the jerk plot at
  rest keeps a minimum span and hovering a plot does not resize it.

Every wait is for a state (of the server or of the page), never a fixed time, so the tests hold
on a loaded machine. Screenshots go to a temporary folder; with ``ELLIPSAFE_SCREENSHOTS=1`` they
replace the README's pictures (docs/screenshot.png, docs/screenshot_800.png).

Skipped when /usr/bin/chromium (or Playwright) is missing, unless the environment variable CI is
set: then it fails.
"""

from __future__ import annotations

import contextlib
import itertools
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.browser_scene import (
    ARGS,
    CHROMIUM,
    PAGE_TIMEOUT_MS,
    choose,
    click_until,
    close_notifications,
    drawn_poses,
    find_viewer,
    hierholzer_walk,
    scene_errors,
    top_level_nodes,
    wait,
    wait_drawn,
)

DOCS = Path(__file__).resolve().parents[2] / "docs"
CONNECT_MS = 180_000  # a first load and replay beside another open page: 90 s was short at load 29

pytestmark = pytest.mark.browser


def _require(ok: bool, why: str) -> None:
    if ok:
        return
    if os.environ.get("CI"):
        pytest.fail(f"{why} (required when CI is set)")
    pytest.skip(why)


def _picture(tmp_path: Path, name: str) -> Path:
    """Where a screenshot goes: docs/ on request (ELLIPSAFE_SCREENSHOTS=1), else a temp folder."""
    if os.environ.get("ELLIPSAFE_SCREENSHOTS") == "1":
        DOCS.mkdir(exist_ok=True)
        return DOCS / name
    return tmp_path / name


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    _require(Path(CHROMIUM).exists(), f"{CHROMIUM} not found")
    try:
        from playwright.sync_api import expect, sync_playwright
    except ImportError:
        _require(False, "playwright is not installed")
        raise
    expect.set_options(timeout=PAGE_TIMEOUT_MS)
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS, timeout=30_000)
        try:
            yield b
        finally:
            b.close()


#: Pages opened by the running test, closed after it: a page left open keeps rendering its
#: scene in software WebGL and slowed the later tests of the module (the narrow-window test
#: took 282 s behind three open pages, 46 s alone).
_PAGES: list[Any] = []


@pytest.fixture(autouse=True)
def _close_pages() -> Iterator[None]:
    yield
    while _PAGES:
        with contextlib.suppress(Exception):  # closed by the test already
            _PAGES.pop().close()


def _open(browser: Any, app: Any, width: int = 1400, height: int = 900) -> Any:
    """A page on the demo, connected, with its replay drawn and notifications closed."""
    from playwright.sync_api import expect

    page = browser.new_page(viewport={"width": width, "height": height})
    _PAGES.append(page)
    page.set_default_timeout(PAGE_TIMEOUT_MS)
    page.goto(app.url)
    expect(page.get_by_text("Connected", exact=True)).to_be_visible(timeout=CONNECT_MS)
    expect(page.get_by_text("Connecting...")).to_have_count(0, timeout=CONNECT_MS)
    find_viewer(page, CONNECT_MS / 1e3)
    wait(lambda: app.scene.root in top_level_nodes(page), 60, "the scenario's nodes in the page")
    return page


def _screenshot(page: Any, path: Path, tries: int = 3) -> None:
    """A screenshot; a busy software-rendered page sometimes gives no frame in time: retried."""
    for k in range(tries):
        try:
            page.screenshot(path=str(path), timeout=60_000)
            return
        except Exception:
            if k == tries - 1:
                raise


def _settled(app: Any, cond: Callable[[], Any]) -> Callable[[], Any]:
    """``cond`` read under the demo's state lock. A GUI callback changes the simulation under
    that lock in several assignments (``set_noise``: the mode, then the estimator, then the
    sensor); read without it, a loaded machine let the test see the new mode while the sensor
    was still None."""

    def check() -> Any:
        with app.state_lock:
            return cond()

    return check


@pytest.fixture
def demo() -> Iterator[Any]:
    from app.web.server import DemoApp

    app = DemoApp("two_link_hrc", host="127.0.0.1", port=0, paced=True, loop=True)  # as serve
    try:
        yield app
    finally:
        app.stop()


def test_demo_in_a_real_browser(browser: Any, demo: Any, tmp_path: Path) -> None:
    from playwright.sync_api import expect

    app = demo
    page = _open(browser, app)
    wait(lambda: len(app.server.get_clients()) >= 1, 10, "the client to register")
    root = app.scene.root

    # the page holds this scenario's nodes (the three.js objects viser drew), drawn where the
    # simulation is
    names = set(drawn_poses(page, [root]))
    for node in ("robot", "ellipsoids", "agents", "handles", "plan", "trace", "markers/goal"):
        assert f"{root}/{node}" in names, node
    assert sum(n.startswith(f"{root}/robot/") for n in names) >= app.sim.robot.n  # URDF frames
    wait_drawn(page, lambda: not scene_errors(page, app), "the start drawn")

    # a click on the candidate control changes the planner on the server
    assert app.sim.config.safety.candidate == 1
    choose(page, "SI candidate", "2 (3.16)", _settled(app, lambda: app.sim.options.candidate == 2))
    assert app.sim.config.safety.candidate == 2

    # the Sensor folder's dropdown switches the noise handling on the server
    assert app.sim.mode is None
    choose(page, "Noise", "kf: Kalman filter (6.1)", _settled(app, lambda: app.sim.mode == "kf"))
    assert app.sim.sensor is not None and app.sim.sensor.sigma == 0.005
    choose(page, "Noise", "off (exact sensing)", _settled(app, lambda: app.sim.mode is None))
    assert app.sim.sensor is None

    # a second browser connecting mid-run sees the shared state
    late = _open(browser, app)
    expect(late.get_by_label("SI candidate")).to_have_value("2 (3.16)")
    late.close()

    # "Play" clicked in the page starts the shared run (paced to real time); a picture of it
    # paused at t ≈ 1.1 s (the left hand reaching out, the robot on its way)
    assert app.sim.t == 0.0
    click_until(
        page,
        page.get_by_role("button", name="Play", exact=True),
        _settled(app, lambda: app.playing),
        "Play",
    )
    wait(lambda: app.sim.t >= 1.1, 60, "1.1 s of simulated time")
    app.pause()
    wait_drawn(page, lambda: not scene_errors(page, app), "the paused frame drawn")
    close_notifications(page)
    page.mouse.move(700, 880)  # no hover highlights in the picture
    shot = _picture(tmp_path, "screenshot.png")
    _screenshot(page, shot)
    assert shot.stat().st_size > 10_000


#: The thesis's four scenarios: every ordered pair is switched. The real arms' scenarios are each
#: switched into and out of once (every pair of all eight would be 56 switches of URDF meshes).
THESIS_SCENARIOS = ("two_link_hrc", "two_link_rrc", "itri_hrc", "itri_rrc")


def test_every_scenario_switch_draws_the_simulation(browser: Any, demo: Any) -> None:
    """A page that stays open: every ordered pair of the thesis's scenarios, then every other
    scenario in and out. After each switch (made in the page's dropdown) the drawn scene equals
    the simulation's state within 1 mm."""
    from planner.scenario.loader import list_scenarios

    app = demo
    page = _open(browser, app)
    names = list_scenarios()
    core = [n for n in THESIS_SCENARIOS if n in names]
    walk = hierholzer_walk([app.scenario.name, *(n for n in core if n != app.scenario.name)])
    assert walk[0] == app.scenario.name and len(walk) == 13  # 12 switches
    others = [n for n in names if n not in core]
    walk = [*walk, *others, walk[-1]] if others else walk
    pairs = set()
    for prev, name in itertools.pairwise(walk):
        choose(page, "Scenario", name, _settled(app, lambda n=name: app.scenario.name == n))
        app.advance(30)  # the robot and the agents away from their start poses
        assert app.sim.log.steps[-1].q.any()
        errors: list[str] = []

        def drawn(errors: list[str] = errors) -> bool:
            errors[:] = scene_errors(page, app)
            return not errors

        try:
            wait_drawn(page, drawn, f"{prev} → {name} drawn")
        except AssertionError:
            raise AssertionError(f"{prev} → {name}: {errors[:8]}") from None
        pairs.add((prev, name))
    assert {(a, b) for a in core for b in core if a != b} <= pairs
    assert {n for pair in pairs for n in pair} == set(names)


def test_the_run_loops_within_5_s_of_the_goal(browser: Any) -> None:
    """Loop on: the run reaches its goal, the script is over, and it starts again within 5 s
    (wall clock); the page then draws the robot back at its start, the status counts the loop."""
    import time

    from playwright.sync_api import expect

    from app.web.server import DemoApp

    app = DemoApp("two_link_hrc", host="127.0.0.1", port=0, paced=True, loop=True)
    try:
        page = _open(browser, app)
        expect(page.get_by_label("Loop")).to_be_checked()
        app.play()

        def goal() -> bool:
            with app.state_lock:
                sim = app.sim
                return sim.at_goal(sim.z) and sim.t >= app.script_end()

        wait(goal, 120, "the goal reached with the script over")
        at_goal = time.monotonic()
        wait(lambda: app.loops >= 1, 30, "the loop to restart")
        took = time.monotonic() - at_goal
        assert took <= 5.0, f"restarted {took:.1f} s after the goal"
        app.pause()
        with app.state_lock:
            start = np.asarray(app.scenario.q_start)
            assert np.abs(app.sim.z[: len(start)] - start).max() < 0.2  # back near the start
        wait_drawn(page, lambda: not scene_errors(page, app), "the restarted run drawn")
        expect(page.get_by_text("loop 2", exact=False).first).to_be_visible()
    finally:
        app.stop()


def test_the_page_explains_itself_and_fits_a_narrow_window(
    browser: Any, demo: Any, tmp_path: Path
) -> None:
    from playwright.sync_api import expect

    from app.web.page import TITLE

    app = demo
    wide = _open(browser, app)
    assert wide.title() == TITLE
    expect(wide.get_by_text("ellipsafe: a robot arm that plans around people")).to_be_visible()
    expect(wide.get_by_text("Scenario two_link_hrc.", exact=False)).to_be_visible()
    expect(wide.get_by_text("planned end-effector path over the horizon")).to_have_count(1)
    fields = wait(lambda: _labelled_fields(wide), 60, "the labels linked to their fields")
    for label in ("S_a", "k_msi", "α"):  # text fields (viser gives them no id: app.page does)
        assert fields.get(label) == "INPUT", fields
    # the jerk plot at rest: a minimum span, not a band of rounding noise
    spans = wait(lambda: _chart_spans(wide), 20, "the charts")
    assert min(spans) >= 1.0, spans
    # hovering the SI plot leaves every chart its height (the legend no longer wraps)
    before = _chart_heights(wide)
    box = wide.locator(".uplot").first.bounding_box()
    wide.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    wide.wait_for_timeout(300)  # a hover has no server state to wait for
    assert _chart_heights(wide) == before
    wide_canvas = _canvas_width(wide)
    wide.close()

    narrow = _open(browser, app, width=800)
    wait(lambda: _canvas_width(narrow) >= 350, 60, "the plot panel minimised at 800 px")
    assert wide_canvas <= 1400 - 600  # both panels docked in the wide page
    close_notifications(narrow)
    narrow.mouse.move(400, 880)
    shot = _picture(tmp_path, "screenshot_800.png")
    _screenshot(narrow, shot)
    assert shot.stat().st_size > 10_000


def _labelled_fields(page: Any) -> dict[str, str] | None:
    """Label text -> tag of the element its ``for`` names (None until S_a, k_msi and α have one;
    a button group's label names none)."""
    found = page.evaluate(
        """() => Object.fromEntries(Array.from(document.querySelectorAll('label[for]'))
              .map(l => [l.textContent, (document.getElementById(l.htmlFor) || {}).tagName]))"""
    )
    return found if found and all(found.get(k) for k in ("S_a", "k_msi", "α")) else None


def _chart_spans(page: Any) -> list[float] | None:
    spans = page.evaluate(
        """() => Object.values((window.__viserTestpoints || {}).uplots || {})
              .map(t => t.chart.scales.y.max - t.chart.scales.y.min)"""
    )
    return spans if spans and len(spans) == 3 else None


def _chart_heights(page: Any) -> list[float]:
    return page.evaluate(
        "() => Array.from(document.querySelectorAll('.uplot')).map(e => e.offsetHeight)"
    )


def _canvas_width(page: Any) -> float:
    return float(page.evaluate("() => document.querySelector('canvas').clientWidth"))
