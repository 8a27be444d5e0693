"""Shared fixtures.

``fresh_install``: ``pip install .`` (non-editable) into a fresh virtual environment, once per
session, for tests/system/test_install.py and tests/system/test_examples.py. The sources are copied
to a temporary folder (the build writes ``build/`` and ``*.egg-info`` there, not into the checkout)
and installed with ``--no-deps --no-index --no-build-isolation``: the build backend (setuptools
>= 77, from the ``test`` extra) and the dependencies come from the environment running the tests,
the latter through a ``.pth`` file in the fresh environment. The fresh environment's own
site-packages comes first on ``sys.path``, so its ``planner`` and ``app`` are the installed
copies, not the checkout. About 7 s; without setuptools >= 77 the build falls back to pip's build
isolation, which downloads it (~40 s more).

Hypothesis: the profile ``HYPOTHESIS_PROFILE`` names (default ``dev``: new random examples on
every run, to find what no one thought of); ``.ci/run`` takes ``ci``, the same examples on every
run (``derandomize``), so that a landing is not refused for an example first drawn there.
"""

from __future__ import annotations

import importlib.metadata
import os
import shutil
import subprocess
import sys
import sysconfig
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import settings

settings.register_profile("dev")
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "dev"))

ROOT = Path(__file__).resolve().parent.parent
SOURCES = ("pyproject.toml", "README.md", "planner", "app", "robots", "static_scenarios")


def _setuptools_is_new() -> bool:
    try:
        major = int(importlib.metadata.version("setuptools").split(".")[0])
    except (importlib.metadata.PackageNotFoundError, ValueError):
        return False
    return major >= 77


@dataclass(frozen=True)
class Install:
    """A fresh, non-editable install and a folder outside the checkout to use it from."""

    venv: Path
    site: Path  # the fresh environment's site-packages
    elsewhere: Path  # the working directory of every command
    env: dict[str, str]  # no ELLIPSAFE_ROOT, no PYTHONPATH; the fresh environment first on PATH
    seconds: float

    @property
    def python(self) -> str:
        return str(self.venv / "bin" / "python")

    def run(
        self, *cmd: str, env: dict[str, str] | None = None, timeout: float = 300.0
    ) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            list(cmd),
            cwd=self.elsewhere,
            env=env or self.env,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )


@pytest.fixture(scope="session")
def fresh_install(tmp_path_factory: pytest.TempPathFactory) -> Install:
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
    how = "no build isolation" if fast else "isolated build"
    print(f"\nfresh venv + pip install . ({how}): {seconds:.1f} s")
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    return Install(venv, site, elsewhere, env, seconds)
