"""Pose-log sink: JSON lines (schema any6d.pose_log/1), optional BOP results CSV and TUM trajectory.

Every line goes to the OS in one unbuffered write as soon as its estimate arrives, so an interrupted run
keeps every pose written before it stopped; failed writes are counted and logged, never dropped quietly.
"""
from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import re
import threading
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from devices.formats import _BOP_CSV_HEADER as BOP_CSV_HEADER
from devices.formats import BopEstimate, pose_to_bop, write_bop_obj_ids, write_bop_results_csv
from tracker.core.geometry import mat_to_quat_xyzw, quat_xyzw_to_mat
from tracker.core.types import PoseEstimate, TrackState

log = logging.getLogger(__name__)

SCHEMA = "any6d.pose_log/1"
_READABLE = ("any6d.pose_log/", "any6d.pose/")  # any6d.pose/1: the pose log's name up to 0.x
TUM_HEADER = "# stamp_s tx ty tz qx qy qz qw"
DEFAULT_TRAJECTORY_STATES = (TrackState.TRACKING,)
ERROR_LOG_EVERY = 100  # after the first failure of a file, log every Nth one so a full disk cannot flood the log


class PoseLogError(ValueError):
    """A pose log, TUM or BOP file cannot be parsed."""


# ------------------------------------------------------------------------------------------ records
def _num(x: Any) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def pose_to_record(est: PoseEstimate) -> dict[str, Any]:
    """The any6d.pose_log/1 JSON object of one estimate; a non-finite pose is written as nulls."""
    T = np.asarray(est.T_cam_obj, dtype=np.float64)
    finite = T.shape == (4, 4) and bool(np.all(np.isfinite(T)))
    return {
        "schema": SCHEMA,
        "object": est.object_name,
        "frame_id": est.frame_id,
        "stamp_ns": int(est.stamp_ns),
        "frame_index": int(est.frame_index),
        "state": TrackState(est.state).value,
        "confidence": _num(est.confidence),
        "latency_ms": _num(est.latency_ms),
        "position": T[:3, 3].tolist() if finite else None,
        "orientation_xyzw": mat_to_quat_xyzw(T[:3, :3]).tolist() if finite else None,
        "T_cam_obj": T.tolist() if finite else None,
        "size": [float(s) for s in est.size_m],
        "stages_ms": {str(k): _num(v) for k, v in (est.stages_ms or {}).items()},
    }


def pose_from_record(rec: Mapping[str, Any]) -> PoseEstimate:
    """Inverse of pose_to_record; the 4x4 wins over position/orientation, a null pose becomes NaN."""
    schema = rec.get("schema", SCHEMA)
    if not str(schema).startswith(_READABLE):
        raise PoseLogError(f"unknown schema {schema!r}")
    try:
        if rec.get("T_cam_obj") is not None:
            T = np.asarray(rec["T_cam_obj"], dtype=np.float64)
            if T.shape != (4, 4):
                raise PoseLogError(f"T_cam_obj must be 4x4, got shape {T.shape}")
        elif rec.get("position") is not None and rec.get("orientation_xyzw") is not None:
            T = np.eye(4)
            T[:3, :3] = quat_xyzw_to_mat(np.asarray(rec["orientation_xyzw"], float))
            T[:3, 3] = np.asarray(rec["position"], float)
        else:
            T = np.full((4, 4), np.nan)
        nan = float("nan")
        conf, lat = rec.get("confidence"), rec.get("latency_ms")
        return PoseEstimate(
            object_name=str(rec["object"]),
            T_cam_obj=T,
            confidence=nan if conf is None else float(conf),
            state=TrackState(rec["state"]),
            stamp_ns=int(rec["stamp_ns"]),
            frame_index=int(rec["frame_index"]),
            latency_ms=nan if lat is None else float(lat),
            size_m=tuple(float(s) for s in rec.get("size", (0.0, 0.0, 0.0))),
            frame_id=str(rec.get("frame_id", "camera_color_optical_frame")),
            stages_ms={k: (nan if v is None else float(v)) for k, v in (rec.get("stages_ms") or {}).items()},
        )
    except KeyError as e:
        raise PoseLogError(f"missing field {e.args[0]!r}") from None
    except (TypeError, ValueError) as e:
        if isinstance(e, PoseLogError):
            raise
        raise PoseLogError(f"bad value ({e})") from None


def tum_line(est: PoseEstimate) -> str:
    """`stamp_s tx ty tz qx qy qz qw`; the stamp is printed from integer ns so it reads back exactly."""
    ns = int(est.stamp_ns)
    sign, ns = ("-", -ns) if ns < 0 else ("", ns)
    t = est.T_cam_obj[:3, 3]
    q = mat_to_quat_xyzw(np.asarray(est.T_cam_obj[:3, :3], dtype=np.float64))
    return f"{sign}{ns // 10**9}.{ns % 10**9:09d} " + " ".join(repr(float(v)) for v in (*t, *q))


def bop_row(est: PoseEstimate, scene_id: int, obj_id: int) -> str:
    """One BOP19 results row formatted as devices.formats.write_bop_results_csv formats it."""
    R, t = pose_to_bop(est.T_cam_obj)
    time_s = est.latency_ms / 1000.0 if math.isfinite(est.latency_ms) and est.latency_ms > 0 else -1.0
    buf = io.StringIO()
    csv.writer(buf, lineterminator="").writerow(
        [int(scene_id), int(est.frame_index), int(obj_id), repr(float(est.confidence)),
         " ".join(f"{x:.9g}" for x in R), " ".join(f"{x:.6f}" for x in t), repr(float(time_s))])
    return buf.getvalue()


def bop_obj_id(name: str, obj_ids: Mapping[str, int] | None = None) -> int | None:
    """The BOP obj_id of an object: from the mapping, else the name's trailing digits (obj_000005 -> 5)."""
    if obj_ids and name in obj_ids:
        return int(obj_ids[name])
    m = re.search(r"(\d+)$", name)
    return int(m.group(1)) if m else None


def assign_obj_ids(names: Iterable[str], given: Mapping[str, int] | None = None) -> dict[str, int]:
    """One distinct BOP obj_id per object: the given one, else its name's trailing digits when no other object
    has them, else the smallest id not taken (three objects named without digits do not all become 1)."""
    out = {n: int(given[n]) for n in names if given and n in given}
    for n in names:
        if n in out:
            continue
        oid = bop_obj_id(n)
        if oid is None or oid < 1 or oid in out.values():
            oid = next(k for k in range(1, len(out) + 2) if k not in out.values())
        out[n] = oid
    return out


# --------------------------------------------------------------------------------------------- files
class _LineFile:
    """A text file written one whole line per os.write, with no user-space buffer.

    A write that fails part-way is truncated back to the last complete line, so a transient failure
    (disk full, quota) never leaves a half line that corrupts the next one.
    """

    def __init__(self, path: Path, fsync: bool = False):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.fsync = fsync
        self.offset = 0
        self.broken = False  # a partial line is on disk and could not be removed

    def write_line(self, line: str) -> None:
        if self.fd is None:
            raise OSError(f"{self.path}: written after close")
        data = (("\n" if self.broken else "") + line + "\n").encode("utf-8")
        view, done = memoryview(data), 0
        try:
            while done < len(data):
                done += os.write(self.fd, view[done:])
            if self.fsync:
                os.fsync(self.fd)
        except OSError:
            if done:
                try:
                    os.ftruncate(self.fd, self.offset)
                    os.lseek(self.fd, self.offset, os.SEEK_SET)
                except OSError:
                    self.offset += done
                    self.broken = True
            raise
        self.offset += done
        self.broken = False

    def close(self) -> None:
        if self.fd is not None:
            fd, self.fd = self.fd, None
            try:
                os.fsync(fd)
            except OSError:  # pipes, /dev/full and the like cannot be synced
                pass
            os.close(fd)


class _Target:
    """One output kind (jsonl / bop / tum): its files and its counters."""

    def __init__(self, kind: str, fsync: bool):
        self.kind = kind
        self.fsync = fsync
        self.files: dict[str, _LineFile] = {}
        self.written = 0
        self.errors = 0
        self.failing = False

    def close(self) -> None:
        for f in self.files.values():
            try:
                f.close()
            except OSError as e:
                self.errors += 1
                log.error("pose log: closing %s failed: %s", f.path, e)
        self.files.clear()


class PoseLogSink:
    """Sink writing every estimate to a JSON-lines log, and believed poses to BOP CSV / TUM on request.

    path:      the JSONL log (every estimate, any state).
    bop_path:  BOP19 results CSV (im_id = frame index, score = confidence, time = latency).
    tum_path:  TUM trajectory; "{object}" in it gives one file per object, otherwise a second object
               goes to `<stem>_<object><suffix>`.
    trajectory_states: which states reach BOP / TUM; by default only TRACKING, the poses the tracker believes.
    fsync:     fsync each line too (survives power loss, not just a killed process; costs a syscall).
    """

    def __init__(self, path: str | Path, bop_path: str | Path | None = None, tum_path: str | Path | None = None,
                 *, bop_scene_id: int = 0, bop_obj_ids: Mapping[str, int] | None = None,
                 trajectory_states: Iterable[TrackState | str] = DEFAULT_TRAJECTORY_STATES, fsync: bool = False):
        self.path = Path(path)
        self.bop_path = None if bop_path is None else Path(bop_path)
        self.tum_path = None if tum_path is None else str(tum_path)
        self.bop_scene_id = int(bop_scene_id)
        self.bop_obj_ids = dict(bop_obj_ids or {})
        self.trajectory_states = frozenset(TrackState(s) for s in trajectory_states)
        self.received = 0
        self.status: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._closed = False
        self._warned: set[str] = set()
        self._jsonl = _Target("jsonl", fsync)
        self._bop = _Target("bop", fsync) if self.bop_path is not None else None
        self._tum = _Target("tum", fsync) if self.tum_path is not None else None
        # Opening is where a wrong path or permission shows; fail loudly at start-up, not mid-run.
        self._jsonl.files[""] = _LineFile(self.path, fsync)
        if self._bop is not None:
            f = self._bop.files[""] = _LineFile(self.bop_path, fsync)
            f.write_line(",".join(BOP_CSV_HEADER))
            self._bop_written: dict[str, int] = {}   # what the obj_id sidecar says: each object as first written

    # -- Sink protocol --------------------------------------------------------------------------
    def write(self, est: PoseEstimate, frame=None) -> None:
        with self._lock:
            self.received += 1
            if self._closed:
                self._jsonl.errors += 1
                log.error("pose log %s: estimate for frame %d arrived after close; not written",
                          self.path, est.frame_index)
                return
            self._emit(self._jsonl, "", lambda: json.dumps(pose_to_record(est), separators=(",", ":"),
                                                           allow_nan=False), est)
            believed = TrackState(est.state) in self.trajectory_states and bool(np.all(np.isfinite(est.T_cam_obj)))
            if not believed:
                return
            if self._bop is not None:
                oid = bop_obj_id(est.object_name, self.bop_obj_ids)
                if oid is None:
                    oid = 1
                    self._warn_once(f"bop:{est.object_name}", "pose log: object %r has no BOP obj_id (pass "
                                    "bop_obj_ids); writing obj_id 1", est.object_name)
                if self._bop_written.get(est.object_name) != oid:
                    self._bop_written[est.object_name] = oid
                    try:
                        write_bop_obj_ids(self.bop_path, self._bop_written)
                    except OSError as e:
                        self._warn_once(f"bop-ids:{e}", "pose log: the obj_id sidecar of %s: %s", self.bop_path, e)
                self._emit(self._bop, "", lambda: bop_row(est, self.bop_scene_id, oid), est)
            if self._tum is not None:
                self._emit(self._tum, est.object_name, lambda: tum_line(est), est)

    def update_status(self, status: Mapping[str, Any]) -> None:
        self.status = dict(status)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            for t in self._targets():
                t.close()
            failed = {t.kind: t.errors for t in self._targets() if t.errors}
            if failed:
                log.error("pose log %s closed with failed writes %s (of %d estimates); those lines are missing",
                          self.path, failed, self.received)
            else:
                log.debug("pose log %s closed: %d estimates", self.path, self.received)

    def __enter__(self) -> "PoseLogSink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- counters ------------------------------------------------------------------------------
    @property
    def written(self) -> int:
        """JSONL lines written."""
        return self._jsonl.written

    @property
    def errors(self) -> int:
        """Failed writes over all files."""
        return sum(t.errors for t in self._targets())

    @property
    def lost_poses(self) -> int:
        """Estimates that did not reach the JSONL log."""
        return self._jsonl.errors

    def stats(self) -> dict[str, Any]:
        return {"received": self.received, "lost_poses": self.lost_poses,
                "written": {t.kind: t.written for t in self._targets()},
                "errors": {t.kind: t.errors for t in self._targets()}}

    # -- internals -----------------------------------------------------------------------------
    def _targets(self) -> list[_Target]:
        return [t for t in (self._jsonl, self._bop, self._tum) if t is not None]

    def _tum_file_path(self, name: str) -> Path:
        if "{object}" in self.tum_path:
            return Path(self.tum_path.format(object=name))
        base = Path(self.tum_path)
        if not self._tum.files:
            return base
        return base.with_name(f"{base.stem}_{re.sub(r'[^A-Za-z0-9_.-]', '_', name)}{base.suffix}")

    def _file(self, target: _Target, key: str) -> _LineFile:
        f = target.files.get(key)
        if f is None:  # TUM files open lazily, one per object
            f = _LineFile(self._tum_file_path(key), target.fsync)
            f.write_line(TUM_HEADER)
            target.files[key] = f
        return f

    def _emit(self, target: _Target, key: str, make_line, est: PoseEstimate) -> None:
        try:
            line = make_line()
            self._file(target, key).write_line(line)
        except Exception as e:  # OSError (disk full, EIO) or a pose that cannot be serialised
            target.errors += 1
            if not target.failing or target.errors % ERROR_LOG_EVERY == 0:
                log.error("pose log: %s write failed for %s frame %d (%d failed so far): %s: %s", target.kind,
                          est.object_name, est.frame_index, target.errors, type(e).__name__, e)
            target.failing = True
            return
        target.written += 1
        if target.failing:
            target.failing = False
            log.warning("pose log: %s writes recovered after %d failures", target.kind, target.errors)

    def _warn_once(self, key: str, msg: str, *args) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(msg, *args)


# ------------------------------------------------------------------------------------------ readers
def _lines(path: Path):
    """(line number, text, ends with newline) of a text file."""
    with path.open("r", encoding="utf-8", newline="") as f:
        for lineno, raw in enumerate(f, start=1):
            yield lineno, raw.rstrip("\r\n"), raw.endswith("\n")


def read_pose_log(path: str | Path, strict: bool = True) -> list[PoseEstimate]:
    """Parse a JSONL pose log back into PoseEstimates.

    A last line cut off mid-write (no newline, not parseable) is skipped with a warning: that is what an
    interrupted writer leaves. Any other bad line raises PoseLogError, or with strict=False is skipped
    with a warning.
    """
    path = Path(path)
    if not path.is_file():
        raise PoseLogError(f"{path}: file not found")
    out: list[PoseEstimate] = []
    for lineno, text, complete in _lines(path):
        if not text.strip():
            continue
        try:
            rec = json.loads(text)
            if not isinstance(rec, dict):
                raise PoseLogError("not a JSON object")
            out.append(pose_from_record(rec))
        except (json.JSONDecodeError, PoseLogError) as e:
            if not complete:
                log.warning("%s: line %d is cut off (interrupted write); ignored", path, lineno)
                continue
            if strict:
                raise PoseLogError(f"{path}: line {lineno}: {e}") from None
            log.warning("%s: line %d skipped: %s", path, lineno, e)
    return out


def read_tum(path: str | Path) -> list[tuple[int, np.ndarray]]:
    """A TUM trajectory as (stamp_ns, T 4x4) pairs; '#' lines are comments; the stamp is parsed exactly."""
    path = Path(path)
    if not path.is_file():
        raise PoseLogError(f"{path}: file not found")
    out = []
    for lineno, text, complete in _lines(path):
        s = text.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        try:
            if len(parts) != 8:
                raise ValueError(f"expected 8 fields (stamp tx ty tz qx qy qz qw), got {len(parts)}")
            stamp_ns = int(Decimal(parts[0]) * 10**9)
            v = np.array([float(p) for p in parts[1:]])
            if not np.all(np.isfinite(v)) or np.linalg.norm(v[3:]) < 1e-9:
                raise ValueError("non-finite values or a zero quaternion")
        except (ValueError, InvalidOperation) as e:
            if not complete:
                log.warning("%s: line %d is cut off (interrupted write); ignored", path, lineno)
                continue
            raise PoseLogError(f"{path}: line {lineno}: {e}") from None
        T = np.eye(4)
        T[:3, :3] = quat_xyzw_to_mat(v[3:])
        T[:3, 3] = v[:3]
        out.append((stamp_ns, T))
    return out


def read_tum_arrays(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM trajectory as (stamps_ns int64 N, T float64 N x 4 x 4)."""
    rows = read_tum(path)
    stamps = np.array([s for s, _ in rows], dtype=np.int64)
    Ts = np.stack([T for _, T in rows]) if rows else np.zeros((0, 4, 4))
    return stamps, Ts


def pose_log_to_bop(log_path: str | Path, csv_path: str | Path, scene_id: int = 0,
                    obj_ids: Mapping[str, int] | None = None,
                    states: Iterable[TrackState | str] = DEFAULT_TRAJECTORY_STATES) -> int:
    """Convert a JSONL pose log (e.g. of an interrupted run) to a BOP results CSV; returns the row count."""
    keep = frozenset(TrackState(s) for s in states)
    rows = []
    for est in read_pose_log(log_path):
        if est.state not in keep or not np.all(np.isfinite(est.T_cam_obj)):
            continue
        oid = bop_obj_id(est.object_name, obj_ids)
        if oid is None:
            raise PoseLogError(f"object {est.object_name!r} has no BOP obj_id; pass obj_ids")
        t = est.latency_ms / 1000.0 if math.isfinite(est.latency_ms) and est.latency_ms > 0 else -1.0
        rows.append(BopEstimate(int(scene_id), est.frame_index, oid, est.confidence, est.T_cam_obj, t))
    write_bop_results_csv(csv_path, rows)
    return len(rows)
