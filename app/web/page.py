"""The browser page around the demo: its tab title, labels linked to their fields, narrow windows.

viser 1.1 (pinned below 1.2 in pyproject.toml) has no public API for these, so this module uses
two of its messages directly, each in one guarded place (a failure only loses the nicety, never
the demo):

* a script run in every page (``RunJavascriptMessage``, kept in viser's buffer, so a page that
  connects later runs it too): the tab title, and a ``MutationObserver`` that gives each text field
  the id its ``<label for=…>`` names -- viser's text fields have none, so "S_a", "k_msi" and "α"
  were not linked to their inputs (a screen reader announced an unnamed field, and a click on the
  label did nothing);
* per page, once: when the scene of a newly connected page is narrower than ``NARROW_ASPECT`` of
  its height (an 800 px wide window: the plots and the controls left ~120 px of scene and hid the
  robot), the live-plot panel is minimised in that page only (``GuiSetPanelCollapsedMessage``);
  its rail expands it again.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from typing import Any

import viser
from viser import _messages

TITLE = "ellipsafe · robot motion planned around people"
#: Scene width / height below which a page starts with the plot panel minimised. The canvas'
#: size in device pixels comes with every camera message; its ratio does not depend on the
#: screen's pixel density. 1400 × 900 with both panels: ≈ 0.73; 800 × 900: ≈ 0.13.
NARROW_ASPECT = 0.5
NARROW_WATCH_S = 60.0  # s after a page connects during which a narrow scene minimises the plots

_PAGE_JS = """
document.title = %(title)s;
(function () {
  function link() {
    document.querySelectorAll("label[for]").forEach(function (label) {
      var id = label.getAttribute("for");
      if (!id || document.getElementById(id)) return;
      var row = label.parentElement;
      for (var i = 0; i < 4 && row; i++, row = row.parentElement) {
        var input = row.querySelector("input, textarea");
        if (input) { input.id = id; return; }  // Mantine's own id named nothing
      }
    });
  }
  var queued = false;
  function later() {  // at most once a frame: the panel changes ~10 times a second
    if (queued) return;
    queued = true;
    requestAnimationFrame(function () { queued = false; link(); });
  }
  link();
  new MutationObserver(later).observe(document.body, { childList: true, subtree: true });
})();
"""


def page_script(title: str = TITLE) -> str:
    """The script every page runs (tab title, labels linked to their fields)."""
    return _PAGE_JS % {"title": json.dumps(title)}


def prepare(server: viser.ViserServer, plot_panel: Any) -> None:
    """Set up every page of ``server``: title and labels now, the narrow-window rule per page."""
    script = _messages.RunJavascriptMessage(source=page_script())
    with contextlib.suppress(Exception):  # a viser without it: the page keeps viser's title
        server._websock_server.queue_message(script)
    lock = threading.Lock()
    decided: set[int] = set()

    def on_connect(client: viser.ClientHandle) -> None:
        connected = time.monotonic()

        def on_camera(camera: Any) -> None:
            # The first camera messages can come before the panels are docked (the whole window
            # then looks wide): the page is watched for NARROW_WATCH_S after it connects.
            with lock:
                if client.client_id in decided:
                    return
                width, height = int(camera.image_width), int(camera.image_height)
                if width <= 0 or height <= 0:
                    return  # not laid out yet
                narrow = width / height < NARROW_ASPECT
                if narrow or time.monotonic() - connected > NARROW_WATCH_S:
                    decided.add(client.client_id)
            if narrow:
                collapse_for(client, server, plot_panel)

        client.camera.on_update(on_camera)

    def on_disconnect(client: viser.ClientHandle) -> None:
        with lock:
            decided.discard(client.client_id)

    server.on_client_connect(on_connect)
    server.on_client_disconnect(on_disconnect)


def collapse_for(client: viser.ClientHandle, server: viser.ViserServer, panel: Any) -> bool:
    """Minimise ``panel`` in one page only; False when viser refused."""
    try:
        gui = server.gui
        message = _messages.GuiSetPanelCollapsedMessage(
            panel._impl.uuid,
            True,
            counter=gui._next_layout_counter(),
            run_id=gui._layout_run_id,
        )
        client._websock_connection.queue_message(message)
    except Exception:
        return False
    return True
