"""PNG figures of a run, like the dissertation's Figs. 5.3/5.14 (paths), 5.5/5.16 (SI), 5.7/5.18
(joint jerk)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Ellipse


def _ellipse_patch(center: np.ndarray, P: np.ndarray, **kw: Any) -> Ellipse:
    w, v = np.linalg.eigh(P)
    radii = 1.0 / np.sqrt(w)
    angle = np.degrees(np.arctan2(v[1, 0], v[0, 0]))
    xy = (float(center[0]), float(center[1]))
    return Ellipse(xy, 2 * radii[0], 2 * radii[1], angle=angle, **kw)


def plot_path(doc: dict[str, Any], path: Path) -> None:
    """End-effector path with the agents at t = 0 (2-D) or x/y/z against time (3-D)."""
    ee = np.array([s["ee"] for s in doc["steps"]])
    centers = np.array(doc["agents"]["centers"])
    matrices = np.array(doc["agents"]["matrices"])
    goal = np.array(doc["goal"]["position"])
    fig = plt.figure(figsize=(7, 5.5))
    if ee.shape[1] == 2:
        ax = fig.add_subplot(111)
        for c, P in zip(centers[0], matrices[0], strict=True):
            ax.add_patch(_ellipse_patch(c, P, fc="tab:red", alpha=0.25, ec="tab:red"))
        ax.plot(ee[:, 0], ee[:, 1], "b-", label="end-effector path")
        ax.plot(*ee[0], "rx", ms=10, label="S")
        ax.plot(*goal, "gx", ms=10, label="E")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(loc="best")
    else:
        t = np.array([s["t"] for s in doc["steps"]])
        for k, name in enumerate("xyz"):
            ax = fig.add_subplot(3, 1, k + 1)
            ax.plot(t, ee[:, k], "b-")
            ax.axhline(goal[k], color="g", ls="--", lw=0.8)
            ax.set_ylabel(f"{name} (m)")
        ax.set_xlabel("t (s)")
    fig.suptitle(f"{doc['scenario']} — {doc['formulation'].upper()}, candidate {doc['candidate']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_si(doc: dict[str, Any], path: Path) -> None:
    """SI with the k_dsi·DSI and k_msi·MSI terms of the worst pair, against S_a."""
    t = np.array([s["t"] for s in doc["steps"]])
    si = np.array([np.nan if s["si"] is None else s["si"] for s in doc["steps"]])
    dsi = np.array([np.nan if s["dsi_term"] is None else s["dsi_term"] for s in doc["steps"]])
    msi = np.array([np.nan if s["msi_term"] is None else s["msi_term"] for s in doc["steps"]])
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, si, "b-", label="SI")
    ax.plot(t, dsi, "g-", lw=0.9, label="k_dsi·DSI")
    ax.plot(t, msi, "r-", lw=0.9, label="k_msi·MSI")
    ax.axhline(doc["params"]["S_a"], color="k", ls="--", lw=0.8, label="S_a")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("safety index")
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_jerk(doc: dict[str, Any], path: Path) -> None:
    """Joint jerk derived numerically from the applied accelerations."""
    qdd = np.array([s["qdd"] for s in doc["steps"]])
    t = np.array([s["t"] for s in doc["steps"]])
    jerk = np.diff(qdd, axis=0) / doc["dt"]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for j in range(jerk.shape[1]):
        ax.plot(t[1:], jerk[:, j], lw=0.9, label=f"joint {j + 1}")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("jerk (rad/s³)")
    ax.legend(loc="best", ncol=2, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_plots(doc: dict[str, Any], out: Path) -> list[Path]:
    """path.png, si.png and jerk.png in ``out``."""
    paths = [out / "path.png", out / "si.png", out / "jerk.png"]
    plot_path(doc, paths[0])
    plot_si(doc, paths[1])
    plot_jerk(doc, paths[2])
    return paths
