"""Ending a frame loop cleanly on SIGINT/SIGTERM: the signal sets a flag the loop checks between
frames, so whatever it writes is flushed and closed rather than cut off mid-frame."""
from __future__ import annotations

import logging
import signal
import threading

log = logging.getLogger(__name__)


class StopOnSignal:
    """Context manager that turns SIGINT/SIGTERM into `signal_name` and a set `event` (main thread only;
    elsewhere it does nothing). With `abort_on_second`, a second SIGINT raises KeyboardInterrupt."""

    def __init__(self, message: str = "stopping after the current frame", abort_on_second: bool = False):
        self.message, self.abort_on_second = message, abort_on_second
        self.event = threading.Event()
        self.signal_name: str | None = None
        self._previous: dict[int, object] = {}

    def __enter__(self) -> "StopOnSignal":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, _frame) -> None:
        if self.abort_on_second and self.signal_name is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal_name = signal.Signals(signum).name
        self.event.set()
        log.warning("%s: %s", self.signal_name, self.message)

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()
