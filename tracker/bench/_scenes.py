"""Single synthetic RGB-D frames for benchmarks: an object on a table with a controlled occlusion.

Frames are rendered with the same sensor model as the synthetic sequences (tracker/sim/sensor.py, the
realistic one by default; effects=None gives the easy simulator's), at full camera resolution, so the
runtime crops them exactly as it crops a camera frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from devices.frame import Intrinsics
from tracker.core.geometry import make_T, random_rotation, rotvec_to_mat
from tracker.stage.render import Renderer
from tracker.sim.sensor import SensorEffects, observe, random_gain, to_working
from tracker.sim.synthetic import Layer, camera_rgb, composite, hand_mesh, relight, sensor_depth, table_mesh

REAL = SensorEffects()


@dataclass(frozen=True)
class Scene:
    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_gt: np.ndarray
    visible: np.ndarray
    occlusion: float


INTR = Intrinsics(600.0, 600.0, 319.5, 239.5, 640, 480)


def make_scene(mesh, rng: np.random.Generator, renderer: Renderer, occlusion: tuple[float, float] = (0.2, 0.4),
               intr: Intrinsics = INTR, tries: int = 30, T_gt: np.ndarray | None = None,
               effects: SensorEffects | None = REAL) -> Scene:
    """Render the mesh at a random (or given) pose with an occluder covering a fraction in `occlusion`."""
    diam = float(np.linalg.norm(mesh.extents))
    table = table_mesh(rng)
    occ_mesh = hand_mesh(rng)
    for _ in range(tries):
        if T_gt is None:
            z = rng.uniform(0.45, 0.9)
            T = make_T(random_rotation(rng), [rng.uniform(-0.08, 0.08) * z, rng.uniform(-0.06, 0.06) * z, z])
        else:
            T = T_gt
        out = renderer.render(mesh, T, intr, shade=False)
        obj = Layer(out.depth[0], out.rgb[0], out.normals[0], out.mask[0])
        full = obj.mask.sum()
        if full < 200:
            continue
        T_tab = make_T(rotvec_to_mat([np.radians(-20), 0, 0]), [0, 0.05, T[2, 3] + 0.3])
        tout = renderer.render(table, T_tab, intr, shade=False)
        layers = [obj, Layer(tout.depth[0], tout.rgb[0], tout.normals[0], tout.mask[0])]
        occ_frac = 0.0
        if occlusion[1] > 0:
            # slide the occluder in from a random side until the hidden fraction is in range
            ang = rng.uniform(0, 2 * np.pi)
            d = np.array([np.cos(ang), np.sin(ang), 0.0])
            zo = T[2, 3] - rng.uniform(0.08, 0.15)
            target = rng.uniform(*occlusion)
            best = None
            for reach in np.linspace(1.6, 0.0, 24):
                c = T[:3, 3] * zo / T[2, 3] + d * reach * diam * zo / T[2, 3]
                To = make_T(rotvec_to_mat([0, 0, ang + np.pi / 2]), c)
                o = renderer.render(occ_mesh, To, intr, shade=False)
                frac = float((o.mask[0] & obj.mask).sum() / full)
                if frac >= target:
                    best = (Layer(o.depth[0], o.rgb[0], o.normals[0], o.mask[0]), frac)
                    break
            if best is None or best[1] > occlusion[1]:
                if T_gt is not None:
                    break
                continue
            layers.append(best[0])
            occ_frac = best[1]
        light = rng.normal(size=3)
        light[2] = abs(light[2]) + 1.0
        light = np.append(-light / np.linalg.norm(light), rng.uniform(0.5, 1.0))
        if effects is not None:  # linear albedo for the realistic sensor
            layers = [Layer(L.depth, to_working(L.rgb, effects), L.normals, L.mask) for L in layers]
        lit = [relight(L, light) for L in layers]
        depth, rgb, nrm, who = composite(lit)
        if effects is None:
            depth = sensor_depth(depth, nrm, intr, rng)
            img = camera_rgb(rgb, rng.uniform(0.85, 1.15, 3), rng)
        else:
            depth, img = observe(depth, rgb, nrm, intr.K, effects, rng, random_gain(rng, effects),
                                 sensor_size=(intr.width, intr.height))
        return Scene(img, depth, intr.K, T, who == 0, occ_frac)
    raise RuntimeError("could not place the object with the requested occlusion")


def perturb(rng: np.random.Generator, T: np.ndarray, rot_deg: float, trans_m: float,
            exact: bool = False) -> np.ndarray:
    """T with a rotation error uniform in [0, rot_deg] and a translation error uniform in [0, trans_m]
    (exactly rot_deg and trans_m with exact=True), about random axes and directions."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    out = T.copy()
    a = rot_deg if exact else rng.uniform(0, rot_deg)
    m = trans_m if exact else rng.uniform(0, trans_m)
    out[:3, :3] = rotvec_to_mat(axis * np.radians(a)) @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + d * m
    return out
