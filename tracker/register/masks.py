"""First masks from a file, a multi-label file, a bounding box or a pixel click (the connected surface
there, support plane removed).

Getting a mask is where users of such tools most often stall, so a box or one click is enough: the
support plane is fitted with RANSAC around the region and removed, then the surface is grown from the
click (or the box centre) across depth-continuous pixels.
"""
from __future__ import annotations

import cv2
import numpy as np

from tracker.core.geometry import backproject, fit_plane
from tracker.core.types import clean_depth


class MaskError(ValueError):
    """The mask input is unusable: empty, outside the image, or without depth on the object."""


def load_mask(path: str, shape: tuple[int, int]) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise MaskError(f"{path}: mask image is missing or corrupt")
    if img.ndim == 3:
        img = img[..., :3].max(axis=2)
    if img.shape[:2] != shape:
        raise MaskError(f"{path}: mask is {img.shape[1]}x{img.shape[0]} but the frame is {shape[1]}x{shape[0]}")
    return img > 0


def load_label_mask(path: str, shape: tuple[int, int], label: int) -> np.ndarray:
    """The pixels of one object in a multi-label PNG (one integer id per object, 0 = background), as
    several objects' visible masks of one frame are stored; 8- or 16-bit single-channel."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise MaskError(f"{path}: label image is missing or corrupt")
    if img.ndim != 2:
        raise MaskError(f"{path}: a label image has one channel (one id per pixel), this one has {img.shape[2]}")
    if img.shape != shape:
        raise MaskError(f"{path}: labels are {img.shape[1]}x{img.shape[0]} but the frame is {shape[1]}x{shape[0]}")
    m = img == int(label)
    if not m.any():
        ids = sorted(int(v) for v in np.unique(img) if v)
        raise MaskError(f"{path}: no pixel has label {label} (labels present: {ids or 'none'})")
    return m


def _grow(depth: np.ndarray, allowed: np.ndarray, seed: tuple[int, int], step: float) -> np.ndarray:
    d = np.where(allowed, depth, 1e3).astype(np.float32)
    h, w = d.shape
    ff = np.zeros((h + 2, w + 2), np.uint8)
    cv2.floodFill(d, ff, seed, 0, loDiff=step, upDiff=step, flags=4 | cv2.FLOODFILL_MASK_ONLY | (1 << 8))
    return ff[1:-1, 1:-1] > 0


def _nearest_allowed(allowed: np.ndarray, x: int, y: int) -> tuple[int, int] | None:
    ys, xs = np.nonzero(allowed)
    if len(xs) == 0:
        return None
    k = np.argmin((xs - x) ** 2 + (ys - y) ** 2)
    return int(xs[k]), int(ys[k])


def mask_from_bbox(depth: np.ndarray, K: np.ndarray, bbox: tuple[int, int, int, int], seed: int = 0) -> np.ndarray:
    """Mask of the object inside bbox = (x0, y0, x1, y1) pixels."""
    h, w = depth.shape
    x0, y0, x1, y1 = [int(round(v)) for v in bbox]
    if x1 <= x0 or y1 <= y0:
        raise MaskError(f"bounding box {bbox} is empty (needs x0 < x1 and y0 < y1)")
    if x1 <= 0 or y1 <= 0 or x0 >= w or y0 >= h:
        raise MaskError(f"bounding box {bbox} lies outside the {w}x{h} image")
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    inside = np.zeros((h, w), bool)
    inside[y0:y1, x0:x1] = True
    allowed = surface_without_plane(depth, K, inside, seed)
    cx, cy = (x0 + x1) // 2, (y0 + y1) // 2
    start = _nearest_allowed(allowed, cx, cy)
    if start is None:
        raise MaskError(f"no valid depth off the support plane inside the box {bbox}")
    # keep the largest depth-continuous component inside the box
    n, lab, stats, _ = cv2.connectedComponentsWithStats(allowed.astype(np.uint8), connectivity=4)
    if n <= 1:
        raise MaskError(f"no object surface found inside the box {bbox}")
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    seed_px = _nearest_allowed(lab == best, cx, cy)
    m = _grow(depth, lab == best, seed_px, 0.01)
    return _tidy(m, depth) & inside


def mask_from_click(depth: np.ndarray, K: np.ndarray, click: tuple[int, int], radius_px: int = 160,
                    seed: int = 0) -> np.ndarray:
    """Mask of the depth-continuous surface around pixel click = (x, y)."""
    h, w = depth.shape
    x, y = int(click[0]), int(click[1])
    if not (0 <= x < w and 0 <= y < h):
        raise MaskError(f"click {click} lies outside the {w}x{h} image")
    region = np.zeros((h, w), bool)
    region[max(y - radius_px, 0):y + radius_px, max(x - radius_px, 0):x + radius_px] = True
    allowed = surface_without_plane(depth, K, region, seed)
    start = _nearest_allowed(allowed, x, y)
    if start is None or (start[0] - x) ** 2 + (start[1] - y) ** 2 > 20 ** 2:
        raise MaskError(f"no valid depth off the support plane near the click {click}")
    return _tidy(_grow(depth, allowed, start, 0.01), depth)


def _tidy(m: np.ndarray, depth: np.ndarray, hole_px: int = 3) -> np.ndarray:
    """Close small gaps and take in the depth holes that stereo sensors leave along object edges."""
    m8 = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    near = cv2.dilate(m8, np.ones((2 * hole_px + 1, 2 * hole_px + 1), np.uint8)) > 0
    out = (m8 > 0) | (near & ~(depth > 0))
    n, lab = cv2.connectedComponents((~out).astype(np.uint8), connectivity=4)
    border = set(np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]])))
    for k in range(1, n):  # fill holes that do not reach the border
        if k not in border:
            out |= lab == k
    return out


def surface_without_plane(depth: np.ndarray, K: np.ndarray, region: np.ndarray, seed: int) -> np.ndarray:
    """Pixels of `region` with valid depth off the RANSAC support plane, split at depth jumps."""
    depth = clean_depth(depth)
    valid = region & (depth > 0)
    if valid.sum() < 30:
        raise MaskError("no valid depth in the selected region")
    xyz = backproject(depth, K)
    # fit the support on a ring around the region, where the object is least likely to be
    ring = cv2.dilate(region.astype(np.uint8), np.ones((41, 41), np.uint8)) > 0
    pts = xyz[(ring | region) & (depth > 0)]
    rng = np.random.default_rng(seed)
    if len(pts) > 5000:
        pts = pts[rng.choice(len(pts), 5000, replace=False)]
    plane = fit_plane(pts.astype(np.float64), rng)
    allowed = valid.copy()
    if plane is not None:
        n, d = plane
        dist = xyz @ n + d
        allowed &= np.abs(dist) > 0.01
    # break the surface at depth jumps so neighbours behind or in front do not join
    gx = np.abs(cv2.Sobel(depth.astype(np.float32), cv2.CV_32F, 1, 0, ksize=1))
    gy = np.abs(cv2.Sobel(depth.astype(np.float32), cv2.CV_32F, 0, 1, ksize=1))
    allowed &= np.maximum(gx, gy) < 0.02
    allowed = cv2.morphologyEx(allowed.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
    return allowed
