"""Symmetric twins and the appearance comparison that decides between them.

A shape with a symmetry (a box turned 180 deg about a principal axis, a can turned about its axis)
fits the depth equally well in several poses: its *twins*. Only the texture can tell them apart.
This module holds, as pure functions, the two things registration and tracking both need:
- `shape_symmetries(mesh)`: the object-frame turns that map the shape onto itself (180 deg about each
  principal axis of the oriented box, and steps about the axis of a body of revolution);
- `appearance(...)`: how well the rendered albedo agrees with the observed image, robust to exposure,
  white balance, shading and blur: gradient-orientation agreement on blurred, per-channel normalised
  images, weighted by the rendered texture's gradient strength (shading is smooth, so it barely moves
  the orientations; gains and offsets cancel). It lies in [-1, 1]; 0 means no agreement;
- `decide(...)`: the twins of a pose ranked by appearance, with a verdict: decided or ambiguous.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from tracker.crop import crop_image, crop_windows
from tracker.geometry import make_T, rotvec_to_mat


@dataclass(frozen=True)
class TwinConfig:
    S: int = 96                   # crop resolution for the appearance comparison
    crop_scale: float = 1.2
    blur_sigma: float = 2.0       # in crop pixels, applied to both images (the camera blurs)
    erode_px: int = 3             # silhouette edges are shared by all twins: leave them out
    min_texture: float = 0.04     # rendered texture strength below which appearance cannot decide
    decide_margin: float = 0.08   # appearance gap between the best twin and the runner-up to decide
    sym_tol: float = 0.025        # shape self-match tolerance, fraction of the diameter
    revolution_steps: int = 8     # turns tried about the axis of a body of revolution
    local_sigma: float = 4.0      # local normalisation window (crop pixels at S = 96)


@dataclass(frozen=True)
class Appearance:
    score: float       # gradient-orientation agreement in [-1, 1]
    texture: float     # rendered texture strength in [0, 1] (0: untextured, appearance says nothing)
    n_px: int


@dataclass(frozen=True)
class TwinVerdict:
    poses: np.ndarray          # N x 4 x 4 twins of the input pose (index 0 = the input pose itself)
    scores: np.ndarray         # appearance score of each
    best: int                  # index of the best twin
    margin: float              # best minus the runner-up (inf with no twins)
    texture: float
    ambiguous: bool            # the shape has twins and the texture cannot decide between them


# --------------------------------------------------------------------------------- symmetries

def principal_frame(mesh: trimesh.Trimesh):
    """(R_obj_box, centre_obj, extents) of the mesh's minimum-volume oriented box."""
    to_box, ext = trimesh.bounds.oriented_bounds(mesh)
    T = np.linalg.inv(to_box)
    return T[:3, :3], T[:3, 3], np.asarray(ext, float)


def shape_symmetries(mesh: trimesh.Trimesh, cfg: TwinConfig = TwinConfig(), points: np.ndarray | None = None):
    """Object-frame 4x4 transforms S (not the identity) with mesh ~= S(mesh): candidate turns about the
    box centre, kept when the turned surface lies within sym_tol x diameter of the original."""
    from scipy.spatial import cKDTree
    R_b, c, ext = principal_frame(mesh)
    if points is None:
        points = np.asarray(trimesh.sample.sample_surface(mesh, 1500, seed=0)[0])
    diam = float(np.linalg.norm(ext))
    tree = cKDTree(points)
    cands = []
    for k in range(3):
        axis = R_b[:, k]
        cands.append(axis * np.pi)
        for j in range(1, cfg.revolution_steps):
            ang = 2 * np.pi * j / cfg.revolution_steps
            if abs(ang - np.pi) > 1e-9:
                cands.append(axis * ang)
    out = []
    for rv in cands:
        R = rotvec_to_mat(rv)
        S = make_T(R, c - R @ c)
        moved = points @ R.T + S[:3, 3]
        d = tree.query(moved)[0]
        if np.percentile(d, 90) < cfg.sym_tol * diam:
            out.append(S)
    return out


def box_turns(mesh: trimesh.Trimesh) -> list[np.ndarray]:
    """The three 180 deg turns about the principal axes through the box centre (object frame): the
    twins a shape fit confuses for any box-like object, symmetric or nearly so."""
    R_b, c, _ = principal_frame(mesh)
    out = []
    for k in range(3):
        R = rotvec_to_mat(R_b[:, k] * np.pi)
        out.append(make_T(R, c - R @ c))
    return out


def twins_of(T_cam_obj: np.ndarray, symmetries) -> np.ndarray:
    """The pose and its twins: T S for each shape symmetry S (object frame)."""
    return np.stack([T_cam_obj] + [T_cam_obj @ S for S in symmetries])


# --------------------------------------------------------------------------------- appearance

def _norm_channels(img: np.ndarray, m: np.ndarray, sigma: float) -> np.ndarray:
    """Per-channel masked blur (normalised convolution) and gain/offset normalisation inside m."""
    f = img.astype(np.float32)
    mf = m.astype(np.float32)
    k = (0, 0)
    den = cv2.GaussianBlur(mf, k, sigma) + 1e-6
    out = np.empty_like(f)
    for c in range(f.shape[2]):
        b = cv2.GaussianBlur(f[..., c] * mf, k, sigma) / den
        v = b[m]
        mu, sd = (float(v.mean()), float(v.std())) if v.size else (0.0, 1.0)
        out[..., c] = (b - mu) / (sd + 4.0)
    return out


def _local_norm(x: np.ndarray, sigma: float, eps: float) -> np.ndarray:
    mu = cv2.GaussianBlur(x, (0, 0), sigma)
    var = cv2.GaussianBlur(x * x, (0, 0), sigma) - mu * mu
    return (x - mu) / np.sqrt(np.maximum(var, 0.0) + eps)


def appearance_crop(ren_rgb: np.ndarray, ren_mask: np.ndarray, obs_rgb: np.ndarray, obs_mask: np.ndarray | None,
                    cfg: TwinConfig = TwinConfig()) -> Appearance:
    """Agreement of one rendered albedo crop with the observed crop (same window, same size):
    locally normalised cross-correlation of the blurred colour channels, pooled over channels, on the
    silhouette's interior. Local normalisation removes exposure, white balance and smooth shading;
    the blur removes the camera's own blur and small misalignments."""
    s = cfg.blur_sigma * ren_rgb.shape[0] / 96.0
    inner = cv2.erode(ren_mask.astype(np.uint8), np.ones((2 * cfg.erode_px + 1,) * 2, np.uint8)) > 0
    if obs_mask is not None:
        inner &= obs_mask
    n = int(inner.sum())
    if n < 30:
        return Appearance(0.0, 0.0, n)
    r = _norm_channels(ren_rgb, ren_mask, s)
    o = _norm_channels(obs_rgb, ren_mask, s * 1.3)
    ls = cfg.local_sigma * ren_rgb.shape[0] / 96.0
    num = 0.0
    ra = 0.0
    ob = 0.0
    for c in range(3):
        a = _local_norm(r[..., c], ls, 0.05)[inner]
        b = _local_norm(o[..., c], ls, 0.05)[inner]
        a = a - a.mean()
        b = b - b.mean()
        num += float((a * b).sum())
        ra += float((a * a).sum())
        ob += float((b * b).sum())
    score = num / np.sqrt(ra * ob) if ra > 1e-9 and ob > 1e-9 else 0.0
    # texture strength: local contrast of the rendered albedo (grey levels), 0 = plain colour
    g = cv2.GaussianBlur(cv2.cvtColor(ren_rgb, cv2.COLOR_RGB2GRAY).astype(np.float32), (0, 0), s)
    mu = cv2.GaussianBlur(g, (0, 0), ls)
    lstd = np.sqrt(np.maximum(cv2.GaussianBlur(g * g, (0, 0), ls) - mu * mu, 0.0))[inner]
    texture = float(np.clip((np.mean(lstd) - 1.5) / 8.0, 0.0, 1.0))
    return Appearance(float(score), texture, n)


def appearance(model, rgb: np.ndarray, K: np.ndarray, T: np.ndarray, renderer, obs_mask: np.ndarray | None = None,
               cfg: TwinConfig = TwinConfig()) -> list[Appearance]:
    """Appearance agreement of the model rendered at each pose (N x 4 x 4) with the frame's image.
    obs_mask (H x W bool, optional): the object's mask in the frame; pixels outside it are not compared."""
    T = np.asarray(T, float)
    if T.ndim == 2:
        T = T[None]
    S = cfg.S
    win = crop_windows(T, K, model.diameter, cfg.crop_scale)
    ren = renderer.render(model.mesh, T, K, window=win, size=(S, S), image_size=(rgb.shape[1], rgb.shape[0]),
                          shade=False)
    out = []
    m8 = None if obs_mask is None else obs_mask.astype(np.uint8)
    for i in range(len(T)):
        o = crop_image(rgb, win[i], S, cv2.INTER_AREA if win[i][2] > S else cv2.INTER_LINEAR)
        om = None if m8 is None else crop_image(m8, win[i], S) > 0
        out.append(appearance_crop(ren.rgb[i], ren.mask[i], o, om, cfg))
    return out


def decide(model, rgb: np.ndarray, K: np.ndarray, T: np.ndarray, symmetries, renderer,
           obs_mask: np.ndarray | None = None, cfg: TwinConfig = TwinConfig()) -> TwinVerdict:
    """Rank the pose and its twins by appearance and say whether the texture decides between them."""
    poses = twins_of(T, symmetries)
    app = appearance(model, rgb, K, poses, renderer, obs_mask, cfg)
    sc = np.array([a.score for a in app])
    tex = float(np.median([a.texture for a in app]))
    best = int(np.argmax(sc))
    margin = float(sc[best] - np.max(np.delete(sc, best))) if len(sc) > 1 else float("inf")
    ambiguous = len(sc) > 1 and (tex < cfg.min_texture or margin < cfg.decide_margin)
    return TwinVerdict(poses, sc, best, margin, tex, bool(ambiguous))
