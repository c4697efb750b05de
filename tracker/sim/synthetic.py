"""Synthetic RGB-D sequences with ground truth, written as native recordings.

A static camera watches a textured object move along a trajectory over a textured table with clutter and a
back wall, with hand or gripper occluders, a hand that covers the object completely for a while, a gripper
sweeping across, partial exits from view, changing light, exposure and white balance, and the sensor model
of tracker/sim/sensor.py (stereo shadow, ragged edges, z^2 noise, blur, Poisson-Gaussian noise, sRGB). The
demo, tests, benchmarks and training use it; `synthetic:SPEC` source specs resolve here into a cached
recording that devices/replay.py reads.

SPEC is comma-separated key=value pairs, e.g.
    object=ycb:006_mustard_bottle,frames=300,profile=mixed,seed=3
object: ycb:NAME | shape:KIND[:SEED] | sym:can|box|carton[:SEED] (shapes symmetric under 180-degree turns,
asymmetric texture) | a mesh path.  profile: smooth | fast | exit | occlusion | mixed.

difficulty: real (default) | easy. `easy` is the simulator of SIM_VERSION 3 and reproduces its recordings
exactly. `real` adds a realistic sensor (tracker/sim/sensor.py) and scene; each effect can be set or switched off
from the spec (0 = off): shadow, jitter, axial, smooth, holes, exposure, wb, vignette, blur, photons, srgb
(sensor), scene, clutter, hand, gripper (scene). Every strength is written into meta.json ("effects").
"""
from __future__ import annotations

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
from tracker.core.config import SpecError
from tracker.core.geometry import make_T, rotvec_to_mat
from tracker.stage.render import Renderer

log = logging.getLogger(__name__)

SIM_VERSION = 4
PROFILES = ("smooth", "fast", "exit", "occlusion", "mixed", "static", "turn")
DIFFICULTIES = ("real", "easy")
SENSOR_KEYS = ("shadow", "jitter", "axial", "smooth", "holes", "exposure", "wb", "vignette", "blur", "photons", "srgb")
SCENE_KEYS = ("scene", "clutter", "hand", "gripper")
EFFECT_KEYS = SENSOR_KEYS + SCENE_KEYS
# the realistic defaults (tracker/sim/sensor.py says what each one does)
REAL_DEFAULTS = {"shadow": 0.06, "jitter": 0.5, "axial": 0.004, "smooth": 0.5, "holes": 0.01, "exposure": 0.2,
                 "wb": 0.05, "vignette": 0.3, "blur": 0.8, "photons": 600.0, "srgb": 1.0,
                 "scene": 1.0, "clutter": 3, "hand": 45, "gripper": 1}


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
    # realistic sensor and scene (difficulty=real, the default); None = the difficulty's strength, 0 = off.
    # difficulty=easy is the simulator before these existed and reproduces its recordings exactly.
    difficulty: str = "real"
    shadow: float | None = None    # m, baseline of the projector / second camera
    jitter: float | None = None    # px, lateral jitter of depth edges
    axial: float | None = None     # 1/m, axial noise sigma = axial * z^2
    smooth: float | None = None    # fraction of the axial noise that is spatially smooth
    holes: float | None = None     # speckle fraction (also grazing holes)
    exposure: float | None = None  # +- exposure drift
    wb: float | None = None        # +- white-balance drift
    vignette: float | None = None  # corner fall-off
    blur: float | None = None      # px, optical blur sigma
    photons: float | None = None   # electrons at white (Poisson-Gaussian noise); 0 = no noise
    srgb: float | None = None      # 1: render linear, encode sRGB
    scene: float | None = None     # 1: table under the object, background structure
    clutter: int | None = None     # textured clutter objects on the table
    hand: int | None = None        # frames a hand covers the object completely (the full occlusion)
    gripper: int | None = None     # gripper sweeps across the view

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
                raise SpecError(f"synthetic spec: bad item {part!r}; keys are {', '.join(types)}")
            t = str(types[key]).replace(" | None", "")
            try:
                kw[key] = (val.lower() in ("1", "true", "yes")) if t == "bool" else \
                    int(float(val)) if t == "int" else float(val) if t == "float" else val
            except ValueError:
                raise SpecError(f"synthetic spec: {key} needs a number, got {val!r}") from None
        spec = cls(**kw)
        if spec.profile not in PROFILES:
            raise SpecError(f"synthetic spec: unknown profile {spec.profile!r}; use one of {PROFILES}")
        if spec.difficulty not in DIFFICULTIES:
            raise SpecError(f"synthetic spec: unknown difficulty {spec.difficulty!r}; use one of {DIFFICULTIES}")
        if spec.difficulty == "easy" and any(getattr(spec, k) is not None for k in EFFECT_KEYS):
            raise SpecError("synthetic spec: sensor/scene effects need difficulty=real")
        if spec.frames < 1:
            raise SpecError("synthetic spec: frames must be at least 1")
        return spec

    def key(self) -> str:
        blob = json.dumps({"v": SIM_VERSION, **asdict(self)}, sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:12]

    def effects(self) -> dict:
        """Every effect's strength for this spec (all 0 for difficulty=easy), as written into meta.json."""
        if self.difficulty == "easy":
            return {k: 0 for k in EFFECT_KEYS}
        out = {}
        for k in EFFECT_KEYS:
            v = getattr(self, k)
            out[k] = REAL_DEFAULTS[k] if v is None else v
        if not self.noise:  # noise=0 switches the whole sensor model off, as in easy
            out.update({k: 0 for k in SENSOR_KEYS if k != "srgb"})
        if not self.lighting:
            out.update(exposure=0, wb=0)
        return out

    def sensor(self):
        from tracker.sim.sensor import SensorEffects
        e = self.effects()
        # disparity quantisation belongs to the axial (stereo matching) noise
        return SensorEffects(quant=0.125 if e["axial"] else 0.0, **{k: float(e[k]) for k in SENSOR_KEYS})

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.fx, self.fx, (self.width - 1) / 2, (self.height - 1) / 2, self.width, self.height)


def object_mesh(spec: str) -> tuple[str, trimesh.Trimesh]:
    """(name, textured metric mesh centred at its box centre) for ycb:NAME, shape:KIND[:SEED] or a path."""
    from tracker.model.meshes import apply_texture, random_texture, textured_shape, textured_ycb
    from tracker.model.object_model import load_mesh
    if spec.startswith("ycb:"):
        name = spec[4:]
        return name, textured_ycb(name, seed=int(hashlib.sha1(name.encode()).hexdigest()[:6], 16))
    if spec.startswith("shape:"):
        parts = spec.split(":")
        kind, seed = parts[1], int(parts[2]) if len(parts) > 2 else 0
        return f"{kind}_{seed}", textured_shape(kind, seed)
    if spec.startswith("sym:"):  # 180-degree-symmetric shape, asymmetric texture: can | box | carton
        from tracker.model.meshes import textured_symmetric
        parts = spec.split(":")
        kind, seed = parts[1], int(parts[2]) if len(parts) > 2 else 0
        return f"sym_{kind}_{seed}", textured_symmetric(kind, seed)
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
    from tracker.model.meshes import apply_texture, random_texture
    m = trimesh.creation.box(extents=(size, size, 0.01))
    return apply_texture(m, random_texture(rng))


def table_mesh(rng: np.random.Generator) -> trimesh.Trimesh:
    from tracker.model.meshes import apply_texture, random_texture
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

def _light_at(spec, tt: float, light0: np.ndarray) -> np.ndarray:
    """The light at time tt (s), as the renderer takes it: unit direction towards the light, then intensity;
    a slow swing when the spec asks for changing light."""
    if not spec.lighting:
        ldir, inten = light0, 0.8
    else:
        ang = 0.6 * np.sin(2 * np.pi * tt / 7.0)
        ldir = rotvec_to_mat([0, ang, 0.3 * np.cos(2 * np.pi * tt / 11.0)]) @ light0
        inten = 0.75 + 0.35 * np.sin(2 * np.pi * tt / 5.0 + 1.0)
    return np.append(-ldir / np.linalg.norm(ldir), inten)


def _part_recorder(out_dir, intr, spec, name: str) -> tuple[Path, Recorder]:
    """A Recorder on the recording's temporary sibling (OUT.part-PID, so that two processes making the same
    recording do not write into one folder), emptied first: renamed into place when complete."""
    tmp = Path(f"{out_dir}.part-{os.getpid()}")
    if tmp.exists():
        import shutil
        shutil.rmtree(tmp)
    info = {"kind": "synthetic", "spec": asdict(spec), "object": name, "sim_version": SIM_VERSION}
    return tmp, Recorder(tmp, intr, info, overwrite=True)


def generate(spec: SimSpec, out_dir: str | Path, renderer: Renderer | None = None, overwrite: bool = True) -> Path:
    """Render the sequence described by `spec` into a native recording at out_dir."""
    if spec.difficulty == "easy":
        return _generate_easy(spec, out_dir, renderer)
    return _generate_real(spec, out_dir, renderer)


def _generate_easy(spec: SimSpec, out_dir: str | Path, renderer: Renderer | None = None) -> Path:
    """The simulator of SIM_VERSION 3, unchanged, so that its figures reproduce."""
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
    tmp, rec = _part_recorder(out_dir, intr, spec, name)
    with rec:
        for i in range(n):
            tt = i / spec.fps
            light = _light_at(spec, tt, light0)
            gain = 1.0 + 0.12 * np.sin(2 * np.pi * tt / np.array([6.0, 8.0, 9.5]) + np.array([0, 1, 2])) \
                if spec.lighting else np.ones(3)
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
    meta["difficulty"] = "easy"
    meta["effects"] = spec.effects()
    return _finish(tmp, meta, mesh, out_dir)


def _finish(tmp: Path, meta: dict, mesh, out_dir) -> Path:
    (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
    mesh.export(str(tmp / "object.glb"))
    return place_recording(tmp, meta, out_dir)


def place_recording(tmp: Path, meta: dict, out_dir) -> Path:
    """Rename a finished part folder into place at out_dir."""
    import shutil
    out = Path(out_dir)
    if _same_recording(out, meta):   # another process made this very recording meanwhile: keep it, it may be read
        shutil.rmtree(tmp, ignore_errors=True)
        return out
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    return out


def _same_recording(out: Path, meta: dict) -> bool:
    try:
        old = json.loads((out / "meta.json").read_text())
    except (OSError, ValueError):
        return False
    return bool(old.get("complete")) and old.get("device") == meta.get("device")


# ------------------------------------------------------------------------------ the realistic scene

def _rest_pose(mesh, up: np.ndarray, level: float, q: np.ndarray, yaw: float) -> np.ndarray:
    """Pose that stands `mesh` (its local z up) on the plane up.x = level, under or over the point q."""
    pitch_R = _plane_R(up)
    R = pitch_R @ rotvec_to_mat([0.0, 0.0, yaw])
    lowest = float((np.asarray(mesh.vertices) @ R.T @ up).min())
    t = q + up * (level - float(up @ q) - lowest)
    return make_T(R, t)


def _plane_R(up: np.ndarray) -> np.ndarray:
    """Rotation about the camera x axis that turns local z into `up` (up has no x component)."""
    return rotvec_to_mat([np.arctan2(-up[1], up[2]), 0.0, 0.0])


def _textured(m: trimesh.Trimesh, rng: np.random.Generator, size: int = 256) -> trimesh.Trimesh:
    from tracker.model.meshes import apply_texture, random_texture
    return apply_texture(m, random_texture(rng, size))


@dataclass(frozen=True)
class _Backdrop:
    layer: Layer | None       # albedo in the sensor's working space
    up: np.ndarray
    level: float
    info: dict


def _backdrop(spec: SimSpec, rng: np.random.Generator, renderer: Renderer, poses: np.ndarray, radius: float,
              eff) -> _Backdrop:
    """Table under the object's path, textured clutter on it and a back wall with boxes: static, rendered once."""
    from tracker.model.meshes import procedural_shape, SHAPES
    from tracker.sim.sensor import to_working
    intr = spec.intrinsics
    pitch = np.radians(rng.uniform(25, 45))
    up = np.array([0.0, -np.cos(pitch), -np.sin(pitch)])
    level = float((poses[:, :3, 3] @ up).min()) - radius - float(rng.uniform(0.0, 0.04))
    fwd = np.array([0.0, -np.sin(pitch), np.cos(pitch)])   # horizontal, away from the camera
    items = []
    table = _textured(trimesh.creation.box(extents=(2.5, 2.5, 0.02)), rng, 1024)
    centre = poses[:, :3, 3].mean(axis=0)
    items.append((table, _rest_pose(table, up, level + 0.02, centre + fwd * 0.5, 0.0)))
    wall_d = float(rng.uniform(1.4, 2.2))
    wall = _textured(trimesh.creation.box(extents=(4.0, 3.0, 0.02)), rng, 512)
    items.append((wall, make_T(_plane_R(-fwd), fwd * wall_d + up * (level + 1.0))))
    for _ in range(int(rng.integers(2, 5))):  # structure at the back: boxes standing by the wall
        b = _textured(trimesh.creation.box(extents=rng.uniform([0.15, 0.15, 0.15], [0.5, 0.4, 0.6])), rng)
        q = fwd * (wall_d - rng.uniform(0.25, 0.6)) + np.array([rng.uniform(-0.8, 0.8), 0, 0])
        items.append((b, _rest_pose(b, up, level, q, float(rng.uniform(0, np.pi)))))
    placed = 0
    for _ in range(40 * max(spec.effects()["clutter"], 0)):  # clutter beside the path, never through it
        if placed >= spec.effects()["clutter"]:
            break
        kind = SHAPES[int(rng.integers(len(SHAPES)))]
        m = _textured(procedural_shape(kind, np.random.default_rng(int(rng.integers(1 << 30))),
                                       float(rng.uniform(0.05, 0.14))), rng)
        q = centre + np.array([rng.choice([-1, 1]) * rng.uniform(0.1, 0.35), 0, 0]) + fwd * rng.uniform(-0.15, 0.3)
        T = _rest_pose(m, up, level, q, float(rng.uniform(0, 2 * np.pi)))
        rc = float(np.linalg.norm(m.extents)) / 2
        if np.linalg.norm(poses[:, :3, 3] - T[:3, 3], axis=1).min() < radius + rc + 0.02:
            continue
        items.append((m, T))
        placed += 1
    layers = []
    for m, T in items:
        o = renderer.render(m, T, intr, shade=False)
        layers.append(Layer(o.depth[0], o.rgb[0], o.normals[0], o.mask[0]))
    depth, rgb, nrm, who = composite(layers)
    layer = Layer(depth, to_working(rgb.astype(np.uint8), eff), nrm, who >= 0)
    return _Backdrop(layer, up, level, {"table_pitch_deg": float(np.degrees(pitch)), "wall_m": wall_d,
                                        "clutter": placed, "background_boxes": len(items) - 2 - placed})


@dataclass(frozen=True)
class _HandCover:
    """A hand that slides in, covers the object completely for `hold` frames while it moves, and leaves."""

    mesh: trimesh.Trimesh
    start: int
    hold: int
    ramp: int
    side: float
    gap: float
    wobble: np.ndarray

    @property
    def stop(self) -> int:
        return self.start + self.hold + 2 * self.ramp

    @property
    def window(self) -> tuple[int, int]:
        return self.start + self.ramp, self.start + self.ramp + self.hold

    def pose(self, i: int, T_obj: np.ndarray, radius: float) -> np.ndarray | None:
        if not (self.start <= i < self.stop):
            return None
        k = i - self.start
        ramp = min(1.0, k / self.ramp, (self.stop - 1 - i) / self.ramp) if self.ramp else 1.0
        c = T_obj[:3, 3]
        z = max(c[2] - radius - self.gap, 0.2)
        w = self.wobble * np.sin(0.3 * k + np.arange(2)) * radius * z / c[2]
        x = c[0] * z / c[2] + w[0] + self.side * (1 - ramp) * 0.5
        return make_T(rotvec_to_mat([0, 0, 0.2 * self.side]), [x, c[1] * z / c[2] + w[1], z])


def _hand_cover(rng, n: int, length: int, poses: np.ndarray, radius: float) -> _HandCover | None:
    ramp = 6
    if length <= 0 or n < length + 2 * ramp + 20:
        return None
    start = int(min(0.4 * n, n - length - 2 * ramp - 30)) if n >= length + 2 * ramp + 30 else n - length - 2 * ramp - 20
    gap = float(rng.uniform(0.1, 0.25))
    # the palm (0.085 x 0.09 m) scaled to hide the object's silhouette with margin at every held frame
    zc = poses[start:start + length + 2 * ramp, 2, 3]
    zh = np.maximum(zc - radius - gap, 0.2)
    need = 1.2 * radius * zh / (zc - radius) / 0.0425 + 0.3
    m = hand_mesh(rng)
    m.apply_scale(float(max(1.0, need.max())))
    return _HandCover(m, start, length, ramp, float(rng.choice([-1, 1])), gap, rng.uniform(-0.15, 0.15, 2))


@dataclass(frozen=True)
class _Sweep:
    """A robot gripper on its arm crossing the whole view in front of the object."""

    mesh: trimesh.Trimesh
    start: int
    length: int
    side: float
    z: float
    half_w: float

    @property
    def stop(self) -> int:
        return self.start + self.length

    def pose(self, i: int, T_obj: np.ndarray) -> np.ndarray | None:
        if not (self.start <= i < self.stop):
            return None
        u = (i - self.start) / max(self.length - 1, 1)
        c = T_obj[:3, 3]
        x = -self.side * (self.half_w * self.z + 0.15) * (1 - 2 * u)
        return make_T(rotvec_to_mat([0, 0, np.pi]), [x, c[1] * self.z / c[2] - 0.02, self.z])


def arm_gripper_mesh(rng: np.random.Generator) -> trimesh.Trimesh:
    """The parallel-jaw gripper with the end of an arm reaching up out of the image."""
    g = gripper_mesh(rng)
    arm = trimesh.creation.box(extents=(0.06, 0.7, 0.06))
    arm.apply_translation([0, 0.37, 0])
    c = np.asarray(g.visual.vertex_colors[0])
    arm.visual = trimesh.visual.ColorVisuals(arm, vertex_colors=np.tile(np.clip(c * 1.3, 0, 255), (len(arm.vertices), 1))
                                             .astype(np.uint8))
    return trimesh.util.concatenate([g, arm])


def _sweeps(rng, spec: SimSpec, n: int, busy: list[tuple[int, int]]) -> list[_Sweep]:
    out = []
    half_w = (spec.width / 2) / spec.fx
    length = 24
    if n < 3 * length:  # a sweep needs a sequence around it; short clips get none (meta says so)
        return out
    for _ in range(int(spec.effects()["gripper"])):
        for _try in range(20):
            start = int(rng.integers(0, max(n - length, 0) + 1))
            if all(start + length + 3 <= a or start >= b + 3 for a, b in busy):
                break
        busy.append((start, start + length))
        out.append(_Sweep(arm_gripper_mesh(rng), start, length, float(rng.choice([-1, 1])),
                          float(rng.uniform(0.25, 0.33)), half_w))
    return out


def _generate_real(spec: SimSpec, out_dir: str | Path, renderer: Renderer | None = None) -> Path:
    """The realistic simulator: the scene of _backdrop, hand cover and gripper sweep, tracker/sim/sensor.py's model."""
    from tracker.sim.sensor import camera_colour, drift, sensor_depth_real, to_working, vignetting
    rng = np.random.default_rng(spec.seed)
    renderer = renderer or Renderer()
    intr = spec.intrinsics
    eff = spec.effects()
    sens = spec.sensor()
    name, mesh = object_mesh(spec.object)
    diameter = float(np.linalg.norm(mesh.extents))
    radius = diameter / 2
    poses = trajectory(spec, rng, diameter)
    n = spec.frames
    srng = np.random.default_rng([spec.seed, 1])  # scene pieces draw from their own stream
    if eff["scene"]:
        back = _backdrop(spec, srng, renderer, poses, radius, sens)
    else:  # the easy simulator's tilted table behind the object
        table = table_mesh(srng)
        T_table = make_T(rotvec_to_mat([np.radians(srng.uniform(-25, -10)), 0, 0]), [0, 0.05, spec.distance + 0.25])
        o = renderer.render(table, T_table, intr, shade=False)
        back = _Backdrop(Layer(o.depth[0], to_working(o.rgb[0], sens), o.normals[0], o.mask[0]), np.zeros(3), 0.0,
                         {"table_pitch_deg": None})
    occ_events = _occluder_events(spec, srng, n) if not eff["hand"] else \
        _occluder_events(SimSpec(**{**asdict(spec), "full_occlusion": 0}), srng, n)
    cover = _hand_cover(srng, n, max(int(eff["hand"]), spec.full_occlusion), poses, radius) if eff["hand"] else None
    if eff["hand"] and cover is None and spec.full_occlusion:
        cover = _hand_cover(srng, n, spec.full_occlusion, poses, radius)
    if eff["hand"] and cover is None and spec.full_occlusion:  # too short for a hand: the board, as asked
        occ_events += [e for e in _occluder_events(SimSpec(**{**asdict(spec), "occluders": 0}), srng, n) if e.full]
    busy = [(cover.start, cover.stop)] if cover else []
    sweeps = _sweeps(srng, spec, n, busy)
    light0 = rng.normal(size=3)
    light0[2] = abs(light0[2]) + 1.0
    expo = drift(n, srng, spec.fps, eff["exposure"])[:, 0]
    wb = drift(n, srng, spec.fps, eff["wb"], 3)
    vig = vignetting(intr.width, intr.height, sens.vignette, intr.cx, intr.cy) if sens.vignette else None
    rays = _unit_rays(intr)
    base_gain = 0.75 if sens.srgb else 1.0  # auto-exposure targets mid-grey in linear light
    tmp, rec = _part_recorder(out_dir, intr, spec, name)
    with rec:
        for i in range(n):
            light = _light_at(spec, i / spec.fps, light0)
            layers = [_working_layer(renderer, mesh, poses[i], intr, sens), back.layer]
            for occ in occ_events:
                T_occ = occ.pose(i, poses[i], diameter)
                if T_occ is not None:
                    layers.append(_working_layer(renderer, occ.mesh, T_occ, intr, sens))
            extra = [(cover, cover.pose(i, poses[i], radius))] if cover else []
            extra += [(sw, sw.pose(i, poses[i])) for sw in sweeps]
            for ev, T_occ in extra:
                if T_occ is not None:
                    layers.append(_working_layer(renderer, ev.mesh, T_occ, intr, sens))
            depth, rgb, nrm, who = composite([relight(L, light) for L in layers])
            visible = who == 0
            depth = sensor_depth_real(depth, nrm, rays, intr.fx, sens, rng)
            gain = base_gain * expo[i] * wb[i]
            img = camera_colour(rgb, sens, rng, gain, 1.0, vig)
            rec.write(Frame(rgb=img, depth=depth, intrinsics=intr, stamp_ns=int(round(i * 1e9 / spec.fps)), index=i,
                            mask=visible, gt={name: poses[i]}))
    meta = json.loads((tmp / "meta.json").read_text())
    meta["objects"] = {name: {"mesh": spec.object, "diameter_m": diameter, "extents_m": list(mesh.extents)}}
    full = [list(e.window) for e in ([cover] if cover else [])] + [[e.start, e.stop] for e in occ_events if e.full]
    meta["full_occlusion"] = full
    meta["difficulty"] = "real"
    meta["effects"] = {**eff, "hand": cover.hold if cover else 0, "clutter": back.info.get("clutter", 0),
                       "gripper": len(sweeps)}
    meta["sensor"] = asdict(sens)
    meta["scene"] = {**back.info, "hand_window": list(cover.window) if cover else None,
                     "gripper_windows": [[s.start, s.stop] for s in sweeps],
                     "distance_m": [float(poses[:, 2, 3].min()), float(poses[:, 2, 3].max())]}
    return _finish(tmp, meta, mesh, out_dir)


def _working_layer(renderer: Renderer, mesh, T: np.ndarray, intr: Intrinsics, eff) -> Layer:
    from tracker.sim.sensor import to_working
    o = renderer.render(mesh, T, intr, shade=False)
    return Layer(o.depth[0], to_working(o.rgb[0], eff), o.normals[0], o.mask[0])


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


def cached(out: Path, make) -> Path:
    """The complete recording at out, or make() writing it there first."""
    meta = out / "meta.json"
    if meta.is_file() and json.loads(meta.read_text()).get("complete"):
        return out
    return make()


def resolve(text: str, root: str | Path | None = None) -> Path:
    """The recording for a synthetic spec: generated on first use, reused afterwards."""
    spec = SimSpec.parse(text)
    out = Path(root or cache_dir()) / f"{spec.profile}-{spec.key()}"

    def make():
        log.info("generating synthetic recording %s (%d frames) -> %s", text or "demo", spec.frames, out)
        return generate(spec, out)
    return cached(out, make)


def open_source(spec: str, **options):
    """devices.open_source with the synthetic resolver injected."""
    from devices import open_source as _open
    return _open(spec, resolvers={"synthetic": resolve}, **options)
