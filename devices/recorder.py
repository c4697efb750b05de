"""Write any Source to the native recording layout, readable without this project.

Layout: meta.json, frames.csv (index, stamp_ns), rgb/NNNNNN.png, depth/NNNNNN.png (uint16 millimetres,
0 = invalid), optional masks/NNNNNN.png and gt.jsonl. Each frame's images are written under temporary
names and renamed before its frames.csv row is appended, so an interrupted recording is readable up to
its last complete row.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from devices.base import SourceError
from devices.frame import Frame, Intrinsics
from devices.stop import StopOnSignal

log = logging.getLogger(__name__)

SCHEMA = "any6d.recording/1"
MAX_DEPTH_MM = 65535


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """float32 metres (0/NaN invalid) -> uint16 millimetres (0 invalid, far values clipped)."""
    d = np.nan_to_num(depth_m, nan=0.0, posinf=0.0, neginf=0.0)
    d = np.where(d > 0, d, 0.0)
    return np.clip(np.round(d * 1000.0), 0, MAX_DEPTH_MM).astype(np.uint16)


def _write_png(path: Path, img: np.ndarray) -> None:
    tmp = path.with_name(path.stem + ".tmp.png")
    if not cv2.imwrite(str(tmp), img):
        raise SourceError(f"{path}: could not write image (disk full or unwritable directory?)")
    os.replace(tmp, path)


def check_next_frame(root, frame: Frame, intrinsics, last_stamp: int | None, closed: bool) -> None:
    """What every recorder refuses: writing after close, changed intrinsics, a stamp that does not advance."""
    if closed:
        raise SourceError(f"{root}: recorder is closed")
    if frame.intrinsics != intrinsics:
        raise SourceError(f"{root}: frame {frame.index} has intrinsics {frame.intrinsics} that differ "
                          f"from the recording's {intrinsics}")
    if last_stamp is not None and int(frame.stamp_ns) <= last_stamp:
        raise SourceError(f"{root}: frame {frame.index} stamp {frame.stamp_ns} is not after the previous {last_stamp}")


class Recorder:
    """Context manager that appends Frames to a native recording directory."""

    def __init__(self, out_dir: str | Path, intrinsics: Intrinsics, device: dict | None = None,
                 overwrite: bool = False):
        self.root = Path(out_dir)
        if self.root.exists() and any(self.root.iterdir()):
            if not overwrite:
                raise SourceError(f"{self.root}: output directory is not empty (pass overwrite to replace it)")
            shutil.rmtree(self.root)
        for sub in ("rgb", "depth"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        self.intrinsics = intrinsics
        self.device = dict(device or {})
        self.frames_written = 0
        self._last_stamp: int | None = None
        self._has_masks = False
        self._labels: dict[str, int] = {}   # per-object masks: the label of each object in masks/
        self._gt = None
        self._csv = open(self.root / "frames.csv", "w", buffering=1)
        self._csv.write("index,stamp_ns\n")
        self._closed = False
        self._write_meta(complete=False)

    def _write_meta(self, complete: bool) -> None:
        meta = {"schema": SCHEMA, "intrinsics": self.intrinsics.to_dict(), "depth_units": "mm",
                "depth_scale_m": 0.001, "device": self.device, "frame_count": self.frames_written,
                "complete": complete, "has_masks": self._has_masks, "created_unix": time.time()}
        if self._labels:
            meta["mask_labels"] = dict(self._labels)
        tmp = self.root / "meta.json.tmp"
        tmp.write_text(json.dumps(meta, indent=2))
        os.replace(tmp, self.root / "meta.json")

    def write(self, frame: Frame) -> None:
        check_next_frame(self.root, frame, self.intrinsics, self._last_stamp, self._closed)
        i = self.frames_written
        name = f"{i:06d}.png"
        _write_png(self.root / "rgb" / name, cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
        _write_png(self.root / "depth" / name, depth_to_mm(frame.depth))
        per_object = frame.extras.get("masks")
        if per_object:   # {name: bool HxW}: one label image (0 = none), labels named in meta.json
            labels = np.zeros(frame.depth.shape, np.uint8)
            for obj, m in per_object.items():
                k = self._labels.setdefault(obj, len(self._labels) + 1)
                labels[np.asarray(m, bool)] = k
            (self.root / "masks").mkdir(exist_ok=True)
            _write_png(self.root / "masks" / name, labels)
            self._has_masks = True
        elif frame.mask is not None:
            (self.root / "masks").mkdir(exist_ok=True)
            _write_png(self.root / "masks" / name, frame.mask.astype(np.uint8) * 255)
            self._has_masks = True
        if frame.gt:
            if self._gt is None:
                self._gt = open(self.root / "gt.jsonl", "a", buffering=1)
            self._gt.write(json.dumps({"index": i, "stamp_ns": int(frame.stamp_ns),
                                       "objects": {k: np.asarray(v).tolist() for k, v in frame.gt.items()}}) + "\n")
        self._csv.write(f"{i},{int(frame.stamp_ns)}\n")
        self._last_stamp = frame.stamp_ns
        self.frames_written += 1
        if self.frames_written % 100 == 0:
            self._write_meta(complete=False)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._csv.close()
        if self._gt is not None:
            self._gt.close()
        self._write_meta(complete=True)

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


PROGRESS_EVERY_S = 5.0


@dataclass(frozen=True)
class RecordResult:
    frames: int
    seconds: float
    stopped_by: str  # "end", "frames", "seconds" or a signal name


def record(source, out_dir: str | Path, *, max_frames: int | None = None, max_seconds: float | None = None,
           overwrite: bool = False, device: dict | None = None, recorder=Recorder) -> RecordResult:
    """Copy `source`'s frames into a new recording made by `recorder` (out_dir, intrinsics, device,
    overwrite=) until the source ends, a limit is hit or SIGINT/SIGTERM arrives (a second SIGINT aborts
    with KeyboardInterrupt; the recording still reads up to its last complete frame)."""
    t0 = time.monotonic()
    last_report = t0
    rec = None
    stopped_by = "end"
    try:
        with StopOnSignal("stopping after the current frame (SIGINT again aborts)", abort_on_second=True) as stop:
            for frame in source:
                if rec is None:
                    info = device if device is not None else getattr(source, "describe", dict)()
                    rec = recorder(out_dir, frame.intrinsics, info, overwrite=overwrite)
                rec.write(frame)
                now = time.monotonic()
                if stop.signal_name:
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
            stopped_by = stop.signal_name or stopped_by
    finally:
        if rec is not None:
            rec.close()
    if rec is None:
        raise SourceError(f"the source produced no frames; nothing recorded to {out_dir}")
    return RecordResult(rec.frames_written, time.monotonic() - t0, stopped_by)


def frames_on_disk(out_dir: str | Path) -> int:
    """Complete frames in a native recording (its frames.csv rows), 0 when there is none."""
    csv = Path(out_dir) / "frames.csv"
    if not csv.is_file():
        return 0
    return len([ln for ln in csv.read_text().splitlines()[1:] if ln.strip()])
