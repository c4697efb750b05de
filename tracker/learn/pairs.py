"""Training pairs for the refiner: rendered crop at a perturbed pose, observed crop at the true pose.

Observed crops get what tracking and registration meet: background planes and distractors, occluders
in front, light and colour changes, and the realistic sensor of tracker/sim/sensor.py (sim: real, the
default; its strengths drawn around the simulator's defaults per pair: stereo shadow, ragged edges,
z^2 noise with a smooth part, exposure / white balance, vignetting, blur, Poisson-Gaussian noise, sRGB),
or the easy simulator's sensor (sim: easy) that the first model was trained on. Perturbations mix small
inter-frame motions with larger coarse-registration errors. Shards are cached as .npz files, named by
the simulator, so training epochs never pay for rendering again.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from devices.frame import Intrinsics
from tracker.stage.crop import crop_windows, make_input
from tracker.core.geometry import make_T, random_rotation
from tracker.model.meshes import HELDOUT_SEED0, SHAPES, apply_texture, procedural_shape, random_texture, training_ycb
from tracker.stage.refiner import target_update
from tracker.stage.render import Renderer, window_K
from tracker.sim.sensor import observe, random_effects, random_gain, to_working
from tracker.sim.synthetic import SIM_VERSION, Layer, camera_rgb, composite, relight, sensor_depth

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PairsConfig:
    """How the refiner's training pairs are made (the train config's `synth:` section; the simulator of
    recordings is tracker/sim/)."""

    S: int = 64
    crop_scale: float = 1.4
    small_rot_deg: float = 10.0
    small_trans_frac: float = 0.06   # of the diameter
    large_rot_deg: float = 35.0
    large_trans_frac: float = 0.25
    p_small: float = 0.5
    p_occluder: float = 0.6
    max_occlusion: float = 0.45
    ycb_fraction: float = 0.5
    pool_size: int = 60
    sim: str = "real"        # real: tracker/sim/sensor.py's sensor model; easy: the SIM_VERSION 3 sensor


def _mesh_pool(rng: np.random.Generator, cfg: PairsConfig):
    from tracker.model.object_model import load_mesh, ycb_mesh_path
    names = training_ycb()
    pool = []
    for k in range(cfg.pool_size):
        if rng.random() < cfg.ycb_fraction and names:
            m = load_mesh(ycb_mesh_path(names[int(rng.integers(len(names)))]), units="m")
            m.vertices -= m.bounds.mean(axis=0)
        else:
            kind = SHAPES[int(rng.integers(len(SHAPES)))]
            m = procedural_shape(kind, np.random.default_rng(int(rng.integers(0, HELDOUT_SEED0))),
                                 float(rng.uniform(0.05, 0.25)))
        pool.append(apply_texture(m, random_texture(rng)))
    return pool


def sample_hypothesis(rng: np.random.Generator, T_gt: np.ndarray, diameter: float, cfg: PairsConfig) -> np.ndarray:
    small = rng.random() < cfg.p_small
    max_r = np.radians(cfg.small_rot_deg if small else cfg.large_rot_deg)
    max_t = (cfg.small_trans_frac if small else cfg.large_trans_frac) * diameter
    dR = random_rotation(rng, max_r)
    d = rng.normal(size=3)
    dt = d / np.linalg.norm(d) * rng.uniform(0, max_t)
    T = T_gt.copy()
    T[:3, :3] = dR @ T_gt[:3, :3]
    T[:3, 3] = T_gt[:3, 3] + dt
    return T


def make_pair(rng: np.random.Generator, mesh, others, renderer: Renderer, cfg: PairsConfig, K: np.ndarray,
              T_gt: np.ndarray | None = None, T_hyp: np.ndarray | None = None, occlusion: bool | None = None):
    """One training pair: (rendered C,S,S, observed C,S,S, rot 3, trans 3) as float32."""
    S = cfg.S
    diam = float(np.linalg.norm(mesh.extents))
    radius = diam / 2
    if T_gt is None:
        z = rng.uniform(0.35, 1.1)
        xy = rng.uniform(-0.2, 0.2, 2) * z
        T_gt = make_T(random_rotation(rng), [xy[0], xy[1], z])
    if T_hyp is None:
        T_hyp = sample_hypothesis(rng, T_gt, diam, cfg)
    win = crop_windows(T_hyp[None], K, diam, cfg.crop_scale)[0]
    Kw = window_K(K, win, (S, S))
    intr_w = Intrinsics(Kw[0, 0], Kw[1, 1], Kw[0, 2], Kw[1, 2], S, S)

    def layer(m, T):
        o = renderer.render(m, T, Kw, image_size=(S, S), shade=False)
        return Layer(o.depth[0], o.rgb[0], o.normals[0], o.mask[0])

    z_obj = T_gt[2, 3]
    layers = [layer(mesh, T_gt)]
    # background: a tilted textured plane behind, sometimes a distractor object beside
    bg = others[int(rng.integers(len(others)))]
    plane_T = make_T(random_rotation(rng, np.radians(50)), T_gt[:3, 3] + [0, 0, rng.uniform(0.05, 0.4)])
    layers.append(layer(_plane(rng), plane_T))
    if rng.random() < 0.5:
        off = rng.normal(size=3) * [1, 1, 0.3]
        off = off / np.linalg.norm(off) * diam * rng.uniform(0.6, 1.2)
        layers.append(layer(bg, make_T(random_rotation(rng), T_gt[:3, 3] + off)))
    if occlusion if occlusion is not None else rng.random() < cfg.p_occluder:
        occ = others[int(rng.integers(len(others)))]
        zo = max(z_obj - rng.uniform(0.03, 0.2), 0.15)
        ang = rng.uniform(0, 2 * np.pi)
        reach = rng.uniform(0.35, 0.9) * diam * zo / z_obj
        c = T_gt[:3, 3] * zo / z_obj + reach * np.array([np.cos(ang), np.sin(ang), 0])
        layers.append(layer(occ, make_T(random_rotation(rng), c)))
    light = rng.normal(size=3)
    light[2] = abs(light[2]) + 0.5
    light = np.append(-light / np.linalg.norm(light), rng.uniform(0.3, 1.0))
    if cfg.sim == "easy":
        lit = [relight(L, light) for L in layers]
        depth, rgb, nrm, who = composite(lit)
        depth = sensor_depth(depth, nrm, intr_w, rng, sigma_k=rng.uniform(0.001, 0.004), sensor_fx=K[0, 0])
        obs_rgb = camera_rgb(rgb, rng.uniform(0.8, 1.2, 3), rng)
    else:
        eff = random_effects(rng)
        lit = [relight(Layer(L.depth, to_working(L.rgb, eff), L.normals, L.mask), light) for L in layers]
        depth, rgb, nrm, who = composite(lit)
        depth, obs_rgb = observe(depth, rgb, nrm, Kw, eff, rng, random_gain(rng, eff), sensor_K=K)
    from tracker.stage.crop import depth_to_xyz
    obs_xyz = depth_to_xyz(depth[None], Kw[None])[0]
    ren = renderer.render(mesh, T_hyp, Kw, image_size=(S, S))
    t_h = T_hyp[None, :3, 3]
    rendered = make_input(ren.rgb, ren.xyz, ren.mask, t_h, radius)[0]
    observed = make_input(obs_rgb[None], obs_xyz[None], (depth > 0)[None], t_h, radius)[0]
    rot, trans = target_update(T_hyp, T_gt, radius)
    return rendered, observed, rot.astype(np.float32), trans.astype(np.float32)


_PLANES: dict = {}


def _plane(rng: np.random.Generator):
    import trimesh
    key = int(rng.integers(8))
    if key not in _PLANES:
        _PLANES[key] = apply_texture(trimesh.creation.box(extents=(2.0, 2.0, 0.01)), random_texture(rng, 256))
    return _PLANES[key]


def make_shard(args: tuple) -> str:
    """Worker: write one shard of n pairs to path; returns the path."""
    path, n, seed, cfg = args
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    rng = np.random.default_rng(seed)
    renderer = Renderer(threads=1)
    pool = _mesh_pool(rng, cfg)
    S = cfg.S
    R = np.zeros((n, 6, S, S), np.float16)
    O = np.zeros((n, 6, S, S), np.float16)
    rot = np.zeros((n, 3), np.float32)
    tr = np.zeros((n, 3), np.float32)
    for i in range(n):
        fx = rng.uniform(500, 700)
        K = np.array([[fx, 0, 319.5], [0, fx, 239.5], [0, 0, 1]])
        mesh = pool[int(rng.integers(len(pool)))]
        r, o, a, b = make_pair(rng, mesh, pool, renderer, cfg, K)
        R[i], O[i], rot[i], tr[i] = r, o, a, b
    tmp = Path(str(path) + ".tmp.npz")
    np.savez(tmp, rendered=R, observed=O, rot=rot, trans=tr)
    os.replace(tmp, path)
    return str(path)


def build_shards(out_dir: str | Path, n_samples: int, shard_size: int, seed: int, cfg: PairsConfig,
                 workers: int | None = None) -> list[Path]:
    """Make (or reuse) shards until n_samples pairs exist under out_dir."""
    if cfg.sim not in ("real", "easy"):
        raise ValueError(f"synth.sim must be real or easy, got {cfg.sim!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n_shards = (n_samples + shard_size - 1) // shard_size
    todo, paths = [], []
    for k in range(n_shards):
        # the easy simulator's shards keep their old names; realistic ones carry the simulator version
        tag = "" if cfg.sim == "easy" else f"_sim{SIM_VERSION}"
        p = out / f"shard_{seed}_{k:05d}_S{cfg.S}{tag}.npz"
        paths.append(p)
        if not p.is_file():
            todo.append((p, shard_size, seed * 100_003 + k, cfg))
    if todo:
        workers = workers or os.cpu_count() or 1
        log.info("rendering %d shards of %d pairs with %d workers", len(todo), shard_size, workers)
        if workers > 1:
            with get_context("spawn").Pool(workers) as pool:
                for done in pool.imap_unordered(make_shard, todo):
                    log.info("shard ready: %s", done)
        else:
            for t in todo:
                make_shard(t)
    return paths
