"""Shape sources for registration: where the object's geometry comes from.

- `mesh:PATH`  a mesh of unknown scale and frame (e.g. image-to-3D output); normalised to [-1, 1].
- `cad:PATH[@UNIT]`  a metric model (UNIT m, cm or mm; default: guessed from its size); size estimation
               is skipped; poses and the saved model stay in the file's frame.
- `depth`      a closed, coloured mesh built from the anchor frame alone: the masked depth as a front
               surface, the hidden side reflected through the centre of the silhouette rim, side walls
               stitched along the mask outline. Limits: the back is a guess (the front turned about its centre), so
               thin, concave or strongly asymmetric objects come out wrong behind; the model covers only
               what the anchor sees; depth noise becomes geometry.
New sources (a local image-to-3D model, say) implement the ShapeSource protocol.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from tracker.core.config import SpecError
from tracker.core.geometry import backproject, fit_plane
from tracker.model.object_model import _UNIT_SCALE, MeshError, check_mesh, detect_unit_scale, load_mesh
from tracker.core.types import clean_depth


@dataclass(frozen=True)
class Shape:
    """Geometry for registration. metric: true size known. T_cam_obj: anchor pose when it is known."""

    name: str
    mesh: trimesh.Trimesh
    metric: bool
    kind: str
    T_cam_obj: np.ndarray | None = None
    offset: np.ndarray | None = None   # cad: where the internal (centred) origin sits in the file's frame
    units: str = "m"                   # cad: the unit the file was read in
    unit_scale: float = 1.0            # cad: metres per file unit as read
    path: str = ""


class ShapeSource(Protocol):
    def build(self, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, mask: np.ndarray) -> Shape: ...


def normalise(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Centre at the bounding-box centre and scale the largest extent to 2 (the [-1, 1] cube)."""
    m = mesh.copy()
    m.vertices = m.vertices - m.bounds.mean(axis=0)
    m.vertices = m.vertices * (2.0 / float(np.max(m.extents)))
    return m


@dataclass(frozen=True)
class MeshShape:
    path: str

    def build(self, rgb, depth, K, mask) -> Shape:
        mesh = load_mesh(self.path, units="m", max_faces=500_000)
        if len(mesh.faces) > 60_000:
            mesh = _decimate(mesh, 60_000)
        return Shape(Path(self.path).stem, normalise(mesh), False, "mesh")


UNITS = ("m", "cm", "mm", "auto")


@dataclass(frozen=True)
class CadShape:
    """A metric mesh. Registration works on it centred at its box centre and reports poses and the
    saved model in the file's own frame (Shape.offset carries the shift)."""

    path: str
    units: str = "auto"

    def build(self, rgb, depth, K, mask) -> Shape:
        if self.units not in UNITS:
            raise MeshError(f"{self.path}: unknown units {self.units!r}; use m, cm, mm or auto")
        mesh = load_mesh(self.path, units="m")   # as the file's numbers; scaled below
        scale = _UNIT_SCALE[self.units] if self.units != "auto" else detect_unit_scale(mesh)
        units = self.units if self.units != "auto" else ("mm" if scale == 1e-3 else "m")
        if scale != 1.0:
            mesh.apply_scale(scale)
        offset = mesh.bounds.mean(axis=0).copy()
        mesh.vertices = mesh.vertices - offset
        return Shape(Path(self.path).stem, mesh, True, "cad", offset=offset, units=units, unit_scale=scale,
                     path=self.path)


def _decimate(mesh: trimesh.Trimesh, faces: int) -> trimesh.Trimesh:
    try:
        return mesh.simplify_quadric_decimation(face_count=faces)
    except Exception:  # the optional decimation backend is missing: keep the full mesh
        return mesh


def remove_outliers(pts: np.ndarray, k: int = 16, std_ratio: float = 2.0) -> np.ndarray:
    """Statistical outlier removal: drop points whose mean k-NN distance is far above the average."""
    if len(pts) <= k + 1:
        return np.ones(len(pts), bool)
    d, _ = cKDTree(pts).query(pts, k=k + 1)
    md = d[:, 1:].mean(axis=1)
    return md < md.mean() + std_ratio * md.std()


@dataclass(frozen=True)
class DepthShape:
    """Closed mesh from the anchor's masked depth (see the module docstring for its limits)."""

    step: int = 2
    name: str = "object"
    min_thickness: float = 0.5   # the reflected depth is at least this x the silhouette's narrow width...
    max_thickness: float = 1.2   # ...and at most this x its wide width
    support_tol_m: float = 0.015  # the object's lowest points within this of a plane: it stands on it

    def build(self, rgb, depth, K, mask) -> Shape:
        depth = clean_depth(depth)
        h, w = depth.shape
        m = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        m &= depth > 0
        xyz = backproject(depth, K).astype(np.float64)
        ys, xs = np.nonzero(m)
        if len(xs) < 50:
            raise MeshError("depth shape: fewer than 50 valid depth pixels inside the mask")
        keep = remove_outliers(xyz[ys, xs])
        m[ys[~keep], xs[~keep]] = False
        s = max(1, int(self.step if len(xs) < 40_000 else np.sqrt(len(xs) / 10_000)))
        grid = m[::s, ::s]
        gxyz = xyz[::s, ::s]
        gh, gw = grid.shape
        ids = -np.ones((gh, gw), np.int64)
        ids[grid] = np.arange(grid.sum())
        front = gxyz[grid]
        col = rgb[::s, ::s][grid]
        a, b, c, d = ids[:-1, :-1], ids[:-1, 1:], ids[1:, :-1], ids[1:, 1:]
        z = gxyz[..., 2]
        jump = 0.03
        zc = [z[:-1, :-1], z[:-1, 1:], z[1:, :-1], z[1:, 1:]]
        smooth = (np.max(zc, axis=0) - np.min(zc, axis=0)) < jump
        full = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0) & smooth
        tris = np.concatenate([np.stack([a[full], c[full], b[full]], 1), np.stack([b[full], c[full], d[full]], 1)])
        if len(tris) < 10:
            raise MeshError("depth shape: the masked depth is too sparse to triangulate")
        surf = trimesh.Trimesh(front, tris, process=False)
        be = surf.edges[trimesh.grouping.group_rows(surf.edges_sorted, require_count=1)]
        gy, gx = np.nonzero(grid)
        back = _reflected_back(front, be, np.stack([gy, gx], 1), s, K, _silhouette_widths(mask, front, K),
                               self.min_thickness, self.max_thickness)
        px = np.stack([gy, gx], 1) * s
        rim = np.unique(be.ravel())
        rim = rim[cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)[px[rim, 0], px[rim, 1]] < 3 + 1.5 * s]
        _out_to_silhouette(front, rim, px, mask, K)
        _out_to_silhouette(back, rim, px, mask, K)
        plane = _support_plane(front, depth, K, mask, self.support_tol_m)
        if plane is not None:
            mesh = _stand_on(front, back, col, plane)
        else:
            n = len(front)
            verts = np.concatenate([front, back])
            faces = [tris, tris[:, ::-1] + n]
            faces.append(np.stack([be[:, 0], be[:, 1], be[:, 1] + n], 1))
            faces.append(np.stack([be[:, 0], be[:, 1] + n, be[:, 0] + n], 1))
            colours = np.concatenate([col, col])
            mesh = trimesh.Trimesh(verts, np.concatenate(faces), process=False,
                                   vertex_colors=np.c_[colours, np.full(len(colours), 255)].astype(np.uint8))
            trimesh.repair.fix_normals(mesh)
        to_origin, _ = trimesh.bounds.oriented_bounds(mesh)
        mesh.apply_transform(to_origin)
        check_mesh(mesh, "depth shape")
        T = np.linalg.inv(to_origin)
        return Shape(self.name, mesh, True, "depth", T)


def _silhouette_widths(mask: np.ndarray, front: np.ndarray, K: np.ndarray) -> tuple[float, float]:
    """(narrow, wide) metric widths of the mask's minimum-area rectangle at the object's median depth."""
    ys, xs = np.nonzero(mask)
    (_, _), (w, h), _ = cv2.minAreaRect(np.stack([xs, ys], 1).astype(np.float32))
    z = float(np.median(front[:, 2]))
    return min(w, h) * z / K[0, 0], max(w, h) * z / K[0, 0]


def _reflected_back(front: np.ndarray, boundary_edges: np.ndarray, cells: np.ndarray, step: int, K: np.ndarray,
                    widths: tuple[float, float], min_thickness: float, max_thickness: float) -> np.ndarray:
    """The hidden side as the front reflected through the object's centre (the rim's centroid, at the rim's
    depth), which completes a box, a cylinder or a bottle seen obliquely where a mirror through the rim
    plane gives a wedge; each front vertex gets, along the view, the reflected surface's depth on its grid
    cell, with a thickness bounded by the silhouette: a flat face seen head-on is not made paper-thin."""
    centre = front.mean(axis=0)
    v = centre / np.linalg.norm(centre)
    along = front @ v
    rim = np.unique(boundary_edges.ravel())
    plane = float(np.median(along[rim])) if len(rim) else float(np.percentile(along, 90))
    plane = max(plane, float(np.percentile(along, 60)))
    c = front[rim].mean(axis=0) if len(rim) else centre
    c = c + (plane - float(c @ v)) * v
    refl = 2 * c - front
    uv = refl @ K.T
    cell = np.rint(uv[:, 1::-1] / uv[:, 2:] / step).astype(np.int64)     # (row, col) on the front's grid
    shape = tuple(cells.max(axis=0) + 1)
    inb = np.all((cell >= 0) & (cell < shape), axis=1)
    total, count = np.zeros(shape, np.float32), np.zeros(shape, np.float32)
    np.add.at(total, (cell[inb, 0], cell[inb, 1]), refl[inb] @ v)
    np.add.at(count, (cell[inb, 0], cell[inb, 1]), 1.0)
    # the mean reflected depth on each cell, a median over its neighbours against stray rim pixels
    far = np.where(count > 0, total / np.maximum(count, 1.0), np.nan)
    back = _nan_median3(far)[cells[:, 0], cells[:, 1]]
    hit = np.isfinite(back)
    if hit.sum() < 0.3 * len(front):   # the reflection misses the silhouette (a very asymmetric view): the mirror
        thick = 2 * np.maximum(plane - along, 0.0)
    else:
        if not hit.all():
            _, j = cKDTree(cells[hit]).query(cells[~hit], k=1)
            back[~hit] = back[hit][j]
        # no deeper than the reflection's bulk: stray pixels behind the front (depth edges) stay inside
        thick = np.maximum(np.minimum(back, np.percentile(back, 98)) - along, 0.0)
    deepest = float(thick.max())
    lo, hi = min_thickness * widths[0], max_thickness * widths[1]
    if deepest > hi:
        thick *= hi / deepest
    extra = max(lo - deepest, 0.0)   # a uniform extrusion where the reflection is thinner than the silhouette allows
    return front + (thick + extra + 1e-3)[:, None] * v


def _nan_median3(a: np.ndarray) -> np.ndarray:
    """3 x 3 median of a grid, ignoring NaN cells (NaN where a cell and all its neighbours are)."""
    p = np.pad(a, 1, constant_values=np.nan)
    h, w = a.shape
    stack = np.stack([p[i:i + h, j:j + w] for i in range(3) for j in range(3)])
    out = np.full(a.shape, np.nan, a.dtype)
    some = np.isfinite(stack).any(axis=0)
    out[some] = np.nanmedian(stack[:, some], axis=0)
    return out


def _out_to_silhouette(pts: np.ndarray, rim: np.ndarray, px: np.ndarray, mask: np.ndarray, K: np.ndarray) -> None:
    """Move the rim vertices (in place) sideways out to the mask's outline: the front was cut from an eroded
    mask on a grid, which would leave the model a few pixels smaller than the object all round."""
    inside = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    g = cv2.GaussianBlur(inside, (0, 0), 2.0)
    gy, gx = np.gradient(g)
    y, x = px[rim, 0], px[rim, 1]
    d = np.stack([-gx[y, x], -gy[y, x]], 1)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    shift = np.maximum(inside[y, x] - 0.5, 0.0)[:, None] * d       # pixels to the outline
    z = pts[rim, 2:3]
    pts[rim, :2] += shift * z / np.array([K[0, 0], K[1, 1]])


def _support_plane(front: np.ndarray, depth: np.ndarray, K: np.ndarray, mask: np.ndarray, tol: float):
    """(n, d) of the plane the object stands on (n points to the object), or None when no plane around
    the mask touches the object's lowest points."""
    ring = cv2.dilate(mask.astype(np.uint8), np.ones((41, 41), np.uint8)) > 0
    ring &= ~(cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0)
    depth = clean_depth(depth)
    ring &= depth > 0
    pts = backproject(depth, K)[ring].astype(np.float64)
    if len(pts) < 200:
        return None
    rng = np.random.default_rng(0)
    if len(pts) > 5000:
        pts = pts[rng.choice(len(pts), 5000, replace=False)]
    plane = fit_plane(pts, rng, tol=0.006)
    if plane is None:
        return None
    n, d = plane
    if n @ front.mean(axis=0) + d < 0:
        n, d = -n, -d
    dist = front @ n + d
    view = front.mean(axis=0) / np.linalg.norm(front.mean(axis=0))
    # the lowest points touch it, nothing is below it, and it is not a wall seen face-on behind the object
    if np.percentile(dist, 2) > tol or np.percentile(dist, 5) < -tol or abs(float(n @ view)) > 0.9:
        return None
    return n, d


def _stand_on(front: np.ndarray, back: np.ndarray, col: np.ndarray, plane) -> trimesh.Trimesh:
    """A closed prior for an object standing on a plane: the hull of its front, its mirrored back clipped
    to the plane, and both dropped onto the plane (the hidden part reaches down to the table)."""
    n, d = plane
    pts = np.concatenate([front, back])
    dist = pts @ n + d
    pts = pts - np.minimum(dist, 0.0)[:, None] * n              # nothing below the table
    foot = pts - (pts @ n + d)[:, None] * n
    hull = trimesh.convex.convex_hull(np.concatenate([pts, foot]))
    _, i = cKDTree(front).query(hull.vertices, k=1)
    hull.visual = trimesh.visual.ColorVisuals(hull, vertex_colors=np.c_[col[i], np.full(len(i), 255)].astype(np.uint8))
    return hull


def parse_shape(spec: str, units: str | None = None) -> ShapeSource:
    """'mesh:PATH' | 'cad:PATH[@UNIT]' | 'depth'; UNIT (or `units`) is m, cm, mm or auto."""
    kind, _, arg = spec.partition(":")
    if kind == "mesh" and arg:
        return MeshShape(arg)
    if kind == "cad" and arg:
        path, at, u = arg.rpartition("@")
        if at and u in UNITS:
            if units and units != u:
                raise SpecError(f"{spec}: unit @{u} disagrees with --units {units}")
            return CadShape(path, u)
        if units and units not in UNITS:
            raise SpecError(f"unknown unit {units!r}: use m, cm, mm or auto")
        return CadShape(arg, units or "auto")
    if kind == "depth":
        return DepthShape()
    raise SpecError(f"unknown shape source {spec!r}: use mesh:PATH, cad:PATH[@m|cm|mm] or depth")
