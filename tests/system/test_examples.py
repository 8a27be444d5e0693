"""Every script in examples/ runs, from the fresh non-editable install (tests/conftest.py) and a
folder outside the checkout, with its steps capped; what it prints or writes is checked.

00's log is compared with the same run made here in-process (the checkout's planner): the steps
must be identical, so the example writes what ``ellipsafe run`` writes.
"""

from __future__ import annotations

import json
import re
import socket
import subprocess
import time
import urllib.request
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from tests.conftest import Install

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
S_A = 1.0  # two_link_hrc's threshold, the one the examples use
VIOLATION_TOL = 1e-3  # planner.run_log.VIOLATION_TOL
MAX_LINES = 46  # "each under ~40 lines"


def example(name: str) -> str:
    path = EXAMPLES / name
    assert path.is_file(), path
    return str(path)


def number(pattern: str, text: str) -> float:
    match = re.search(pattern, text)
    assert match, f"{pattern!r} not in:\n{text}"
    return float(match.group(1))


def test_examples_are_numbered_and_short() -> None:
    names = sorted(p.name for p in EXAMPLES.glob("*.py"))
    assert names == [
        "00_headless_run.py",
        "01_single_replan.py",
        "02_custom_agents.py",
        "03_viser_live.py",
    ]
    for name in names:
        lines = (EXAMPLES / name).read_text().splitlines()
        assert len(lines) <= MAX_LINES, (name, len(lines))
        assert lines[0].startswith('"""'), name  # says what it shows


def test_00_headless_run_writes_the_log_of_ellipsafe_run(
    fresh_install: Install, tmp_path: Path
) -> None:
    from app.report import log_document
    from planner import RunOptions, Simulation, load_scenario

    out = tmp_path / "out"
    res = fresh_install.run(
        fresh_install.python, example("00_headless_run.py"), "--steps", "30", "--out", str(out)
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert "two_link_hrc: 30 steps" in res.stdout
    log = json.loads((out / "log.json").read_text())
    assert json.loads((out / "summary.json").read_text()) == log["summary"]
    sim = Simulation(load_scenario("two_link_hrc"), RunOptions(stop_at_goal=False))
    sim.run(30)
    reference = json.loads(json.dumps(log_document(sim)))  # as written: lists, None for NaN
    assert log["steps"] == reference["steps"]
    assert log["agents"] == reference["agents"]
    assert log["params"] == reference["params"] and log["goal"] == reference["goal"]


def test_01_single_replan(fresh_install: Install) -> None:
    res = fresh_install.run(fresh_install.python, example("01_single_replan.py"))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Traceback" not in res.stderr and "Warning" not in res.stderr, res.stderr
    assert "fallback None" in res.stdout, res.stdout  # a verified plan, not a brake
    si = number(r"evaluated again\): max ([0-9.]+)", res.stdout)
    assert 0.5 < si <= S_A + 1e-4, res.stdout  # the hand is close and the plan keeps S_a
    d0 = number(r"distance to the goal: ([0-9.]+) m", res.stdout)
    dN = number(r"-> ([0-9.]+) m after", res.stdout)
    assert dN < d0, res.stdout


def test_02_custom_agents(fresh_install: Install) -> None:
    res = fresh_install.run(fresh_install.python, example("02_custom_agents.py"), "--steps", "60")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    assert res.stdout.startswith("60 steps"), res.stdout
    si = number(r"max SI ([0-9.]+)", res.stdout)
    assert 0.0 < si <= S_A + VIOLATION_TOL, res.stdout
    assert "0 steps above S_a" in res.stdout
    bad = fresh_install.run(fresh_install.python, example("02_custom_agents.py"), "--steps", "0")
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert "--steps must be at least 1" in bad.stderr.splitlines()[-1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_03_viser_live_serves_and_stops_by_itself(fresh_install: Install, tmp_path: Path) -> None:
    port, seconds = _free_port(), 6.0
    log = tmp_path / "03.log"
    with log.open("w") as out:
        proc = subprocess.Popen(
            [
                fresh_install.python,
                example("03_viser_live.py"),
                "--port",
                str(port),
                "--seconds",
                str(seconds),
            ],
            cwd=fresh_install.elsewhere,
            env=fresh_install.env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
        try:
            page = b""
            t0 = time.monotonic()
            while not page and proc.poll() is None and time.monotonic() - t0 < 120:
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as r:
                        page = r.read(4000) if r.status == 200 else b""
                except OSError:
                    time.sleep(0.2)
            assert b"<html" in page.lower(), log.read_text()
            code = proc.wait(seconds + 60)  # it stops by itself
        except subprocess.TimeoutExpired:
            pytest.fail(f"still running long after --seconds {seconds:g}:\n{log.read_text()}")
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
    text = log.read_text()
    assert code == 0, text
    assert "Traceback" not in text
    steps = number(r"stopped after (\d+) steps", text)
    assert steps > 0
    assert number(r"max SI ([0-9.]+)", text) <= S_A + VIOLATION_TOL
