"""Thread counts for the libraries under the tracker, so they do not oversubscribe a small CPU.

The frame loop and the recovery worker each keep one core busy at most; library thread pools on top of
that only add context switches. Measured on the 2-core bench machine (README, "Threads"): onnxruntime
with one intra-op thread and no spin-waiting, OpenCV single-threaded, the renderer's batch pool at two
threads (only batches of poses, in registration and recovery, use it) are the fastest per frame. The
GIL switch interval drops from 5 ms to 1 ms, so the recovery worker's Python cannot hold the frame loop.
"""
from __future__ import annotations

import os

ORT_THREADS = 1          # intra-op threads of the refiner's onnxruntime session
ORT_SPINNING = False     # idle onnxruntime threads spin-wait by default, burning the other core
OPENCV_THREADS = 1
RENDER_THREADS = 2
SWITCH_INTERVAL_S = 0.001  # the frame loop waits at most this long for the GIL the recovery worker holds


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
