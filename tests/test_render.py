import numpy as np
import pytest
import trimesh

from tracker.core.geometry import make_T, rotvec_to_mat
from tracker.model.meshes import textured_shape
from tracker.stage.render import HAVE_EMBREE, Renderer


BACKENDS = ["raster"] + (["embree"] if HAVE_EMBREE else [])


@pytest.mark.parametrize("backend", BACKENDS)
def test_sphere_depth_matches_analytic(backend, small_intr):
    r, z0 = 0.05, 0.5
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=r)
    out = Renderer(backend, threads=1).render(mesh, make_T(np.eye(3), [0, 0, z0]), small_intr)
    d = out.depth[0]
    K = small_intr.K
    v, u = np.nonzero(out.mask[0])
    # ray through each pixel hits the sphere at the analytic depth
    x, y = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    a = x ** 2 + y ** 2 + 1
    b = -2 * z0
    c = z0 ** 2 - r ** 2
    disc = np.maximum(b * b - 4 * a * c, 0)
    z = (-b - np.sqrt(disc)) / (2 * a)
    inner = disc > 0.5 * disc.max()  # avoid the silhouette where faceting dominates
    assert np.median(np.abs(d[v, u][inner] - z[inner])) < 2e-4
    assert abs(d[120, 160] - (z0 - r)) < 5e-4
    # silhouette area close to the projected disc
    rad_px = K[0, 0] * r / np.sqrt(z0 ** 2 - r ** 2)
    assert abs(out.mask[0].sum() / (np.pi * rad_px ** 2) - 1) < 0.05
    # normals face the camera and xyz matches depth
    assert out.normals[0][120, 160, 2] < -0.99
    assert np.allclose(out.xyz[0][..., 2], d)


@pytest.mark.parametrize("backend", BACKENDS)
def test_window_equals_crop_of_full_frame(backend, small_intr):
    mesh = textured_shape("box", 2)
    T = make_T(rotvec_to_mat([0.3, 0.5, 0.1]), [0.01, -0.01, 0.45])
    rend = Renderer(backend, threads=1)
    full = rend.render(mesh, T, small_intr)
    win = rend.render(mesh, T, small_intr, window=(100, 60, 120, 100))
    assert win.depth.shape == (1, 100, 120)
    agree = (full.mask[0][60:160, 100:220] == win.mask[0]).mean()
    assert agree > 0.999
    both = full.mask[0][60:160, 100:220] & win.mask[0]
    assert np.abs(full.depth[0][60:160, 100:220][both] - win.depth[0][both]).max() < 1e-5
    assert (np.abs(full.rgb[0][60:160, 100:220][both].astype(int) - win.rgb[0][both]) <= 1).mean() > 0.99


@pytest.mark.parametrize("backend", BACKENDS)
def test_depth_only_equals_full_render(backend, small_intr):
    """Renderer.depth (no normals, points, colours) is the full render's depth, pixel for pixel, and all 0
    for a pose off the image."""
    mesh = textured_shape("box", 2)
    rend = Renderer(backend, threads=1)
    size = (small_intr.width, small_intr.height)
    for T in (make_T(rotvec_to_mat([0.3, 0.5, 0.1]), [0.01, -0.01, 0.45]), make_T(np.eye(3), [0.12, 0.05, 0.3])):
        full = rend.render(mesh, T, small_intr).depth[0]
        d = rend.depth(mesh, T, small_intr.K, size)
        assert d.shape == full.shape and d.dtype == np.float32 and (d > 0).sum() > 500
        assert np.array_equal(d, full)
    assert not rend.depth(mesh, make_T(np.eye(3), [0, 0, -1.0]), small_intr.K, size).any()


def test_backends_agree(small_intr):
    if not HAVE_EMBREE:
        pytest.skip("embreex not installed")
    mesh = textured_shape("bottle", 4)
    Ts = np.stack([make_T(rotvec_to_mat(np.random.default_rng(i).normal(size=3)), [0, 0, 0.5]) for i in range(3)])
    a = Renderer("embree", threads=2).render(mesh, Ts, small_intr)
    b = Renderer("raster", threads=1).render(mesh, Ts, small_intr)
    assert (a.mask == b.mask).mean() > 0.998
    both = a.mask & b.mask
    assert np.median(np.abs(a.depth[both] - b.depth[both])) < 1e-5
    assert (np.abs(a.rgb[both].astype(int) - b.rgb[both]) < 3).mean() > 0.98


def test_texture_and_vertex_colours(small_intr):
    mesh = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile([200, 20, 30, 255], (len(mesh.vertices), 1)))
    out = Renderer(threads=1, shade=False).render(mesh, make_T(np.eye(3), [0, 0, 0.5]), small_intr)
    assert tuple(out.rgb[0][120, 160]) == (200, 20, 30)
    tex = textured_shape("cylinder", 1)
    out = Renderer(threads=1).render(tex, make_T(rotvec_to_mat([1.2, 0, 0]), [0, 0, 0.4]), small_intr)
    vals = out.rgb[0][out.mask[0]]
    assert vals.std(axis=0).max() > 10  # a textured surface is not one flat colour


def test_batch_and_crops_sizes(small_intr):
    mesh = textured_shape("capsule", 0)
    Ts = np.stack([make_T(np.eye(3), [0.0, 0.0, 0.4 + 0.05 * i]) for i in range(5)])
    wins = np.array([[100, 60, 120, 120]] * 5, float)
    out = Renderer(threads=2).render(mesh, Ts, small_intr, window=wins, size=(64, 64))
    assert out.depth.shape == (5, 64, 64) and out.K.shape == (5, 3, 3)
    assert out.mask.any(axis=(1, 2)).all()
    # farther poses project smaller
    areas = out.mask.sum(axis=(1, 2))
    assert all(areas[i] > areas[i + 1] for i in range(4))


def test_offscreen_and_behind_camera(small_intr):
    mesh = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    out = Renderer(threads=1).render(mesh, make_T(np.eye(3), [0, 0, -1.0]), small_intr)
    assert not out.mask.any()
    out = Renderer(threads=1).render(mesh, make_T(np.eye(3), [5.0, 0, 1.0]), small_intr)
    assert not out.mask.any()
