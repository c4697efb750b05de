"""Point-to-plane ICP of a posed model against observed depth in a crop: the tracker's geometric polish
and, run alone frame after frame, the classical peer tracker.

Model points and normals come from a rendering at the current pose (so only the visible side takes
part); observed points come from the depth inside the same window, limited to a ball around the
object. Correspondences are nearest neighbours (cKDTree) with a shrinking rejection radius and Huber
weights. Given the RGB image, direct photometric residuals (rendered texture against the observed
one, on the object's main colour axis) join the same Gauss-Newton step: they pin the motions depth
cannot see, such as sliding along a face or turning about a symmetry axis. Pixels whose observed depth lies
in front of the rendered surface (an occluder) are left out of the photometric term, and a gain fitted at
each step absorbs the lighting's contrast.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from tracker.stage.crop import crop_depth, crop_observed, crop_windows
from tracker.stage.occlusion import in_front
from tracker.stage.score import ScoreConfig
from tracker.core.geometry import rotvec_to_mat
from tracker.stage.render import Renderer, default_renderer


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
    colour_weight: float = 0.3   # share of the colour (texture-flow) terms against the depth terms
    photo_scale_m: float = 2e-4  # metres of depth residual worth one grey level of texture residual
    point_weight: float = 0.0    # share of point-to-point terms: they hold a face from sliding along itself
    # photometric samples whose observed depth lies the score's tau in front of the render are on an occluder;
    # with less than this share of the mask left, no photometric term
    min_unoccluded: float = 0.3


def point_to_plane_step(src: np.ndarray, dst: np.ndarray, normals: np.ndarray, w: np.ndarray,
                        rows: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Twist (rx, ry, rz, tx, ty, tz) minimising sum w ((R src + t - dst) . n)^2, linearised about identity.

    rows = (J, r, w) adds other linearised residuals (the photometric ones) to the same normal equations."""
    a = np.cross(src, normals)
    J = np.concatenate([a, normals], axis=1)
    r = np.einsum("ij,ij->i", dst - src, normals)
    Jw = J * w[:, None]
    H = Jw.T @ J + 1e-9 * np.eye(6)
    g = Jw.T @ r
    if rows is not None:
        Jr, rr, wr = rows
        Jw2 = Jr * wr[:, None]
        H += Jw2.T @ Jr
        g += Jw2.T @ rr
    return np.linalg.solve(H, g)


def texture_channels(ren_rgb: np.ndarray, ren_mask: np.ndarray, obs_rgb: np.ndarray):
    """Both crops projected on the rendered object's main colour axis and contrast-normalised to uint8,
    so hue-only texture (yellow on teal) is visible and lighting gain does not matter."""
    px = ren_rgb[ren_mask].astype(np.float32)
    if len(px) < 20:
        return None, None
    mu = px.mean(axis=0)
    cov = np.cov((px - mu).T)
    w, v = np.linalg.eigh(cov)
    if w[-1] < 4.0:  # untextured: nothing for the flow to hold on to
        return None, None
    axis = v[:, -1]

    def proj(img, m):
        c = (img.astype(np.float32) - img[m].astype(np.float32).mean(axis=0)) @ axis
        sd = float(c[m].std()) + 1e-6
        return np.clip(128 + 40 * c / sd, 0, 255).astype(np.uint8)

    obs_m = np.ones(ren_mask.shape, bool) if not ren_mask.any() else ren_mask
    return proj(ren_rgb, ren_mask), proj(obs_rgb, obs_m)


@dataclass(frozen=True)
class PhotoTerm:
    """Direct photometric alignment samples: model points (object frame) with their rendered texture
    value, and the observed texture image with its gradients in the crop's pixel frame."""

    pts_obj: np.ndarray
    ref: np.ndarray
    img: np.ndarray
    gx: np.ndarray
    gy: np.ndarray
    K: np.ndarray


def photo_term(ren_rgb, ren_xyz, ren_mask, obs_rgb, K_win, T, max_samples: int = 200) -> PhotoTerm | None:
    import cv2
    g_r, g_o = texture_channels(ren_rgb, ren_mask, obs_rgb)
    if g_r is None:
        return None
    inner = cv2.erode(ren_mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    gr = g_r.astype(np.float32)
    mag = np.abs(cv2.Sobel(gr, cv2.CV_32F, 1, 0, ksize=3)) + np.abs(cv2.Sobel(gr, cv2.CV_32F, 0, 1, ksize=3))
    mag[~inner] = 0
    ys, xs = np.nonzero(mag > max(40.0, 0.2 * float(mag.max())))
    if len(xs) < 10:
        return None
    if len(xs) > max_samples:
        sel = np.random.default_rng(0).choice(len(xs), max_samples, replace=False)
        ys, xs = ys[sel], xs[sel]
    pts_cam = ren_xyz[ys, xs].astype(np.float64)
    pts_obj = (pts_cam - T[:3, 3]) @ T[:3, :3]
    img = cv2.GaussianBlur(g_o.astype(np.float32), (5, 5), 1.0)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    ref = cv2.GaussianBlur(gr, (5, 5), 1.0)[ys, xs].astype(np.float64)
    return PhotoTerm(pts_obj, ref, img, gx, gy, np.asarray(K_win, float))


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    import cv2
    return cv2.remap(img, u.astype(np.float32)[:, None], v.astype(np.float32)[:, None], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)[:, 0].astype(np.float64)


def photo_rows(term: PhotoTerm, R: np.ndarray, t: np.ndarray, scale: float, huber: float = 12.0):
    """Linearised photometric rows (J N x 6, r N, w N) for the current pose; scale maps grey levels to metres.
    The residual is taken after a least-squares gain and offset between the rendered and the observed values:
    the normalisation of the crops cannot remove the shading of a lit, curved surface."""
    p = term.pts_obj @ R.T + t
    z = np.maximum(p[:, 2], 1e-4)
    K = term.K
    u = K[0, 0] * p[:, 0] / z + K[0, 2]
    v = K[1, 1] * p[:, 1] / z + K[1, 2]
    h, w = term.img.shape
    ok = (u > 1) & (u < w - 2) & (v > 1) & (v < h - 2)
    p, z, u, v, ref = p[ok], z[ok], u[ok], v[ok], term.ref[ok]
    if len(p) < 10:
        return None
    I = _bilinear(term.img, u, v)
    gx, gy = _bilinear(term.gx, u, v), _bilinear(term.gy, u, v)
    # d(u, v)/dp for the pinhole, then dp/dxi = [-[p]x | I] for p' = p + w x p + tau
    du = np.stack([K[0, 0] / z, np.zeros_like(z), -K[0, 0] * p[:, 0] / z ** 2], 1)
    dv = np.stack([np.zeros_like(z), K[1, 1] / z, -K[1, 1] * p[:, 1] / z ** 2], 1)
    gp = gx[:, None] * du + gy[:, None] * dv        # dI/dp
    J = np.concatenate([np.cross(p, gp), gp], axis=1)  # dI/dw = p x gp ; dI/dtau = gp
    rc, ic = ref - ref.mean(), I - I.mean()
    r = float(rc @ ic) / max(float(rc @ rc), 1e-9) * rc - ic
    wgt = np.where(np.abs(r) < huber, 1.0, huber / np.maximum(np.abs(r), 1e-9))
    return J * scale, r * scale, wgt


def point_rows(src: np.ndarray, dst: np.ndarray, w: np.ndarray):
    """Point-to-point rows (J 3N x 6, r 3N, w 3N), linearised about identity: on a plane the nearest
    neighbour lies below the point, so only pairs at an edge pull, against a slide along the face."""
    E = np.eye(3)
    J = np.concatenate([np.concatenate([np.cross(src, E[k]), np.tile(E[k], (len(src), 1))], 1) for k in range(3)])
    r = np.concatenate([(dst - src)[:, k] for k in range(3)])
    return J, r, np.tile(w, 3)


def _stack_rows(a, b):
    if a is None:
        return b
    return tuple(np.concatenate([x, y]) for x, y in zip(a, b))


def icp(model, depth: np.ndarray, K: np.ndarray, T_init: np.ndarray, cfg: IcpConfig = IcpConfig(),
        renderer: Renderer | None = None, obs_mask: np.ndarray | None = None,
        rgb: np.ndarray | None = None) -> IcpResult:
    """Refine T_init (4x4) so the model's visible surface fits the observed depth; with `rgb`, texture
    correspondences also pin the motions depth cannot see (turns about a symmetry axis, sliding)."""
    renderer = renderer or default_renderer()
    diam = model.diameter
    T = np.array(T_init, dtype=np.float64, copy=True)
    win = crop_windows(T[None], K, diam, cfg.crop_scale)
    use_colour = rgb is not None and cfg.colour_weight > 0
    ren = renderer.render(model.mesh, T, K, window=win, size=(cfg.S, cfg.S),
                          image_size=(depth.shape[1], depth.shape[0]), shade=not use_colour)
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
    photo = None
    if use_colour:
        o_rgb, o_xyz, o_valid, Kw = crop_observed(rgb, depth, K, win, cfg.S)
        # an occluder's texture would pull the print onto it, and its colours skew the crops' normalisation
        front = in_front(o_xyz[0][..., 2], ren.depth[0], m & o_valid[0], np.zeros_like(m), ScoreConfig().tau(diam))
        clear = m & ~front
        if clear.sum() >= cfg.min_unoccluded * m.sum():
            photo = photo_term(ren.rgb[0], ren.xyz[0], clear, o_rgb[0], Kw[0], T)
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
        rows = None
        if photo is not None:
            rows = photo_rows(photo, R, t, cfg.photo_scale_m)
            if rows is not None:  # balance: the photometric terms carry colour_weight of the total
                rows = (rows[0], rows[1], rows[2] * cfg.colour_weight * w.sum() / max(rows[2].sum(), 1e-9))
        if cfg.point_weight > 0:
            rows = _stack_rows(rows, point_rows(s, q, w * cfg.point_weight))
        xi = point_to_plane_step(s, q, nn, w, rows=rows)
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
