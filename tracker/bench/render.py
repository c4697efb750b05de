"""Renderer speed: a 128x128 crop, 32 crops in one call, and a 640x480 frame of a 50k-face textured mesh."""
from __future__ import annotations

import time

import numpy as np

from devices.frame import Intrinsics
from tracker.bench.common import emit, latency
from tracker.core.geometry import look_at, make_T


def _mesh(spec: str):
    from tracker.model.meshes import apply_texture, random_texture, textured_ycb
    from tracker.model.object_model import load_mesh
    if spec.startswith("ycb:"):
        m = textured_ycb(spec[4:], seed=0)
    else:
        m = load_mesh(spec)
        if getattr(m.visual, "kind", None) != "texture":
            m = apply_texture(m, random_texture(np.random.default_rng(0)))
    while len(m.faces) < 50_000:
        m = m.subdivide()
    return m


def _time(fn, repeats: int) -> list[float]:
    fn()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1e3)
    return out


def run(args) -> int:
    from tracker.stage.render import Renderer
    mesh = _mesh(args.mesh)
    K = Intrinsics(615.0, 615.0, 319.5, 239.5, 640, 480)
    rng = np.random.default_rng(0)
    poses = []
    for _ in range(32):
        eye = rng.normal(size=3)
        eye = 0.6 * eye / np.linalg.norm(eye)
        R = look_at(eye, np.zeros(3))
        poses.append(make_T(R, -R @ eye))
    poses = np.stack(poses)
    diam = float(np.linalg.norm(mesh.extents))
    f = K.fx
    side = 1.0 * diam * f / 0.6  # the refiner crop: one diameter at the object distance
    win = (K.cx - side / 2, K.cy - side / 2, side, side)
    one = Renderer(args.backend, threads=1)
    two = Renderer(args.backend, threads=2)
    res = {
        "crop128": {"latency_ms": latency(_time(lambda: one.render(mesh, poses[0], K, window=win, size=(128, 128)),
                                                args.repeats)), "threads": 1},
        "batch32_crop128": {"latency_ms": latency(_time(lambda: two.render(
            mesh, poses, K, window=win, size=(128, 128)), max(5, args.repeats // 5))), "threads": 2},
        "full640x480": {"latency_ms": latency(_time(lambda: one.render(mesh, poses[0], K), max(5, args.repeats // 3))),
                        "threads": 1},
    }
    hit = one.render(mesh, poses[0], K, window=win, size=(128, 128)).mask.mean()
    cfg = {"mesh": args.mesh, "faces": int(len(mesh.faces)), "textured": True, "backend": one.backend,
           "crop_fill_fraction": float(hit), "outputs": ["depth", "xyz", "normals", "mask", "rgb"]}
    emit("render", cfg, res, args.json_path)
    one.close()
    two.close()
    return 0
