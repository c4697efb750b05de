"""Known occluders: where another tracked object hides this one, from renders at their current poses.

An object's polish and score must not be pulled by, nor count against, pixels that another tracked object
covers in front of it. `occluder_masks` renders every object once per frame on a coarse grid and orders
them by rendered depth; `mark_occluders` writes the result into the object's view of the depth as a
sentinel just in front of the camera (KNOWN_OCCLUDER_M), so every stage treats those pixels as what they
are, something in front: no correspondence, no contour edge, neither consistent nor contradicting in the
score, which (`known_occluded`, `expected_px`) also leaves them out of the silhouette it expects to see,
down to 40% of it: a pose more than 60% hidden has that much less evidence.

An *unknown* occluder (a hand, a gripper) is not excused by the score itself: a wrong pose behind a surface
would be. `occlusion_expected_px` gives the silhouette a second count that also leaves out the pixels whose
observed depth lies clearly in front of the pose, down to MIN_EXPECTED_UNKNOWN of it: the score's
`occluded` confidence, which only the tracker's decisions that may excuse an occluder use (keep TRACKING
through a hand coming in, re-acquire a half-hidden object at a stricter bar).
"""
from __future__ import annotations

import cv2
import numpy as np

from tracker.stage.crop import crop_windows
from tracker.stage.render import window_K

KNOWN_OCCLUDER_M = 1e-3   # no depth sensor reports 1 mm: the value cannot be a measurement
_BELOW_M = 2e-3
MIN_EXPECTED = 0.4
MIN_EXPECTED_UNKNOWN = 0.3   # an unknown occluder excuses at most 70% of the silhouette


def known_occluded(depth: np.ndarray) -> np.ndarray:
    """Where a depth image (or samples of one) carries the known-occluder sentinel."""
    return (depth > 0) & (depth < _BELOW_M)


def expected_px(rendered: np.ndarray, hidden: np.ndarray) -> int:
    """How many of a pose's rendered pixels (or points) a score expects to see: those no known occluder
    hides, but never fewer than MIN_EXPECTED of all, so that a pose mostly behind another object cannot
    score high on the few points left of it."""
    n = int(rendered.sum())
    k = int((rendered & hidden).sum())
    return max(n - k, int(np.ceil(MIN_EXPECTED * n))) if k else n


def in_front(d_obs, d_ren, both, hidden, tau: float):
    """Where the observation lies clearly (by tau) in front of the rendered surface: an occluder the depth
    shows (the known occluders' pixels, `hidden`, are left out: they are excused already)."""
    return both & ~hidden & (d_obs - d_ren <= -tau)


def occlusion_expected_px(rendered: np.ndarray, hidden: np.ndarray, in_front: np.ndarray) -> int:
    """`expected_px` with the pixels (or points) whose observed depth is clearly in front of the pose also
    left out (`in_front`: an occluder the depth shows), but never fewer than MIN_EXPECTED_UNKNOWN of all."""
    n = int(rendered.sum())
    k = int((rendered & (hidden | in_front)).sum())
    return max(n - k, int(np.ceil(MIN_EXPECTED_UNKNOWN * n)))


def mark_occluders(depth: np.ndarray, occluders: np.ndarray) -> np.ndarray:
    """A copy of float32 depth with the known occluders' pixels set to the sentinel."""
    out = np.array(depth, dtype=np.float32, copy=True)
    np.copyto(out, np.float32(KNOWN_OCCLUDER_M), where=occluders)
    return out


def prepare_occluders(renderer, models: list) -> None:
    """Build what `occluder_masks` needs per model ahead of the first frame (its diameter, the renderer's scene
    of its mesh): ~13 ms for three objects, on frame 1's step otherwise."""
    K = np.array([[10.0, 0.0, 2.0], [0.0, 10.0, 2.0], [0.0, 0.0, 1.0]])
    for m in models:
        T = np.eye(4)
        T[2, 3] = 2.0 * m.diameter + 0.1
        renderer.depth(m.mesh, T, K, (4, 4))


def occluder_masks(renderer, models: list, poses: list, K: np.ndarray, shape: tuple[int, int],
                   cell_px: int | None = None, band: int = 2) -> list[np.ndarray | None]:
    """Per object (with .mesh, .diameter), the full-resolution bool mask of pixels other objects hide it at
    (None: none).

    poses[i] is object i's current (predicted) pose, or None when it has none it believes (LOST, INIT).
    For an object with a pose, another object is an occluder only where it is rendered in front of it, and
    only on and within `band` grid cells of its rendered silhouette; for one without a pose, every other
    object's silhouette is (its search must not find it there). Renders on a grid of `cell_px` pixels, and
    only the objects whose projected spheres overlap another's (all of them while one has no pose)."""
    h, w = shape
    s = cell_px or max(1, int(round(w / 100)))   # 6 px at 640 x 480
    n = len(models)
    posed = [i for i, T in enumerate(poses) if T is not None]
    boxes = {}
    for i in posed:
        x0, y0, side, _ = crop_windows(np.asarray(poses[i])[None], K, models[i].diameter, 1.1)[0]
        boxes[i] = (x0 - band * s, y0 - band * s, x0 + side + band * s, y0 + side + band * s)

    def overlap(i, j):
        a, b = boxes[i], boxes[j]
        return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]
    lost = len(posed) < n
    need = [i for i in posed if lost or any(overlap(i, j) for j in posed if j != i)]
    if not need:
        return [None] * n
    gw, gh = max(1, w // s), max(1, h // s)
    Kg = window_K(K, (0.0, 0.0, gw * s, gh * s), (gw, gh))
    z: dict[int, np.ndarray] = {}
    for i in need:
        d = renderer.depth(models[i].mesh, poses[i], Kg, (gw, gh))
        z[i] = np.where(d > 0, d, np.float32(np.inf))
    kernel = np.ones((2 * band + 1, 2 * band + 1), np.uint8)
    out: list[np.ndarray | None] = []
    for i in range(n):
        others = [z[j] for j in need if j != i and (i not in boxes or overlap(i, j))]
        if not others or (i in boxes and i not in z):
            out.append(None)
            continue
        front = np.minimum.reduce(others) if len(others) > 1 else others[0]
        if i in z:
            near = cv2.erode(z[i], kernel)          # this object's nearest surface, out to the band
            occ = np.isfinite(near) & (front < near)
        else:
            occ = np.isfinite(front)
        if not occ.any():
            out.append(None)
            continue
        # each grid cell to its s x s pixels, only over the cells' bounding box (the rest of the frame stays 0)
        rows, cols = np.flatnonzero(occ.any(axis=1)), np.flatnonzero(occ.any(axis=0))
        r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        block = np.repeat(np.repeat(occ[r0:r1, c0:c1], s, axis=0), s, axis=1)
        up = np.zeros((h, w), bool)
        up[r0 * s:r1 * s, c0 * s:c1 * s] = block
        out.append(up)
    return out
