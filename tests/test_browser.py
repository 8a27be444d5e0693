"""End to end in a real browser: Debian's Chromium, driven by Playwright (sync API).

The demo runs paced in this process; the page must connect, hold the robot and the ellipsoid nodes
in its scene tree (viser's own scene-tree table, read from the page), and a click on the SI
candidate control in the page must change the server's planner, which a second browser connecting
later also shows. A screenshot of the running demo is saved to docs/screenshot.png.

Skipped when /usr/bin/chromium (or Playwright) is missing, unless the environment variable CI is
set: then it fails.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

CHROMIUM = Path("/usr/bin/chromium")
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
SCREENSHOT = Path(__file__).resolve().parent.parent / "docs" / "screenshot.png"

pytestmark = pytest.mark.browser


def _require(ok: bool, why: str) -> None:
    if ok:
        return
    if os.environ.get("CI"):
        pytest.fail(f"{why} (required when CI is set)")
    pytest.skip(why)


def _wait(cond, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


def test_demo_in_a_real_browser() -> None:
    _require(CHROMIUM.exists(), f"{CHROMIUM} not found")
    try:
        from playwright.sync_api import expect, sync_playwright
    except ImportError:
        _require(False, "playwright is not installed")
        raise
    from app.server import DemoApp

    expect.set_options(timeout=25_000)  # a loaded 2-core CI machine renders slowly
    app = DemoApp("two_link_hrc", host="127.0.0.1", port=0, paced=True)
    try:
        with sync_playwright() as pw:  # the run starts paused, at t = 0
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=ARGS, timeout=20_000)
            try:
                page = browser.new_page(viewport={"width": 1400, "height": 900})
                page.set_default_timeout(25_000)
                page.goto(app.url)
                # connected: the status line says so and "Connecting..." is gone
                expect(page.get_by_text("Connected", exact=True)).to_be_visible()
                expect(page.get_by_text("Connecting...")).to_have_count(0, timeout=10_000)
                _wait(lambda: len(app.server.get_clients()) >= 1, 10, "the client to register")

                # the scene tree in the page holds the robot, its ellipsoids and the agents
                page.locator("svg.tabler-icon-adjustments").first.click()
                for node in ("/robot", "/ellipsoids", "/agents", "/handles", "/plan"):
                    expect(page.locator(f'[data-scene-node="{node}"]')).to_have_count(1)
                page.locator('[data-scene-node="/ellipsoids"]').click()
                n_links = app.sim.robot.n_ell
                for j in range(n_links):
                    expect(page.locator(f'[data-scene-node="/ellipsoids/link{j}"]')).to_have_count(
                        1
                    )
                page.locator('[data-scene-node="/robot"]').click()
                assert page.locator('[data-scene-node^="/robot/"]').count() >= 1  # URDF frames
                page.locator("svg.tabler-icon-arrow-back").first.click()

                # a click on the candidate control changes the planner on the server
                assert app.sim.config.safety.candidate == 1
                page.get_by_label("SI candidate").click()
                page.get_by_role("option", name="2 (3.16)").click()
                _wait(
                    lambda: app.sim.config.safety.candidate == 2,
                    10,
                    "the server's SI candidate to become 2",
                )
                assert app.sim.options.candidate == 2

                # the Sensor folder's dropdown switches the noise handling on the server
                assert app.sim.mode is None
                page.get_by_label("Noise").click()
                page.get_by_role("option", name="kf: Kalman filter (6.1)").click()
                _wait(lambda: app.sim.mode == "kf", 10, "the server's noise handling to become kf")
                assert app.sim.sensor is not None and app.sim.sensor.sigma == 0.005
                page.get_by_label("Noise").click()  # and back: the picture shows exact sensing
                page.get_by_role("option", name="off (exact sensing)").click()
                _wait(lambda: app.sim.mode is None, 10, "the server's sensing to become exact")
                assert app.sim.sensor is None

                # a second browser connecting mid-run sees the shared state
                late = browser.new_page(viewport={"width": 1400, "height": 900})
                late.goto(app.url)
                expect(late.get_by_label("SI candidate")).to_have_value("2 (3.16)", timeout=20_000)
                late.close()

                # "Play" clicked in the page starts the shared run (paced to real time); keep a
                # picture of it paused at t ≈ 1.1 s (the left hand reaching out, the robot on its
                # way)
                assert app.sim.t == 0.0
                page.get_by_role("button", name="Play", exact=True).click()
                _wait(lambda: app.playing, 10, "the server to play")
                _wait(lambda: app.sim.t >= 1.1, 30, "1.1 s of simulated time")
                app.pause()  # (from here: a click in the page lands a few steps later)
                time.sleep(1.0)  # the last frame and plots reach the page
                for close in page.locator(".mantine-Notification-closeButton").all():
                    close.click()
                page.mouse.move(700, 880)  # no hover highlights in the picture
                time.sleep(0.5)
                SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(SCREENSHOT))
                assert SCREENSHOT.stat().st_size > 10_000
            finally:
                browser.close()
    finally:
        app.stop()
