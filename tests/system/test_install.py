"""``pip install .`` (non-editable) into a fresh virtual environment, then use it from elsewhere.

What a person who installs ellipsafe as a library gets: the wheel must carry the shipped robots
and scenarios (pyproject.toml maps ``robots/`` and ``static_scenarios/`` to ``planner/_data/``),
so that from a folder outside the checkout, with no ``ELLIPSAFE_ROOT``, ``ellipsafe run
two_link_hrc`` works and ``ellipsafe serve`` answers HTTP; ``ELLIPSAFE_ROOT`` and scenario files
given by path keep working in that install.

How the fresh install is made (and how long it takes): ``fresh_install`` in tests/conftest.py.
"""

from __future__ import annotations

import json
import shutil
import signal
import socket
import subprocess
import time
import urllib.request
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tests.conftest import Install

ROOT = Path(__file__).resolve().parents[2]
DATA = ("robots", "static_scenarios")
START_TIMEOUT = 90.0  # s until ``serve`` answers (imports of cvxpy, viser, … on a loaded machine)

# run in the fresh environment: where the packages and data are, and every shipped file loads
PROBE = """
import json, sys
import app, planner, planner.scenario.paths as p
from planner.model.robot import load_robot
from planner.scenario.loader import list_scenarios, load_scenario
names = list_scenarios()
robots = sorted(q.stem for q in p.ROBOTS_DIR.glob("*.toml"))
for r in robots:
    load_robot(r)
loaded = [load_scenario(n).name for n in names]
by_path = [load_scenario(a).name for a in sys.argv[1:]]
print(json.dumps({"planner": planner.__file__, "app": app.__file__, "root": str(p.ROOT),
                  "scenarios": names, "robots": robots, "loaded": loaded, "by_path": by_path}))
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _files(folder: Path) -> dict[str, bytes]:
    """Every file below ``folder`` (relative path -> bytes), caches left out."""
    return {
        p.relative_to(folder).as_posix(): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and "__pycache__" not in p.parts
    }


def test_the_wheel_carries_the_data_and_py_typed(fresh_install: Install) -> None:
    for folder in DATA:
        shipped = _files(ROOT / folder)
        assert shipped, folder
        assert _files(fresh_install.site / "planner" / "_data" / folder) == shipped, folder
    assert (fresh_install.site / "planner" / "py.typed").is_file()
    assert (fresh_install.site / "app" / "py.typed").is_file()


def test_installed_copy_finds_its_data_without_the_checkout(
    fresh_install: Install, tmp_path: Path
) -> None:
    # a scenario file of one's own, elsewhere, naming a shipped robot
    mine = tmp_path / "mine.toml"
    mine.write_text((ROOT / "static_scenarios" / "two_link_rrc.toml").read_text())
    res = fresh_install.run("python", "-c", PROBE, str(mine))
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout)
    for key in ("planner", "app"):
        assert Path(got[key]).is_relative_to(fresh_install.site), got[key]  # not the checkout
    assert Path(got["root"]) == fresh_install.site / "planner" / "_data"
    assert got["scenarios"] == sorted(p.stem for p in (ROOT / "static_scenarios").glob("*.toml"))
    assert got["robots"] == sorted(p.stem for p in (ROOT / "robots").glob("*.toml"))
    assert len(got["loaded"]) == len(got["scenarios"])
    assert got["by_path"] == ["two_link_rrc"]


def test_ellipsafe_root_still_overrides_the_packaged_data(
    fresh_install: Install, tmp_path: Path
) -> None:
    root = tmp_path / "root"
    shutil.copytree(ROOT / "robots", root / "robots")
    (root / "static_scenarios").mkdir()
    text = (ROOT / "static_scenarios" / "two_link_hrc.toml").read_text()
    (root / "static_scenarios" / "my_cell.toml").write_text(text)
    res = fresh_install.run(
        "python", "-c", PROBE, env={**fresh_install.env, "ELLIPSAFE_ROOT": str(root)}
    )
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout)
    assert Path(got["root"]) == root
    assert got["scenarios"] == ["my_cell"]


def test_ellipsafe_run_from_elsewhere(fresh_install: Install) -> None:
    out = fresh_install.elsewhere / "out"
    res = fresh_install.run("ellipsafe", "run", "two_link_hrc", "--steps", "30", "--out", str(out))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Traceback" not in res.stderr
    assert "two_link_hrc QPS" in res.stdout
    log = json.loads((out / "log.json").read_text())
    assert log["scenario"] == "two_link_hrc" and len(log["steps"]) == 30
    summary = json.loads((out / "summary.json").read_text())
    assert summary == log["summary"] and summary["n_steps"] == 30


def test_ellipsafe_serve_from_elsewhere(fresh_install: Install, tmp_path: Path) -> None:
    port = _free_port()
    log = tmp_path / "serve.log"
    with log.open("w") as out:
        proc = subprocess.Popen(
            ["ellipsafe", "serve", "--port", str(port)],
            cwd=fresh_install.elsewhere,
            env=fresh_install.env,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            t0 = time.monotonic()
            page = b""
            while time.monotonic() - t0 < START_TIMEOUT and not page:
                assert proc.poll() is None, f"exited with {proc.returncode}:\n{log.read_text()}"
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as r:
                        assert r.status == 200
                        page = r.read(4000)
                except OSError:
                    time.sleep(0.25)
            assert b"<html" in page.lower(), log.read_text()
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
    assert code in (0, -signal.SIGTERM), log.read_text()
    assert "Traceback" not in log.read_text()
