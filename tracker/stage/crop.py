"""Square crops centred on a pose hypothesis, and the refiner's normalised input tensors.

The window is centred on the projected object centre and spans `scale` x diameter at the object's
depth, resampled to S x S. Rendered and observed crops use the same window, so their pixels align.
"""
from __future__ import annotations

import cv2
import numpy as np

from tracker.stage.render import window_K

CROP_SCALE = 1.4
XYZ_CLIP = 2.0  # observed points farther than this many radii from the hypothesis centre are zeroed


def crop_windows(T: np.ndarray, K: np.ndarray, diameter: float, scale: float = CROP_SCALE) -> np.ndarray:
    """N x 4 image-space windows (x0, y0, side, side) for poses N x 4 x 4."""
    c = T[:, :3, 3]
    z = np.maximum(c[:, 2], 1e-3)
    u = K[0, 0] * c[:, 0] / z + K[0, 2]
    v = K[1, 1] * c[:, 1] / z + K[1, 2]
    side = np.maximum(scale * diameter * K[0, 0] / z, 4.0)
    return np.stack([u - side / 2, v - side / 2, side, side], axis=1)


def crop_observed(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, windows: np.ndarray, S: int):
    """Observed crops: rgb N,S,S,3 uint8, xyz N,S,S,3 float32 (camera frame), valid N,S,S bool."""
    rgb_c = np.stack([crop_image(rgb, w, S, cv2.INTER_LINEAR) for w in windows])
    _, xyz, valid, Ks = crop_depth(depth, K, windows, S)
    return rgb_c, xyz, valid, Ks


def crop_image(img: np.ndarray, window, S: int, interpolation: int = cv2.INTER_NEAREST) -> np.ndarray:
    """The image-space window (x0, y0, w, h) resampled to S x S (pixel centres as in window_K), 0 outside."""
    x0, y0, w, h = window
    M = np.array([[w / S, 0.0, x0 - 0.5 + 0.5 * w / S], [0.0, h / S, y0 - 0.5 + 0.5 * h / S]])
    return cv2.warpAffine(img, M, (S, S), flags=interpolation | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def crop_inside(window, S: int, image_shape: tuple[int, int]) -> np.ndarray:
    """S x S bool: the crop pixels whose centre samples a pixel of the image (the window may reach past it)."""
    x0, y0, w, h = window
    H, W = image_shape[:2]
    x = x0 - 0.5 + (np.arange(S) + 0.5) * (w / S)
    y = y0 - 0.5 + (np.arange(S) + 0.5) * (h / S)
    return ((y >= -0.5) & (y < H - 0.5))[:, None] & ((x >= -0.5) & (x < W - 0.5))[None, :]


def crop_depth(depth: np.ndarray, K: np.ndarray, windows: np.ndarray, S: int):
    """Depth-only crops: (None, xyz N,S,S,3, valid N,S,S, Ks) like crop_observed without colour."""
    dep_c = np.stack([crop_image(depth, w, S) for w in windows]).astype(np.float32, copy=False)
    Ks = np.stack([window_K(K, w, (S, S)) for w in windows])
    return None, depth_to_xyz(dep_c, Ks), dep_c > 0, Ks


def depth_to_xyz(depth: np.ndarray, Ks: np.ndarray) -> np.ndarray:
    """N,H,W depth and N,3,3 intrinsics -> N,H,W,3 camera-frame points."""
    n, h, w = depth.shape
    u = np.arange(w, dtype=np.float32)[None, None, :]
    v = np.arange(h, dtype=np.float32)[None, :, None]
    fx, fy = Ks[:, 0, 0, None, None].astype(np.float32), Ks[:, 1, 1, None, None].astype(np.float32)
    cx, cy = Ks[:, 0, 2, None, None].astype(np.float32), Ks[:, 1, 2, None, None].astype(np.float32)
    x = (u - cx) / fx * depth
    y = (v - cy) / fy * depth
    return np.stack([x, y, depth], axis=-1)


def make_input(rgb: np.ndarray, xyz: np.ndarray, valid: np.ndarray, t_hyp: np.ndarray, radius: float) -> np.ndarray:
    """N,6,S,S float32: RGB/255 and (XYZ - t_hyp)/radius, zeroed where invalid or implausibly far."""
    d = (xyz - t_hyp[:, None, None, :].astype(np.float32)) / np.float32(radius)
    ok = valid & (np.max(np.abs(d), axis=-1) < XYZ_CLIP)
    d = np.where(ok[..., None], d, 0.0)
    out = np.concatenate([rgb.astype(np.float32) * np.float32(1 / 255.0), d.astype(np.float32)], axis=-1)
    return np.ascontiguousarray(out.transpose(0, 3, 1, 2))


# a window with less than this share of its area in the image is cut to it; one mostly inside keeps its square
# (the cut window's unequal pixel scales change the normals and the separation ring: a fused sugar box's
# model-free track fell from 95.7 to 61.4 ADD when every window was cut)
CLIP_BELOW = 0.5


def clip_windows(windows: np.ndarray, image_shape: tuple[int, int], min_px: float = 4.0) -> np.ndarray:
    """Windows (x0, y0, w, h) with less than CLIP_BELOW of their area in the image cut to it (at least min_px a
    side): an object mostly past the image's edge keeps the crop's resolution for the part that is in it."""
    H, W = image_shape[:2]
    x0 = np.clip(windows[:, 0], 0.0, W - min_px)
    y0 = np.clip(windows[:, 1], 0.0, H - min_px)
    x1 = np.clip(windows[:, 0] + windows[:, 2], x0 + min_px, W)
    y1 = np.clip(windows[:, 1] + windows[:, 3], y0 + min_px, H)
    inside = (x1 - x0) * (y1 - y0) / np.maximum(windows[:, 2] * windows[:, 3], 1e-9)
    cut = np.stack([x0, y0, x1 - x0, y1 - y0], axis=1)
    return np.where((inside < CLIP_BELOW)[:, None], cut, windows)


def render_crops(renderer, model, rgb: np.ndarray, K: np.ndarray, T: np.ndarray, S: int, scale: float,
                 clip: bool = False):
    """(poses N x 4 x 4, windows, unshaded S x S renders) for one pose or a batch, in the frame of rgb; with
    `clip`, the windows cut to the image (clip_windows)."""
    T = np.asarray(T, dtype=np.float64)
    if T.ndim == 2:
        T = T[None]
    win = crop_windows(T, K, model.diameter, scale)
    if clip:
        win = clip_windows(win, rgb.shape)
    ren = renderer.render(model.mesh, T, K, window=win, size=(S, S), image_size=(rgb.shape[1], rgb.shape[0]),
                          shade=False)
    return T, win, ren
