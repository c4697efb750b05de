"""Replay recorded RGB-D streams: the native layout, BOP scenes (and single BOP frames), YCBInEOAT.

`open_replay(path)` detects the layout. Replay runs as fast as possible, or in real time: paced by
stamp_ns, and dropping frames whose successor is already due, the way a live camera drops for a slow
consumer. A frame whose files are missing, cut short or corrupt is counted in `bad_frames`, logged
with its path and skipped; a recording that cannot be read at all raises SourceError naming the file.
"""
from __future__ import annotations

import csv
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence, TypeVar

import cv2
import numpy as np

from devices import formats
from devices.base import BadFrameError, SourceBase, SourceError
from devices.frame import Frame, FrameError, Intrinsics

log = logging.getLogger(__name__)

DEFAULT_PERIOD_NS = 33_333_333  # layouts without stamps are replayed at 30 Hz


def read_image(path: Path, kind: str) -> np.ndarray:
    """Read an RGB (uint8 HxWx3), uint16 depth or mask PNG; BadFrameError names the file on failure."""
    if not path.is_file():
        raise BadFrameError(str(path), f"{kind} image is missing")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise BadFrameError(str(path), f"{kind} image is corrupt or not an image")
    if kind == "rgb":
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
        elif img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
        else:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        if img.dtype != np.uint8:
            img = (img / 257).astype(np.uint8) if img.dtype == np.uint16 else img.astype(np.uint8)
    elif kind == "depth":
        if img.ndim != 2 or img.dtype not in (np.uint16, np.uint8, np.float32):
            raise BadFrameError(str(path), f"depth must be a single-channel 16-bit PNG, got {img.dtype} {img.shape}")
    elif kind == "labels":
        if img.ndim == 3:
            img = img[..., 0]
    elif kind == "mask":
        if img.ndim == 3:
            img = img[..., :3].max(axis=2)
        img = img > 0
    return img


@dataclass(frozen=True)
class FrameRef:
    """Where one frame's files are, and what is known about it before decoding."""

    index: int
    stamp_ns: int
    rgb: Path
    depth: Path
    mask: Path | None = None
    gt: dict | None = None
    K: np.ndarray | None = None
    depth_scale_m: float = 1e-3
    labels: dict | None = None    # {object: label} when the mask is a label image of several objects


class ReplaySource(SourceBase):
    """Iterates FrameRefs of one recording, decoding lazily; optional real-time pacing with drops."""

    name = "replay"

    def __init__(self, root: Path, layout: str, refs: Sequence[FrameRef], intrinsics: Intrinsics,
                 realtime: bool = False, start: int = 0, stop: int | None = None, loop: bool = False,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep):
        super().__init__()
        self.root, self.layout = root, layout
        self._refs = list(refs)[start:stop]
        if not self._refs:
            raise SourceError(f"{root}: no frames to replay (layout {layout}, range {start}:{stop})")
        stamps = [r.stamp_ns for r in self._refs]
        for a, b, r in zip(stamps, stamps[1:], self._refs[1:]):
            if b <= a:
                raise SourceError(f"{root}: stamps are not increasing at frame {r.index} ({a} then {b})")
        self._intrinsics = intrinsics
        self.realtime, self.loop = realtime, loop
        self.length = len(self._refs)
        self._clock, self._sleep = clock, sleep

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def describe(self) -> dict:
        return {"kind": "replay", "layout": self.layout, "path": str(self.root), "frames": self.length}

    def load(self, ref: FrameRef) -> Frame:
        rgb = read_image(ref.rgb, "rgb")
        raw = read_image(ref.depth, "depth")
        if raw.shape[:2] != rgb.shape[:2]:
            raise BadFrameError(str(ref.depth), f"depth is {raw.shape[1]}x{raw.shape[0]} but rgb {ref.rgb.name} is "
                                f"{rgb.shape[1]}x{rgb.shape[0]}")
        depth = raw.astype(np.float32) if raw.dtype == np.float32 else raw.astype(np.float32) * ref.depth_scale_m
        has_mask = ref.mask is not None and ref.mask.is_file()
        extras = {}
        if has_mask and ref.labels:
            lab = read_image(ref.mask, "labels")
            mask = lab > 0
            extras["masks"] = {obj: lab == k for obj, k in ref.labels.items()}
        else:
            mask = read_image(ref.mask, "mask") if has_mask else None
        intr = self._intrinsics
        if ref.K is not None:
            intr = Intrinsics.from_K(ref.K, rgb.shape[1], rgb.shape[0])
        try:
            return Frame(rgb=rgb, depth=depth, intrinsics=intr, stamp_ns=ref.stamp_ns, index=ref.index,
                         mask=mask, gt=ref.gt, extras=extras)
        except FrameError as e:
            raise SourceError(f"{ref.rgb}: {e}") from None

    def __iter__(self) -> Iterator[Frame]:
        while True:
            refs = iter(self._refs)
            if self.realtime:
                refs = paced(refs, lambda r: r.stamp_ns, self._clock, self._sleep, self._on_drop,
                             lambda: self._closed)
            for ref in refs:
                try:
                    frame = self.load(ref)
                except BadFrameError as e:
                    self.skip_bad(e)
                    continue
                yield frame
            if not self.loop or self._closed:
                return

    def _on_drop(self, _ref) -> None:
        self.dropped += 1  # the consumer is behind: this frame is already stale


T = TypeVar("T")


def paced(items: Iterable[T], stamp_ns: Callable[[T], int], clock: Callable[[], float],
          sleep: Callable[[float], None], on_drop: Callable[[T], None],
          closed: Callable[[], bool] = lambda: False) -> Iterator[T]:
    """Hand items over at the pace of their stamps, from a stream (one item of lookahead).

    An item whose successor is already due when its turn comes is passed to `on_drop` instead: the
    consumer is behind, and a live camera would have dropped it too.
    """
    it = iter(items)
    cur = next(it, None)
    if cur is None:
        return
    t0, s0 = clock(), stamp_ns(cur)
    nxt = next(it, None)
    while cur is not None and not closed():
        due = t0 + (stamp_ns(cur) - s0) * 1e-9
        now = clock()
        if now < due:
            sleep(due - now)
        elif nxt is not None and now >= t0 + (stamp_ns(nxt) - s0) * 1e-9:
            on_drop(cur)
            cur, nxt = nxt, next(it, None)
            continue
        yield cur
        cur, nxt = nxt, next(it, None)


# ----------------------------------------------------------------------------------- layouts

def detect_layout(root: Path) -> str:
    if (root / "meta.json").is_file() and (root / "frames.csv").is_file():
        return "native"
    if (root / "scene_camera.json").is_file():
        return "bop"
    if (root / "camera.json").is_file() and (root / "rgb.png").is_file():
        return "bop-frame"
    if (root / "cam_K.txt").is_file() and (root / "rgb").is_dir():
        return "ycbineoat"
    raise SourceError(f"{root}: not a recognised recording (native needs meta.json + frames.csv; BOP scene "
                      "needs scene_camera.json; YCBInEOAT needs cam_K.txt + rgb/)")


def open_replay(spec: str, realtime: bool = False, loop: bool = False, **options) -> ReplaySource:
    """Open PATH[:start[:stop]] as a replay source, detecting its layout."""
    path, start, stop = _split_range(spec)
    root = Path(path)
    if not root.exists():
        raise SourceError(f"{root}: recording not found")
    layout = detect_layout(root)
    refs, intr = {"native": _native, "bop": _bop_scene, "bop-frame": _bop_frame, "ycbineoat": _ycbineoat}[layout](root)
    src = ReplaySource(root, layout, refs, intr, realtime=realtime, start=start, stop=stop, loop=loop, **options)
    src.truncated = layout == "native" and _native_truncated(root, len(refs))
    return src


def _split_range(spec: str) -> tuple[str, int, int | None]:
    parts = spec.split(":")
    if len(parts) > 1 and all(p.lstrip("-").isdigit() or p == "" for p in parts[1:]) and len(parts) <= 3:
        start = int(parts[1]) if parts[1] else 0
        stop = int(parts[2]) if len(parts) == 3 and parts[2] else None
        return parts[0], start, stop
    return spec, 0, None


def _native(root: Path) -> tuple[list[FrameRef], Intrinsics]:
    try:
        meta = json.loads((root / "meta.json").read_text())
    except json.JSONDecodeError as e:
        raise SourceError(f"{root / 'meta.json'}: corrupt JSON ({e})") from None
    try:
        intr = Intrinsics.from_dict(meta["intrinsics"])
    except (KeyError, FrameError, TypeError, ValueError) as e:
        raise SourceError(f"{root / 'meta.json'}: bad intrinsics ({e})") from None
    scale = float(meta.get("depth_scale_m", 1e-3))
    labels = {str(k): int(v) for k, v in meta["mask_labels"].items()} if meta.get("mask_labels") else None
    gt = {i: objs for i, _, objs in _read(formats.read_gt_jsonl, root / "gt.jsonl", optional=[])}
    refs = []
    text = (root / "frames.csv").read_text()
    complete = text if text.endswith("\n") else text[: text.rfind("\n") + 1]
    rows = list(csv.reader(complete.splitlines()))
    if not rows or rows[0][:2] != ["index", "stamp_ns"]:
        raise SourceError(f"{root / 'frames.csv'}: header must be 'index,stamp_ns'")
    for lineno, row in enumerate(rows[1:], start=2):
        try:
            i, stamp = int(row[0]), int(row[1])
        except (ValueError, IndexError):
            raise SourceError(f"{root / 'frames.csv'}: line {lineno} is not 'index,stamp_ns': {row}") from None
        name = f"{i:06d}.png"
        mask = root / "masks" / name
        refs.append(FrameRef(i, stamp, root / "rgb" / name, root / "depth" / name,
                             mask if mask.is_file() else None, gt.get(i), None, scale, labels))
    if _native_truncated(root, len(refs)):
        log.warning("%s: recording is truncated (interrupted?); replaying its %d complete frames", root, len(refs))
    if refs and not refs[-1].rgb.is_file() and meta.get("complete") is False:
        refs.pop()  # the last row of an interrupted recording may point at files still being renamed
    return refs, intr


def _native_truncated(root: Path, rows: int) -> bool:
    """An interrupted recording: not marked complete, fewer rows than its frame_count, or a cut last row."""
    meta = json.loads((root / "meta.json").read_text())
    text = (root / "frames.csv").read_text()
    expected = meta.get("frame_count")
    return meta.get("complete") is False or (expected is not None and expected > rows) or not text.endswith("\n")


def _read(read, path: Path, optional=None):
    """`read(path)` with its ValueError as a SourceError; a missing `path` gives `optional` if one is given."""
    if optional is not None and not path.exists():
        return optional
    try:
        return read(path)
    except ValueError as e:
        raise SourceError(str(e)) from None


def _bop_gt(root: Path) -> dict[int, dict[str, np.ndarray]]:
    """scene_gt.json, if there is one, as {im_id: {"obj_NNNNNN": T_cam_obj}}."""
    gts = _read(formats.read_bop_scene_gt, root / "scene_gt.json", optional={})
    return {im_id: {f"obj_{o:06d}": T for o, T in anns} for im_id, anns in gts.items()}


def _bop_scene(root: Path) -> tuple[list[FrameRef], Intrinsics]:
    cams = _read(formats.read_bop_scene_camera, root / "scene_camera.json")
    gts = _bop_gt(root)
    rgb_dir = root / "rgb" if (root / "rgb").is_dir() else root / "gray"
    refs = []
    for im_id, (K, scale) in cams.items():
        rgb = _find_image(rgb_dir, im_id)
        refs.append(FrameRef(im_id, im_id * DEFAULT_PERIOD_NS, rgb, root / "depth" / f"{im_id:06d}.png", None,
                             gts.get(im_id) or None, K, scale * 1e-3))
    if not refs:
        raise SourceError(f"{root / 'scene_camera.json'}: lists no images")
    first = _first_readable(refs)
    return refs, Intrinsics.from_K(refs[0].K, first.shape[1], first.shape[0])


def _first_readable(refs: Sequence[FrameRef]) -> np.ndarray:
    """The first RGB image that reads, for the image size (a bad first frame is skipped later, not fatal)."""
    err = None
    for ref in refs[:50]:
        try:
            return read_image(ref.rgb, "rgb")
        except BadFrameError as e:
            err = err or e
    raise SourceError(f"none of the first {min(len(refs), 50)} RGB images can be read ({err})")


def _find_image(d: Path, im_id: int) -> Path:
    for ext in (".png", ".jpg", ".tif"):
        p = d / f"{im_id:06d}{ext}"
        if p.is_file():
            return p
    return d / f"{im_id:06d}.png"  # missing: read_image will name it


def _bop_frame(root: Path) -> tuple[list[FrameRef], Intrinsics]:
    cam = _read(formats.read_bop_camera, root / "camera.json")
    gts = _bop_gt(root)
    im_id = next(iter(gts), 0)
    gt = gts.get(im_id) or None
    first = read_image(root / "rgb.png", "rgb")
    intr = Intrinsics.from_K(cam.K, first.shape[1], first.shape[0])
    return [FrameRef(im_id, 0, root / "rgb.png", root / "depth.png", None, gt, cam.K, cam.depth_scale * 1e-3)], intr


def _ycbineoat(root: Path) -> tuple[list[FrameRef], Intrinsics]:
    K = _read(formats.read_ycbineoat_cam_K, root / "cam_K.txt")
    poses = _read(formats.read_ycbineoat_poses, root / "annotated_poses", optional={})
    rgbs = sorted((root / "rgb").glob("*.png")) + sorted((root / "rgb").glob("*.jpg"))
    if not rgbs:
        raise SourceError(f"{root / 'rgb'}: no images")
    refs = []
    for i, p in enumerate(rgbs):
        mask = root / "masks" / f"{p.stem}.png"
        gt = {"object": poses[p.stem]} if p.stem in poses else None
        refs.append(FrameRef(i, i * DEFAULT_PERIOD_NS, p, root / "depth" / f"{p.stem}.png",
                             mask if mask.is_file() else None, gt, None, 1e-3))
    first = _first_readable(refs)
    return refs, Intrinsics.from_K(K, first.shape[1], first.shape[0])
