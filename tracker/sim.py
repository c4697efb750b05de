"""Synthetic RGB-D sequences with ground truth, written as native recordings.

A static camera watches a textured object move along a trajectory above a textured table, with hand- or
gripper-like occluders, an optional full occlusion, partial exits from view, changing light and colour,
and depth noise in the style of a stereo / structured-light sensor: sigma growing with z^2, holes at
depth edges and on grazing surfaces, disparity quantisation. The demo, tests, benchmarks and training use
it; `synthetic:SPEC` source specs resolve here into a cached recording that devices/replay.py reads.

SPEC is comma-separated key=value pairs, e.g.
    object=ycb:006_mustard_bottle,frames=300,profile=mixed,seed=3
object: ycb:NAME | shape:KIND[:SEED] | a mesh path.  profile: smooth | fast | exit | occlusion | mixed.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import trimesh

from devices.frame import Frame, Intrinsics
from devices.recorder import Recorder
from tracker.geometry import make_T, rotvec_to_mat
from tracker.render import Renderer

log = logging.getLogger(__name__)

SIM_VERSION = 3
PROFILES = ("smooth", "fast", "exit", "occlusion", "mixed", "static", "turn")


@dataclass(frozen=True)
class SimSpec:
    """Everything that determines a synthetic sequence; its hash names the cached recording."""

    object: str = "shape:bottle:7"
    frames: int = 120
    fps: float = 30.0
    width: int = 640
    height: int = 480
    fx: float = 600.0
    profile: str = "smooth"
    occluders: int = 1          # hand/gripper passes over the sequence
    full_occlusion: int = 0     # length in frames of one full occlusion (0 = none)
    noise: bool = True
    lighting: bool = True
    distance: float = 0.6       # mean object distance, m
    seed: int = 0

    @classmethod
    def parse(cls, text: str) -> "SimSpec":
        if not text or text == "demo":
            return cls(object="shape:blob:5", profile="mixed", frames=150, occluders=1, full_occlusion=20)
        kw: dict = {}
        types = {f.name: f.type for f in fields(cls)}
        for part in text.split(","):
            if not part.strip():
                continue
            key, eq, val = part.partition("=")
            key = key.strip()
            if not eq or key not in types:
                raise ValueError(f"synthetic spec: bad item {part!r}; keys are {', '.join(types)}")
            t = types[key]
            kw[key] = (val.lower() in ("1", "true", "yes")) if t in ("bool", bool) else \
                int(val) if t in ("int", int) else float(val) if t in ("float", float) else val
        spec = cls(**kw)
        if spec.profile not in PROFILES:
            raise ValueError(f"synthetic spec: unknown profile {spec.profile!r}; use one of {PROFILES}")
        if spec.frames < 1:
            raise ValueError("synthetic spec: frames must be at least 1")
        return spec

    def key(self) -> str:
        blob = json.dumps({"v": SIM_VERSION, **asdict(self)}, sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:12]

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.fx, self.fx, (self.width - 1) / 2, (self.height - 1) / 2, self.width, self.height)


def object_mesh(spec: str) -> tuple[str, trimesh.Trimesh]:
    """(name, textured metric mesh centred at its box centre) for ycb:NAME, shape:KIND[:SEED] or a path."""
    from tracker.meshes import apply_texture, random_texture, textured_shape, textured_ycb
    from tracker.object_model import load_mesh
    if spec.startswith("ycb:"):
        name = spec[4:]
        return name, textured_ycb(name, seed=int(hashlib.sha1(name.encode()).hexdigest()[:6], 16))
    if spec.startswith("shape:"):
        parts = spec.split(":")
        kind, seed = parts[1], int(parts[2]) if len(parts) > 2 else 0
        return f"{kind}_{seed}", textured_shape(kind, seed)
    m = load_mesh(spec)
    if getattr(m.visual, "kind", None) is None:
        m = apply_texture(m, random_texture(np.random.default_rng(0)))
    m.vertices -= m.bounds.mean(axis=0)
    return Path(spec).stem, m


# ------------------------------------------------------------------------------ trajectories

def trajectory(spec: SimSpec, rng: np.random.Generator, diameter: float) -> np.ndarray:
    """N x 4 x 4 object poses in the camera frame for the spec's motion profile."""
    n, dt = spec.frames, 1.0 / spec.fps
    intr = spec.intrinsics
    z0 = spec.distance
    half_w = (intr.width / 2) / intr.fx * z0  # half view width at z0, m
    half_h = (intr.height / 2) / intr.fy * z0
    t = np.arange(n) * dt
    if spec.profile == "mixed":
        seg = np.array_split(np.arange(n), 4)
        prof = np.empty(n, dtype=object)
        for s, name in zip(seg, ("smooth", "fast", "smooth", "exit")):
            prof[s] = name
    else:
        prof = np.full(n, spec.profile, dtype=object)
    lin_speed = {"static": 0.0, "smooth": 0.12, "fast": 0.5, "exit": 0.2, "occlusion": 0.12, "turn": 0.08}
    ang_speed = {"static": 0.0, "smooth": np.radians(40), "fast": np.radians(180), "exit": np.radians(45),
                 "occlusion": np.radians(40), "turn": np.radians(45)}
    pos = np.zeros((n, 3))
    p = np.array([0.0, 0.0, z0])
    R = rotvec_to_mat(rng.normal(size=3) * 2.0)
    Rs = np.zeros((n, 3, 3))
    phase = rng.uniform(0, 2 * np.pi, (3, 3))
    freq = rng.uniform(0.15, 0.5, (3, 3))
    wphase = rng.uniform(0, 2 * np.pi, (3, 3))
    wfreq = rng.uniform(0.1, 0.4, (3, 3))
    exit_dir = rng.choice([-1.0, 1.0])
    margin = 0.5 * diameter
    for i in range(n):
        name = prof[i]
        # velocity: a smooth random field scaled to the profile's speed, plus a spring back to centre
        v_dir = np.array([np.sum(np.sin(2 * np.pi * freq[k] * t[i] + phase[k])) for k in range(3)]) / 3.0
        v = lin_speed[name] * v_dir * np.array([1.0, 1.0, 0.5])
        target = np.array([0.0, 0.0, z0])
        if name == "exit":
            target = np.array([exit_dir * (half_w + 0.1 * diameter), 0.0, z0])
        v += 1.5 * (target - p) * (0.3 if name != "exit" else 1.0)
        speed = np.linalg.norm(v)
        cap = max(lin_speed[name], 0.05)
        if speed > cap:
            v *= cap / speed
        p = p + v * dt
        if name != "exit":  # keep the object in view except where the profile asks it to leave
            p[0] = np.clip(p[0], -half_w + margin, half_w - margin)
            p[1] = np.clip(p[1], -half_h + margin, half_h - margin)
        p[2] = np.clip(p[2], z0 - 0.15, z0 + 0.2)
        w_dir = np.array([np.sum(np.sin(2 * np.pi * wfreq[k] * t[i] + wphase[k])) for k in range(3)])
        w_dir /= max(np.linalg.norm(w_dir), 1e-6)
        if name == "turn":  # a turntable: about the image's vertical axis, with a little wobble
            w_dir = np.array([0.0, -1.0, 0.0]) + 0.15 * w_dir
        R = rotvec_to_mat(w_dir * ang_speed[name] * dt) @ R
        pos[i], Rs[i] = p, R
    return np.stack([make_T(Rs[i], pos[i]) for i in range(n)])


# ------------------------------------------------------------------------------ scene pieces

def hand_mesh(rng: np.random.Generator) -> trimesh.Trimesh:
    """A hand-like occluder: palm and four fingers plus a thumb, skin-coloured."""
    parts = [trimesh.creation.box(extents=(0.085, 0.09, 0.025))]
    for k in range(4):
        f = trimesh.creation.capsule(height=0.06, radius=0.009, count=[8, 8])
        f.apply_transform(make_T(rotvec_to_mat([np.pi / 2, 0, 0]), [-0.03 + 0.02 * k, -0.085, 0.0]))
        parts.append(f)
    th = trimesh.creation.capsule(height=0.045, radius=0.01, count=[8, 8])
    th.apply_transform(make_T(rotvec_to_mat([0, np.pi / 2.5, 0]), [0.06, -0.01, 0.0]))
    parts.append(th)
    m = trimesh.util.concatenate(parts)
    skin = np.array([rng.uniform(150, 230), rng.uniform(100, 170), rng.uniform(80, 140), 255])
    m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=np.tile(skin, (len(m.vertices), 1)).astype(np.uint8))
    return m


def gripper_mesh(rng: np.random.Generator) -> trimesh.Trimesh:
    """A parallel-jaw gripper: a base block and two fingers, dark grey."""
    base = trimesh.creation.box(extents=(0.11, 0.04, 0.05))
    f1 = trimesh.creation.box(extents=(0.015, 0.08, 0.02))
    f1.apply_translation([-0.04, -0.06, 0])
    f2 = f1.copy()
    f2.apply_translation([0.08, 0, 0])
    m = trimesh.util.concatenate([base, f1, f2])
    g = rng.uniform(40, 110)
    m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=np.tile([g, g, g * 1.05, 255], (len(m.vertices), 1))
                                           .astype(np.uint8))
    return m


def board_mesh(rng: np.random.Generator, size: float) -> trimesh.Trimesh:
    from tracker.meshes import apply_texture, random_texture
    m = trimesh.creation.box(extents=(size, size, 0.01))
    return apply_texture(m, random_texture(rng))


def table_mesh(rng: np.random.Generator) -> trimesh.Trimesh:
    from tracker.meshes import apply_texture, random_texture
    m = trimesh.creation.box(extents=(3.0, 3.0, 0.01))
    m = apply_texture(m, random_texture(rng, 512))
    return m


@dataclass(frozen=True)
class Layer:
    depth: np.ndarray
    rgb: np.ndarray      # float32 lit colour
    normals: np.ndarray
    mask: np.ndarray


def render_layer(renderer: Renderer, mesh, T: np.ndarray, intr: Intrinsics, light: np.ndarray) -> Layer:
    out = renderer.render(mesh, T, intr, shade=False)
    return relight(Layer(out.depth[0], out.rgb[0], out.normals[0], out.mask[0]), light)


def relight(albedo: Layer, light: np.ndarray) -> Layer:
    """Lambert shading with ambient: light = (direction the light travels, 3) + intensity."""
    diffuse = np.clip(-(albedo.normals @ light[:3].astype(np.float32)), 0, 1)
    lit = albedo.rgb.astype(np.float32) * (0.55 + np.float32(light[3]) * diffuse)[..., None]
    return Layer(albedo.depth, lit, albedo.normals, albedo.mask)


def composite(layers: list[Layer]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Z-order the layers: (depth, rgb float, normals, index of the visible layer or -1)."""
    stack = np.stack([np.where(L.mask, L.depth, np.inf) for L in layers])
    who = np.argmin(stack, axis=0).astype(np.int32)
    depth = np.take_along_axis(stack, who[None], 0)[0]
    hit = np.isfinite(depth)
    who[~hit] = -1
    sel = np.where(hit, who, 0)
    rgb = np.choose(sel[..., None], [L.rgb for L in layers]) if len(layers) < 32 else None
    nrm = np.choose(sel[..., None], [L.normals for L in layers])
    rgb = np.where(hit[..., None], rgb, 0).astype(np.float32)
    depth = np.where(hit, depth, 0).astype(np.float32)
    return depth, rgb, nrm, who


def sensor_depth(depth: np.ndarray, normals: np.ndarray, intr: Intrinsics, rng: np.random.Generator,
                 sigma_k: float = 0.0025, baseline: float = 0.075, subpixel: float = 0.125,
                 sensor_fx: float | None = None) -> np.ndarray:
    """Stereo-like depth: N(0, (k z^2)^2) noise, edge and grazing holes, speckle, disparity quantisation.

    sensor_fx is the real camera's focal length when `depth` is a resampled crop (quantisation is in
    the sensor's disparity pixels, not the crop's)."""
    fq = sensor_fx or intr.fx
    import cv2
    z = depth.copy()
    valid = z > 0
    z[valid] += rng.normal(size=valid.sum()).astype(np.float32) * sigma_k * z[valid] ** 2
    disp = np.zeros_like(z)
    disp[valid] = fq * baseline / z[valid]
    disp = np.round(disp / subpixel) * subpixel
    z = np.where(disp > 0, fq * baseline / np.maximum(disp, 1e-6), 0).astype(np.float32)
    # holes where depth jumps (occlusion shadows in stereo) and where surfaces are seen edge-on
    dz = np.maximum(np.abs(cv2.Sobel(depth, cv2.CV_32F, 1, 0, ksize=3)), np.abs(cv2.Sobel(depth, cv2.CV_32F, 0, 1, ksize=3)))
    edges = cv2.dilate((dz > 0.04).astype(np.uint8), np.ones((3, 3), np.uint8), iterations=int(rng.integers(1, 3))) > 0
    cosang = np.abs(np.einsum("hwc,hwc->hw", normals, _unit_rays(intr)))
    grazing = valid & (cosang < 0.2) & (rng.random(depth.shape) < 0.8)
    speckle = rng.random(depth.shape) < 0.01
    z[edges & (rng.random(depth.shape) < 0.7) | grazing | speckle | ~valid] = 0
    return z


_RAYS: dict = {}


def _unit_rays(intr: Intrinsics) -> np.ndarray:
    if intr not in _RAYS:
        u, v = np.meshgrid((np.arange(intr.width) - intr.cx) / intr.fx, (np.arange(intr.height) - intr.cy) / intr.fy)
        ray = np.dstack([u, v, np.ones_like(u)]).astype(np.float32)
        _RAYS[intr] = ray / np.linalg.norm(ray, axis=2, keepdims=True)
    return _RAYS[intr]


def camera_rgb(rgb: np.ndarray, gain: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    import cv2
    img = rgb * gain[None, None, :]
    img = cv2.GaussianBlur(img, (3, 3), 0.6)
    img = img + rng.normal(0, 3.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------ generation

def generate(spec: SimSpec, out_dir: str | Path, renderer: Renderer | None = None, overwrite: bool = True) -> Path:
    """Render the sequence described by `spec` into a native recording at out_dir."""
    rng = np.random.default_rng(spec.seed)
    renderer = renderer or Renderer()
    intr = spec.intrinsics
    name, mesh = object_mesh(spec.object)
    diameter = float(np.linalg.norm(mesh.extents))
    poses = trajectory(spec, rng, diameter)
    n = spec.frames
    # table: tilted plane behind the object
    table = table_mesh(rng)
    T_table = make_T(rotvec_to_mat([np.radians(rng.uniform(-25, -10)), 0, 0]), [0, 0.05, spec.distance + 0.25])
    t_out = renderer.render(table, T_table, intr, shade=False)  # static: rendered once, relit per frame
    table_albedo = Layer(t_out.depth[0], t_out.rgb[0], t_out.normals[0], t_out.mask[0])
    light0 = rng.normal(size=3)
    light0[2] = abs(light0[2]) + 1.0
    occ_events = _occluder_events(spec, rng, n)
    tmp = Path(str(out_dir) + ".part")
    if tmp.exists():
        import shutil
        shutil.rmtree(tmp)
    with Recorder(tmp, intr, {"kind": "synthetic", "spec": asdict(spec), "object": name, "sim_version": SIM_VERSION},
                  overwrite=True) as rec:
        for i in range(n):
            tt = i / spec.fps
            if spec.lighting:
                ang = 0.6 * np.sin(2 * np.pi * tt / 7.0)
                ldir = rotvec_to_mat([0, ang, 0.3 * np.cos(2 * np.pi * tt / 11.0)]) @ light0
                inten = 0.75 + 0.35 * np.sin(2 * np.pi * tt / 5.0 + 1.0)
                gain = 1.0 + 0.12 * np.sin(2 * np.pi * tt / np.array([6.0, 8.0, 9.5]) + np.array([0, 1, 2]))
            else:
                ldir, inten, gain = light0, 0.8, np.ones(3)
            ldir = -ldir / np.linalg.norm(ldir)
            light = np.append(ldir, inten)
            layers = [render_layer(renderer, mesh, poses[i], intr, light), relight(table_albedo, light)]
            for occ in occ_events:
                T_occ = occ.pose(i, poses[i], diameter)
                if T_occ is not None:
                    layers.append(render_layer(renderer, occ.mesh, T_occ, intr, light))
            depth, rgb, nrm, who = composite(layers)
            if spec.noise:
                depth = sensor_depth(depth, nrm, intr, rng)
            visible = who == 0
            img = camera_rgb(rgb, gain, rng) if spec.noise else np.clip(rgb * gain, 0, 255).astype(np.uint8)
            rec.write(Frame(rgb=img, depth=depth.astype(np.float32), intrinsics=intr,
                            stamp_ns=int(round(i * 1e9 / spec.fps)), index=i, mask=visible, gt={name: poses[i]}))
    meta = json.loads((tmp / "meta.json").read_text())
    meta["objects"] = {name: {"mesh": spec.object, "diameter_m": diameter, "extents_m": list(mesh.extents)}}
    meta["full_occlusion"] = [[e.start, e.stop] for e in occ_events if e.full]
    (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
    mesh.export(str(tmp / "object.glb"))
    out = Path(out_dir)
    if out.exists():
        import shutil
        shutil.rmtree(out)
    os.replace(tmp, out)
    return out


@dataclass(frozen=True)
class _Occluder:
    mesh: trimesh.Trimesh
    start: int
    stop: int
    full: bool
    side: float
    depth_gap: float
    cover: float

    def pose(self, i: int, T_obj: np.ndarray, diameter: float) -> np.ndarray | None:
        if not (self.start <= i < self.stop):
            return None
        u = (i - self.start) / max(self.stop - self.start - 1, 1)
        c = T_obj[:3, 3]
        z = max(c[2] - self.depth_gap, 0.15)
        if self.full:  # slides in fast, holds, slides out
            ramp = min(1.0, 4 * u, 4 * (1 - u))
            x = c[0] * z / c[2] + self.side * (1 - ramp) * 0.6
            return make_T(np.eye(3), [x, c[1] * z / c[2], z])
        # approaches to cover part of the object, then withdraws
        reach = np.sin(np.pi * u)
        x = c[0] * z / c[2] + self.side * (0.9 - self.cover * reach) * diameter
        R = rotvec_to_mat([0.0, 0.0, np.pi / 2 * np.sign(self.side)])
        return make_T(R, [x, c[1] * z / c[2], z])


def _occluder_events(spec: SimSpec, rng: np.random.Generator, n: int) -> list[_Occluder]:
    events = []
    for k in range(spec.occluders):
        length = int(min(n, max(20, n // (2 * max(spec.occluders, 1)))))
        start = int(rng.integers(0, max(n - length, 1)))
        mesh = hand_mesh(rng) if rng.random() < 0.6 else gripper_mesh(rng)
        events.append(_Occluder(mesh, start, start + length, False, float(rng.choice([-1, 1])),
                                float(rng.uniform(0.08, 0.15)), float(rng.uniform(0.5, 1.0))))
    if spec.full_occlusion > 0 and n > spec.full_occlusion + 10:
        start = int(n * 0.55)
        events.append(_Occluder(board_mesh(rng, 0.45), start, min(n, start + spec.full_occlusion), True,
                                float(rng.choice([-1, 1])), 0.12, 1.0))
    return events


# ------------------------------------------------------------------------------ cache / resolver

def cache_dir() -> Path:
    return Path(os.environ.get("ANY6D_CACHE", Path.home() / ".cache" / "any6d")) / "synthetic"


def resolve(text: str, root: str | Path | None = None) -> Path:
    """The recording for a synthetic spec: generated on first use, reused afterwards."""
    spec = SimSpec.parse(text)
    out = Path(root or cache_dir()) / f"{spec.profile}-{spec.key()}"
    meta = out / "meta.json"
    if meta.is_file() and json.loads(meta.read_text()).get("complete"):
        return out
    log.info("generating synthetic recording %s (%d frames) -> %s", text or "demo", spec.frames, out)
    return generate(spec, out)


def open_source(spec: str, **options):
    """devices.open_source with the synthetic resolver injected."""
    from devices import open_source as _open
    return _open(spec, resolvers={"synthetic": resolve}, **options)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", help="synthetic SPEC, e.g. object=ycb:006_mustard_bottle,frames=300,profile=mixed")
    p.add_argument("--out", required=True, help="recording directory to write")


def run(args) -> int:
    out = generate(SimSpec.parse(args.spec), args.out)
    print(out)
    return 0
