"""Thread counts for the libraries under the tracker, so they do not oversubscribe a small CPU.

The frame loop and the recovery worker each keep one core busy at most; library thread pools on top of
that only add context switches. Measured on the 2-core bench machine (README, "Threads"): onnxruntime
with one intra-op thread and no spin-waiting, OpenCV single-threaded, the renderer's batch pool at two
threads (only batches of poses, in registration and recovery, use it) are the fastest per frame. The
GIL switch interval drops from 5 ms to 1 ms, so the recovery worker's Python cannot hold the frame loop.
`LOOP_GATE` goes further: background threads (the recovery search, the twin check) give way at each pose
they polish or score while a frame loop is inside a step, so the step does not ping-pong the GIL with them.
"""
from __future__ import annotations

import os
import threading
import time
from contextlib import contextmanager

ORT_THREADS = 1          # intra-op threads of the refiner's onnxruntime session
ORT_SPINNING = False     # idle onnxruntime threads spin-wait by default, burning the other core
OPENCV_THREADS = 1
RENDER_THREADS = 2
SWITCH_INTERVAL_S = 0.001  # the frame loop waits at most this long for the GIL the recovery worker holds
GIVE_WAY_MAX_S = 0.004     # a background thread waits at most this long per pose: with several objects the loop
# steps most of the time, and a search that waited for whole steps would re-acquire frames later


class LoopGate:
    """Frame loops hold it during a step (`with gate.step():`, reentrant per thread); any other thread
    calling `give_way()` then waits, without the GIL, until no step runs (at most max_s). `waited_s`:
    the background threads' total wait."""

    def __init__(self, max_s: float = GIVE_WAY_MAX_S):
        self.max_s = max_s
        self._cv = threading.Condition()
        self._owners: dict[int, int] = {}   # thread id -> nesting depth
        self.waited_s = 0.0

    @contextmanager
    def step(self):
        me = threading.get_ident()
        with self._cv:
            self._owners[me] = self._owners.get(me, 0) + 1
        try:
            yield
        finally:
            with self._cv:
                self._owners[me] -= 1
                if not self._owners[me]:
                    del self._owners[me]
                    self._cv.notify_all()

    def give_way(self) -> None:
        if not self._owners or threading.get_ident() in self._owners:   # the common case: no lock taken
            return
        t = time.perf_counter()
        with self._cv:
            self._cv.wait_for(lambda: not self._owners, self.max_s)
        self.waited_s += time.perf_counter() - t


LOOP_GATE = LoopGate()   # one per process: every tracker's frame loop and every background thread


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def pin_threads(opencv: int | None = None, render: int | None = None) -> dict:
    """Apply the process-wide settings (OpenCV, the default renderer's pool); return what is in force.
    onnxruntime's are per session: tracker/stage/refiner.py reads ORT_THREADS and ORT_SPINNING."""
    import sys

    import cv2
    from tracker.stage import render as _render
    cv2.setNumThreads(OPENCV_THREADS if opencv is None else opencv)
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    _render.set_default_threads(min(RENDER_THREADS if render is None else render, cores()))
    return {"cores": cores(), "opencv": cv2.getNumThreads(), "onnxruntime_intra_op": ORT_THREADS,
            "onnxruntime_spinning": ORT_SPINNING, "render": _render.DEFAULT_THREADS,
            "gil_switch_interval_ms": sys.getswitchinterval() * 1e3}
