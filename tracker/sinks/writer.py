"""One background writer for the sinks that must not hold the frame loop: a daemon thread that hands
each queued item to a handler, behind a bounded queue whose overflow is dropped and counted."""
from __future__ import annotations

import math
import queue
import threading
import time
from typing import Any, Callable

_STOP = object()


class BackgroundWriter:
    """Runs `handle(item)` on its own thread for every item `put()`; the caller never waits.

    A full queue drops, and counts in `dropped`, either the item being put (`keep="oldest"`: a video
    keeps its frames in order) or the oldest waiting one (`keep="newest"`: a status keeps the latest).
    With `idle_s`, `on_idle()` runs whenever nothing arrived for that long; `handle` returning True
    counts as such a run and restarts the idle clock. `handle` and `on_idle` must not raise.
    """

    def __init__(self, handle: Callable[[Any], bool | None], name: str, maxsize: int = 16,
                 keep: str = "oldest", idle_s: float = 0.0, on_idle: Callable[[], None] | None = None):
        if keep not in ("oldest", "newest"):
            raise ValueError(f"keep must be 'oldest' or 'newest', got {keep!r}")
        self._handle, self._keep = handle, keep
        self._idle_s = idle_s if on_idle is not None and idle_s > 0 else 0.0
        self._on_idle = on_idle
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, maxsize))
        self.dropped = 0
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, item: Any, block: bool = False) -> bool:
        """Queue `item`; False when it was dropped (keep="oldest" and block=False only)."""
        try:
            self._queue.put(item, block=block)
            return True
        except queue.Full:
            if self._keep == "oldest":
                self.dropped += 1
                return False
        try:
            self._queue.get_nowait()
            self.dropped += 1
        except queue.Empty:  # the worker took it meanwhile
            pass
        try:
            self._queue.put_nowait(item)
            return True
        except queue.Full:
            self.dropped += 1
            return False

    def close(self, timeout: float | None = None) -> bool:
        """Stop after the items queued so far (keep="newest" may drop the oldest to make room);
        wait up to `timeout` s (None: until done). Returns False if the thread is still busy; call again
        to wait more."""
        if not self._stopping:
            self._stopping = True
            self.put(_STOP, block=self._keep == "oldest")
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def _run(self) -> None:
        next_idle = time.monotonic() + self._idle_s if self._idle_s else math.inf
        while True:
            timeout = max(0.0, next_idle - time.monotonic()) if self._idle_s else None
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                self._on_idle()
                next_idle = time.monotonic() + self._idle_s
                continue
            if item is _STOP:
                return
            if self._handle(item) and self._idle_s:
                next_idle = time.monotonic() + self._idle_s
