"""Soak test of the browser demo: the real server, scripted like a busy visitor, for a while.

The demo runs in this process exactly as ``ellipsafe serve`` runs it (paced control and drawing
loops, on 127.0.0.1 and a free port) with a websocket client connected that reads everything the
server broadcasts (like a browser tab). A driver thread acts like the visitor, through the same
entry points as viser's callbacks: it drags agent groups (and the master robot's target) along
smooth paths at ~30 updates per second -- sometimes right into the robot --, toggles the SI
candidate, the formulation, S_a, k_msi, the sensor noise, the speed and the view, resumes
scripts, resets, and switches scenarios in a fixed cycle (``two_link_hrc`` → ``itri_hrc`` →
``two_link_rrc`` → ``itri_rrc``), one segment per scenario.

Printed figures: per segment the control steps, the replans against ⌈steps/T_c⌉ (the cadence),
the real-time factor, replan overruns and fallbacks; overall the errors (any ``**Error:**``
message, planner errors, dead threads, uncaught exceptions) and the resident memory (RSS, after a
garbage collection) at the end of every full cycle of scenarios, with the growth from the end of
the first cycle (the baseline: every scenario compiled once) to the end.

Run: ``.venv/bin/python scripts/soak.py --minutes 10`` (``--help`` for the options). Exit code 0
when no error occurred and the cadence held in every segment, 1 otherwise.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import gc
import json
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

CYCLE = ("two_link_hrc", "itri_hrc", "two_link_rrc", "itri_rrc")
QUAT_ID = np.array([1.0, 0.0, 0.0, 0.0])
DRAG_HZ = 30.0


def rss_mb() -> float:
    """Resident set size of this process (MB)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):  # not Linux
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10


@dataclass
class Segment:
    """One scenario's stretch of the soak (until the next switch or reset)."""

    scenario: str
    Tc: int
    dt: float
    steps: int
    replans: int
    wall_s: float
    overruns: int
    fallbacks: int

    @property
    def expected_replans(self) -> int:
        return math.ceil(self.steps / self.Tc)

    @property
    def cadence_ok(self) -> bool:
        return abs(self.replans - self.expected_replans) <= 1

    @property
    def rtf(self) -> float:
        return self.steps * self.dt / self.wall_s if self.wall_s > 0 else float("nan")


@dataclass
class SoakReport:
    """Figures of a soak run."""

    seconds: float
    segments: list[Segment] = field(default_factory=list)
    rss_mb: list[float] = field(default_factory=list)  # start, after every cycle, end
    errors: list[str] = field(default_factory=list)
    actions: dict[str, int] = field(default_factory=dict)
    client_messages: int = 0

    @property
    def steps(self) -> int:
        return sum(s.steps for s in self.segments)

    @property
    def replans(self) -> int:
        return sum(s.replans for s in self.segments)

    @property
    def expected_replans(self) -> int:
        return sum(s.expected_replans for s in self.segments)

    @property
    def cadence_ok(self) -> bool:
        return all(s.cadence_ok for s in self.segments)

    @property
    def rss_growth_mb(self) -> float:
        """RSS at the end minus RSS after the first full cycle (NaN before two cycles)."""
        return self.rss_mb[-1] - self.rss_mb[1] if len(self.rss_mb) > 2 else float("nan")

    @property
    def rss_growth_late_mb(self) -> float:
        """RSS at the end minus RSS after the second cycle (NaN before three cycles)."""
        return self.rss_mb[-1] - self.rss_mb[2] if len(self.rss_mb) > 3 else float("nan")

    def summary(self) -> dict[str, Any]:
        return {
            "seconds": round(self.seconds, 1),
            "segments": len(self.segments),
            "steps": self.steps,
            "replans": self.replans,
            "expected_replans": self.expected_replans,
            "cadence_ok": self.cadence_ok,
            "rtf_median": float(np.median([s.rtf for s in self.segments])),
            "overruns": sum(s.overruns for s in self.segments),
            "fallbacks": sum(s.fallbacks for s in self.segments),
            "errors": len(self.errors),
            "rss_mb": [round(x, 1) for x in self.rss_mb],
            "rss_growth_mb": round(self.rss_growth_mb, 1),
            "rss_growth_late_mb": round(self.rss_growth_late_mb, 1),
            "actions": dict(self.actions),
            "client_messages": self.client_messages,
        }

    def lines(self) -> list[str]:
        out = [
            f"{'scenario':14s} {'Tc':>2s} {'steps':>6s} {'replans':>7s} {'⌈steps/Tc⌉':>10s} "
            f"{'RTF':>5s} {'overruns':>8s} {'fallbacks':>9s}"
        ]
        for s in self.segments:
            flag = "" if s.cadence_ok else "  <-- cadence"
            out.append(
                f"{s.scenario:14s} {s.Tc:2d} {s.steps:6d} {s.replans:7d} {s.expected_replans:10d} "
                f"{s.rtf:5.2f} {s.overruns:8d} {s.fallbacks:9d}{flag}"
            )
        sm = self.summary()
        out += [
            f"total: {sm['steps']} steps, {sm['replans']} replans (⌈steps/Tc⌉: "
            f"{sm['expected_replans']}), cadence {'held' if sm['cadence_ok'] else 'BROKEN'}, "
            f"median RTF {sm['rtf_median']:.2f}, {sm['overruns']} overruns, "
            f"{sm['fallbacks']} fallbacks, {sm['errors']} errors in {sm['seconds']:.0f} s",
            f"RSS (MB) at start, after each cycle and at the end: {sm['rss_mb']}; growth after "
            f"the first cycle: {sm['rss_growth_mb']:+.1f} MB, after the second: "
            f"{sm['rss_growth_late_mb']:+.1f} MB",
            f"actions: {sm['actions']}; messages read by the client: {sm['client_messages']}",
        ]
        out += [f"error: {e}" for e in self.errors[:20]]
        return out


class _Client:
    """A websocket client that keeps reading what the server sends (a browser tab's role)."""

    def __init__(self, url: str) -> None:
        import msgspec
        import viser
        from websockets.sync.client import connect

        self.ws = connect(
            url.replace("http://", "ws://"),
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            max_size=None,
            open_timeout=10,
        )
        camera = {
            "type": "ViewerCameraMessage",
            "wxyz": [1.0, 0.0, 0.0, 0.0],
            "position": [1.5, 1.5, 1.5],
            "fov": 1.0,
            "near": 0.01,
            "far": 100.0,
            "image_height": 720,
            "image_width": 1280,
            "look_at": [0.0, 0.0, 0.0],
            "up_direction": [0.0, 0.0, 1.0],
        }
        self.ws.send(msgspec.msgpack.encode(camera))  # from now on viser counts it as a client
        self.received = 0
        self._thread = threading.Thread(target=self._read, name="soak-client", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        with contextlib.suppress(Exception):  # closed at the end
            for _ in self.ws:
                self.received += 1

    def close(self) -> None:
        self.ws.close()
        self._thread.join(timeout=5)


class _Driver:
    """The scripted visitor (runs in its own thread, like viser's callback pool)."""

    def __init__(self, app: Any, rng: np.random.Generator, report: SoakReport) -> None:
        self.app, self.rng, self.report = app, rng, report
        self.stop = threading.Event()
        self.busy = threading.Lock()  # held during an action; a scenario switch waits for it

    def count(self, what: str) -> None:
        self.report.actions[what] = self.report.actions.get(what, 0) + 1

    def _target(self) -> np.ndarray:
        """Where to drag: near the robot's links (sometimes onto one), in 3-D coordinates."""
        app, rng = self.app, self.rng
        with app.state_lock:
            sim = app.sim
            n = sim.robot.n
            centers = sim.robot.link_state(sim.z[:n], sim.z[n:]).center
            m = sim.robot.task_dim
        onto = rng.random() < 0.25
        base = centers[rng.integers(len(centers))]
        p = base + (0.0 if onto else rng.normal(0.0, 0.25, m))
        return np.concatenate([p, np.zeros(3 - m)]) if m == 2 else p

    def drag(self) -> None:
        app, rng = self.app, self.rng
        group = str(rng.choice(sorted(app.agents.groups)))
        start = app.agents.anchors()[group].position
        start = np.concatenate([start, np.zeros(3 - len(start))])
        end = self._target()
        n = int(rng.integers(10, 40))
        app.on_drag(group, "start", start, QUAT_ID)
        for s in np.linspace(0.0, 1.0, n)[1:]:
            if self.stop.is_set():
                break
            app.on_drag(group, "update", (1 - s) * start + s * end, QUAT_ID)
            time.sleep(1.0 / DRAG_HZ)
        app.on_drag(group, "end", end, QUAT_ID)
        self.count("drag")
        # the app applies queued drag events at its next step or frame; wait for that, so that a
        # scenario switch cannot overtake them (app/web keeps them across a switch)
        deadline = time.monotonic() + 10.0  # (a loaded machine draws late)
        while app._drag_events and time.monotonic() < deadline:
            time.sleep(0.01)

    def toggle(self) -> None:
        panel, rng = self.app.panel, self.rng
        k = int(rng.integers(9))
        if k == 0:
            panel.candidate.value = str(rng.choice(["1 (3.14)", "2 (3.16)"]))
            self.count("candidate")
        elif k == 1:
            panel.formulation.value = str(rng.choice(["QPS", "QP"]))
            self.count("formulation")
        elif k == 2:
            panel.S_a.value = str(rng.choice([0.8, 1.0, 1.5]))
            self.count("S_a")
        elif k == 3:
            panel.k_msi.value = str(rng.choice([10.0, 25.0, 50.0]))
            self.count("k_msi")
        elif k == 4:
            panel.show_ellipsoids.value = bool(rng.integers(2))
            panel.show_contours.value = bool(rng.integers(2))
            self.count("view")
        elif k == 5:
            panel.resume.value = True
            self.count("resume")
        elif k == 6:
            panel.speed.value = float(rng.choice([1.0, 1.0, 1.5]))
            self.count("speed")
        elif k == 7:
            from app.web.labels import NOISE_MODES

            panel.noise.value = str(rng.choice(list(NOISE_MODES)))
            panel.sigma.value = float(rng.choice([0.002, 0.005, 0.01]))
            self.count("sensor")
        else:
            panel.run.value = "Pause"
            time.sleep(0.2)
            panel.run.value = "Play"
            self.count("pause-play")

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                with self.busy:
                    if self.rng.random() < 0.5:
                        self.drag()
                    else:
                        self.toggle()
            except Exception as exc:  # the app's own callbacks never raise: this is an error
                self.report.errors.append(f"driver: {type(exc).__name__}: {exc}")
            self.stop.wait(float(self.rng.uniform(0.05, 0.4)))


def _close_segment(app: Any, started: float, report: SoakReport) -> None:
    with app.state_lock:
        report.segments.append(
            Segment(
                scenario=app.scenario.name,
                Tc=app.scenario.Tc,
                dt=app.scenario.dt,
                steps=app.sim.step_index,
                replans=app.replans_seen,
                wall_s=time.perf_counter() - started,
                overruns=app.overruns,
                fallbacks=app.fallbacks,
            )
        )


def run_soak(
    seconds: float,
    *,
    segment_s: float = 30.0,
    seed: int = 0,
    client: bool = True,
    progress: bool = False,
) -> SoakReport:
    """Run the server for about ``seconds`` (``round(seconds / segment_s)`` scenario segments of
    ``segment_s`` each, plus the switches) with the scripted visitor; see the module docstring."""
    from app.web.server import DemoApp

    report = SoakReport(seconds=seconds)
    rng = np.random.default_rng(seed)
    uncaught: list[str] = []
    old_hook = threading.excepthook

    def hook(args: threading.ExceptHookArgs) -> None:
        uncaught.append(f"thread {args.thread.name if args.thread else '?'}: {args.exc_value!r}")
        old_hook(args)

    threading.excepthook = hook
    app = DemoApp(CYCLE[0], host="127.0.0.1", port=0, paced=True)
    report_fn = app.report

    def reporting(message: str, *, error: bool = False) -> None:
        if error:
            report.errors.append(message)
        report_fn(message, error=error)

    app.report = reporting  # type: ignore[method-assign]
    viewer = _Client(app.url) if client else None
    driver = _Driver(app, rng, report)
    thread = threading.Thread(target=driver.run, name="soak-driver", daemon=True)
    t0 = time.perf_counter()
    try:
        gc.collect()
        report.rss_mb.append(rss_mb())
        app.play()
        thread.start()
        segments = max(1, round(seconds / segment_s))
        for k in range(1, segments + 1):
            started = time.perf_counter()
            time.sleep(segment_s)
            if not all(th.is_alive() for th in app._threads):
                report.errors.append("a loop thread died")
                break
            _close_segment(app, started, report)
            if progress:
                s = report.segments[-1]
                print(
                    f"[{time.perf_counter() - t0:6.0f} s] {s.scenario}: {s.steps} steps, "
                    f"{s.replans} replans (expected {s.expected_replans}), RTF {s.rtf:.2f}, "
                    f"RSS {rss_mb():.0f} MB, errors {len(report.errors)}",
                    flush=True,
                )
            if k % len(CYCLE) == 0:
                gc.collect()
                report.rss_mb.append(rss_mb())
            if k == segments:
                break
            # next scenario, between two actions of the visitor (a drag in flight would name a
            # group of the old scenario)
            with driver.busy:
                app.panel.scenario.value = CYCLE[k % len(CYCLE)]
                app.play()
            if app.scenario.name != CYCLE[k % len(CYCLE)]:
                report.errors.append(f"scenario switch to {CYCLE[k % len(CYCLE)]} failed")
    finally:
        driver.stop.set()
        thread.join(timeout=10)
        if viewer is not None:
            report.client_messages = viewer.received
            viewer.close()
        app.stop()
        threading.excepthook = old_hook
    report.seconds = time.perf_counter() - t0
    gc.collect()
    report.rss_mb.append(rss_mb())  # at the end (after the server stopped)
    report.errors += uncaught
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="duration (default 10)")
    parser.add_argument("--segment", type=float, default=30.0, help="seconds per scenario")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-client", action="store_true", help="no websocket client")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)
    report = run_soak(
        60.0 * args.minutes,
        segment_s=args.segment,
        seed=args.seed,
        client=not args.no_client,
        progress=True,
    )
    print("\n".join(report.lines()), flush=True)
    if args.json is not None:
        doc = report.summary() | {
            "segments_detail": [
                dataclasses.asdict(s) | {"expected_replans": s.expected_replans, "rtf": s.rtf}
                for s in report.segments
            ],
            "error_messages": report.errors,
        }
        args.json.write_text(json.dumps(doc, indent=2))
    return 0 if report.cadence_ok and not report.errors else 1


if __name__ == "__main__":
    sys.exit(main())
