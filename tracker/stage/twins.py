"""Symmetric twins and the appearance comparison that decides between them.

A shape with a symmetry (a box turned 180 deg about a principal axis, a can turned about its axis)
fits the depth equally well in several poses: its *twins*. Only the texture can tell them apart.
This module holds, as pure functions, the two things registration and tracking both need:
- `twin_transforms(mesh)`: the object-frame turns whose twins are always scored (180 deg about each
  principal axis of the oriented box, and steps about the axis of a body of revolution);
- `appearance(...)`: how well the rendered albedo agrees with the observed image, robust to exposure,
  white balance, shading and blur: locally normalised cross-correlation of the blurred colour channels
  (measured against gradient-orientation agreement and plain NCC on the real YCB-V and LM-O frames: it
  separated the right twin best). It lies in [-1, 1]; 0 means no agreement;
- `choose(...)`: given each twin's full score and appearance, the one to keep and whether the
  texture decided (or the answer is ambiguous).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from tracker.stage.crop import crop_image, render_crops
from tracker.stage.occlusion import in_front
from tracker.core.geometry import make_T, mat_to_rotvec, rotvec_to_mat


@dataclass(frozen=True)
class TwinConfig:
    S: int = 96                   # crop resolution for the appearance comparison
    crop_scale: float = 1.2
    blur_sigma: float = 2.0       # in crop pixels, applied to both images (the camera blurs)
    erode_px: int = 3             # silhouette edges are shared by all twins: leave them out
    min_texture: float = 0.04     # rendered texture strength below which appearance cannot decide
    decide_margin: float = 0.08   # appearance gap between the best twin and the runner-up to decide
    sym_tol: float = 0.025        # shape self-match tolerance, fraction of the diameter
    revolution_steps: int = 24    # turns tried about the axis of a body of revolution (15 deg)
    square_tol: float = 0.15      # a cross-section this close to square also gets its 90 deg turns
    appearance_weight: float = 0.3  # share of the fine appearance term in choosing among twins
    local_sigma: float = 4.0      # local normalisation window (crop pixels at S = 96)
    max_occluded: float = 0.5     # with a frame's depth: more of the silhouette behind an occluder cannot decide


@dataclass(frozen=True)
class Appearance:
    score: float       # gradient-orientation agreement in [-1, 1]
    texture: float     # rendered texture strength in [0, 1] (0: untextured, appearance says nothing)
    n_px: int


@dataclass(frozen=True)
class TwinVerdict:
    candidates: np.ndarray     # indices: the best twin, then its rivals (full score within the ratio)
    appearance: np.ndarray     # appearance score of every twin
    best: int                  # index of the best twin
    margin: float              # appearance of the best minus its best rival (inf with no rivals)
    texture: float
    ambiguous: bool            # rivals exist and the texture cannot decide between them


# --------------------------------------------------------------------------------- symmetries

def principal_frame(mesh: trimesh.Trimesh):
    """(R_obj_box, centre_obj, extents) of the mesh's minimum-volume oriented box."""
    to_box, ext = trimesh.bounds.oriented_bounds(mesh)
    T = np.linalg.inv(to_box)
    return T[:3, :3], T[:3, 3], np.asarray(ext, float)


def _self_match(points, tree, S, tol) -> bool:
    moved = points @ S[:3, :3].T + S[:3, 3]
    return bool(np.percentile(tree.query(moved)[0], 90) < tol)


def twin_transforms(mesh: trimesh.Trimesh, cfg: TwinConfig = TwinConfig()) -> tuple[list[np.ndarray], np.ndarray]:
    """Object-frame 4x4 turns (not the identity) whose twins registration must always score, and for
    each whether it maps the shape exactly onto itself (then polishing the twin is pointless): the three
    180 deg turns about the principal axes through the box centre; where the shape is a body of
    revolution about an axis, steps of 360/revolution_steps deg about it; where the cross-section is
    near-square, 90 deg turns; and these combined with the 180 deg turns. Near-symmetric shapes keep
    their 180 deg turns: the score decides."""
    from scipy.spatial import cKDTree
    R_b, c, ext = principal_frame(mesh)
    # a dense reference sample, so the test measures the shape and not the sampling
    dense = np.asarray(trimesh.sample.sample_surface(mesh, 20000, seed=0)[0])
    points = dense[:800]
    tree = cKDTree(dense)
    tol = cfg.sym_tol * float(np.linalg.norm(ext))

    def turn(axis, ang):
        R = rotvec_to_mat(axis * ang)
        return make_T(R, c - R @ c)

    flips = [turn(R_b[:, k], np.pi) for k in range(3)]
    flip_exact = [_self_match(points, tree, F, tol) for F in flips]
    group = [(F, e) for F, e in zip(flips, flip_exact)]
    for k in range(3):
        others = np.delete(ext, k)
        if _self_match(points, tree, turn(R_b[:, k], np.pi / 4), tol):
            n, exact = cfg.revolution_steps, True
        elif others.min() > (1 - cfg.square_tol) * others.max():
            n, exact = 4, _self_match(points, tree, turn(R_b[:, k], np.pi / 2), tol)
        else:
            continue
        steps = [turn(R_b[:, k], 2 * np.pi * j / n) for j in range(1, n)]
        group += [(S, exact) for S in steps]
        group += [(F @ S, exact and fe) for F, fe in zip(flips, flip_exact) for S in steps]
    out, ex = [], []
    for S, e in group:
        if np.allclose(S[:3, :3], np.eye(3), atol=1e-6):
            continue
        if not any(np.allclose(S[:3, :3], U[:3, :3], atol=1e-3) for U in out):
            out.append(S)
            ex.append(e)
    return out, np.array(ex, bool)


def revolution_axis(turns: list[np.ndarray], exact: np.ndarray,
                    cfg: TwinConfig = TwinConfig()) -> tuple[np.ndarray, np.ndarray] | None:
    """(unit axis, a point on it), object frame, of a body of revolution, read from `twin_transforms`' output:
    its exact turn of 360/revolution_steps deg; None for any other shape."""
    step = 2 * np.pi / cfg.revolution_steps
    for S, e in zip(turns, exact):
        w = mat_to_rotvec(S[:3, :3])
        if e and abs(np.linalg.norm(w) - step) < 1e-6:
            # the turn's fixed points, (I - R) x = t, are its axis line
            x = np.linalg.lstsq(np.eye(3) - S[:3, :3], S[:3, 3], rcond=None)[0]
            return w / np.linalg.norm(w), x
    return None


def without_spin(T_from: np.ndarray, T_to: np.ndarray, axis: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """T_to with the turn about the object's axis of revolution since T_from taken out (swing-twist: the
    swing is kept, the twist dropped), the axis line staying where T_to put it. For N x 4 x 4 or 4 x 4."""
    from scipy.spatial.transform import Rotation
    a, c = axis
    A, B = np.asarray(T_from, float).reshape(-1, 4, 4), np.asarray(T_to, float).reshape(-1, 4, 4)
    out = B.copy()
    for i in range(len(B)):
        D = A[i, :3, :3].T @ B[i, :3, :3]            # object-frame turn from T_from to T_to
        x, y, z, w = Rotation.from_matrix(D).as_quat()
        v = np.dot([x, y, z], a) * a                  # the twist: the quaternion's part about the axis
        n = np.linalg.norm([w, *v])
        twist = Rotation.from_quat([*v, w] / n if n > 1e-9 else [0, 0, 0, 1]).as_matrix()
        R = A[i, :3, :3] @ D @ twist.T                # T_from's rotation times the swing alone
        out[i, :3, :3] = R
        out[i, :3, 3] = B[i, :3, :3] @ c + B[i, :3, 3] - R @ c
    return out.reshape(np.shape(T_to))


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
               cfg: TwinConfig = TwinConfig(), depth: np.ndarray | None = None, tau: float = 0.0) -> list[Appearance]:
    """Appearance agreement of the model rendered at each pose (N x 4 x 4) with the frame's image.
    obs_mask (H x W bool, optional): the object's mask in the frame; pixels outside it are not compared.
    depth (optional, with tau): the frame's depth; pixels where it lies tau or more in front of the render (a
    hand, a gripper) are not compared, and a pose with more than max_occluded of its silhouette behind
    such an occluder gets no appearance at all (texture 0: it cannot decide)."""
    S = cfg.S
    T, win, ren = render_crops(renderer, model, rgb, K, T, S, cfg.crop_scale)
    out = []
    m8 = None if obs_mask is None else obs_mask.astype(np.uint8)
    for i in range(len(T)):
        o = crop_image(rgb, win[i], S, cv2.INTER_AREA if win[i][2] > S else cv2.INTER_LINEAR)
        om = None if m8 is None else crop_image(m8, win[i], S) > 0
        if depth is not None:
            od = crop_image(depth, win[i], S)
            front = in_front(od, ren.depth[i], ren.mask[i] & (od > 0), np.zeros_like(ren.mask[i]), tau)
            n = int(ren.mask[i].sum())
            if n == 0 or front.sum() > cfg.max_occluded * n:
                out.append(Appearance(0.0, 0.0, n))
                continue
            om = ~front if om is None else om & ~front
        out.append(appearance_crop(ren.rgb[i], ren.mask[i], o, om, cfg))
    return out


def choose(scores: np.ndarray, app: list[Appearance], poses: np.ndarray, cfg: TwinConfig = TwinConfig(),
           rival_ratio: float = 0.8, distinct_deg: float = 25.0) -> TwinVerdict:
    """Pick among twins by their full scores (depth, silhouette, appearance) plus a share of the finer
    appearance term (the score's colour term saturates). Twins at least distinct_deg from the best
    and scoring within rival_ratio of it are its rivals; the answer is ambiguous when a rival's
    appearance is within decide_margin of the best's, or the texture is too weak to compare."""
    scores = np.asarray(scores, float)
    a = np.array([x.score for x in app])
    best = int(np.argmax(scores + cfg.appearance_weight * np.clip(a, 0, 1)))
    R0 = poses[best][:3, :3]
    far = [np.degrees(np.arccos(np.clip((np.trace(R0.T @ P[:3, :3]) - 1) / 2, -1, 1))) >= distinct_deg
           for P in poses]
    rivals = [j for j in range(len(scores)) if j != best and far[j] and scores[j] >= rival_ratio * scores[best]]
    tex = float(app[best].texture)
    margin = float(a[best] - max(a[j] for j in rivals)) if rivals else float("inf")
    ambiguous = bool(rivals) and (tex < cfg.min_texture or margin < cfg.decide_margin)
    return TwinVerdict(np.array([best] + rivals), a, best, margin, tex, ambiguous)
