"""The control panel's plumbing: guarded callbacks (an exception is reported, never raised into
viser's thread pool), values shown without firing their action, and number fields that refuse a
value outside their range (the field goes back to the value in effect once typing pauses)."""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from typing import Any, Protocol

from app.web.labels import REVERT_DELAY_S, SETTLE_S, PanelValues, number_text, parse_number


class Actions(Protocol):
    """What the panel asks of the app (all thread-safe)."""

    def select_scenario(self, name: str) -> None: ...
    def play(self) -> None: ...
    def pause(self) -> None: ...
    def step_once(self) -> None: ...
    def reset(self) -> None: ...
    def set_speed(self, speed: float) -> None: ...
    def set_loop(self, loop: bool) -> None: ...
    def resume_script(self) -> None: ...
    def set_candidate(self, candidate: int) -> None: ...
    def set_formulation(self, formulation: str) -> None: ...
    def set_prediction(self, prediction: str) -> None: ...
    def set_S_a(self, value: float) -> None: ...
    def set_k_msi(self, value: float) -> None: ...
    def set_noise_mode(self, mode: str | None) -> None: ...
    def set_noise_sigma(self, value: float) -> None: ...
    def set_alpha(self, value: float) -> None: ...
    def set_show_ellipsoids(self, visible: bool) -> None: ...
    def set_show_contours(self, visible: bool) -> None: ...
    def report(self, message: str, *, error: bool = False) -> None: ...


class PanelInputs:
    """Callbacks and number fields of the panel (the base of :class:`~app.web.gui.ControlPanel`).

    Args:
        gui: ``server.gui``.
        actions: the app.
        values: the numbers in effect to start with.
    """

    def __init__(self, gui: Any, actions: Actions, values: PanelValues) -> None:
        self.gui = gui
        self.actions = actions
        self._sync = threading.local()  # this thread is showing values (set_value)
        self.revert_delay_s = REVERT_DELAY_S
        self.settle_s = SETTLE_S
        self._typed: dict[str, int] = {}  # per typed number: the generation of its last value
        self._typed_lock = threading.Lock()
        self._accepted = {**self._accepted_of(values), "speed": 1.0}

    def _guard(self, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        """Callbacks never raise into viser: errors are reported in the panel."""

        @functools.wraps(fn)
        def wrapped(event: Any) -> None:
            if getattr(self._sync, "on", False):
                return  # a value the app shows, not a user's
            try:
                fn(event)
            except Exception as exc:  # report, keep serving
                self.actions.report(f"{fn.__name__}: {type(exc).__name__}: {exc}", error=True)

        return wrapped

    @staticmethod
    def _accepted_of(values: PanelValues) -> dict[str, float]:
        """The numbers in effect, shown again when a typed value is refused."""
        return {
            "S_a": values.S_a,
            "k_msi": values.k_msi,
            "sigma": values.sigma,
            "alpha": values.alpha,
        }

    def _number(
        self,
        key: str,
        bounds: tuple[float, float],
        apply: Callable[[float], None],
        *,
        typed: bool = False,
    ) -> Callable[[Any], None]:
        """The callback of a number control: a value within ``bounds`` is applied, any other
        (NaN included) refused with a message and the value in effect shown again.

        ``typed`` (a number field): the value is decided on only once it has settled (no newer
        value for ``settle_s``), so the prefixes a browser sends while a number is typed never
        take effect. Sliders decide at once (every value they send is one the user chose).
        """
        handle = getattr(self, key)

        def decide(value: Any) -> None:
            lo, hi = bounds
            number = parse_number(value)
            if number is not None and lo <= number <= hi:  # NaN fails both comparisons
                apply(number)
                self._accepted[key] = number
                return
            kept = self._accepted[key]
            shown = value.strip() if isinstance(value, str) else repr(value)
            self.actions.report(
                f"{key} = {shown or '(empty)'} refused: it must be a number within "
                f"[{lo:g}, {hi:g}]; keeping {kept:g}.",
                error=True,
            )
            if typed:  # the typing has ended: show the value in effect now
                self.set_value(handle, number_text(kept))
            else:
                self._revert_later(handle, value, key)

        def on_number(_: Any) -> None:
            value = handle.value
            if not typed or self.settle_s <= 0:
                decide(value)
                return
            with self._typed_lock:
                generation = self._typed[key] = self._typed.get(key, 0) + 1

            def settled() -> None:
                with self._typed_lock:
                    if self._typed.get(key) != generation:
                        return  # a newer value (or a scenario's) came meanwhile
                try:
                    decide(value)
                except Exception as exc:  # a timer thread: report, never raise
                    self.actions.report(f"set_{key}: {type(exc).__name__}: {exc}", error=True)

            timer = threading.Timer(self.settle_s, settled)
            timer.daemon = True
            timer.start()

        on_number.__name__ = f"set_{key}"
        return on_number

    def _revert_later(self, handle: Any, refused: Any, key: str) -> None:
        """Show the value in effect again, unless a newer value arrives first.

        Browsers send every keystroke ("0", "0.", "0.5"), so an out-of-range prefix of a valid
        number must not be overwritten while it is being typed.
        """

        def same(a: Any, b: Any) -> bool:  # NaN is refused too, and NaN != NaN
            return a == b or (isinstance(a, float) and isinstance(b, float) and a != a and b != b)

        def revert() -> None:
            if same(handle.value, refused):
                self.set_value(handle, self._accepted[key])

        if self.revert_delay_s <= 0:
            revert()
            return
        timer = threading.Timer(self.revert_delay_s, revert)
        timer.daemon = True
        timer.start()

    def set_value(self, handle: Any, value: Any) -> None:
        """Show a value without firing the control's action."""
        self._sync.on = True  # viser runs the callbacks at once, in this thread
        try:
            handle.value = value
        finally:
            self._sync.on = False

    def forget_typing(self) -> None:
        """Drop every typed number that has not settled yet (its timer then does nothing)."""
        with self._typed_lock:
            for key in self._typed:
                self._typed[key] += 1
