"""A bounded soak of the browser demo (about 40 s; ``scripts/soak.py --minutes 10``: longer).

The real server runs in this process on 127.0.0.1 and a free port, paced to real time, with a
websocket client reading its broadcasts and a scripted visitor dragging agents (sometimes into the
robot), toggling the planner and the view, and switching scenarios through all four twice. Over
the many replans: no error of any kind, the replan cadence held in every scenario segment
(replans = ⌈steps/T_c⌉), and resident memory bounded from the end of the first cycle (every
scenario compiled once) to the end. The figures are printed (``pytest -s``).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "soak.py"
SECONDS = 24.0  # in segments; each scenario switch adds a second or two (about 40 s in all)
SEGMENT_S = 3.0  # 8 segments: every scenario twice
MAX_GROWTH_MB = 40.0


def _soak_module() -> ModuleType:
    spec = importlib.util.spec_from_file_location("ellipsafe_soak", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_half_a_minute_of_a_busy_visitor() -> None:
    soak = _soak_module()
    report = soak.run_soak(SECONDS, segment_s=SEGMENT_S, seed=1, client=True)
    print("\n" + "\n".join(report.lines()))
    assert not report.errors, report.errors[:10]
    assert [s.scenario for s in report.segments] == [*soak.CYCLE, *soak.CYCLE]
    for s in report.segments:
        # every scenario ran and planned (how far depends on the machine's load: speed is
        # measured by the soak script and the bench, not asserted here)
        assert s.steps >= 2 * s.Tc and s.replans >= 2, s
        assert s.cadence_ok, s  # one replan every T_c steps, none lost or extra
    assert report.replans >= 2 * len(report.segments)
    # (about 40 actions on an idle machine; a loaded one drags more slowly)
    assert sum(report.actions.values()) > 2 * len(report.segments)
    assert report.actions.get("drag", 0) > len(report.segments) // 2
    assert report.client_messages > 100  # the viewer was served all along
    assert len(report.rss_mb) == 4  # start, after each of the two cycles, end
    assert report.rss_growth_mb < MAX_GROWTH_MB, report.rss_mb
