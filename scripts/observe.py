#!/usr/bin/env python3
"""Leave the demo open in a headless page, as a visitor would, and sample that it keeps moving.

    .venv/bin/python scripts/observe.py [--minutes 5] [--every 10] [--scenario two_link_hrc]
                                        [--shots docs] [--width 1400]

The demo runs as ``ellipsafe serve`` does (paced, Loop on) in this process; one Chromium page
stays open. Every ``--every`` seconds the script reads, from the page itself, where it draws the
robot's end-effector link and the agents (``tests/browser_scene.py``), and from the server the
simulated time and the loops so far; a sample "moved" when the drawn end-effector or an agent
moved more than 1 mm since the previous sample. Screenshots at the start, the middle and the end
go to ``--shots`` (observe_<k>.png). Prints a table and a one-line verdict; exits 1 when some
sample window saw nothing move.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.browser_scene import ARGS, CHROMIUM, drawn_poses, find_viewer, wait  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=5.0)
    p.add_argument("--every", type=float, default=10.0, help="seconds between samples")
    p.add_argument("--scenario", default="two_link_hrc")
    p.add_argument("--shots", type=Path, default=ROOT / "docs", help="folder of the screenshots")
    p.add_argument("--width", type=int, default=1400)
    args = p.parse_args(argv)

    from playwright.sync_api import sync_playwright

    from app.web.server import DemoApp

    app = DemoApp(args.scenario, host="127.0.0.1", port=0, paced=True, loop=True)
    rows: list[tuple[float, float, int, float, float, bool]] = []
    try:
        app.play()
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS, timeout=60_000)
            page = browser.new_page(viewport={"width": args.width, "height": 900})
            page.set_default_timeout(60_000)
            page.goto(app.url)
            find_viewer(page, 90)
            wait(lambda: drawn_poses(page, [app.scene.root]), 90, "the scene in the page")
            args.shots.mkdir(parents=True, exist_ok=True)
            t0 = time.monotonic()
            total = 60.0 * args.minutes
            shots = {0: 0.1 * total, 1: 0.5 * total}  # and observe_2.png at the end
            taken: set[int] = set()
            prev: tuple[np.ndarray, np.ndarray] | None = None
            while (elapsed := time.monotonic() - t0) < total:
                for k, at in shots.items():
                    if k not in taken and elapsed >= at:
                        taken.add(k)
                        try:
                            page.screenshot(path=str(args.shots / f"observe_{k}.png"))
                        except Exception as exc:  # a busy page: note it, keep observing
                            print(f"screenshot {k} failed: {exc}".splitlines()[0])
                ee, agents = _drawn(page, app)
                moved_ee = moved_agents = 0.0
                if prev is not None:
                    moved_ee = float(np.linalg.norm(ee - prev[0]))
                    if agents.shape == prev[1].shape:
                        moved_agents = float(np.abs(agents - prev[1]).max(initial=0.0))
                    else:
                        moved_agents = float("inf")  # another scenario
                prev = (ee, agents)
                moving = moved_ee > 1e-3 or moved_agents > 1e-3
                rows.append((elapsed, app.sim.t, app.loops, moved_ee, moved_agents, moving))
                time.sleep(max(0.0, args.every - (time.monotonic() - t0 - elapsed)))
            try:
                page.screenshot(path=str(args.shots / "observe_2.png"))
            except Exception as exc:
                print(f"screenshot 2 failed: {exc}".splitlines()[0])
            browser.close()
    finally:
        app.stop()
    print("| wall (s) | sim t (s) | loops | end-effector moved (m) | agents moved (m) | moving |")
    print("|---|---|---|---|---|---|")
    for wall, t, loops, de, da, moving in rows:
        yes = "yes" if moving else "NO"
        print(f"| {wall:.0f} | {t:.2f} | {loops} | {de:.3f} | {da:.3f} | {yes} |")
    still = [r for r in rows[1:] if not r[5]]
    print(
        f"{len(rows)} samples over {rows[-1][0]:.0f} s, {rows[-1][2]} loops; "
        + ("something moved between every two samples" if not still else f"{len(still)} still")
    )
    return 1 if still else 0


def _drawn(page, app) -> tuple[np.ndarray, np.ndarray]:
    """The page's drawn end-effector link position (3,) and agent centres (N_o, 3)."""
    root = app.scene.root
    poses = drawn_poses(page, [root])
    ee = next(
        (
            v["m"][:3, 3]
            for k, v in poses.items()
            if k.startswith(f"{root}/robot/") and k.endswith("/ee_link")
        ),
        np.full(3, np.nan),
    )
    n = app.agents.n_agents
    agents = np.array(
        [poses[f"{root}/agents/{i}"]["m"][:3, 3] for i in range(n) if f"{root}/agents/{i}" in poses]
    )
    return np.asarray(ee), agents


if __name__ == "__main__":
    sys.exit(main())
