#!/usr/bin/env python3
"""One-command bootstrap: create .venv, install ellipsafe into it, and run a job.

    python3 tasks.py demo    # set up and start the browser demo (ellipsafe serve)
    python3 tasks.py test    # set up and run the whole test suite (ruff + pytest)
    python3 tasks.py setup   # only set up .venv (with the test extras)

Needs nothing but Python >= 3.11 (venv and pip ship with it). Extra arguments after the job are
passed on (``python3 tasks.py demo --port 8090``, ``python3 tasks.py test -k kinematics``).

The ``ellipsafe`` command is installed into .venv, not on PATH: run ``.venv/bin/ellipsafe`` (or
``source .venv/bin/activate`` first). Ctrl+C on the demo stops it quietly (the signal goes to
``ellipsafe serve``, which shuts the server down).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import signal
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
PY = BIN / "python"
STAMP = VENV / ".ellipsafe-installed"


def _run(*cmd: str | Path) -> int:
    return subprocess.call([str(c) for c in cmd], cwd=ROOT)


def _run_forwarding(*cmd: str | Path) -> int:
    """Run a long job (the demo) and hand it Ctrl+C and SIGTERM: this script then waits for it
    to stop and returns its exit code, with no KeyboardInterrupt traceback of its own."""
    proc = subprocess.Popen([str(c) for c in cmd], cwd=ROOT)

    def forward(signum: int, _frame: object) -> None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signum)

    signal.signal(signal.SIGINT, forward)  # a terminal's Ctrl+C reaches the child too
    signal.signal(signal.SIGTERM, forward)
    while True:
        try:
            code = proc.wait()
            break
        except KeyboardInterrupt:  # (before the handler was installed)
            forward(signal.SIGINT, None)
    return 0 if code == -signal.SIGINT else code


def where() -> str:
    """How to reach the installed command (it is not on PATH)."""
    exe = BIN / "ellipsafe"
    try:
        shown = exe.relative_to(Path.cwd())
    except ValueError:
        shown = exe
    activate = BIN / ("activate.bat" if os.name == "nt" else "activate")
    return (
        f"the ellipsafe command is {shown} (not on PATH; or first run: source {activate})"
        if os.name != "nt"
        else f"the ellipsafe command is {shown} (not on PATH; or first run {activate})"
    )


def setup(extras: str = "") -> None:
    """Create .venv and install ellipsafe (with ``extras``, e.g. "test") unless it already is.

    The stamp records pyproject.toml's digest and the extras installed: a change of
    pyproject.toml reinstalls, and the demo (no extras) is content with a test install.
    """
    if not PY.exists():
        print("creating .venv ...", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    stamp = STAMP.read_text().split() if STAMP.exists() else []
    if stamp[:1] == [digest] and (not extras or extras in stamp[1:]):
        return
    target = f".[{extras}]" if extras else "."
    print(f"installing ellipsafe{target[1:]} into .venv ...", flush=True)
    if _run(PY, "-m", "pip", "install", "-q", "--upgrade", "pip") != 0:
        sys.exit("pip upgrade failed")
    if _run(PY, "-m", "pip", "install", "-q", "-e", target) != 0:
        sys.exit("installing ellipsafe failed")
    kept = stamp[1:] if stamp[:1] == [digest] else []
    STAMP.write_text(" ".join([digest, *sorted({*kept, *([extras] if extras else [])})]))


def main() -> None:
    if sys.version_info < (3, 11):  # noqa: UP036 (this script may be run by any python3)
        sys.exit(f"ellipsafe needs Python >= 3.11; this is {sys.version.split()[0]}")
    job, *rest = sys.argv[1:] or ["demo"]
    if job == "setup":
        setup("test")
        print(where(), flush=True)
    elif job == "demo":
        setup()
        print(where(), flush=True)
        sys.exit(_run_forwarding(BIN / "ellipsafe", "serve", *rest))
    elif job == "test":
        setup("test")
        for cmd in (("ruff", "check", "."), ("ruff", "format", "--check", ".")):
            if _run(BIN / cmd[0], *cmd[1:]) != 0:
                sys.exit(f"{' '.join(cmd)} failed")
        sys.exit(_run(PY, "-m", "pytest", *rest))
    else:
        sys.exit(f"unknown job {job!r}; use demo, test or setup")


if __name__ == "__main__":
    main()
