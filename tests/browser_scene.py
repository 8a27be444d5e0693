"""Reading the demo's 3-D scene back out of a real page (headless Chromium via Playwright).

The page's three.js objects are reached through viser's viewer context (React's fiber of the
canvas holds the provider; its ``mutable.nodeRefFromName`` maps scene-node names to the objects
drawn). :func:`drawn_poses` returns each node's world matrix relative to the scene root as the
browser composed it (parents, the +z-up root rotation, the icosphere's scale group), so a stale
pose or a leftover node of an earlier scenario shows up as a mismatch.

:func:`scene_errors` compares them with the simulation: the robot's URDF link frames with the
chain's forward kinematics at the drawn joints, the master's with its FK from its base pose, the
link-ellipsoid frames with the link state, and every agent ellipsoid's drawn shape M Mᵀ (M: its
body's 3×3 world matrix, the unit sphere scaled and turned) with P⁻¹ of the ground truth.

Also used by ``scripts/screenshots.py`` and ``scripts/observe.py``.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from typing import Any

import numpy as np

CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
POS_TOL = 1e-3  # m: a drawn frame sits within 1 mm of the simulation's
ROT_TOL = 1e-3  # rotation-matrix entries
SHAPE_TOL = 1e-3  # relative: ‖M Mᵀ − P⁻¹‖ / ‖P⁻¹‖ of an agent ellipsoid
FLAT = 0.004  # app.scene.FLAT: a planar ellipsoid's third radius

_FIND_VIEWER = """
() => {
  if (!window.__ellipsafeFrames) {  // the page's animation frames so far (see wait_drawn)
    window.__ellipsafeFrames = 1;
    const count = () => { window.__ellipsafeFrames++; requestAnimationFrame(count); };
    requestAnimationFrame(count);
  }
  if (window.__ellipsafeViewer) return true;
  const canvas = document.querySelector('canvas');
  if (!canvas) return false;
  const key = Object.keys(canvas).find(k => k.startsWith('__reactFiber$'));
  for (let f = key ? canvas[key] : null; f; f = f.return) {
    const v = f.memoizedProps && f.memoizedProps.value;
    if (v && v.mutable && v.mutable.current && v.mutable.current.nodeRefFromName) {
      window.__ellipsafeViewer = v;
      return true;
    }
  }
  return false;
}
"""

_POSES = """
(prefixes) => {
  const refs = window.__ellipsafeViewer.mutable.current.nodeRefFromName;
  const root = refs[''];
  if (!root) return null;
  root.updateMatrixWorld(true);
  const inv = root.matrixWorld.clone().invert();
  const out = {};
  for (const [name, obj] of Object.entries(refs)) {
    if (!obj || !prefixes.some(p => name === p || name.startsWith(p + '/'))) continue;
    let o = obj;
    while (o && o !== root) o = o.parent;
    if (o !== root) continue;  // unmounted (its ref outlives it)
    const m = inv.clone().multiply(obj.matrixWorld).elements;
    const inner = obj.children.length
      ? inv.clone().multiply(obj.children[0].matrixWorld).elements : null;
    out[name] = { m: Array.from(m), inner: inner ? Array.from(inner) : null };
  }
  return out;
}
"""

_TOP_LEVEL = """
() => {
  const refs = window.__ellipsafeViewer.mutable.current.nodeRefFromName;
  const root = refs[''];
  const attached = (o) => { for (; o; o = o.parent) if (o === root) return true; return false; };
  return Object.entries(refs)
    .filter(([n, o]) => n.startsWith('/') && o && attached(o))
    .map(([n, o]) => '/' + n.split('/')[1]);
}
"""


def wait(cond: Callable[[], Any], timeout: float, what: str, every: float = 0.05) -> Any:
    """Poll ``cond`` until it returns something truthy; AssertionError after ``timeout`` s."""
    end = time.monotonic() + timeout
    last: Any = None
    while time.monotonic() < end:
        last = cond()
        if last:
            return last
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what} (last: {last!r})")


def page_frames(page: Any) -> int:
    """Animation frames the page has run since :func:`find_viewer` (viser handles its queued
    messages and applies node poses once a frame)."""
    return int(page.evaluate("() => window.__ellipsafeFrames || 0"))


# -- a visitor's mouse ----------------------------------------------------------------------

#: a Playwright action's timeout: a loaded 2-core machine renders slowly
PAGE_TIMEOUT_MS = 25_000


def press(page: Any, locator: Any, timeout_ms: int = PAGE_TIMEOUT_MS) -> None:
    """A real mouse click at the element's centre. Playwright's own click first waits for the
    element to be stable over animation frames, which a software-rendered page on a loaded
    machine draws about once a second: it took 39 s at load 10 (and timed out at 25 s)."""
    locator.wait_for(state="visible", timeout=timeout_ms)
    box = locator.bounding_box(timeout=timeout_ms)
    assert box is not None
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)


def click_until(
    page: Any,
    locator: Any,
    done: Callable[[], Any],
    what: str,
    tries: int = 4,
    timeout: float = 15.0,
    timeout_ms: int = PAGE_TIMEOUT_MS,
) -> None:
    """Click until ``done()`` holds (the click of a busy page is repeated if it was dropped)."""
    for k in range(tries):
        if done():
            return
        try:
            press(page, locator, timeout_ms)
            wait(done, timeout, what)
            return
        except Exception:
            if k == tries - 1:
                raise


def choose(
    page: Any,
    label: str,
    option: str,
    done: Callable[[], Any],
    tries: int = 4,
    timeout: float = 15.0,
    timeout_ms: int = PAGE_TIMEOUT_MS,
) -> None:
    """Pick ``option`` of the dropdown ``label`` until ``done()`` holds.

    A pick is repeated only when the page did not take it (its field does not show the option);
    once it shows it, the server's callback is waited for (a scenario load beside two CPU hogs
    took longer than the 15 s after which the pick used to be repeated). Each try starts when the
    page runs again (a page busy drawing two arms' meshes let a 25 s bounding-box read time out).
    """
    field = page.get_by_label(label, exact=True)
    for k in range(tries):
        try:
            page_frames(page)  # returns once the page's main thread answers (no timeout)
            press(page, field, timeout_ms)
            press(page, page.get_by_role("option", name=option, exact=True), timeout_ms)
            wait(lambda: done() or field.input_value() == option, timeout, f"{option} in the page")
            break
        except Exception:
            page.keyboard.press("Escape")
            if k == tries - 1:
                raise
    wait(done, 300.0, f"the server's {label} = {option}")  # a hang guard, not a pace


def close_notifications(
    page: Any, timeout: float = 10.0, timeout_ms: int = PAGE_TIMEOUT_MS
) -> None:
    """Close viser's toasts (the software-WebGL warning) before a picture."""
    buttons = page.locator(".mantine-Notification-closeButton")
    for _ in range(3):
        if not buttons.count():
            return
        with contextlib.suppress(Exception):  # it went by itself
            press(page, buttons.first, timeout_ms)
            wait(lambda: not buttons.count(), timeout, "the notification to close")


def wait_drawn(
    page: Any,
    cond: Callable[[], Any],
    what: str,
    seconds: float = 30.0,
    frames: int = 40,
    cap: float = 600.0,
) -> Any:
    """Poll ``cond`` (a check of the drawn scene) until it holds. It fails only once both
    ``seconds`` of wall-clock time and ``frames`` of the page's animation frames have passed
    (or after ``cap`` s): viser applies what it received once a frame, and a software-rendered
    page beside two CPU hogs at load 9 drew 0.5 frames a second, so 30 s alone was 15 frames
    and a scenario switch with two arms' meshes was still being drawn (it matched later)."""
    start, f0 = time.monotonic(), page_frames(page)
    last: Any = None
    while True:
        last = cond()
        if last:
            return last
        waited, ran = time.monotonic() - start, page_frames(page) - f0
        if (waited >= seconds and ran >= frames) or waited >= cap:
            raise AssertionError(
                f"timed out after {waited:.0f} s and {ran} page frames waiting for {what}"
                f" (last: {last!r})"
            )
        time.sleep(0.05)


def find_viewer(page: Any, timeout: float = 30.0) -> None:
    wait(lambda: page.evaluate(_FIND_VIEWER), timeout, "viser's viewer in the page")


def drawn_poses(page: Any, prefixes: list[str]) -> dict[str, dict[str, np.ndarray | None]]:
    """World matrices (4×4, relative to the scene root) of the nodes under ``prefixes``."""
    raw = page.evaluate(_POSES, prefixes) or {}
    out = {}
    for name, r in raw.items():
        m = np.array(r["m"]).reshape(4, 4).T  # three.js stores column-major
        inner = None if r["inner"] is None else np.array(r["inner"]).reshape(4, 4).T
        out[name] = {"m": m, "inner": inner}
    return out


def top_level_nodes(page: Any) -> set[str]:
    """First components of every scene node in the page's scene graph ("/two_link_hrc_0",
    "/WorldAxes")."""
    return set(page.evaluate(_TOP_LEVEL))


def _lift(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, float)
    return x if x.shape[-1] == 3 else np.concatenate([x, np.zeros((*x.shape[:-1], 1))], -1)


def _lift_rot(r: np.ndarray) -> np.ndarray:
    r = np.asarray(r, float)
    if r.shape[-1] == 3:
        return r
    out = np.zeros((*r.shape[:-2], 3, 3))
    out[..., :2, :2] = r
    out[..., 2, 2] = 1.0
    return out


def _frame_errors(
    drawn: dict[str, dict], prefix: str, chain: Any, q: np.ndarray, base: np.ndarray
) -> list[str]:
    """URDF link frames under ``prefix`` (their last name component is the link) against the
    chain's FK at q, placed at ``base`` (4×4)."""
    errors = []
    fk = base @ chain.fk(np.asarray(q, float))  # (L, 4, 4)
    frames = [
        n for n in drawn if n.startswith(prefix + "/") and n.split("/")[-1] in chain.link_names
    ]
    if len(frames) < chain.n:
        errors.append(f"{prefix}: {len(frames)} link frames drawn, the chain has {chain.n} joints")
    for name in frames:
        link = name.split("/")[-1]
        want = fk[chain.link_names.index(link)]
        got = drawn[name]["m"]
        dp = float(np.linalg.norm(got[:3, 3] - want[:3, 3]))
        dr = float(np.abs(got[:3, :3] - want[:3, :3]).max())
        if dp > POS_TOL or dr > ROT_TOL:
            errors.append(f"{name}: {1e3 * dp:.1f} mm, rotation off by {dr:.3g}")
    return errors


def scene_errors(page: Any, app: Any) -> list[str]:
    """Every way the page's scene differs from the simulation's last step (empty: it matches).

    Also a leftover node of an earlier scenario (a top-level node other than this scenario's
    root and viser's own /WorldAxes).
    """
    with app.state_lock:
        scene, sim, agents = app.scene, app.sim, app.agents
        root = scene.root
        rec = sim.log.steps[-1] if sim.log.steps else None
        n = sim.robot.n
        q = rec.q.copy() if rec is not None else sim.z[:n].copy()
        if rec is not None:
            centers, matrices = rec.centers.copy(), rec.matrices.copy()
        else:
            centers, matrices = agents.current_geometry()
        master_q = agents.master_joints() if agents.kind == "robot" else None
        robot = sim.robot
        state = robot.link_state(q, np.zeros(n))
    errors = [f"stale node {t}" for t in sorted(top_level_nodes(page) - {root, "/WorldAxes"})]
    drawn = drawn_poses(page, [root])
    errors += _frame_errors(drawn, f"{root}/robot", robot.chain, q, np.eye(4))
    if master_q is not None:
        base = np.eye(4)
        base[:3, :3] = _lift_rot(agents.base_rot)
        base[:3, 3] = _lift(agents.base_position)
        errors += _frame_errors(drawn, f"{root}/master", agents.robot.chain, master_q, base)
    for j in range(robot.n_ell):
        node = drawn.get(f"{root}/ellipsoids/link{j}")
        if node is None:
            errors.append(f"link ellipsoid {j} not drawn")
            continue
        m = node["m"]
        dp = float(np.linalg.norm(m[:3, 3] - _lift(state.center[j])))
        dr = float(np.abs(m[:3, :3] - _lift_rot(state.rotation[j])).max())
        if dp > POS_TOL or dr > ROT_TOL:
            errors.append(f"link ellipsoid {j}: {1e3 * dp:.1f} mm, rotation off by {dr:.3g}")
    dim = centers.shape[-1]
    for i in range(len(centers)):
        node = drawn.get(f"{root}/agents/{i}/body")
        if node is None or node["inner"] is None:
            errors.append(f"agent {i} not drawn")
            continue
        m = node["inner"]
        want = np.linalg.inv(_lift_rot(matrices[i]))  # R diag(r²) Rᵀ
        if dim == 2:
            want[2, 2] = FLAT**2
        shape = m[:3, :3] @ m[:3, :3].T
        rel = float(np.abs(shape - want).max() / np.abs(want).max())
        dp = float(np.linalg.norm(m[:3, 3] - _lift(centers[i])))
        if rel > SHAPE_TOL or dp > POS_TOL:
            errors.append(f"agent {i}: shape off by {rel:.3g} (relative), {1e3 * dp:.1f} mm")
    return errors


def hierholzer_walk(names: list[str]) -> list[str]:
    """A walk through ``names`` that takes every ordered pair (a → b, a ≠ b) exactly once."""
    todo = {a: [b for b in names if b != a] for a in names}
    stack, walk = [names[0]], []
    while stack:
        here = stack[-1]
        if todo[here]:
            stack.append(todo[here].pop(0))
        else:
            walk.append(stack.pop())
    return walk[::-1]
