"""Online model completion: the object model grows as unseen sides come into view.

A truncated signed-distance grid over the object's box, in the object's own frame, is seeded with the
prior shape (the `depth` mirror or a `mesh:` shape) at a low weight, so parts never seen keep the prior
and observations replace it where they exist. While the tracker is confident, frames whose viewpoint is
new (in the object frame) are integrated on a background thread:
- every valid depth pixel carves free space in front of what it sees;
- only pixels inside the rendered silhouette (grown a little, since the prior may be too thin) write the
  surface and its colour, and never where the observation lies in front of the model (an occluder).
Every few keyframes the zero level set is re-meshed and a new ObjectModel (version + 1) is published.
The tracker swaps it in between frames (`ModelFusion.poll`) and never waits for it.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, replace

import cv2
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from tracker.stage.crop import crop_windows
from tracker.model.object_model import ObjectModel, set_observed
from tracker.core.types import Observation

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FusionConfig:
    enabled: bool = True
    voxels: int = 72               # cells along each side of the cubic grid: 72^3 x 36 B = 13 MB per object
    pad: float = 0.6               # the cube spans (1 + pad) x the prior's longest side: a prior a third too small still fits
    trunc_vox: float = 2.0         # truncation band, in cells
    prior_weight: float = 0.3      # the first observation outvotes the prior (1.0 left the surface halfway between)
    max_weight: float = 40.0       # caps the running average so a late correction still moves the surface
    min_confidence: float = 0.6    # fuse only frames the tracker firmly believes
    novelty_deg: float = 5.0       # a keyframe needs a viewing direction this far from every earlier one
    max_keyframes: int = 150
    remesh_interval_s: float = 0.3  # at most ~3 re-meshes a second: bounds the worker's share of the CPU
    silhouette_grow: float = 0.12  # surface writes allowed this fraction of the projected diameter outside the render
    occluder_frac: float = 0.04    # observed depth this fraction of the diameter in front of the model: an occluder
    max_faces: int = 40_000
    # offline evaluation only: offer() waits until the worker has integrated the keyframe and re-meshed, so the
    # model a frame is tracked with does not depend on the wall clock and results repeat
    wait: bool = False


def _camera_dir(T_cam_obj: np.ndarray) -> np.ndarray:
    """Unit direction from the object origin to the camera, in the object frame."""
    c = -T_cam_obj[:3, :3].T @ T_cam_obj[:3, 3]
    return c / max(np.linalg.norm(c), 1e-9)


def _signed_distance(mesh: trimesh.Trimesh, origin: np.ndarray, voxel: float, n: int) -> np.ndarray:
    """Signed distance (m, positive outside) of a closed mesh at the centres of an n^3 grid, flattened.

    Inside and outside come from splatting dense surface samples into the grid and filling the inside;
    far from the surface the distance is a Euclidean distance transform of that, and within two cells of
    it the exact distance to the nearest sample."""
    from scipy import ndimage
    count = int(np.clip(mesh.area / voxel**2 * 8, 20_000, 400_000))
    pts, fid = trimesh.sample.sample_surface(mesh, count, seed=0)
    ijk = np.rint((pts - origin) / voxel).astype(np.int64)
    ijk = ijk[np.all((ijk >= 0) & (ijk < n), axis=1)]
    surf = np.zeros((n, n, n), bool)
    surf[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    solid = ndimage.binary_fill_holes(surf)
    centres = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3) * voxel + origin
    if solid.sum() <= surf.sum() * 1.05:  # the splat leaks (an open mesh): fall back to ray tests
        solid = mesh.contains(centres).reshape(n, n, n) | surf
    outside = ndimage.distance_transform_edt(~solid)
    inside = ndimage.distance_transform_edt(solid)
    sd = ((outside - inside) * voxel).reshape(-1)
    band = np.nonzero((np.where(solid, inside, outside) <= 2.0).reshape(-1))[0]
    d, i = cKDTree(pts).query(centres[band], k=1, workers=1)
    # the side from the fill, except in the splatted shell itself, where the nearest sample's normal decides
    # (a normal alone misjudges points beside an edge, the fill misjudges cells the surface crosses)
    outward = ~solid.reshape(-1)[band]
    shell = surf.reshape(-1)[band]
    side = np.einsum("ij,ij->i", centres[band[shell]] - pts[i[shell]], mesh.face_normals[fid[i[shell]]])
    outward[shell] = side >= 0
    sd[band] = np.where(outward, d, -d)
    return sd


def _vertex_colours(mesh: trimesh.Trimesh) -> np.ndarray:
    """V x 3 float32 colours of a mesh (texture sampled at the vertices), mid-grey when it has none."""
    try:
        vis = mesh.visual.to_color() if mesh.visual.kind == "texture" else mesh.visual
        vc = vis.vertex_colors
        if vc is not None and len(vc) == len(mesh.vertices):
            return np.asarray(vc)[:, :3].astype(np.float32)
    except Exception:  # a visual that cannot be converted: no colour to keep
        pass
    return np.full((len(mesh.vertices), 3), 128.0, np.float32)


class TsdfMap:
    """The fused shape: TSDF, weights and colour on a cube of voxels in the object frame."""

    def __init__(self, prior: trimesh.Trimesh, cfg: FusionConfig = FusionConfig(), prior_colours: bool = True):
        """prior_colours: unseen parts keep the prior's colours (a `mesh:` shape's texture); False for a prior
        whose hidden side only copies the front (`depth`): there a plain colour, which the score treats as
        saying nothing, rather than a wrong texture that argues against the right pose."""
        self.cfg = cfg
        self.prior_colours = prior_colours
        lo, hi = prior.bounds
        side = float(np.max(hi - lo)) * (1.0 + cfg.pad)
        n = cfg.voxels
        self.voxel = side / n
        self.origin = (lo + hi) / 2 - side / 2 + self.voxel / 2     # centre of cell (0, 0, 0)
        ax = np.arange(n, dtype=np.float64) * self.voxel
        gx, gy, gz = np.meshgrid(ax, ax, ax, indexing="ij")
        self.centres = (np.stack([gx, gy, gz], -1).reshape(-1, 3) + self.origin).astype(np.float32)
        self.trunc = cfg.trunc_vox * self.voxel
        sd = _signed_distance(prior, self.origin, self.voxel, n)
        self.tsdf = np.clip(sd / self.trunc, -1.0, 1.0).astype(np.float32)
        self.weight = np.full(len(self.tsdf), cfg.prior_weight, np.float32)
        self.colour = np.zeros((len(self.tsdf), 3), np.float32)
        self.colour_w = np.zeros(len(self.tsdf), np.float32)
        self._prior_pts = np.asarray(prior.vertices, np.float64)
        self._prior_col = _vertex_colours(prior)
        self.observed = 0

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.centres, self.tsdf, self.weight, self.colour, self.colour_w))

    def integrate(self, depth: np.ndarray, rgb: np.ndarray, K: np.ndarray, T_cam_obj: np.ndarray,
                  surface_ok: np.ndarray) -> int:
        """Fuse one observation. surface_ok (H x W bool): pixels allowed to write surface and colour."""
        R, t = T_cam_obj[:3, :3].astype(np.float32), T_cam_obj[:3, 3].astype(np.float32)
        pc = self.centres @ R.T + t
        z = pc[:, 2]
        h, w = depth.shape
        front = z > 1e-3
        zs = np.where(front, z, 1.0)
        u = np.rint(K[0, 0] * pc[:, 0] / zs + K[0, 2]).astype(np.int64)
        v = np.rint(K[1, 1] * pc[:, 1] / zs + K[1, 2]).astype(np.int64)
        ok = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        idx = np.nonzero(ok)[0]
        uu, vv = u[idx], v[idx]
        d = depth[vv, uu]
        sdf = d - z[idx]
        surf = surface_ok[vv, uu]
        # free space in front of any valid observation; surface only where the pixel is the object's
        upd = (d > 0) & ((sdf > self.trunc) | (surf & (sdf > -self.trunc)))
        idx, sdf, surf, uu, vv = idx[upd], sdf[upd], surf[upd], uu[upd], vv[upd]
        val = np.clip(sdf / self.trunc, -1.0, 1.0)
        # behind the surface a cell is less surely inside (near an edge the ray may graze past the
        # object): weigh it down linearly, so edges and corners do not bulge
        w_obs = np.where(val >= 0, 1.0, 1.0 + val).astype(np.float32)
        wt = self.weight[idx]
        self.tsdf[idx] = (self.tsdf[idx] * wt + val * w_obs) / (wt + w_obs)
        self.weight[idx] = np.minimum(wt + w_obs, self.cfg.max_weight)
        near = surf & (np.abs(sdf) < self.trunc)
        ci = idx[near]
        cw = self.colour_w[ci]
        self.colour[ci] = (self.colour[ci] * cw[:, None] + rgb[vv[near], uu[near]].astype(np.float32)) / (cw[:, None] + 1.0)
        self.colour_w[ci] = np.minimum(cw + 1.0, self.cfg.max_weight)
        self.observed += 1
        return int(len(idx))

    def mesh(self) -> trimesh.Trimesh | None:
        """The zero level set as a coloured mesh (largest piece), or None when there is none."""
        import mcubes
        n = self.cfg.voxels
        grid = self.tsdf.reshape(n, n, n)
        # close the grid's faces so the surface is watertight where the object touches the cube
        padded = np.pad(grid, 1, constant_values=1.0)
        verts, faces = mcubes.marching_cubes(padded.astype(np.float64), 0.0)
        if len(faces) < 20:
            return None
        verts = (verts - 1.0) * self.voxel + self.origin
        m = trimesh.Trimesh(verts, faces[:, ::-1], process=True)
        parts = m.split(only_watertight=False)
        if len(parts) > 1:
            m = max(parts, key=lambda p: len(p.faces))
        if len(m.faces) > self.cfg.max_faces:
            try:
                m = m.simplify_quadric_decimation(face_count=self.cfg.max_faces)
            except Exception:  # the optional decimation backend is missing: keep the full mesh
                pass
        col, seen = self._colours(np.asarray(m.vertices))
        m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=col)
        if not self.prior_colours:   # the plain colour of the unseen part says nothing: mark where it is
            set_observed(m, seen)
        return m

    def _colours(self, verts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(colours V x 4 uint8, observed V bool): observed colour of the nearest cell where there is one,
        else the prior's nearest colour (or the mean observed colour, plain, without prior_colours)."""
        n = self.cfg.voxels
        ijk = np.clip(np.rint((verts - self.origin) / self.voxel).astype(np.int64), 0, n - 1)
        flat = (ijk[:, 0] * n + ijk[:, 1]) * n + ijk[:, 2]
        col = self.colour[flat].copy()
        seen = self.colour_w[flat] > 0
        if not self.prior_colours:
            col[~seen] = col[seen].mean(axis=0) if seen.any() else 128.0
        elif (~seen).any():
            _, i = cKDTree(self._prior_pts).query(verts[~seen], k=1, workers=1)
            col[~seen] = self._prior_col[i]
        return np.c_[np.clip(col, 0, 255), np.full(len(col), 255)].astype(np.uint8), seen


def surface_pixels(depth: np.ndarray, ren_depth: np.ndarray, ren_mask: np.ndarray, window, diameter: float,
                   K: np.ndarray, cfg: FusionConfig) -> np.ndarray:
    """Full-frame mask of pixels that may write the object's surface: the rendered silhouette grown by a
    band (the prior may be too small), minus anything observed in front of the model (an occluder)."""
    h, w = depth.shape
    x0, y0 = int(round(window[0])), int(round(window[1]))
    out = np.zeros((h, w), bool)
    rh, rw = ren_mask.shape
    sx0, sy0 = max(0, -x0), max(0, -y0)
    dx0, dy0 = max(0, x0), max(0, y0)
    cw, ch = min(rw - sx0, w - dx0), min(rh - sy0, h - dy0)
    if cw <= 0 or ch <= 0 or not ren_mask.any():
        return out
    m = ren_mask[sy0:sy0 + ch, sx0:sx0 + cw]
    rd = ren_depth[sy0:sy0 + ch, sx0:sx0 + cw]
    obs = depth[dy0:dy0 + ch, dx0:dx0 + cw]
    z = float(np.median(rd[m])) if m.any() else 1.0
    grow = max(1, int(round(cfg.silhouette_grow * diameter * K[0, 0] / max(z, 1e-3))))
    band = cv2.dilate(m.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1,) * 2)) > 0
    tol = cfg.occluder_frac * diameter
    nearest = float(rd[m].min())
    in_front = np.where(m, obs < rd - tol, obs < nearest - tol) & (obs > 0)
    # a band pixel may hold the object's unseen side, but not something farther than the object is deep
    too_far = ~m & (obs > float(rd[m].max()) + diameter)
    out[dy0:dy0 + ch, dx0:dx0 + cw] = band & ~in_front & ~too_far
    return out


@dataclass(frozen=True)
class FusionStats:
    offered: int
    keyframes: int
    dropped: int
    remeshes: int
    version: int
    map_mb: float
    last_remesh_ms: float


class ModelFusion:
    """Grows one object's model on a background thread; `offer` and `poll` never block the frame loop."""

    def __init__(self, model: ObjectModel, cfg: FusionConfig = FusionConfig(), renderer=None, prepare=None):
        from tracker.stage.render import Renderer
        self.cfg = cfg
        self._base = model
        self._renderer = renderer or Renderer(threads=1)
        # prepare(model, renderer) -> anything the tracker needs per mesh (its view sphere), made here in
        # the worker rather than on the frame loop; poll() hands it over with the model
        self._prepare = prepare
        self._dirs: list[np.ndarray] = []
        self._queue: queue.Queue = queue.Queue(maxsize=2)
        self._ready: tuple[ObjectModel, object] | None = None
        self._lock = threading.Lock()
        self._map: TsdfMap | None = None
        self._offered = self._keyframes = self._dropped = self._remeshes = 0
        self._version = model.version
        self._last_remesh_ms = 0.0
        self._current = model
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"fusion-{model.name}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ frame loop side
    def offer(self, obs: Observation, T_cam_obj: np.ndarray, confidence: float) -> bool:
        """Queue the frame for fusion when it is confident and shows a new side; True if queued."""
        self._offered += 1
        if confidence < self.cfg.min_confidence or self._keyframes >= self.cfg.max_keyframes:
            return False
        d = _camera_dir(T_cam_obj)
        if self._dirs and max(float(d @ p) for p in self._dirs) > np.cos(np.radians(self.cfg.novelty_deg)):
            return False
        try:
            self._queue.put_nowait(("frame", (obs.rgb, obs.depth, np.asarray(obs.K, float).copy(),
                                              np.asarray(T_cam_obj, float).copy())))
        except queue.Full:
            self._dropped += 1
            return False
        self._dirs.append(d)
        self._keyframes += 1
        if self.cfg.wait:   # integrated and re-meshed before the next frame: poll() has it, whatever the CPU load
            self._queue.join()
        return True

    def poll(self) -> tuple[ObjectModel, object] | None:
        """(newest fused model, what prepare made for it) if one was published since the last call."""
        with self._lock:
            ready, self._ready = self._ready, None
        if ready is not None:
            self._current = ready[0]
        return ready

    @property
    def stats(self) -> FusionStats:
        mb = self._map.nbytes / 2**20 if self._map is not None else 0.0
        return FusionStats(self._offered, self._keyframes, self._dropped, self._remeshes, self._version, mb,
                           self._last_remesh_ms)

    def close(self, timeout: float = 5.0) -> None:
        self._stop.set()
        try:
            self._queue.put_nowait(None)
        except queue.Full:
            pass
        self._thread.join(timeout)

    def flush(self, timeout: float = 30.0) -> ObjectModel:
        """Integrate what is queued, re-mesh once, and return the newest model (end of a run, --save-model)."""
        self._queue.join()
        if self._map is not None and self._map.observed and self._thread.is_alive():
            done = threading.Event()
            self._queue.put(("remesh", done))
            done.wait(timeout)
        self.poll()
        return self._current

    # ------------------------------------------------------------------ worker side
    def _run(self) -> None:
        """Queue items: ("frame", (rgb, depth, K, T)), ("remesh", Event) from flush, or None to stop."""
        pending = 0
        model = self._base
        last = 0.0
        while not self._stop.is_set():
            try:
                item = self._queue.get(timeout=self.cfg.remesh_interval_s)
            except queue.Empty:
                item = ("idle", None)
            try:
                if item is None:
                    return
                kind, payload = item
                if kind == "frame":
                    if self._map is None:
                        self._map = TsdfMap(self._base.mesh, self.cfg,
                                            self._base.provenance.get("shape_source") != "depth")
                    self._integrate(model, *payload)
                    pending += 1
                due = self.cfg.wait or time.monotonic() - last >= self.cfg.remesh_interval_s
                if pending and (due or kind == "remesh"):
                    model, pending, last = self._remesh(model), 0, time.monotonic()
                if kind == "remesh":
                    payload.set()
            except Exception:  # a fusion failure must never take the tracker down; the model stays as it was
                log.exception("%s: model fusion failed; keeping the current model", self._base.name)
            finally:
                if item is None or item[0] != "idle":
                    self._queue.task_done()

    def _integrate(self, model: ObjectModel, rgb, depth, K, T) -> None:
        h, w = depth.shape
        win = crop_windows(T[None], K, model.diameter, 1.6)[0]
        side = int(round(win[2]))
        win = np.array([round(win[0]), round(win[1]), side, side], float)
        ren = self._renderer.render(model.mesh, T, K, window=win, size=(side, side), image_size=(w, h), shade=False)
        ok = surface_pixels(depth, ren.depth[0], ren.mask[0], win, model.diameter, K, self.cfg)
        self._map.integrate(depth, rgb, K, T, ok)

    def _remesh(self, model: ObjectModel) -> ObjectModel:
        t = time.perf_counter()
        mesh = self._map.mesh()
        if mesh is None:
            return model
        prov = dict(model.provenance, fused_keyframes=self._map.observed)
        new = replace(model, mesh=mesh, version=model.version + 1, provenance=prov)
        _ = new.diameter, new.extents      # computed here, not on the frame loop
        extra = self._prepare(new, self._renderer) if self._prepare is not None else None
        self._last_remesh_ms = (time.perf_counter() - t) * 1e3
        self._remeshes += 1
        self._version = new.version
        with self._lock:
            self._ready = (new, extra)
        log.debug("%s: model v%d from %d keyframes (%d faces, %.0f ms)", model.name, new.version,
                 self._map.observed, len(mesh.faces), self._last_remesh_ms)
        return new
