"""Point-to-plane ICP of a posed model against observed depth in a crop: the tracker's geometric polish
and, run alone frame after frame, the classical peer tracker.

Model points and normals come from a rendering at the current pose (so only the visible side takes
part); observed points come from the depth inside the same window, limited to a ball around the
object. Correspondences are nearest neighbours (cKDTree) with a shrinking rejection radius and Huber
weights; each iteration solves the linearised 6-DoF least-squares step.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from tracker.crop import crop_depth, crop_windows
from tracker.geometry import rotvec_to_mat
from tracker.render import Renderer, default_renderer


@dataclass(frozen=True)
class IcpResult:
    T: np.ndarray
    inlier_fraction: float
    rmse_m: float
    iterations: int


@dataclass(frozen=True)
class IcpConfig:
    iterations: int = 12
    S: int = 64                 # rendering / cropping resolution
    crop_scale: float = 1.5
    max_dist_frac: float = 0.15  # initial rejection radius, fraction of the diameter
    min_dist_m: float = 0.004
    ball_frac: float = 0.9      # observed points farther than this x diameter from the centre are ignored
    huber_m: float = 0.005
    min_pairs: int = 30
    max_points: int = 1200


def point_to_plane_step(src: np.ndarray, dst: np.ndarray, normals: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Twist (rx, ry, rz, tx, ty, tz) minimising sum w ((R src + t - dst) . n)^2, linearised about identity."""
    a = np.cross(src, normals)
    J = np.concatenate([a, normals], axis=1)
    r = np.einsum("ij,ij->i", dst - src, normals)
    Jw = J * w[:, None]
    H = Jw.T @ J + 1e-9 * np.eye(6)
    return np.linalg.solve(H, Jw.T @ r)


def icp(model, depth: np.ndarray, K: np.ndarray, T_init: np.ndarray, cfg: IcpConfig = IcpConfig(),
        renderer: Renderer | None = None, obs_mask: np.ndarray | None = None) -> IcpResult:
    """Refine T_init (4x4) so the model's visible surface fits the observed depth."""
    renderer = renderer or default_renderer()
    diam = model.diameter
    T = np.array(T_init, dtype=np.float64, copy=True)
    win = crop_windows(T[None], K, diam, cfg.crop_scale)
    ren = renderer.render(model.mesh, T, K, window=win, size=(cfg.S, cfg.S),
                          image_size=(depth.shape[1], depth.shape[0]))
    m = ren.mask[0]
    if m.sum() < cfg.min_pairs:
        return IcpResult(T, 0.0, float("inf"), 0)
    # model samples expressed in the object frame, so re-posing them needs no re-render
    pts_cam = ren.xyz[0][m].astype(np.float64)
    nrm_cam = ren.normals[0][m].astype(np.float64)
    if len(pts_cam) > cfg.max_points:
        sel = np.random.default_rng(0).choice(len(pts_cam), cfg.max_points, replace=False)
        pts_cam, nrm_cam = pts_cam[sel], nrm_cam[sel]
    R0, t0 = T[:3, :3], T[:3, 3]
    pts_obj = (pts_cam - t0) @ R0
    nrm_obj = nrm_cam @ R0
    dmask = depth if obs_mask is None else np.where(obs_mask, depth, 0).astype(np.float32)
    big = crop_windows(T[None], K, diam, cfg.crop_scale * 1.3)
    _, oxyz, ovalid, _ = crop_depth(dmask, K, big, int(cfg.S * 1.5))
    obs = oxyz[0][ovalid[0]].astype(np.float64)
    obs = obs[np.linalg.norm(obs - t0, axis=1) < cfg.ball_frac * diam]
    if len(obs) < cfg.min_pairs:
        return IcpResult(T, 0.0, float("inf"), 0)
    tree = cKDTree(obs)
    radius = max(cfg.max_dist_frac * diam, cfg.min_dist_m * 2)
    it = 0
    inl, rmse = 0.0, float("inf")
    for it in range(1, cfg.iterations + 1):
        R, t = T[:3, :3], T[:3, 3]
        src = pts_obj @ R.T + t
        n = nrm_obj @ R.T
        d, idx = tree.query(src, distance_upper_bound=radius)
        ok = np.isfinite(d)
        # model points seen from behind cannot be matched to the observed front surface
        if ok.sum() < cfg.min_pairs:
            break
        s, q, nn, dd = src[ok], obs[idx[ok]], n[ok], d[ok]
        res = np.abs(np.einsum("ij,ij->i", q - s, nn))
        w = np.where(res < cfg.huber_m, 1.0, cfg.huber_m / np.maximum(res, 1e-12))
        xi = point_to_plane_step(s, q, nn, w)
        dR = rotvec_to_mat(xi[:3])
        T_new = np.eye(4)
        T_new[:3, :3] = dR @ R
        T_new[:3, 3] = dR @ t + xi[3:]
        # rotate about the camera origin as the linearisation did
        T = T_new
        inl = float(ok.mean())
        rmse = float(np.sqrt(np.mean(dd ** 2)))
        radius = max(radius * 0.7, cfg.min_dist_m)
        if np.linalg.norm(xi[:3]) < 1e-5 and np.linalg.norm(xi[3:]) < 1e-5:
            break
    return IcpResult(T, inl, rmse, it)
