"""tasks.py, the bootstrap script: it says where ``ellipsafe`` is, and Ctrl+C on the demo (a
terminal's SIGINT to the whole process group) stops it quietly, without a traceback."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.skipif(os.name == "nt", reason="process groups")
def test_ctrl_c_on_the_demo_is_quiet() -> None:
    if not (ROOT / ".venv" / ".ellipsafe-installed").exists():
        pytest.skip("needs the .venv tasks.py set up")
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "tasks.py"), "demo", "--port", "0"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group, as a terminal's foreground job
    )
    try:
        lines = []
        end = time.monotonic() + 120
        while time.monotonic() < end:
            line = proc.stdout.readline()
            lines.append(line)
            if "Ctrl+C to stop" in line or not line:
                break
        assert any("Ctrl+C to stop" in x for x in lines), lines
        assert any(".venv/bin/ellipsafe" in x and "PATH" in x for x in lines), lines
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl+C in a terminal does
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode in (0, 130), (proc.returncode, err)  # 130: stopped by Ctrl+C
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
