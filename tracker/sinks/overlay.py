"""Overlay drawing (contour, axes, 3D box, status text) and the overlay-video sink.

Images are RGB uint8; colours below are RGB. BGR appears only at the OpenCV writers.
"""
from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np
import trimesh

from devices.frame import Intrinsics
from tracker.core.geometry import project, transform_points
from tracker.sinks.writer import BackgroundWriter
from tracker.stage.render import Renderer, default_renderer
from tracker.core.types import PoseEstimate, TrackState

log = logging.getLogger(__name__)

AXIS_COLOURS = ((255, 0, 0), (0, 255, 0), (0, 0, 255))  # x red, y green, z blue
CONTOUR_COLOUR = (255, 255, 0)
CONTOUR_COLOUR_UNSURE = (255, 140, 0)  # INIT / LOST: the pose shown is not one the tracker believes
BOX_COLOUR = (0, 255, 255)
# several objects: each its own contour, box and text colour (the unsure contour stays CONTOUR_COLOUR_UNSURE)
OBJECT_COLOURS = ((255, 255, 0), (255, 0, 255), (0, 255, 255), (120, 255, 120), (255, 255, 255), (150, 120, 255))
TEXT_COLOUR = (255, 255, 255)
TEXT_BG = (20, 20, 20)
AXIS_LENGTH = 0.5  # times the model diameter
NEAR_M = 1e-3
MASK_MAX_SIDE = 128  # a larger window is rendered at reduced resolution: the contour needs no more
MAX_PIXEL = 1e5  # segments that project further out than this (object at the camera plane) are skipped
BOX_EDGES = ((0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7))


def _K_of(K, width: int, height: int) -> tuple[np.ndarray, Intrinsics]:
    if isinstance(K, Intrinsics):
        return K.K, K
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    return K, Intrinsics.from_K(K, width, height)


def _box_corners(mesh: trimesh.Trimesh) -> np.ndarray:
    """8 corners of the object-frame bounding box, index bits (x, y, z) = (4, 2, 1)."""
    lo, hi = np.asarray(mesh.bounds, dtype=np.float64)
    return np.array([[(hi if i & 4 else lo)[0], (hi if i & 2 else lo)[1], (hi if i & 1 else lo)[2]]
                     for i in range(8)])


def _segment(img: np.ndarray, p: np.ndarray, q: np.ndarray, colour, thickness: int, arrow: bool = False) -> None:
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))) or max(np.abs(p).max(), np.abs(q).max()) > MAX_PIXEL:
        return
    a, b = tuple(int(round(v)) for v in p), tuple(int(round(v)) for v in q)
    if arrow:
        cv2.arrowedLine(img, a, b, colour, thickness, cv2.LINE_AA, tipLength=0.15)
    else:
        cv2.line(img, a, b, colour, thickness, cv2.LINE_AA)


def object_window(model, T_cam_obj: np.ndarray, K: np.ndarray, width: int, height: int,
                  pad: int = 2) -> tuple[int, int, int, int] | None:
    """Image rectangle (x0, y0, w, h) covering the projected bounding box, clipped to the image, or None."""
    c = transform_points(T_cam_obj, _box_corners(model.mesh))
    if np.any(c[:, 2] <= NEAR_M):
        return None
    uv = project(c, K)
    x0 = max(int(np.floor(uv[:, 0].min())) - pad, 0)
    y0 = max(int(np.floor(uv[:, 1].min())) - pad, 0)
    x1 = min(int(np.ceil(uv[:, 0].max())) + pad + 1, width)
    y1 = min(int(np.ceil(uv[:, 1].max())) + pad + 1, height)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1 - x0, y1 - y0


def _silhouette_edges(m: np.ndarray) -> list[tuple[np.ndarray, bool]]:
    """Outer contour runs (N x 2 int pixel coordinates, closed?) of a mask, leaving out the parts that lie on
    the mask's border: there the silhouette is cut by the image, and that line is not an object edge."""
    h, w = m.shape
    cs, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    runs = []
    for c in cs:
        p = c[:, 0, :]
        inner = (p[:, 0] > 0) & (p[:, 0] < w - 1) & (p[:, 1] > 0) & (p[:, 1] < h - 1)
        if inner.all():
            runs.append((p, True))
            continue
        k = int(np.argmin(inner))  # start at a border point so no run wraps around the end
        p, inner = np.roll(p, -k, axis=0), np.roll(inner, -k)
        edges = np.flatnonzero(np.diff(np.r_[0, inner.astype(np.int8), 0]))
        runs += [(p[a:b], False) for a, b in zip(edges[::2], edges[1::2]) if b - a > 1]
    return runs


def _contours(model, T: np.ndarray, intr: Intrinsics, K: np.ndarray, shape: tuple[int, int], mask,
              renderer: Renderer | None) -> list[tuple[np.ndarray, bool]]:
    h, w = shape
    if mask is not None:
        m = np.asarray(mask)
        if m.ndim == 3 and m.shape[0] == 1:
            m = m[0]
        if m.shape != (h, w):
            raise ValueError(f"mask is {m.shape[1::-1]} but the image is {w}x{h}")
        return _silhouette_edges(m)
    win = object_window(model, T, K, w, h)
    if win is None:
        return []
    x0, y0, ww, wh = win
    s = min(1.0, MASK_MAX_SIDE / max(ww, wh))
    size = (max(1, round(ww * s)), max(1, round(wh * s)))
    r = renderer if renderer is not None else default_renderer()
    m = r.render(model.mesh, T, intr, window=win, size=size, shade=False).mask[0]
    # window pixel centres: x = (u + 0.5) * ww / W - 0.5 + x0, as the renderer's window_K maps them
    sc = np.array([ww / size[0], wh / size[1]])
    return [(np.round((p + 0.5) * sc - 0.5 + (x0, y0)).astype(np.int32), closed)
            for p, closed in _silhouette_edges(m)]


def status_text(state=None, fps=None, confidence=None, label=None) -> str:
    parts = []
    if label:
        parts.append(str(label))
    if state is not None:
        parts.append(TrackState(state).value)
    if confidence is not None and np.isfinite(confidence):
        parts.append(f"conf {float(confidence):.2f}")
    if fps is not None and np.isfinite(fps):
        parts.append(f"{float(fps):.1f} fps")
    return "  ".join(parts)


def _draw_text(img: np.ndarray, text: str, row: int = 0, colour=TEXT_COLOUR) -> None:
    if not text:
        return
    scale = max(0.35, min(img.shape[0], img.shape[1]) / 900.0)
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    pad = 3
    y0 = row * (th + base + 2 * pad)
    cv2.rectangle(img, (0, y0), (tw + 2 * pad, y0 + th + base + 2 * pad), TEXT_BG, -1)
    cv2.putText(img, text, (pad, y0 + pad + th), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def draw_overlay_into(img: np.ndarray, model, T_cam_obj, K, state=None, fps=None, confidence=None, mask=None,
                      *, label=None, renderer: Renderer | None = None, axis_length: float | None = None,
                      text_row: int = 0, thickness: int | None = None, colour=None) -> np.ndarray:
    """draw_overlay, in place on `img` (RGB uint8, C-contiguous); `text_row` stacks several objects' text and
    `colour` (RGB) tells an object from the others: its box, believed contour and text."""
    h, w = img.shape[:2]
    Kmat, intr = _K_of(K, w, h)
    T = None if T_cam_obj is None else np.asarray(T_cam_obj, dtype=np.float64)
    lw = thickness or max(1, round(min(h, w) / 240))
    if model is not None and T is not None and T.shape == (4, 4) and np.all(np.isfinite(T)):
        believed = state is None or TrackState(state) == TrackState.TRACKING
        # box
        c = transform_points(T, _box_corners(model.mesh))
        uv = project(c, Kmat)
        for i, j in BOX_EDGES:
            if c[i, 2] > NEAR_M and c[j, 2] > NEAR_M:
                _segment(img, uv[i], uv[j], colour or BOX_COLOUR, max(1, lw // 2))
        # contour
        edge = (colour or CONTOUR_COLOUR) if believed else CONTOUR_COLOUR_UNSURE
        for pts, closed in _contours(model, T, intr, Kmat, (h, w), mask, renderer):
            cv2.polylines(img, [pts.reshape(-1, 1, 2)], closed, edge, lw + 1, cv2.LINE_AA)
        # axes, farthest first so the nearer ones stay visible
        L = AXIS_LENGTH * model.diameter if axis_length is None else float(axis_length)
        pts = transform_points(T, np.vstack([np.zeros(3), L * np.eye(3)]))
        if pts[0, 2] > NEAR_M:
            puv = project(pts, Kmat)
            for a in sorted(range(3), key=lambda a: -pts[a + 1, 2]):
                if pts[a + 1, 2] > NEAR_M:
                    _segment(img, puv[0], puv[a + 1], AXIS_COLOURS[a], lw + 1, arrow=True)
    _draw_text(img, status_text(state, fps, confidence, label), text_row, colour or TEXT_COLOUR)
    return img


def draw_overlay(rgb: np.ndarray, model, T_cam_obj: np.ndarray, K, state=None, fps=None, confidence=None,
                 mask=None, *, label=None, renderer: Renderer | None = None,
                 axis_length: float | None = None) -> np.ndarray:
    """A copy of `rgb` with the object's contour, axes (x red, y green, z blue), 3D box and a status line.

    K: 3x3 or Intrinsics. mask: optional H x W bool silhouette at this pose; without it the mesh is rendered
    in a window around the projected object only. axis_length: metres, default 0.5 x model.diameter (which
    ObjectModel recomputes on every access: pass it when drawing many frames). A non-finite or missing pose
    draws just the text.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be HxWx3 uint8, got {rgb.shape} {rgb.dtype}")
    return draw_overlay_into(np.ascontiguousarray(rgb).copy(), model, T_cam_obj, K, state, fps, confidence, mask,
                             label=label, renderer=renderer, axis_length=axis_length)


def write_overlay_png(path: str | Path, rgb: np.ndarray, model, T_cam_obj: np.ndarray, K, **kw) -> Path:
    """draw_overlay, written as a PNG (keyword arguments as draw_overlay's)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img = draw_overlay(rgb, model, T_cam_obj, K, **kw)
    if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: could not write the overlay PNG")
    return path


@dataclass
class _Pending:
    """One frame and the estimates (one per object) drawn on it."""

    rgb: np.ndarray
    intrinsics: Any
    index: int
    stamp_ns: int
    ests: list[PoseEstimate] = field(default_factory=list)
    fps: float | None = None


class OverlayVideoSink:
    """Sink writing an overlay video: mp4 (mp4v) through cv2.VideoWriter, or PNG frames if that fails.

    Drawing and encoding run on a background thread behind a bounded queue, so write() only hands over a
    reference to the frame; when the queue is full the frame is dropped and counted (`dropped`). Estimates
    of several objects on the same frame are drawn together, so a frame is queued once its successor (or
    close()) arrives. Every `every`-th frame is kept. close() drains the queue and is idempotent.
    """

    def __init__(self, path: str | Path, fps: float = 30.0, every: int = 1, *, model=None,
                 models: Mapping[str, Any] | None = None, queue_size: int = 16, codec: str = "mp4v",
                 renderer: Renderer | None = None):
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        self.path = Path(path)
        self.fps = float(fps)
        self.every = int(every)
        self.codec = codec
        self.frames_dir: Path | None = None  # set when the PNG fallback is in use
        self.seen = 0
        self.queued = 0
        self.written = 0
        self.errors = 0
        self._models: dict[str, Any] = {}
        self._axis_len: dict[str, float] = {}
        for name, m in (models or {}).items():
            self.set_model(m, name)
        if model is not None:
            self.set_model(model)
        self._renderer = renderer
        self._own_renderer = renderer is None
        self._status_fps: float | None = None
        self._fps_est: float | None = None
        self._last_stamp: int | None = None
        self._pending: _Pending | None = None
        self._last_index: int | None = None
        self._writer: cv2.VideoWriter | None = None
        self._size: tuple[int, int] | None = None
        self._warned: set[str] = set()
        self._closed = False
        self._lock = threading.Lock()
        self._worker = BackgroundWriter(self._draw_and_encode, "overlay-video", queue_size, keep="oldest")

    def set_model(self, model, name: str | None = None) -> None:
        """Register (or replace) the ObjectModel drawn for estimates of `name` (default model.name)."""
        name = model.name if name is None else name
        self._models[name] = model
        self._axis_len.pop(name, None)

    # -- Sink protocol --------------------------------------------------------------------------
    def write(self, est: PoseEstimate, frame=None) -> None:
        with self._lock:
            if self._closed:
                self._warn_once("closed", "overlay video %s: write after close ignored", self.path)
                return
            if frame is None:
                self._warn_once("noframe", "overlay video %s: estimates come without frames; nothing to draw",
                                self.path)
                return
            if frame.index == self._last_index:  # another object on the same frame
                if self._pending is not None:
                    self._pending.ests.append(est)
                return
            self._last_index = frame.index
            self._flush_pending()
            self.seen += 1
            if (self.seen - 1) % self.every:
                return
            self._pending = _Pending(frame.rgb, frame.intrinsics, frame.index, frame.stamp_ns, [est],
                                     self._fps_now(frame.stamp_ns))

    def update_status(self, status: Mapping[str, Any]) -> None:
        fps = status.get("fps")
        if fps is not None:
            self._status_fps = float(fps)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._flush_pending(block=True)
            self._closed = True
        self._worker.close()  # drains everything queued so far
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        if self._own_renderer and self._renderer is not None:
            self._renderer.close()
        where = self.frames_dir if self.frames_dir is not None else self.path
        msg = "overlay video %s: %d frames written, %d dropped from the queue, %d failed"
        (log.warning if self.dropped or self.errors else log.info)(msg, where, self.written, self.dropped,
                                                                   self.errors)

    def __enter__(self) -> "OverlayVideoSink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def dropped(self) -> int:
        """Frames dropped because the encoder was behind."""
        return self._worker.dropped

    def stats(self) -> dict[str, Any]:
        return {"seen": self.seen, "queued": self.queued, "written": self.written, "dropped": self.dropped,
                "errors": self.errors, "output": str(self.frames_dir or self.path)}

    # -- tracking-thread side ------------------------------------------------------------------
    def _fps_now(self, stamp_ns: int) -> float | None:
        if self._last_stamp is not None and stamp_ns > self._last_stamp:
            inst = 1e9 / (stamp_ns - self._last_stamp)
            self._fps_est = inst if self._fps_est is None else 0.9 * self._fps_est + 0.1 * inst
        self._last_stamp = stamp_ns
        return self._status_fps if self._status_fps is not None else self._fps_est

    def _flush_pending(self, block: bool = False) -> None:
        p, self._pending = self._pending, None
        if p is None:
            return
        if self._worker.put(p, block=block):
            self.queued += 1
        elif self.dropped == 1 or self.dropped % 100 == 0:
            log.warning("overlay video %s: encoder behind, %d frames dropped so far", self.path, self.dropped)

    # -- worker side ---------------------------------------------------------------------------
    def _draw_and_encode(self, p: _Pending) -> None:
        try:
            self._encode(self._draw(p))
            self.written += 1
        except Exception as e:  # one bad frame must not stop the video
            self.errors += 1
            if self.errors == 1 or self.errors % 100 == 0:
                log.error("overlay video %s: frame %d failed (%d so far): %s: %s", self.path, p.index,
                          self.errors, type(e).__name__, e)

    def _draw(self, p: _Pending) -> np.ndarray:
        if self._renderer is None:
            self._renderer = Renderer(threads=1)  # its own: the tracker's renderer is busy on another thread
        img = np.ascontiguousarray(p.rgb).copy()
        order = list(self._models)
        for row, est in enumerate(p.ests):
            model = self._models.get(est.object_name)
            if model is None:
                self._warn_once(f"model:{est.object_name}", "overlay video %s: no model for %r; text only",
                                self.path, est.object_name)
            elif est.object_name not in self._axis_len:
                self._axis_len[est.object_name] = AXIS_LENGTH * model.diameter
            draw_overlay_into(img, model, est.T_cam_obj, p.intrinsics, est.state, p.fps, est.confidence,
                              label=est.object_name if len(p.ests) > 1 else None, renderer=self._renderer,
                              axis_length=self._axis_len.get(est.object_name), text_row=row,
                              colour=self.colour_of(est.object_name, order) if len(p.ests) > 1 else None)
        return img

    @staticmethod
    def colour_of(name: str, order: list[str]):
        """An object's colour: by its place among the registered models (then by its name's hash)."""
        i = order.index(name) if name in order else sum(map(ord, name))
        return OBJECT_COLOURS[i % len(OBJECT_COLOURS)]

    def _encode(self, rgb: np.ndarray) -> None:
        h, w = rgb.shape[:2]
        if self._size is None:
            self._open(w, h)
        elif (w, h) != self._size:
            self._warn_once("size", "overlay video %s: frame size changed from %dx%d to %dx%d; resizing",
                            self.path, *self._size, w, h)
            rgb = cv2.resize(rgb, self._size, interpolation=cv2.INTER_AREA)
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        if self._writer is not None:
            self._writer.write(bgr)
        else:
            out = self.frames_dir / f"{self.written:06d}.png"
            if not cv2.imwrite(str(out), bgr):
                raise OSError(f"{out}: could not write the overlay frame")

    def _open(self, w: int, h: int) -> None:
        self._size = (w, h)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        writer = None
        if len(self.codec) == 4:
            writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*self.codec), self.fps, (w, h))
        if writer is not None and writer.isOpened():
            self._writer = writer
            return
        self.frames_dir = self.path.with_name(self.path.stem + "_frames")
        self.frames_dir.mkdir(parents=True, exist_ok=True)
        log.warning("overlay video: codec %r unavailable for %s; writing PNG frames to %s/ instead",
                    self.codec, self.path, self.frames_dir)

    def _warn_once(self, key: str, msg: str, *args) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(msg, *args)
