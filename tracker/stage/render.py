"""Render a mesh at N poses: depth, camera-frame XYZ, normals, mask and colour, optionally in a crop window.

Two backends share one shading stage: Embree ray casting through `embreex` (one cached scene per mesh,
rays expressed in the object frame) and a numpy z-buffer rasteriser for machines without embreex.
Both produce per-pixel (triangle id, barycentrics, depth); shading turns that into the outputs.
"""
from __future__ import annotations

import logging
import os
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import trimesh

from devices.frame import Intrinsics

log = logging.getLogger(__name__)

try:  # embreex has no aarch64 wheel; the rasteriser takes over there
    from embreex import mesh_construction as _emc
    from embreex import rtcore_scene as _ers
    HAVE_EMBREE = True
except ImportError:  # pragma: no cover - depends on the platform
    HAVE_EMBREE = False


@dataclass(frozen=True)
class RenderOut:
    """Per-pose images, N x H x W(...). depth is 0 and xyz/normals are 0 where mask is False."""

    depth: np.ndarray      # float32 N,H,W metres
    xyz: np.ndarray        # float32 N,H,W,3 camera frame
    normals: np.ndarray    # float32 N,H,W,3 camera frame, facing the camera
    mask: np.ndarray       # bool N,H,W
    rgb: np.ndarray        # uint8 N,H,W,3
    K: np.ndarray          # float64 N,3,3 intrinsics of each rendered image (window applied)

    def __len__(self) -> int:
        return self.depth.shape[0]


@dataclass
class _MeshData:
    """Arrays derived once per mesh: triangles, face normals and the colour source."""

    tris: np.ndarray          # F,3,3 float32
    face_normals: np.ndarray  # F,3 float32
    faces: np.ndarray         # F,3 int
    vcolours: np.ndarray | None  # V,3 float32 0..255
    uv: np.ndarray | None     # V,2
    texture: np.ndarray | None  # Ht,Wt,3 uint8
    base_colour: np.ndarray    # 3 float32
    corners: np.ndarray       # 8,3 bounding-box corners in the object frame
    face_uv: np.ndarray | None = None      # F,3,2: UVs gathered per face once, for one lookup per pixel
    face_colours: np.ndarray | None = None  # F,3,3
    scene: object | None = None


def _mesh_data(mesh: trimesh.Trimesh) -> _MeshData:
    faces = np.asarray(mesh.faces, dtype=np.int64)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    tris = verts[faces].astype(np.float32)
    fn = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    vcolours = uv = texture = None
    base = np.array([180.0, 180.0, 180.0], np.float32)
    vis = mesh.visual
    if getattr(vis, "kind", None) == "texture" and getattr(vis, "uv", None) is not None:
        img = getattr(vis.material, "image", None)
        if img is None and hasattr(vis.material, "baseColorTexture"):
            img = vis.material.baseColorTexture
        if img is not None:
            uv = np.asarray(vis.uv, dtype=np.float32)
            texture = np.ascontiguousarray(np.asarray(img.convert("RGB"), dtype=np.uint8))
        else:
            col = getattr(vis.material, "main_color", None)
            if col is not None:
                base = np.asarray(col[:3], np.float32)
    elif getattr(vis, "kind", None) == "vertex":
        vcolours = np.asarray(vis.vertex_colors[:, :3], dtype=np.float32)
    elif getattr(vis, "kind", None) == "face":
        fc = np.asarray(vis.face_colors[:, :3], dtype=np.float32)
        vcolours = None
        base = fc.mean(axis=0)
    face_uv = uv[faces].astype(np.float32) if texture is not None else None
    face_colours = vcolours[faces] if vcolours is not None else None
    return _MeshData(face_uv=face_uv, face_colours=face_colours, tris=tris, face_normals=fn.astype(np.float32), faces=faces, vcolours=vcolours, uv=uv,
                     texture=texture, base_colour=base,
                     corners=np.asarray(trimesh.bounds.corners(mesh.bounds), np.float64))


def window_K(K: np.ndarray, window: Sequence[float], size: tuple[int, int]) -> np.ndarray:
    """Intrinsics of an image-space window (x0, y0, w, h) resampled to size (W, H)."""
    x0, y0, w, h = [float(v) for v in window]
    sx, sy = size[0] / w, size[1] / h
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[0, 0] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = (K[0, 2] - x0 + 0.5) * sx - 0.5
    K2[1, 2] = (K[1, 2] - y0 + 0.5) * sy - 0.5
    return K2


class Renderer:
    """Renders meshes at batches of poses; caches per-mesh data; spreads a batch over threads."""

    def __init__(self, backend: str = "auto", threads: int | None = None, shade: bool = True,
                 cache_size: int = 128):
        if backend == "auto":
            backend = "embree" if HAVE_EMBREE else "raster"
        if backend == "embree" and not HAVE_EMBREE:
            raise RuntimeError("the embree backend needs the embreex package, which is not installed")
        if backend not in ("embree", "raster"):
            raise ValueError(f"unknown render backend {backend!r}: use auto, embree or raster")
        self.backend = backend
        self.threads = max(1, threads or DEFAULT_THREADS or min(os.cpu_count() or 1, 8))
        self.shade = shade
        self.cache_size = cache_size
        self._cache: OrderedDict[int, tuple[trimesh.Trimesh, _MeshData]] = OrderedDict()
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None

    def _data(self, mesh: trimesh.Trimesh) -> _MeshData:
        key = id(mesh)
        hit = self._cache.get(key)
        if hit is not None and hit[0] is mesh:
            self._cache.move_to_end(key)
        else:
            while len(self._cache) >= self.cache_size:
                self._cache.popitem(last=False)
            md = _mesh_data(mesh)
            if self.backend == "embree":
                md.scene = _ers.EmbreeScene()
                _emc.TriangleMesh(md.scene, md.tris)
            hit = (mesh, md)
            self._cache[key] = hit
        return hit[1]

    def render(self, mesh, T_cam_obj: np.ndarray, intrinsics: Intrinsics | np.ndarray,
               window=None, size: tuple[int, int] | None = None, image_size: tuple[int, int] | None = None,
               shade: bool | None = None) -> RenderOut:
        """Render `mesh` (Trimesh or ObjectModel) at poses T_cam_obj (4x4 or Nx4x4).

        window: None (full image), (x0, y0, w, h), or an Nx4 array of per-pose windows in image pixels.
        size:   output (W, H) for a window; defaults to the window's own size. Only the window is rendered.
        """
        mesh = getattr(mesh, "mesh", mesh)
        T = np.asarray(T_cam_obj, dtype=np.float64)
        if T.ndim == 2:
            T = T[None]
        n = T.shape[0]
        if isinstance(intrinsics, Intrinsics):
            K, W, H = intrinsics.K, intrinsics.width, intrinsics.height
        else:
            if image_size is None:
                raise ValueError("a raw K needs image_size=(W, H)")
            K, (W, H) = np.asarray(intrinsics, float), image_size
        if window is None:
            Ks = np.repeat(K[None], n, axis=0)
            out_w, out_h = (W, H) if size is None else size
            if size is not None:
                Ks = np.stack([window_K(K, (0, 0, W, H), size)] * n)
        else:
            win = np.asarray(window, dtype=np.float64)
            if win.ndim == 1:
                win = np.repeat(win[None], n, axis=0)
            if win.shape != (n, 4):
                raise ValueError(f"window must be (x0, y0, w, h) or Nx4, got shape {win.shape}")
            out_w, out_h = size if size is not None else (int(round(win[0, 2])), int(round(win[0, 3])))
            Ks = np.stack([window_K(K, w, (out_w, out_h)) for w in win])
        md = self._data(mesh)
        shade = self.shade if shade is None else shade
        trace = self._trace_embree if self.backend == "embree" else self._trace_raster
        depth = np.zeros((n, out_h, out_w), np.float32)
        xyz = np.zeros((n, out_h, out_w, 3), np.float32)
        nrm = np.zeros((n, out_h, out_w, 3), np.float32)
        mask = np.zeros((n, out_h, out_w), bool)
        rgb = np.zeros((n, out_h, out_w, 3), np.uint8)

        def trace_one(i: int):
            # only pixels inside the projected bounding box can see the mesh
            r = _footprint(md.corners, T[i], Ks[i], out_w, out_h)
            if r is None:
                return None
            x0, y0, x1, y1 = r
            Kr = Ks[i].copy()
            Kr[0, 2] -= x0
            Kr[1, 2] -= y0
            prim, bu, bv, z = trace(md, T[i], Kr, x1 - x0, y1 - y0)
            hit = np.nonzero(prim >= 0)[0]
            ys, xs = np.divmod(hit, x1 - x0)
            return prim[hit], bu[hit], bv[hit], z[hit], ys + y0, xs + x0

        def group(ids) -> None:
            traced = [(i, trace_one(i)) for i in ids]
            _shade_batch(md, T, Ks, traced, shade, depth, xyz, nrm, mask, rgb)

        # each worker casts its share of poses (embreex releases the GIL) and shades them in one
        # vectorised pass; workers write disjoint poses
        if self._pool is not None and n > 1:
            list(self._pool.map(group, np.array_split(np.arange(n), min(self.threads, n))))
        else:
            group(range(n))
        return RenderOut(depth=depth, xyz=xyz, normals=nrm, mask=mask, rgb=rgb, K=Ks)

    def depth(self, mesh, T_cam_obj: np.ndarray, K: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
        """Camera-z depth H x W float32 (0: no surface) of `mesh` at one pose: what `render(...).depth[0]`
        gives, without the normals, points and colours (a silhouette with its depth order, e.g. occluders)."""
        mesh = getattr(mesh, "mesh", mesh)
        T = np.asarray(T_cam_obj, dtype=np.float64)
        K = np.asarray(K, dtype=np.float64)
        w, h = image_size
        out = np.zeros((h, w), np.float32)
        md = self._data(mesh)
        r = _footprint(md.corners, T, K, w, h)
        if r is None:
            return out
        x0, y0, x1, y1 = r
        Kr = K.copy()
        Kr[0, 2] -= x0
        Kr[1, 2] -= y0
        trace = self._trace_embree if self.backend == "embree" else self._trace_raster
        prim, _, _, z = trace(md, T, Kr, x1 - x0, y1 - y0)
        out[y0:y1, x0:x1] = np.where(prim >= 0, z, 0).reshape(y1 - y0, x1 - x0)
        return out

    # --- backends: return flat per-pixel (prim id or -1, bary u, bary v, depth) -------------------

    @staticmethod
    def _trace_embree(md: _MeshData, T: np.ndarray, K: np.ndarray, w: int, h: int):
        R, t = T[:3, :3], T[:3, 3]
        u = (np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]
        v = (np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]
        dirs_cam = np.empty((h, w, 3))
        dirs_cam[..., 0] = u[None, :]
        dirs_cam[..., 1] = v[:, None]
        dirs_cam[..., 2] = 1.0
        # rays in the object frame: origin = camera centre, direction rotated; tfar is then camera z
        d_obj = (dirs_cam.reshape(-1, 3) @ R).astype(np.float32)
        o_obj = np.broadcast_to((-R.T @ t).astype(np.float32), d_obj.shape).copy()
        res = md.scene.run(o_obj, d_obj, output=1)
        return res["primID"].astype(np.int64) * (res["geomID"] >= 0) - (res["geomID"] < 0), \
            res["u"], res["v"], res["tfar"]

    @staticmethod
    def _trace_raster(md: _MeshData, T: np.ndarray, K: np.ndarray, w: int, h: int):
        return rasterize(md.tris, T, K, w, h)


def rasterize(tris_obj: np.ndarray, T: np.ndarray, K: np.ndarray, w: int, h: int):
    """Numpy z-buffer: per pixel the nearest triangle id (or -1), its barycentrics (u, v) and depth.

    Pixel centres are tested against each triangle's screen bounding box, vectorised over all
    (triangle, pixel) candidates; the nearest candidate per pixel wins.
    """
    n_pix = w * h
    tris = tris_obj.reshape(-1, 3).astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    tris = tris.reshape(-1, 3, 3)
    z = tris[:, :, 2]
    keep = np.all(z > 1e-4, axis=1)
    ids = np.nonzero(keep)[0]
    tz = z[ids]
    px = K[0, 0] * tris[ids, :, 0] / tz + K[0, 2]
    py = K[1, 1] * tris[ids, :, 1] / tz + K[1, 2]
    x0 = np.maximum(np.ceil(px.min(1)), 0).astype(np.int64)
    x1 = np.minimum(np.floor(px.max(1)), w - 1).astype(np.int64)
    y0 = np.maximum(np.ceil(py.min(1)), 0).astype(np.int64)
    y1 = np.minimum(np.floor(py.max(1)), h - 1).astype(np.int64)
    bw, bh = x1 - x0 + 1, y1 - y0 + 1
    ok = (bw > 0) & (bh > 0)
    ids, px, py, tz, x0, y0, bw, bh = ids[ok], px[ok], py[ok], tz[ok], x0[ok], y0[ok], bw[ok], bh[ok]
    prim = np.full(n_pix, -1, np.int64)
    bu = np.zeros(n_pix, np.float32)
    bv = np.zeros(n_pix, np.float32)
    zbuf = np.full(n_pix, np.inf)
    if len(ids) == 0:
        return prim, bu, bv, np.zeros(n_pix, np.float32)
    area = bw * bh
    # process in chunks so huge triangles close to the camera cannot exhaust memory
    order = np.arange(len(ids))
    csum = np.cumsum(area)
    chunk = 4_000_000
    start = 0
    while start < len(order):
        base = csum[start - 1] if start else 0
        stop = int(np.searchsorted(csum, base + chunk, side="right"))
        stop = max(stop, start + 1)
        sl = slice(start, stop)
        a = area[sl]
        tri_of = np.repeat(np.arange(start, stop), a)
        local = np.arange(a.sum()) - np.repeat(np.cumsum(a) - a, a)
        xx = x0[tri_of] + local % bw[tri_of]
        yy = y0[tri_of] + local // bw[tri_of]
        cx, cy = xx, yy  # pixel centres sit at integer coordinates (OpenCV)
        ax, ay = px[tri_of, 0], py[tri_of, 0]
        e1x, e1y = px[tri_of, 1] - ax, py[tri_of, 1] - ay
        e2x, e2y = px[tri_of, 2] - ax, py[tri_of, 2] - ay
        det = e1x * e2y - e1y * e2x
        good = np.abs(det) > 1e-12
        rx, ry = cx - ax, cy - ay
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (rx * e2y - ry * e2x) / det   # screen-space barycentric of vertex 1
            r = (e1x * ry - e1y * rx) / det   # of vertex 2
        inside = good & (s >= -1e-9) & (r >= -1e-9) & (s + r <= 1 + 1e-9)
        tri_of, xx, yy, s, r = tri_of[inside], xx[inside], yy[inside], s[inside], r[inside]
        z0, z1, z2 = tz[tri_of, 0], tz[tri_of, 1], tz[tri_of, 2]
        # perspective-correct: interpolate 1/z in screen space
        inv_z = (1 - s - r) / z0 + s / z1 + r / z2
        depth = 1.0 / inv_z
        bu_p = s / z1 * depth
        bv_p = r / z2 * depth
        pix = yy * w + xx
        srt = np.lexsort((depth, pix))
        pix_s = pix[srt]
        first = np.ones(len(pix_s), bool)
        first[1:] = pix_s[1:] != pix_s[:-1]
        sel = srt[first]
        p = pix[sel]
        better = depth[sel] < zbuf[p]
        sel, p = sel[better], p[better]
        zbuf[p] = depth[sel]
        prim[p] = ids[tri_of[sel]]
        bu[p] = bu_p[sel]
        bv[p] = bv_p[sel]
        start = stop
    zout = np.where(prim >= 0, zbuf, 0).astype(np.float32)
    return prim, bu, bv, zout


def _footprint(corners: np.ndarray, T: np.ndarray, K: np.ndarray, w: int, h: int):
    """Pixel rectangle [x0, x1) x [y0, y1) covering the projected box, or None if it is off-image."""
    c = corners @ T[:3, :3].T + T[:3, 3]
    if np.any(c[:, 2] <= 1e-6):
        return (0, 0, w, h) if np.any(c[:, 2] > 0) else None
    u = K[0, 0] * c[:, 0] / c[:, 2] + K[0, 2]
    v = K[1, 1] * c[:, 1] / c[:, 2] + K[1, 2]
    x0, x1 = max(int(np.floor(u.min())), 0), min(int(np.ceil(u.max())) + 1, w)
    y0, y1 = max(int(np.floor(v.min())), 0), min(int(np.ceil(v.max())) + 1, h)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def _shade_batch(md: _MeshData, T, Ks, traced, shade, depth, xyz, nrm, mask, rgb) -> None:
    """Fill the output images from per-pose hits (prim, bary u, bary v, depth, row, col)."""
    parts = [(i, t) for i, t in traced if t is not None and len(t[0])]
    if not parts:
        return
    pose = np.concatenate([np.full(len(t[0]), i, np.int64) for i, t in parts])
    p, bu, bv, zz, ys, xs = (np.concatenate([t[k] for _, t in parts]) for k in range(6))
    zz = zz.astype(np.float32)
    K = Ks[pose]
    x = ((xs - K[:, 0, 2]) / K[:, 0, 0] * zz).astype(np.float32)
    y = ((ys - K[:, 1, 2]) / K[:, 1, 1] * zz).astype(np.float32)
    pts = np.stack([x, y, zz], axis=1)
    R = T[:, :3, :3].astype(np.float32)
    n_cam = np.einsum("nij,nj->ni", R[pose], md.face_normals[p])
    facing = np.einsum("ij,ij->i", n_cam, pts) / np.sqrt(np.einsum("ij,ij->i", pts, pts))
    n_cam *= np.where(facing > 0, -1.0, 1.0).astype(np.float32)[:, None]
    depth[pose, ys, xs] = zz
    xyz[pose, ys, xs] = pts
    nrm[pose, ys, xs] = n_cam
    mask[pose, ys, xs] = True
    col = _albedo(md, p, bu.astype(np.float32), bv.astype(np.float32))
    if shade:
        col *= (0.45 + 0.55 * np.abs(facing)).astype(np.float32)[:, None]
    rgb[pose, ys, xs] = np.clip(col, 0, 255).astype(np.uint8)


def _albedo(md: _MeshData, p: np.ndarray, bu: np.ndarray, bv: np.ndarray) -> np.ndarray:
    if md.face_uv is not None:
        fuv = md.face_uv[p]  # n,3,2
        uv = fuv[:, 0] + (fuv[:, 1] - fuv[:, 0]) * bu[:, None] + (fuv[:, 2] - fuv[:, 0]) * bv[:, None]
        th, tw = md.texture.shape[:2]
        tx = ((uv[:, 0] % 1.0) * (tw - 1)).astype(np.int32)
        ty = ((1.0 - uv[:, 1] % 1.0) * (th - 1)).astype(np.int32)
        return md.texture[ty, tx].astype(np.float32)
    if md.face_colours is not None:
        fc = md.face_colours[p]
        return fc[:, 0] + (fc[:, 1] - fc[:, 0]) * bu[:, None] + (fc[:, 2] - fc[:, 0]) * bv[:, None]
    return np.broadcast_to(md.base_colour, (len(p), 3)).astype(np.float32)


_default: Renderer | None = None
DEFAULT_THREADS: int | None = None   # batch pool size for renderers made without `threads` (tracker/stage/threads.py)


def set_default_threads(n: int) -> None:
    """Pool size for renderers created from now on, and for the process-wide one (rebuilt if it differs)."""
    global DEFAULT_THREADS, _default
    DEFAULT_THREADS = max(1, int(n))
    if _default is not None and _default.threads != DEFAULT_THREADS:
        _default.close()
        _default = None


def default_renderer() -> Renderer:
    """A process-wide renderer for callers that do not inject their own."""
    global _default
    if _default is None:
        _default = Renderer()
    return _default
