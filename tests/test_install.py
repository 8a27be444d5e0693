"""``pip install .`` (non-editable) into a fresh virtual environment, then use it from elsewhere.

What a person who installs ellipsafe as a library gets: the wheel must carry the shipped robots
and scenarios (pyproject.toml maps ``robots/`` and ``static_scenarios/`` to ``planner/_data/``),
so that from a folder outside the checkout, with no ``ELLIPSAFE_ROOT``, ``ellipsafe run
two_link_hrc`` works and ``ellipsafe serve`` answers HTTP; ``ELLIPSAFE_ROOT`` and scenario files
given by path keep working in that install.

Speed: the sources are copied to a temporary folder (the build writes ``build/`` and
``*.egg-info`` there, not into the checkout) and installed with ``--no-deps --no-index
--no-build-isolation``: the build backend (setuptools >= 77, from the ``test`` extra) and the
dependencies come from the environment running the tests, the latter through a ``.pth`` file in
the fresh environment. The fresh environment's own site-packages comes first on ``sys.path``, so
its ``planner`` and ``app`` are the installed copies, not the checkout. About 30 s in all (the
install itself ~7 s); without setuptools >= 77 the build falls back to pip's build isolation,
which downloads it (~40 s more).
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import sysconfig
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SOURCES = ("pyproject.toml", "README.md", "planner", "app", "robots", "static_scenarios")
DATA = ("robots", "static_scenarios")
START_TIMEOUT = 90.0  # s until ``serve`` answers (imports of cvxpy, viser, … on a loaded machine)

# run in the fresh environment: where the packages and data are, and every shipped file loads
PROBE = """
import json, sys
import app, planner, planner.paths as p
from planner.robot import load_robot
from planner.scenario import list_scenarios, load_scenario
names = list_scenarios()
robots = sorted(q.stem for q in p.ROBOTS_DIR.glob("*.toml"))
for r in robots:
    load_robot(r)
loaded = [load_scenario(n).name for n in names]
by_path = [load_scenario(a).name for a in sys.argv[1:]]
print(json.dumps({"planner": planner.__file__, "app": app.__file__, "root": str(p.ROOT),
                  "scenarios": names, "robots": robots, "loaded": loaded, "by_path": by_path}))
"""


def _setuptools_is_new() -> bool:
    try:
        major = int(importlib.metadata.version("setuptools").split(".")[0])
    except (importlib.metadata.PackageNotFoundError, ValueError):
        return False
    return major >= 77


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _files(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and "__pycache__" not in p.parts
    }


@dataclass(frozen=True)
class Install:
    venv: Path
    site: Path  # the fresh environment's site-packages
    elsewhere: Path  # a folder outside the checkout, the working directory of every command
    env: dict[str, str]
    seconds: float

    def run(self, *cmd: str, env: dict[str, str] | None = None, timeout: float = 300.0):
        return subprocess.run(
            list(cmd),
            cwd=self.elsewhere,
            env=env or self.env,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )


@pytest.fixture(scope="module")
def install(tmp_path_factory: pytest.TempPathFactory) -> Install:
    base = tmp_path_factory.mktemp("install")
    src, venv, elsewhere = base / "src", base / "venv", base / "elsewhere"
    src.mkdir()
    elsewhere.mkdir()
    skip = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build")
    for name in SOURCES:
        path = ROOT / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=skip)
        else:
            shutil.copy2(path, src / name)
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    site = Path(
        subprocess.run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    )
    here = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (site / "_ellipsafe_test_deps.pth").write_text("\n".join(sorted(here)) + "\n")
    fast = ["--no-index", "--no-build-isolation"] if _setuptools_is_new() else []
    cmd = [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", *fast]
    env = {k: v for k, v in os.environ.items() if k not in ("ELLIPSAFE_ROOT", "PYTHONPATH")}
    env.pop("VIRTUAL_ENV", None)
    res = subprocess.run(
        [*cmd, str(src)], env=env, capture_output=True, text=True, timeout=600, check=False
    )
    assert res.returncode == 0, f"{cmd}\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    seconds = time.monotonic() - t0
    print(
        f"\nfresh venv + pip install . ({'no build isolation' if fast else 'isolated'}): "
        f"{seconds:.1f} s"
    )
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    return Install(venv, site, elsewhere, env, seconds)


def test_the_wheel_carries_the_data_and_py_typed(install: Install) -> None:
    for folder in DATA:
        shipped = _files(ROOT / folder)
        assert shipped, folder
        assert _files(install.site / "planner" / "_data" / folder) == shipped, folder
    assert (install.site / "planner" / "py.typed").is_file()
    assert (install.site / "app" / "py.typed").is_file()


def test_installed_copy_finds_its_data_without_the_checkout(
    install: Install, tmp_path: Path
) -> None:
    # a scenario file of one's own, elsewhere, naming a shipped robot
    mine = tmp_path / "mine.toml"
    mine.write_text((ROOT / "static_scenarios" / "two_link_rrc.toml").read_text())
    res = install.run("python", "-c", PROBE, str(mine))
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout)
    for key in ("planner", "app"):
        assert Path(got[key]).is_relative_to(install.site), got[key]  # not the checkout
    assert Path(got["root"]) == install.site / "planner" / "_data"
    assert got["scenarios"] == sorted(p.stem for p in (ROOT / "static_scenarios").glob("*.toml"))
    assert got["robots"] == sorted(p.stem for p in (ROOT / "robots").glob("*.toml"))
    assert len(got["loaded"]) == len(got["scenarios"])
    assert got["by_path"] == ["two_link_rrc"]


def test_ellipsafe_root_still_overrides_the_packaged_data(install: Install, tmp_path: Path) -> None:
    root = tmp_path / "root"
    shutil.copytree(ROOT / "robots", root / "robots")
    (root / "static_scenarios").mkdir()
    text = (ROOT / "static_scenarios" / "two_link_hrc.toml").read_text()
    (root / "static_scenarios" / "my_cell.toml").write_text(text)
    res = install.run("python", "-c", PROBE, env={**install.env, "ELLIPSAFE_ROOT": str(root)})
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout)
    assert Path(got["root"]) == root
    assert got["scenarios"] == ["my_cell"]


def test_ellipsafe_run_from_elsewhere(install: Install) -> None:
    out = install.elsewhere / "out"
    res = install.run("ellipsafe", "run", "two_link_hrc", "--steps", "30", "--out", str(out))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Traceback" not in res.stderr
    assert "two_link_hrc QPS" in res.stdout
    log = json.loads((out / "log.json").read_text())
    assert log["scenario"] == "two_link_hrc" and len(log["steps"]) == 30
    summary = json.loads((out / "summary.json").read_text())
    assert summary == log["summary"] and summary["n_steps"] == 30


def test_ellipsafe_serve_from_elsewhere(install: Install, tmp_path: Path) -> None:
    port = _free_port()
    log = tmp_path / "serve.log"
    with log.open("w") as out:
        proc = subprocess.Popen(
            ["ellipsafe", "serve", "--port", str(port)],
            cwd=install.elsewhere,
            env=install.env,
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
