"""The record loop behind `any6d record`: copy any source (a live OAK, a BOP scene, a recording, a bag) into a
native recording, or with `--format bag` into a ROS 2 bag (MCAP by default; topics in devices/bag_recorder.py).

The first SIGINT or SIGTERM stops after the frame in hand, leaving a complete recording; a second
SIGINT aborts at once (the recording still reads up to its last complete frame).
"""
from __future__ import annotations

import logging
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from devices.base import SourceError
from devices.recorder import Recorder

log = logging.getLogger(__name__)

PROGRESS_EVERY_S = 5.0


@dataclass
class RecordResult:
    frames: int
    seconds: float
    stopped_by: str  # "end", "frames", "seconds", a signal name, or "error"


class _StopRequest:
    """Turns the first SIGINT/SIGTERM into a flag; a second SIGINT raises KeyboardInterrupt."""

    def __init__(self) -> None:
        self.signal_name: str | None = None
        self._previous: dict[int, object] = {}

    def __enter__(self) -> "_StopRequest":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, _frame) -> None:
        name = signal.Signals(signum).name
        if self.signal_name is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal_name = name
        log.warning("%s: stopping after the current frame (SIGINT again aborts)", name)

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def make_recorder(fmt: str = "native", storage: str = "mcap", compressed: bool = False):
    """A function (out_dir, intrinsics, device, overwrite) -> recorder for the chosen output format."""
    if fmt == "native":
        return Recorder
    from devices.bag_recorder import BagRecorder

    def bag(out_dir, intrinsics, device=None, overwrite=False):
        return BagRecorder(out_dir, intrinsics, device, overwrite=overwrite, storage=storage, compressed=compressed)
    return bag


def record_source(source, out_dir: Path, *, max_frames: int | None = None, max_seconds: float | None = None,
                  overwrite: bool = False, recorder=Recorder) -> RecordResult:
    """Write `source`'s frames to `out_dir` until it ends, a limit is hit or a stop signal arrives."""
    t0 = time.monotonic()
    last_report = t0
    rec: Recorder | None = None
    stopped_by = "end"
    try:
        with _StopRequest() as stop:
            for frame in source:
                if rec is None:
                    info = source.describe() if hasattr(source, "describe") else {}
                    rec = recorder(out_dir, frame.intrinsics, info, overwrite=overwrite)
                rec.write(frame)
                now = time.monotonic()
                if stop.signal_name:
                    stopped_by = stop.signal_name
                    break
                if max_frames is not None and rec.frames_written >= max_frames:
                    stopped_by = "frames"
                    break
                if max_seconds is not None and now - t0 >= max_seconds:
                    stopped_by = "seconds"
                    break
                if now - last_report >= PROGRESS_EVERY_S:
                    last_report = now
                    log.info("recorded %d frames (%.1f fps, %d dropped by the source)", rec.frames_written,
                             rec.frames_written / (now - t0), getattr(source, "dropped", 0))
            else:
                if stop.signal_name:
                    stopped_by = stop.signal_name
    finally:
        if rec is not None:
            rec.close()
    if rec is None:
        raise SourceError(f"the source produced no frames; nothing recorded to {out_dir}")
    return RecordResult(rec.frames_written, time.monotonic() - t0, stopped_by)


def frames_on_disk(out_dir: Path) -> int:
    """Complete frames in a native recording being written (0 when there is none yet)."""
    csv = Path(out_dir) / "frames.csv"
    if not csv.is_file():
        return 0
    lines = [ln for ln in csv.read_text().splitlines()[1:] if ln.strip()]
    return len(lines)
