"""Sparse polish and sparse confidence: a fixed budget of model points per viewpoint, nothing rendered per frame.

At model setup a view sphere (geodesic directions around the object, as ICG / M3T keep it) is rendered
once; for each view we keep a few hundred surface points with normals and albedo, and the silhouette's
contour points with their outward directions, all in the object frame. Each frame takes the view
closest to the predicted viewing direction and works on those points only:
- depth: projective point-to-plane residuals against the observed depth (Huber, shrinking gate);
- contour: along each contour point's projected normal, the observed depth edge (object -> background)
  gives a residual in pixels;
- photometric: the albedo on the model's main colour axis against the observed image on the same axis,
  with a per-frame gain and offset fitted on the points (lighting does not matter).
A few Gauss-Newton iterations over all three. `sparse_score` builds the dense score's formula
(tracker/stage/score.py) from the same points, so one absolute number can still say "lost".
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from scipy.spatial import cKDTree

from tracker.model.object_model import observed_vertices
from tracker.stage.occlusion import expected_px, in_front, known_occluded, occlusion_expected_px
from tracker.stage.render import Renderer, default_renderer
from tracker.stage.score import (CONTINUE_TAU, MIN_RENDERED_PX, NORMAL_AGREE_COS, confidence, depth_agreement,
                                 occluded_visibility)

GREY = np.array([0.299, 0.587, 0.114])   # luma weights of RGB: the grey level albedo and image are compared on
# the score on points: grey-level NCC on points runs higher than the dense score's blurred LNCC, so its
# chance level is higher; the albedo's grey-level spread (std) ramps texture from none to full over 4..20
SPARSE_COLOUR_FLOOR = 0.3
TEXTURE_STD_MIN = 4.0
TEXTURE_STD_SPAN = 16.0
MIN_CONSISTENT_POINTS = 5


@dataclass(frozen=True)
class SparseConfig:
    subdivisions: int = 2          # icosphere level of the view sphere: 2 -> 162 views (~15 deg apart)
    n_surface: int = 240
    n_contour: int = 80
    view_px: int = 64              # resolution of the setup renderings
    iterations: int = 4
    # from the second step on, a step that moves the surface less than this x the diameter ends the polish
    # (steps 3-4 move it ~0.1 mm, the sensor's noise level; the last one is left out on most frames)
    settled_frac: float = 0.003
    gate_frac: float = 0.12        # first depth gate, fraction of the diameter
    gate_min_m: float = 0.01
    huber_m: float = 0.004
    search_grid: int = 3           # correspondences: the nearest observed point in a grid x grid window...
    search_frac: float = 0.05      # ...reaching this fraction of the object's size in pixels (halving)
    tikhonov: float = 0.02         # prior weight, a fraction of the depth rows' (rotation in radius units)
    facing: float = 0.2            # cosine between a point's normal and its viewing ray, at least
    contour_weight: float = 0.05   # share of the contour rows against the depth rows
    contour_px: int = 12           # search half-length along a contour normal, full-resolution pixels
    colour_weight: float = 0.3
    photo_huber: float = 0.6       # in units of the observed texture's standard deviation
    photo_scale_m: float = 0.003   # metres of depth residual worth one standard deviation of texture
    # score (mirrors tracker/stage/score.py ScoreConfig)
    tau_frac: float = 0.03
    tau_min_m: float = 0.006
    full_visibility: float = 0.5
    score_crop_scale: float = 1.3  # the dense score's crop: sets the pixel scale of its normals and ring
    score_S: int = 64

    def tau(self, diameter: float) -> float:
        """The score's depth tolerance (metres) for an object of this diameter."""
        return max(self.tau_frac * diameter, self.tau_min_m)


@dataclass(frozen=True)
class ViewSphere:
    """Per viewpoint v (unit vector object -> camera, object frame): sampled points, normals, albedo, and
    contour points with outward directions. Arrays are V x n x 3 (a view with fewer points repeats some)."""

    dirs: np.ndarray        # V,3
    pts: np.ndarray         # V,n,3
    nrm: np.ndarray         # V,n,3
    albedo: np.ndarray      # V,n (grey, 0..255)
    colour: np.ndarray      # V,n (main colour axis value)
    rgb: np.ndarray         # V,n,3 albedo
    c_pts: np.ndarray       # V,m,3
    c_dir: np.ndarray       # V,m,3 outward contour direction (object frame, perpendicular to the view ray)
    axis: np.ndarray        # 3: the model's main colour axis (RGB)
    textured: bool
    centre: np.ndarray      # 3: object-frame box centre
    # V,n bool: points whose colour was observed (a fused model's prior-only surface is not); None: all
    observed: np.ndarray | None = None

    def view(self, T: np.ndarray) -> int:
        """Index of the view closest to the direction from the object to the camera at pose T."""
        c = T[:3, :3] @ self.centre + T[:3, 3]
        v = -(T[:3, :3].T @ c)
        v /= max(np.linalg.norm(v), 1e-12)
        return int(np.argmax(self.dirs @ v))


_SPHERES: dict[int, tuple[object, SparseConfig, ViewSphere]] = {}


def view_sphere(model, cfg: SparseConfig = SparseConfig(), renderer: Renderer | None = None) -> ViewSphere:
    """The model's view sphere, built once per mesh (and config) and cached."""
    mesh = getattr(model, "mesh", model)
    hit = _SPHERES.get(id(mesh))
    if hit is not None and hit[0] is mesh and hit[1] == cfg:
        return hit[2]
    vs = build_view_sphere(mesh, cfg, renderer)
    if len(_SPHERES) > 32:
        _SPHERES.clear()
    _SPHERES[id(mesh)] = (mesh, cfg, vs)
    return vs


def build_view_sphere(mesh, cfg: SparseConfig = SparseConfig(), renderer: Renderer | None = None) -> ViewSphere:
    import trimesh
    renderer = renderer or default_renderer()
    dirs = np.asarray(trimesh.creation.icosphere(subdivisions=cfg.subdivisions).vertices, np.float64)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    centre = np.asarray(mesh.bounds.mean(axis=0), np.float64)
    diam = float(np.linalg.norm(mesh.extents))
    dist = 3.0 * diam
    S = cfg.view_px
    f = S / (1.2 * diam / dist)
    K = np.array([[f, 0, (S - 1) / 2], [0, f, (S - 1) / 2], [0, 0, 1.0]])
    Ts = []
    for v in dirs:
        z = -v
        up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(up, z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])           # rows: camera axes in the object frame
        Ts.append(np.block([[R, (np.array([0, 0, dist]) - R @ centre)[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))
    Ts = np.stack(Ts)
    ren = renderer.render(mesh, Ts, K, size=(S, S), image_size=(S, S), shade=False)
    rng = np.random.default_rng(0)
    n, m = cfg.n_surface, cfg.n_contour
    V = len(dirs)
    pts = np.zeros((V, n, 3)); nrm = np.zeros((V, n, 3)); rgb = np.zeros((V, n, 3))
    c_pts = np.zeros((V, m, 3)); c_dir = np.zeros((V, m, 3))
    for i in range(V):
        R, t = Ts[i, :3, :3], Ts[i, :3, 3]
        mk = ren.mask[i]
        ys, xs = np.nonzero(mk)
        if len(xs) == 0:
            continue
        sel = rng.choice(len(xs), n, replace=len(xs) < n)
        p_cam = ren.xyz[i][ys[sel], xs[sel]].astype(np.float64)
        pts[i] = (p_cam - t) @ R
        nrm[i] = ren.normals[i][ys[sel], xs[sel]].astype(np.float64) @ R
        rgb[i] = ren.rgb[i][ys[sel], xs[sel]]
        # contour: mask pixels next to the outside, outward direction from the distance field's gradient
        m8 = mk.astype(np.uint8)
        edge = mk & ~(cv2.erode(m8, np.ones((3, 3), np.uint8)) > 0)
        dt = cv2.distanceTransform(m8, cv2.DIST_L2, 3)
        gx = cv2.Sobel(dt, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(dt, cv2.CV_32F, 0, 1, ksize=3)
        ey, ex = np.nonzero(edge)
        g = -np.stack([gx[ey, ex], gy[ey, ex]], 1)      # outward = down the distance field
        gn = np.linalg.norm(g, axis=1)
        ok = gn > 1e-6
        ey, ex, g = ey[ok], ex[ok], g[ok] / gn[ok, None]
        if len(ex) == 0:
            continue
        sel = rng.choice(len(ex), m, replace=len(ex) < m)
        cp = ren.xyz[i][ey[sel], ex[sel]].astype(np.float64)
        d_cam = np.concatenate([g[sel], np.zeros((len(sel), 1))], 1)   # image-plane direction, camera frame
        # make it perpendicular to the viewing ray of the point
        ray = cp / np.linalg.norm(cp, axis=1, keepdims=True)
        d_cam -= ray * np.sum(d_cam * ray, axis=1, keepdims=True)
        d_cam /= np.maximum(np.linalg.norm(d_cam, axis=1, keepdims=True), 1e-12)
        # the rim pixel's centre lies up to a pixel inside the silhouette: move it out by half a pixel
        cp = cp + d_cam * (0.5 * cp[:, 2:3] / f)
        c_pts[i] = (cp - t) @ R
        c_dir[i] = d_cam @ R
    allrgb = rgb.reshape(-1, 3)
    mu = allrgb.mean(axis=0)
    w, vec = np.linalg.eigh(np.cov((allrgb - mu).T))
    axis = vec[:, -1] * np.sign(vec[:, -1].sum() or 1.0)
    grey = rgb @ GREY
    return ViewSphere(dirs, pts, nrm, grey, (rgb - mu) @ axis, rgb.astype(np.float32), c_pts, c_dir, axis,
                      bool(np.sqrt(max(w[-1], 0.0)) >= 4.0), centre, _observed_points(mesh, pts))


def _observed_points(mesh, pts: np.ndarray) -> np.ndarray | None:
    """V,n: whether the mesh vertex nearest each view point was observed; None when the mesh has no such
    flag or every vertex was (the whole surface is known)."""
    seen = observed_vertices(mesh)
    if seen is None or seen.all():
        return None
    _, i = cKDTree(np.asarray(mesh.vertices)).query(pts.reshape(-1, 3), k=1, workers=1)
    return seen[i].reshape(pts.shape[:2])


@dataclass(frozen=True)
class SparseResult:
    T: np.ndarray
    view: int
    iterations: int
    inlier_fraction: float


def _project(p: np.ndarray, K: np.ndarray):
    z = np.maximum(p[:, 2], 1e-4)
    return K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2], z


def _contour_image(vs, view: int, R: np.ndarray, t: np.ndarray, K: np.ndarray, diam: float):
    """A view's contour points in the camera (cp), projected (cu, cv, cz), and their outward image normals."""
    cp = vs.c_pts[view] @ R.T + t
    cd = vs.c_dir[view] @ R.T
    cu, cv_, cz = _project(cp, K)
    eu, ev, _ = _project(cp + cd * (0.01 * diam), K)
    n2 = np.stack([eu - cu, ev - cv_], 1)
    n2 /= np.maximum(np.linalg.norm(n2, axis=1, keepdims=True), 1e-9)
    return cp, cu, cv_, cz, n2


def _median(x: np.ndarray) -> float:
    """np.median of a short finite 1-D array, without its general machinery (~10x faster on 80 values)."""
    x = np.sort(x)
    m = len(x) // 2
    return float(x[m] if len(x) % 2 else (x[m - 1] + x[m]) / 2)


def _lookup(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-pixel values (0 outside) and the inside mask."""
    h, w = img.shape[:2]
    ui = (u + 0.5).astype(np.int64)       # u > -0.5 rounds to its pixel; the mask drops the rest
    vi = (v + 0.5).astype(np.int64)
    ok = (u > -0.5) & (ui < w) & (v > -0.5) & (vi < h)
    idx = np.where(ok, vi * w + ui, 0)
    out = img.reshape((h * w,) + img.shape[2:])[idx]
    out[~ok] = 0
    return out, ok


def _nearest_observed(depth, K, p, u, v, stride: int, grid: int):
    """For each model point (camera frame, projected at u, v) the nearest observed 3D point among the
    pixels of a grid x grid window with the given stride (or one per point) around its projection (ICG-style)."""
    cell = np.arange(grid * grid)
    du, dv = cell % grid - grid // 2, cell // grid - grid // 2   # np.meshgrid of the offsets, raveled (cheaper)
    s = np.reshape(stride, (-1, 1)) if np.ndim(stride) else stride   # one stride, or one per point
    uu = (u[:, None] + du[None] * s).ravel()
    vv = (v[:, None] + dv[None] * s).ravel()
    d, ok = _lookup(depth, uu, vv)
    ui, vi = np.floor(uu + 0.5), np.floor(vv + 0.5)
    d = d.astype(np.float64)
    q = np.stack([(ui - K[0, 2]) / K[0, 0] * d, (vi - K[1, 2]) / K[1, 1] * d, d], 1).reshape(len(p), -1, 3)
    valid = (ok & (d > 0)).reshape(len(p), -1)
    dq = q - p[:, None]
    dist = np.where(valid, dq[..., 0] ** 2 + dq[..., 1] ** 2 + dq[..., 2] ** 2, np.inf)   # = sum over axis 2
    j = np.argmin(dist, axis=1)
    best = q[np.arange(len(p)), j]
    return best, np.isfinite(dist[np.arange(len(p)), j])


class _Texture:
    """The observed image on the model's colour axis, blurred, with gradients, in a box around the object."""

    def __init__(self, rgb: np.ndarray, axis: np.ndarray, box, object_px: float | None = None):
        x0, y0, x1, y1 = box
        crop = rgb[y0:y1, x0:x1]
        # big silhouettes: half resolution is still finer than the points are spaced
        self.f = 0.5 if (min(x1 - x0, y1 - y0) if object_px is None else object_px) > 160 else 1.0
        if self.f != 1.0:
            crop = cv2.resize(crop, None, fx=self.f, fy=self.f, interpolation=cv2.INTER_AREA)
        img = cv2.transform(crop.astype(np.float32), axis.astype(np.float32)[None])
        img = cv2.GaussianBlur(img, (5, 5), 1.0)
        gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3) * np.float32(self.f / 8.0)
        gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3) * np.float32(self.f / 8.0)
        self.stack = cv2.merge([img, gx, gy])
        self.x0, self.y0 = x0, y0

    def sample(self, u, v):
        uu = ((u - self.x0 + 0.5) * self.f - 0.5).astype(np.float32)[:, None]
        vv = ((v - self.y0 + 0.5) * self.f - 0.5).astype(np.float32)[:, None]
        f = cv2.remap(self.stack, uu, vv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[:, 0].astype(np.float64)
        h, w = self.stack.shape[:2]
        ok = (uu[:, 0] > 0) & (uu[:, 0] < w - 1) & (vv[:, 0] > 0) & (vv[:, 0] < h - 1)
        return f[:, 0], f[:, 1], f[:, 2], ok


def _box(u, v, w, h, margin):
    x0 = int(max(0, np.floor(u.min()) - margin)); x1 = int(min(w, np.ceil(u.max()) + margin + 1))
    y0 = int(max(0, np.floor(v.min()) - margin)); y1 = int(min(h, np.ceil(v.max()) + margin + 1))
    return x0, y0, max(x1, x0 + 8), max(y1, y0 + 8)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _image_rows(p: np.ndarray, z: np.ndarray, K: np.ndarray, gu: np.ndarray, gv: np.ndarray,
                c: np.ndarray) -> np.ndarray:
    """Rows d(gu * u + gv * v)/d(w, tau) for camera points p under p' = p + w x (p - c) + tau (N x 6)."""
    gp = np.empty_like(p)
    a, b = gu * K[0, 0] / z, gv * K[1, 1] / z
    gp[:, 0] = a
    gp[:, 1] = b
    gp[:, 2] = -(a * p[:, 0] + b * p[:, 1]) / z
    return np.concatenate([_cross(p - c, gp), gp], axis=1)


def _update(T: np.ndarray, xi: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Apply a twist linearised about the object centre c (camera frame): p' = dR (p - c) + c + tau."""
    dR = cv2.Rodrigues(xi[:3].reshape(3, 1))[0]
    out = np.eye(4)
    out[:3, :3] = dR @ T[:3, :3]
    out[:3, 3] = dR @ (T[:3, 3] - c) + c + xi[3:]
    return out


def _contour_edges(depth, u, v, du2, dv2, z, L: int, tol: float):
    """Signed position (pixels along the outward normal) of the observed object->background depth edge for
    each contour point, or NaN where the line shows no clean edge (occluded, no object, no background).

    Sensors leave a band without depth at edges (ragged edges, stereo shadow): the edge is placed midway
    between the last object sample and the first background one, across such a band."""
    k = np.arange(-L, L + 1, dtype=np.float64)
    n, m = len(u), len(k)
    uu = u[:, None] + du2[:, None] * k[None]
    vv = v[:, None] + dv2[:, None] * k[None]
    d, inside = _lookup(depth, uu.ravel(), vv.ravel())
    d = d.reshape(n, m).astype(np.float64)
    valid = inside.reshape(n, m) & (d > 0)
    zc = z[:, None]
    on = valid & (np.abs(d - zc) < tol)
    front = valid & (d < zc - tol)
    bg = valid & (d >= zc + tol)
    # forward-fill the class of the last valid sample across the invalid ones
    last = np.maximum.accumulate(np.where(valid, np.arange(m)[None], -1), axis=1)
    rows = np.arange(n)[:, None]
    on_ff = np.where(last >= 0, on[rows, np.maximum(last, 0)], False)
    trans = on_ff[:, :-1] & bg[:, 1:]              # an object run, maybe a gap, then background at j + 1
    j_last_on = last[:, :-1]
    mid = 0.5 * (k[np.maximum(j_last_on, 0)] + k[1:][None])
    pos = np.where(trans, np.abs(mid), np.inf)
    j = np.argmin(pos, axis=1)
    found = np.isfinite(pos[np.arange(n), j])
    e = mid[np.arange(n), j]
    # an occluder between the edge and the prediction makes the edge untrustworthy
    occl = (front & (np.abs(k)[None] <= np.abs(e)[:, None] + 1)).any(axis=1)
    return np.where(found & ~occl, e, np.nan)


def sparse_polish(model, depth: np.ndarray, K: np.ndarray, T_init: np.ndarray, cfg: SparseConfig = SparseConfig(),
                  rgb: np.ndarray | None = None, vs: ViewSphere | None = None, iterations: int | None = None,
                  points: int | None = None) -> SparseResult:
    """Gauss-Newton on depth, contour and photometric residuals of the closest view's points (the first
    `points` of them only, e.g. for a quick triage of many hypotheses: they are a random sample)."""
    vs = vs or view_sphere(model, cfg)
    diam = model.diameter
    rad2 = (0.5 * diam) ** 2
    T = np.array(T_init, dtype=np.float64, copy=True)
    h, w = depth.shape
    gate = max(cfg.gate_frac * diam, cfg.gate_min_m)
    side_px = diam * K[0, 0] / max(T[2, 3], 1e-3)
    stride = max(1, int(round(side_px * cfg.search_frac / max(cfg.search_grid // 2, 1))))
    tex = None
    it = 0
    inl = 0.0
    view = vs.view(T)
    for it in range(1, (iterations or cfg.iterations) + 1):
        R, t = T[:3, :3], T[:3, 3]
        view = vs.view(T)
        c = R @ vs.centre + t          # rotations about the object's centre keep the normal equations
        p = vs.pts[view, :points] @ R.T + t   # well conditioned (about the camera they mix with translation)
        nrm = vs.nrm[view, :points] @ R.T
        u, v, z = _project(p, K)
        facing = np.einsum("ij,ij->i", nrm, p) < -cfg.facing * np.linalg.norm(p, axis=1)
        # the view's points were visible from a direction up to ~half the view spacing away: the ones
        # that turned away from the camera are dropped (they would match the surface in front of them)
        q, ok = _nearest_observed(depth, K, p, u, v, stride, cfg.search_grid)
        ok &= facing & (np.linalg.norm(q - p, axis=1) < gate)
        if ok.sum() < 15:
            break
        inl = float(ok.mean())
        q = q[ok]
        s, nn = p[ok], nrm[ok]
        r = np.einsum("ij,ij->i", q - s, nn)
        wd = np.where(np.abs(r) < cfg.huber_m, 1.0, cfg.huber_m / np.maximum(np.abs(r), 1e-12))
        J = np.concatenate([_cross(s - c, nn), nn], axis=1)
        Jw = J * wd[:, None]
        wsum = wd.sum()
        # Tikhonov: a weak pull to the prediction, so directions the data cannot see (a turn of a round
        # object) stay put instead of following the noise
        H = Jw.T @ J + np.diag(wsum * cfg.tikhonov * np.array([rad2] * 3 + [1.0] * 3))
        g = Jw.T @ r
        # contour rows: pixel residual along the projected outward normal
        if cfg.contour_weight > 0 and points is None:
            cp, cu, cv_, cz, n2 = _contour_image(vs, view, R, t, K, diam)
            e = _contour_edges(depth, cu, cv_, n2[:, 0], n2[:, 1], cz, cfg.contour_px, max(0.15 * diam, 0.02))
            good = np.isfinite(e)
            if good.sum() >= 8:
                cpg, czg, n2g = cp[good], cz[good], n2[good]
                Jc = _image_rows(cpg, czg, K, n2g[:, 0], n2g[:, 1], c)   # d(pixel along the normal)/dxi
                rc = e[good]
                wc = 2.0 / np.maximum(np.abs(rc), 2.0)
                # balance: pixels to metres at the object's depth, then the share of the depth rows
                scale = _median(czg) / K[0, 0]
                wc = wc * cfg.contour_weight * wsum / max(wc.sum(), 1e-9)
                Jcs = Jc * scale
                H += (Jcs * wc[:, None]).T @ Jcs
                g += (Jcs * wc[:, None]).T @ (rc * scale)
        if rgb is not None and vs.textured and cfg.colour_weight > 0:
            if tex is None:
                tex = _Texture(rgb, vs.axis, _box(u, v, w, h, 12))
            I, gx, gy, okp = tex.sample(u, v)
            sel = ok & okp
            if sel.sum() >= 15:
                ref = vs.colour[view, :points][sel]
                Is = I[sel]
                rc_, ic_ = ref - ref.mean(), Is - Is.mean()
                gain = float(rc_ @ ic_) / max(float(rc_ @ rc_), 1e-9)   # observed = gain * albedo + offset
                sd = float(np.sqrt(ic_ @ ic_ / len(ic_))) + 1e-6
                rp = (gain * rc_ - ic_) / sd
                Jp = _image_rows(p[sel], z[sel], K, gx[sel] / sd, gy[sel] / sd, c) * cfg.photo_scale_m
                wp = np.where(np.abs(rp) < cfg.photo_huber, 1.0, cfg.photo_huber / np.maximum(np.abs(rp), 1e-9))
                wp = wp * cfg.colour_weight * wsum / max(wp.sum(), 1e-9)
                H += (Jp * wp[:, None]).T @ Jp
                g += (Jp * wp[:, None]).T @ (rp * cfg.photo_scale_m)
        xi = np.linalg.solve(H, g)
        T = _update(T, xi, c)
        gate = max(gate * 0.6, cfg.gate_min_m)
        stride = max(1, stride // 2)
        moved = np.linalg.norm(xi[:3]) * 0.5 * diam + np.linalg.norm(xi[3:])   # how far the surface moved
        if (np.linalg.norm(xi[:3]) < 2e-4 and np.linalg.norm(xi[3:]) < 1e-4) or \
                (it >= 2 and moved < cfg.settled_frac * diam):
            break
    return SparseResult(T, view, it, inl)


def sparse_polish_many(model, depth: np.ndarray, K: np.ndarray, T_init: np.ndarray, cfg: SparseConfig = SparseConfig(),
                       rgb: np.ndarray | None = None, vs: ViewSphere | None = None, iterations: int = 3,
                       points: int = 100) -> np.ndarray:
    """`sparse_polish` of many poses N x 4 x 4 at once on `points` of each closest view's points, depth and
    photometric rows (no contour, as for one pose with `points`): the triage of recovery hypotheses, where
    a loop over poses spends most of its time in numpy's per-call overhead. Returns N x 4 x 4."""
    vs = vs or view_sphere(model, cfg)
    T = np.array(T_init, dtype=np.float64, copy=True).reshape(-1, 4, 4)
    n, m = len(T), min(points, vs.pts.shape[1])
    if n == 0:
        return T
    diam = model.diameter
    h, w = depth.shape
    gate = max(cfg.gate_frac * diam, cfg.gate_min_m)
    side_px = diam * K[0, 0] / np.maximum(T[:, 2, 3], 1e-3)
    stride = np.maximum(1, np.rint(side_px * cfg.search_frac / max(cfg.search_grid // 2, 1))).astype(np.int64)
    prior = cfg.tikhonov * np.array([(0.5 * diam) ** 2] * 3 + [1.0] * 3)
    live = np.ones(n, bool)
    tex = None
    for _ in range(iterations):
        R, t = T[:, :3, :3], T[:, :3, 3]
        c = np.einsum("nij,j->ni", R, vs.centre) + t
        view = np.argmax(-np.einsum("nji,nj->ni", R, c) @ vs.dirs.T, axis=1)
        p = np.einsum("nij,nkj->nki", R, vs.pts[view, :m]) + t[:, None]
        nrm = np.einsum("nij,nkj->nki", R, vs.nrm[view, :m])
        P, Nr, C = p.reshape(-1, 3), nrm.reshape(-1, 3), np.repeat(c, m, axis=0)
        u, v, z = _project(P, K)
        facing = np.einsum("ij,ij->i", Nr, P) < -cfg.facing * np.linalg.norm(P, axis=1)
        q, ok = _nearest_observed(depth, K, P, u, v, np.repeat(stride, m), cfg.search_grid)
        ok &= facing & (np.linalg.norm(q - P, axis=1) < gate) & np.repeat(live, m)
        r = np.where(ok, np.einsum("ij,ij->i", q - P, Nr), 0.0)
        wd = np.where(ok, np.where(np.abs(r) < cfg.huber_m, 1.0, cfg.huber_m / np.maximum(np.abs(r), 1e-12)), 0.0)
        J = np.concatenate([_cross(P - C, Nr), Nr], axis=1)
        Jn, Jwn = J.reshape(n, m, 6), (J * wd[:, None]).reshape(n, m, 6)
        wsum = wd.reshape(n, m).sum(1)
        H = np.einsum("nki,nkj->nij", Jwn, Jn) + wsum[:, None, None] * np.diag(prior)[None]
        g = np.einsum("nki,nk->ni", Jwn, r.reshape(n, m))
        if rgb is not None and vs.textured and cfg.colour_weight > 0:
            if tex is None:
                tex = _Texture(rgb, vs.axis, _box(u, v, w, h, 12), object_px=float(np.median(side_px)))
            I, gx, gy, okp = tex.sample(u, v)
            sel = (ok & okp).reshape(n, m)
            cnt = sel.sum(1)
            use = cnt >= 15
            if use.any():
                ref = vs.colour[view, :m]
                Ii = I.reshape(n, m)
                mean = lambda a: (a * sel).sum(1, keepdims=True) / np.maximum(cnt, 1)[:, None]   # noqa: E731
                rc_, ic_ = (ref - mean(ref)) * sel, (Ii - mean(Ii)) * sel
                gain = (rc_ * ic_).sum(1) / np.maximum((rc_ * rc_).sum(1), 1e-9)
                sd = np.sqrt((ic_ * ic_).sum(1) / np.maximum(cnt, 1)) + 1e-6
                rp = (gain[:, None] * rc_ - ic_) / sd[:, None]
                sdp = np.repeat(sd, m)
                Jp = _image_rows(P, z, K, gx / sdp, gy / sdp, C).reshape(n, m, 6) * cfg.photo_scale_m
                wp = np.where(np.abs(rp) < cfg.photo_huber, 1.0, cfg.photo_huber / np.maximum(np.abs(rp), 1e-9))
                wp = wp * sel * use[:, None]
                wp = wp * (cfg.colour_weight * wsum / np.maximum(wp.sum(1), 1e-9))[:, None]
                Jpw = Jp * wp[..., None]
                H += np.einsum("nki,nkj->nij", Jpw, Jp)
                g += np.einsum("nki,nk->ni", Jpw, rp * cfg.photo_scale_m)
        live &= ok.reshape(n, m).sum(1) >= 15   # as for one pose: too few correspondences ends its polish
        if not live.any():
            break
        xi = np.zeros((n, 6))
        xi[live] = np.linalg.solve(H[live], g[live][..., None])[..., 0]
        for i in np.nonzero(live)[0]:
            T[i] = _update(T[i], xi[i], c[i])
        live &= ~((np.linalg.norm(xi[:, :3], axis=1) < 2e-4) & (np.linalg.norm(xi[:, 3:], axis=1) < 1e-4))
        gate = max(gate * 0.6, cfg.gate_min_m)
        stride = np.maximum(1, stride // 2)
    return T


@dataclass(frozen=True)
class SparseScore:
    confidence: float
    depth_ratio: float
    visibility: float
    normal: float
    colour: float
    separation: float
    points: int
    consistent: int
    occluded: float = 0.0   # as the dense Score's: an occluder the depth shows in front excused


def sparse_score(model, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, T: np.ndarray,
                 cfg: SparseConfig = SparseConfig(), vs: ViewSphere | None = None) -> SparseScore:
    """The dense score's formula (tracker/stage/score.py) on the closest view's points."""
    vs = vs or view_sphere(model, cfg)
    diam = model.diameter
    tau = cfg.tau(diam)
    h, w = depth.shape
    R, t = T[:3, :3], T[:3, 3]
    view = vs.view(T)
    p = vs.pts[view] @ R.T + t
    u, v, z = _project(p, K)
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1) & (p[:, 2] > 0)
    d, ok = _lookup(depth, u, v)
    d = d.astype(np.float64)
    hidden = known_occluded(d)
    n_ren = expected_px(inside, hidden)   # what another tracked object hides is not expected
    zero = SparseScore(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, n_ren, 0)
    if n_ren < MIN_RENDERED_PX or t[2] <= 0:
        return zero
    both = inside & ok & (d > 0)
    con, n_con, depth_ratio, visibility = depth_agreement(d, z, both, tau, n_ren, cfg.full_visibility)
    n_exp = occlusion_expected_px(inside, hidden, in_front(d, z, both, hidden, tau))
    if n_con < MIN_CONSISTENT_POINTS:
        return SparseScore(0.0, depth_ratio, visibility, 0.0, 0.0, 0.0, n_ren, n_con)
    # the dense score works at score_S pixels over its crop: use its pixel pitch for normals and the ring
    side = cfg.score_crop_scale * diam * K[0, 0] / max(t[2], 1e-3)
    pitch = max(1.0, side / cfg.score_S)
    uc, vc, zc = u[con], v[con], z[con]
    dl, _ = _lookup(depth, uc - pitch, vc); dr, _ = _lookup(depth, uc + pitch, vc)
    du_, _ = _lookup(depth, uc, vc - pitch); dd, _ = _lookup(depth, uc, vc + pitch)
    okn = (dl > 0) & (dr > 0) & (du_ > 0) & (dd > 0)
    if okn.sum() >= 5:
        Kinv = np.linalg.inv(K)

        def bp(uu, vv, dz):
            return (np.stack([uu, vv, np.ones_like(uu)], 1) @ Kinv.T) * dz[:, None]
        ex = bp(uc + pitch, vc, dr.astype(np.float64)) - bp(uc - pitch, vc, dl.astype(np.float64))
        ey = bp(uc, vc + pitch, dd.astype(np.float64)) - bp(uc, vc - pitch, du_.astype(np.float64))
        on = _cross(ex, ey)   # np.cross's formula, without its axis handling (a tenth of its cost)
        on /= np.maximum(np.linalg.norm(on, axis=1, keepdims=True), 1e-12)
        rn = vs.nrm[view][con] @ R.T
        normal = float(np.mean(np.abs(np.sum(on[okn] * rn[okn], axis=1)) > NORMAL_AGREE_COS))
    else:
        normal = 0.0
    # colour: grey-level NCC of the observed image against the albedo on consistent points (of a fused model,
    # those whose colour was observed: its never-observed surface is plain, and weighs as an untextured model)
    px, _ = _lookup(rgb, uc, vc)
    g_obs = px.astype(np.float64) @ GREY
    g_ren = vs.albedo[view][con]
    share = 1.0
    if vs.observed is not None:
        known = vs.observed[view][con]
        share = float(known.mean())
        g_obs, g_ren = (g_obs[known], g_ren[known]) if known.sum() >= MIN_CONSISTENT_POINTS else (g_obs[:0], g_ren[:0])
    if len(g_ren):
        a, b = g_obs - g_obs.mean(), g_ren - g_ren.mean()
        den = np.sqrt((a * a).sum() * (b * b).sum())
        colour = float(np.clip((a * b).sum() / den, 0.0, 1.0)) if den > 1e-6 else 0.5
        texture = share * float(np.clip((b.std() - TEXTURE_STD_MIN) / TEXTURE_STD_SPAN, 0.0, 1.0))
    else:
        colour, texture = 0.5, 0.0
    # separation: just outside the contour the observed surface must not continue at the contour's depth
    cp, cu, cv_, cz, n2 = _contour_image(vs, view, R, t, K, diam)
    seps = []
    for k in (1.0, 2.0):
        dring, okr = _lookup(depth, cu + n2[:, 0] * k * pitch, cv_ + n2[:, 1] * k * pitch)
        okr &= dring > 0
        if okr.sum() >= 5:
            seps.append(np.abs(dring[okr] - cz[okr]) < tau * CONTINUE_TAU)
    separation = 1.0 - float(np.concatenate(seps).mean()) if seps else 1.0
    conf = confidence(depth_ratio, visibility, normal, colour, texture, separation, SPARSE_COLOUR_FLOOR)
    occ = confidence(depth_ratio, occluded_visibility(n_con, n_exp, cfg.full_visibility), normal, colour, texture,
                     separation, SPARSE_COLOUR_FLOOR)
    return SparseScore(float(conf), float(depth_ratio), float(visibility), normal, colour, separation, n_ren, n_con,
                       float(max(occ, conf)))


def contour_agreement(vs: ViewSphere, T: np.ndarray, depth: np.ndarray, K: np.ndarray, diameter: float,
                      px: float = 2.0, search_px: int = 12) -> float:
    """Share of the closest view's contour points at pose T whose observed object->background depth edge lies
    within px pixels along the contour normal (a point with no clean edge, occluded included, fails): how
    well the silhouette's outline matches the depth."""
    R, t = T[:3, :3], T[:3, 3]
    _, cu, cv_, cz, n2 = _contour_image(vs, vs.view(T), R, t, K, diameter)
    e = _contour_edges(depth, cu, cv_, n2[:, 0], n2[:, 1], cz, search_px, max(0.15 * diameter, 0.02))
    return float(np.mean(np.abs(np.nan_to_num(e, nan=np.inf)) <= px))
