"""Synthetic scenes of 2-4 objects that cross in front of each other, written as native recordings.

The objects move on depth lanes across the view of a static camera, over the realistic scene and through
the sensor model of tracker/sim/synthetic.py and tracker/sim/sensor.py:
- object 1 (the middle lane) turns its broad face to the camera and drifts slowly;
- object 2 (the back lane) drifts in from one side, crosses behind object 1's edge in 8 frames, stays on
  its viewing ray for `hidden` frames (fully hidden about that long: cover starts a little before its centre
  reaches the ray), crosses out to the other side in 8 frames and drifts on;
- objects 3 and 4 sweep across on lanes in front, above and below the middle, covering parts of the others.
Each frame records every object's GT pose (gt.jsonl) and its visible mask (masks/ as a label image, labels
in meta.json `mask_labels`); meta.json `objects` gives each object's mesh file, diameter and the frames it is
fully hidden (`full_occlusion`).

SPEC: `objects=ycb:003_cracker_box+ycb:004_sugar_box+ycb:006_mustard_bottle,frames=150,hidden=30,seed=1` plus
any camera / sensor / scene key of a synthetic SPEC (fps, width, height, fx, distance, difficulty=real keys).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from devices.frame import Frame
from devices.recorder import Recorder
from tracker.core.geometry import make_T, rotvec_to_mat
from tracker.sim.synthetic import (SIM_VERSION, SimSpec, _backdrop, _light_at, _unit_rays,
                                   _working_layer, cache_dir, cached, composite, object_mesh, place_recording,
                                   relight)
from tracker.stage.render import Renderer

log = logging.getLogger(__name__)

MULTI_VERSION = 2
DEFAULT_OBJECTS = ("ycb:003_cracker_box", "ycb:004_sugar_box", "ycb:006_mustard_bottle")


@dataclass(frozen=True)
class MultiSpec:
    objects: tuple[str, ...] = DEFAULT_OBJECTS
    hidden: int = 30           # frames object 2 is fully hidden behind object 1 (0: never)
    base: SimSpec = SimSpec(frames=150, distance=0.65, occluders=0)   # camera, sensor, scene, seed

    @classmethod
    def parse(cls, text: str) -> "MultiSpec":
        objects, hidden, rest = DEFAULT_OBJECTS, cls.hidden, []
        for part in (p.strip() for p in text.split(",")):
            key, _, val = part.partition("=")
            if key == "objects":
                objects = tuple(o for o in val.split("+") if o)
            elif key == "hidden":
                hidden = int(val)
            elif part:
                rest.append(part)
        if not 2 <= len(objects) <= 4:
            raise ValueError(f"multi-object spec: 2 to 4 objects, got {len(objects)}")
        base = SimSpec.parse(",".join(["frames=150", "distance=0.65"] + rest))
        if base.difficulty != "real":
            raise ValueError("multi-object spec: only difficulty=real")
        if hidden and base.frames < hidden + 20:
            raise ValueError(f"multi-object spec: {base.frames} frames are too few for hidden={hidden}")
        return cls(objects, hidden, replace(base, occluders=0, full_occlusion=0))

    def key(self) -> str:
        blob = json.dumps({"v": [SIM_VERSION, MULTI_VERSION], "objects": self.objects, "hidden": self.hidden,
                           **asdict(self.base)}, sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:12]

    @property
    def hide_window(self) -> tuple[int, int]:
        n = self.base.frames
        start = max(int(n * 0.4), 12)
        return start, start + self.hidden


def _face_camera(extents: np.ndarray) -> np.ndarray:
    """Rotation that shows the camera the mesh's broadest face, its longest side upright."""
    order = np.argsort(extents)            # thinnest, middle, longest
    R = np.zeros((3, 3))
    R[:, order[0]] = [0, 0, 1]             # thinnest axis along the viewing ray
    R[:, order[2]] = [0, 1, 0]
    R[:, order[1]] = [1, 0, 0]
    if np.linalg.det(R) < 0:
        R[:, order[1]] *= -1
    return R


def trajectories(spec: MultiSpec, meshes: list, rng: np.random.Generator) -> np.ndarray:
    """n_objects x frames x 4 x 4 poses: object 1 in the middle lane; object 2 behind, sliding in from one side,
    on object 1's viewing ray while hidden, out to the other side; objects 3-4 sweep across in front."""
    b = spec.base
    n, k = b.frames, len(meshes)
    t = np.arange(n) / b.fps
    f = np.arange(n, dtype=float)

    def half_w(z):   # half the view's width (and height) at depth z
        return (b.width / 2) / b.fx * z

    def half_h(z):
        return (b.height / 2) / b.fx * z
    lanes = [b.distance, b.distance + 0.3, b.distance - 0.15, b.distance - 0.1][:k]
    out = np.zeros((k, n, 4, 4))
    # object 1: broad face to the camera, a slow drift and a small wobble
    R1 = _face_camera(np.asarray(meshes[0].extents))
    ph = rng.uniform(0, 2 * np.pi, 4)
    x1 = 0.25 * half_w(lanes[0]) * np.sin(2 * np.pi * t / 9.0 + ph[0])
    y1 = 0.08 * half_h(lanes[0]) * np.sin(2 * np.pi * t / 7.0 + ph[1])
    for i in range(n):
        wob = rotvec_to_mat([0.08 * np.sin(2 * np.pi * t[i] / 4.0 + ph[2]),
                             0.1 * np.sin(2 * np.pi * t[i] / 5.0 + ph[3]),
                             0.05 * np.sin(2 * np.pi * t[i] / 6.0)])
        out[0, i] = make_T(wob @ R1, [x1[i], y1[i], lanes[0]])
    a, e = spec.hide_window if spec.hidden else (n // 2, n // 2)
    ramp = 8
    side = float(rng.choice([-1.0, 1.0]))
    for j in range(1, k):
        z = lanes[j]
        if j == 1:   # in from one side, fast across object 1's edge, on its ray over [a, e), out to the other
            ray_x, ray_y = x1 * z / lanes[0], y1 * z / lanes[0]
            edge = 0.7 * half_w(z)
            clear = np.sort(meshes[0].extents)[1] / 2 * z / lanes[0] + np.linalg.norm(meshes[j].extents) / 2
            x = ray_x.copy()
            for lo, hi, x_from, x_to in ((0, a - ramp, side * edge, ray_x + side * clear),
                                         (a - ramp, a, ray_x + side * clear, ray_x),
                                         (e, e + ramp, ray_x, ray_x - side * clear),
                                         (e + ramp, n, ray_x - side * clear, -side * edge)):
                sl = slice(max(lo, 0), min(hi, n))
                u = (f[sl] - lo) / max(hi - lo, 1)
                x[sl] = np.broadcast_to(x_from, (n,))[sl] * (1 - u) + np.broadcast_to(x_to, (n,))[sl] * u
            y = ray_y
        else:        # sweeps across in front, above or below the middle
            period = rng.uniform(5.0, 7.0)
            x = 0.6 * half_w(z) * np.sin(2 * np.pi * t / period + rng.uniform(0, 2 * np.pi))
            y = (0.32 if j == 2 else -0.32) * half_h(z) + 0.05 * half_h(z) * np.sin(2 * np.pi * t / 3.0)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        speed = np.radians(rng.uniform(20, 35))
        R0 = rotvec_to_mat(rng.normal(size=3) * 2.0)
        for i in range(n):
            out[j, i] = make_T(rotvec_to_mat(axis * speed * t[i]) @ R0, [x[i], y[i], z])
    return out


def generate(spec: MultiSpec, out_dir: str | Path, renderer: Renderer | None = None) -> Path:
    """Render the scene into a native recording at out_dir (objects/NAME.glb beside it)."""
    from tracker.sim.sensor import camera_colour, drift, sensor_depth_real, vignetting
    b = spec.base
    rng = np.random.default_rng(b.seed)
    renderer = renderer or Renderer()
    intr = b.intrinsics
    sens = b.sensor()
    names, meshes = [], []
    for o in spec.objects:
        name, mesh = object_mesh(o)
        while name in names:
            name += "_b"
        names.append(name)
        meshes.append(mesh)
    poses = trajectories(spec, meshes, rng)
    n = b.frames
    radius = max(float(np.linalg.norm(m.extents)) / 2 for m in meshes)
    srng = np.random.default_rng([b.seed, 1])
    back = _backdrop(b, srng, renderer, poses.reshape(-1, 4, 4), radius, sens)
    light0 = rng.normal(size=3)
    light0[2] = abs(light0[2]) + 1.0
    expo = drift(n, srng, b.fps, b.effects()["exposure"])[:, 0]
    wb = drift(n, srng, b.fps, b.effects()["wb"], 3)
    vig = vignetting(intr.width, intr.height, sens.vignette, intr.cx, intr.cy) if sens.vignette else None
    rays = _unit_rays(intr)
    base_gain = 0.75 if sens.srgb else 1.0
    hidden_frames: dict[str, list[int]] = {nm: [] for nm in names}
    tmp = Path(f"{out_dir}.part-{os.getpid()}")   # as the single-object simulator: one part folder per process
    if tmp.exists():
        shutil.rmtree(tmp)
    with Recorder(tmp, intr, {"kind": "synthetic-multi", "spec": _spec_dict(spec), "objects": names,
                              "sim_version": SIM_VERSION}, overwrite=True) as rec:
        for i in range(n):
            light = _light_at(b, i / b.fps, light0)
            layers = [_working_layer(renderer, m, poses[j, i], intr, sens) for j, m in enumerate(meshes)]
            depth, rgb, nrm, who = composite([relight(L, light) for L in layers + [back.layer]])
            masks = {nm: who == j for j, nm in enumerate(names)}
            for nm, m in masks.items():
                if not m.any():
                    hidden_frames[nm].append(i)
            depth = sensor_depth_real(depth, nrm, rays, intr.fx, sens, rng)
            img = camera_colour(rgb, sens, rng, base_gain * expo[i] * wb[i], 1.0, vig)
            rec.write(Frame(rgb=img, depth=depth, intrinsics=intr, stamp_ns=int(round(i * 1e9 / b.fps)), index=i,
                            mask=(who >= 0) & (who < len(names)),
                            gt={nm: poses[j, i] for j, nm in enumerate(names)}, extras={"masks": masks}))
    meta = json.loads((tmp / "meta.json").read_text())
    (tmp / "objects").mkdir()
    meta["objects"] = {}
    for nm, o, m in zip(names, spec.objects, meshes):
        m.export(str(tmp / "objects" / f"{nm}.glb"))
        meta["objects"][nm] = {"mesh": o, "mesh_file": f"objects/{nm}.glb",
                               "diameter_m": float(np.linalg.norm(m.extents)),
                               "extents_m": [float(x) for x in m.extents], "full_occlusion": _runs(hidden_frames[nm])}
    meta["hide_window"] = list(spec.hide_window) if spec.hidden else None
    meta["difficulty"] = "real"
    meta["effects"] = {**b.effects(), "clutter": back.info.get("clutter", 0), "hand": 0, "gripper": 0}
    meta["scene"] = {**back.info, "lanes_m": [float(poses[j, 0, 2, 3]) for j in range(len(names))]}
    (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
    return place_recording(tmp, meta, out_dir)


def _runs(frames: list[int]) -> list[list[int]]:
    """Consecutive frame indices as [start, stop) windows."""
    out: list[list[int]] = []
    for f in frames:
        if out and out[-1][1] == f:
            out[-1][1] = f + 1
        else:
            out.append([f, f + 1])
    return out


def _spec_dict(spec: MultiSpec) -> dict:
    return {"objects": list(spec.objects), "hidden": spec.hidden, **asdict(spec.base)}


def resolve(text: str, root: str | Path | None = None) -> Path:
    """The recording for a multi-object spec: generated on first use, reused afterwards."""
    spec = MultiSpec.parse(text)
    out = Path(root or cache_dir()) / f"multi-{spec.key()}"

    def make():
        log.info("generating multi-object recording %s (%d frames) -> %s", text, spec.base.frames, out)
        return generate(spec, out)
    return cached(out, make)


def load_models(rec: str | Path) -> dict:
    """{name: ObjectModel} of a multi-object recording's meshes (metric), in the recording's object order."""
    from tracker.model.object_model import ObjectModel, load_mesh
    rec = Path(rec)
    meta = json.loads((rec / "meta.json").read_text())
    return {nm: ObjectModel(nm, load_mesh(rec / o["mesh_file"], units="m")) for nm, o in meta["objects"].items()}
