"""SIGINT and SIGTERM as a request to stop, for the long-running commands (sim-bridge, recorder,
router, can-log).

The handler only notes the signal: the main loop sees it and ends. A handler that took a lock
(``threading.Event.set`` takes one) would deadlock whenever the signal landed while the main
thread held that same lock inside its wait, and the process would then ignore every later
SIGTERM::

    with StopSignals() as stop:
        ...start...
        stop.sleep_until_signalled()
    # the handlers it replaced are back
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable
from typing import Any


class StopSignals:
    """While in its ``with`` block, SIGINT and SIGTERM are noted in :attr:`got`, in order."""

    def __init__(self, signals: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)) -> None:
        self.signals = signals
        self.got: list[int] = []
        self._old: dict[signal.Signals, Any] = {}

    def _note(self, signum: int, frame: Any) -> None:
        self.got.append(signum)  # nothing else: no lock, no I/O

    def install(self) -> StopSignals:
        """Note the signals from now on (the main thread only, as for any handler)."""
        self._old = {s: signal.signal(s, self._note) for s in self.signals}
        return self

    def restore(self) -> None:
        """The handlers :meth:`install` replaced are back."""
        for s, handler in self._old.items():
            signal.signal(s, handler)
        self._old = {}

    def __enter__(self) -> StopSignals:
        return self.install()

    def __exit__(self, *exc: object) -> None:
        self.restore()

    def __bool__(self) -> bool:
        return bool(self.got)

    @property
    def first(self) -> int | None:
        """The first signal noted, or None."""
        return self.got[0] if self.got else None

    def sleep_until_signalled(self, period_s: float = 0.2, until: Callable[[], bool] | None = None) -> None:
        """Sleep until a signal has come (or ``until()`` is true), looking every ``period_s``."""
        while not self.got and not (until is not None and until()):
            time.sleep(period_s)
