"""Live uPlot charts of the browser demo: SI and its terms, replan time, joint jerk.

The simulation thread appends samples (:meth:`LivePlots.append_step`,
:meth:`LivePlots.append_replan`); the drawing thread sends the rolling window (about 10 s) to the
browser with :meth:`LivePlots.push` about ten times a second. Buffers have their own lock, so
neither thread waits for the other for long.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Any

import numpy as np

PALETTE = ("#1f77b4", "#2ca02c", "#d62728", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")
MAX_POINTS = 500  # per series and push; older samples of the window are thinned by a stride
SI_COLOR = "rgba(31, 119, 180, 0.55)"  # a broad translucent band: k_dsi·DSI stays visible on it
#: Smallest y-span of each chart (uPlot soft limits, mode 1: the axis always reaches them). At
#: rest the jerk is ~1e-13 and autoscaling drew that as a solid band labelled "0 / −0".
MIN_SPAN = {"si": (0.0, 1.0), "replan": (0.0, 1.0), "jerk": (-1.0, 1.0)}
PADDING = (12, 24, 0, 0)  # px (top, right, bottom, left): the top tick label is not clipped
LEGEND = {"show": True, "live": False}  # values on hover widened the legend, which wrapped


def _scales(span: tuple[float, float]) -> dict[str, Any]:
    lo, hi = span
    return {
        "x": {"time": False, "auto": True},
        "y": {
            "auto": True,
            "range": {
                "min": {"pad": 0.1, "soft": lo, "mode": 1},
                "max": {"pad": 0.1, "soft": hi, "mode": 1},
            },
        },
    }


def _series(label: str, color: str, *, width: float = 1.5, dash: list[int] | None = None) -> dict:
    s: dict[str, Any] = {"label": label, "stroke": color, "width": width}
    if dash is not None:
        s["dash"] = dash
    return s


class LivePlots:
    """The three charts and their rolling buffers.

    Args:
        gui: ``server.gui`` (or a folder context already entered).
        dt: control period Δt (s).
        Tc: replan interval in control steps (the replan budget is T_c·Δt).
        n_joints: joints of the planning robot.
        S_a: threshold drawn as a line in the SI chart.
        window_s: length of the rolling window (s).
    """

    def __init__(
        self,
        gui: Any,
        *,
        dt: float,
        Tc: int,
        n_joints: int,
        S_a: float,
        window_s: float = 10.0,
    ) -> None:
        self.dt, self.Tc, self.n_joints = dt, Tc, n_joints
        self.S_a = float(S_a)
        self._lock = threading.Lock()
        steps = max(2, round(window_s / dt))
        self._steps: deque[tuple[float, float, float, float, np.ndarray]] = deque(maxlen=steps)
        self._replans: deque[tuple[float, float]] = deque(maxlen=max(2, steps // max(Tc, 1)))
        self._prev_qdd: np.ndarray | None = None
        self._dirty = True
        empty = np.zeros(1)
        axes = ({"label": "t (s)"}, {"label": ""})
        self.si = gui.add_uplot(
            (empty, empty, empty, empty, empty),
            (
                {"label": "t"},
                _series("SI", SI_COLOR, width=5),
                _series("k_dsi·DSI", PALETTE[1]),
                _series("k_msi·MSI", PALETTE[2]),
                _series("S_a", "#444444", dash=[6, 4]),
            ),
            title="Safety index (worst pair)",
            scales=_scales(MIN_SPAN["si"]),
            axes=axes,
            legend=LEGEND,
            padding=PADDING,
            aspect=1.6,
        )
        self.replan = gui.add_uplot(
            (empty, empty, empty),
            (
                {"label": "t"},
                _series("replan (ms)", PALETTE[3], width=2),
                _series("budget T_c·Δt", "#444444", dash=[6, 4]),
            ),
            title="Replan time (ms)",
            scales=_scales(MIN_SPAN["replan"]),
            axes=axes,
            legend=LEGEND,
            padding=PADDING,
            aspect=1.6,
        )
        self.jerk = gui.add_uplot(
            tuple(empty for _ in range(n_joints + 1)),
            (
                {"label": "t"},
                *(_series(f"joint {j + 1}", PALETTE[j % len(PALETTE)]) for j in range(n_joints)),
            ),
            title="Joint jerk (rad/s³)",
            scales=_scales(MIN_SPAN["jerk"]),
            axes=axes,
            legend=LEGEND,
            padding=PADDING,
            aspect=1.6,
        )

    # -- samples (simulation thread) ----------------------------------------------------------

    def append_step(self, t: float, si: float, dsi: float, msi: float, qdd: np.ndarray) -> None:
        """One control step: SI and its terms, and the jerk (q̈_k − q̈_(k−1)) / Δt."""
        qdd = np.asarray(qdd, dtype=float)
        with self._lock:
            jerk = (
                np.zeros_like(qdd) if self._prev_qdd is None else (qdd - self._prev_qdd) / self.dt
            )
            self._prev_qdd = qdd.copy()
            self._steps.append((t, si, dsi, msi, jerk))
            self._dirty = True

    def append_replan(self, t: float, time_s: float) -> None:
        """One replan at time t that took ``time_s`` of wall-clock time (the agents' prediction
        and the replan: the controller's cycle, against its budget T_c·Δt)."""
        with self._lock:
            self._replans.append((t, 1e3 * time_s))
            self._dirty = True

    def set_S_a(self, S_a: float) -> None:
        with self._lock:
            self.S_a = float(S_a)
            self._dirty = True

    def clear(self) -> None:
        """Forget every sample (reset, new scenario)."""
        with self._lock:
            self._steps.clear()
            self._replans.clear()
            self._prev_qdd = None
            self._dirty = True

    # -- drawing (drawing thread) -------------------------------------------------------------

    def arrays(
        self,
    ) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
        """The data of the three charts (thinned to at most MAX_POINTS samples)."""
        with self._lock:
            steps = list(self._steps)
            replans = list(self._replans)
            S_a = self.S_a
        stride = max(1, -(-len(steps) // MAX_POINTS))
        steps = steps[::-1][::stride][::-1]  # keep the newest sample
        if steps:
            t = np.array([s[0] for s in steps])
            si = np.array([s[1] for s in steps])
            dsi = np.array([s[2] for s in steps])
            msi = np.array([s[3] for s in steps])
            jerk = np.array([s[4] for s in steps]).reshape(len(steps), self.n_joints)
        else:
            t = si = dsi = msi = np.zeros(1)
            jerk = np.zeros((1, self.n_joints))
        si_data = (t, _finite(si), _finite(dsi), _finite(msi), np.full_like(t, S_a))
        if replans:
            tr = np.array([r[0] for r in replans])
            ms = np.array([r[1] for r in replans])
        else:
            tr = ms = np.zeros(1)
        replan_data = (tr, ms, np.full_like(tr, 1e3 * self.Tc * self.dt))
        jerk_data = (t, *(jerk[:, j] for j in range(self.n_joints)))
        return si_data, replan_data, jerk_data

    def push(self) -> bool:
        """Send the window to the browser if anything changed; returns whether it did."""
        with self._lock:
            if not self._dirty:
                return False
            self._dirty = False
        si_data, replan_data, jerk_data = self.arrays()
        self.si.data = si_data
        self.replan.data = replan_data
        self.jerk.data = jerk_data
        return True

    def remove(self) -> None:
        for handle in (self.si, self.replan, self.jerk):
            handle.remove()


def _finite(x: np.ndarray) -> np.ndarray:
    """NaN/inf samples (e.g. the SI of a failed evaluation) as 0: uPlot's auto-scaling needs
    finite numbers."""
    return np.where(np.isfinite(x), x, 0.0)
