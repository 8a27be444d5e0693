"""Timing the bare solvers during a run, and the machine a bench ran on."""

from __future__ import annotations

import contextlib
import os
import platform
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cvxpy
import numpy as np
import osqp
import scipy

from planner.optimization.backend import CompiledOSQP


class SolverTimer:
    """Times every bare solver call while active: ``osqp.OSQP.solve`` and the Clarabel backup
    (:meth:`planner.optimization.backend.CompiledOSQP._clarabel`), class-level patches restored on
    exit.

    ``total`` is the accumulated wall-clock time of those calls and ``calls`` the number of OSQP
    solves; OSQP's own iteration counts are kept in ``iterations``, the Clarabel solves counted in
    ``backups``.
    """

    def __init__(self) -> None:
        self.total = 0.0
        self.calls = 0
        self.backups = 0
        self.iterations: list[int] = []

    @contextlib.contextmanager
    def active(self) -> Iterator[SolverTimer]:
        original = osqp.OSQP.solve
        original_backup = CompiledOSQP._clarabel
        timer = self

        def timed(solver: Any, *args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            result = original(solver, *args, **kwargs)
            timer.total += time.perf_counter() - t0
            timer.calls += 1
            with contextlib.suppress(AttributeError):
                timer.iterations.append(int(result.info.iter))
            return result

        def timed_backup(compiled: Any, *args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            result = original_backup(compiled, *args, **kwargs)
            timer.total += time.perf_counter() - t0
            timer.backups += 1
            return result

        osqp.OSQP.solve = timed
        CompiledOSQP._clarabel = timed_backup  # type: ignore[method-assign,assignment]
        try:
            yield self
        finally:
            osqp.OSQP.solve = original
            CompiledOSQP._clarabel = original_backup  # type: ignore[method-assign]


def machine_info() -> dict[str, str]:
    """Platform, CPU model, cores and the versions of the numerical stack."""
    cpu = platform.processor() or "unknown"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        usable = os.cpu_count() or 0
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu": cpu,
        "cores": f"{os.cpu_count()} ({usable} usable)",
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "cvxpy": cvxpy.__version__,
        "osqp": getattr(osqp, "__version__", "?"),
        "load": " ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "?",
    }


def machine_line(info: dict[str, str]) -> str:
    """The machine in one line."""
    return (
        f"{info['platform']}, Python {info['python']}, CPU {info['cpu']}, {info['cores']} cores; "
        f"numpy {info['numpy']}, scipy {info['scipy']}, cvxpy {info['cvxpy']}, "
        f"osqp {info['osqp']}; load average {info.get('load', '?')} (1/5/15 min, at the end)"
    )
