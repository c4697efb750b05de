"""Synthetic sequences: replayed through the native reader with ground truth that matches the images."""
import json
from pathlib import Path

import numpy as np

from devices import open_source
from tracker.model.object_model import ObjectModel, load_mesh
from tracker.stage.render import Renderer
from tracker.sim.synthetic import SimSpec, resolve


def test_replayed_sequence_gt_matches_depth(short_sequence):
    meta = json.loads((short_sequence / "meta.json").read_text())
    name = next(iter(meta["objects"]))
    model = ObjectModel(name, load_mesh(short_sequence / "object.glb", units="m"))
    r = Renderer(threads=1)
    n = 0
    with open_source(f"replay:{short_sequence}") as src:
        assert src.length == 24
        for f in src:
            T = f.gt[name]
            out = r.render(model.mesh, T, f.intrinsics)
            vis = f.mask & (f.depth > 0)
            if vis.sum() < 50:
                continue
            # where the object is visible, the noisy sensor depth agrees with the GT rendering
            err = np.abs(f.depth[vis] - out.depth[0][vis])
            assert np.median(err) < 0.004
            assert (out.mask[0] | ~f.mask).mean() > 0.99  # the visible mask lies inside the GT silhouette
            n += 1
    assert n > 15


def test_spec_parsing_and_cache(tmp_path):
    spec = SimSpec.parse("object=shape:box:1,frames=3,width=160,height=120,fx=150,profile=fast,seed=2")
    assert spec.frames == 3 and spec.profile == "fast" and spec.width == 160
    a = resolve("object=shape:box:1,frames=3,width=160,height=120,fx=150,profile=fast,seed=2", tmp_path)
    mtime = (a / "meta.json").stat().st_mtime
    b = resolve("object=shape:box:1,frames=3,width=160,height=120,fx=150,profile=fast,seed=2", tmp_path)
    assert a == b and (b / "meta.json").stat().st_mtime == mtime
    import pytest
    with pytest.raises(ValueError, match="profile"):
        SimSpec.parse("profile=zigzag")
    with pytest.raises(ValueError, match="bad item"):
        SimSpec.parse("speed=3")


def test_trajectory_profiles_move_as_specified():
    from tracker.sim.synthetic import trajectory
    rng = np.random.default_rng(0)
    fast = trajectory(SimSpec(profile="fast", frames=90), rng, 0.15)
    smooth = trajectory(SimSpec(profile="smooth", frames=90), np.random.default_rng(0), 0.15)
    def speeds(P):
        v = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1) * 30
        w = [np.degrees(np.arccos(np.clip((np.trace(P[i + 1, :3, :3] @ P[i, :3, :3].T) - 1) / 2, -1, 1))) * 30
             for i in range(len(P) - 1)]
        return v.max(), max(w)
    vf, wf = speeds(fast)
    vs, ws = speeds(smooth)
    assert vf <= 0.51 and wf <= 181 and wf > 150
    assert ws < 45 and vs < 0.13


# ------------------------------------------------------------------------------ the realistic simulator

def test_easy_reproduces_the_previous_simulator(tmp_path):
    """difficulty=easy is SIM_VERSION 3: figures measured on that code for the conftest spec."""
    from tracker.sim.synthetic import generate
    spec = SimSpec(object="shape:blob:3", frames=24, width=320, height=240, fx=300.0, profile="smooth",
                   occluders=1, seed=1, difficulty="easy")
    rec = generate(spec, tmp_path / "easy")
    with open_source(f"replay:{rec}") as src:
        fr = list(src)
    assert abs(np.mean([f.rgb.mean() for f in fr]) - 57.69922670717592) < 1e-3
    assert abs(np.mean([f.depth[f.depth > 0].mean() for f in fr]) - 0.83880967) < 1e-5
    assert abs(np.mean([(f.depth == 0).mean() for f in fr]) - 0.03593207465277778) < 1e-5
    assert sum(int(f.mask.sum()) for f in fr) == 35479
    assert fr[5].rgb[100, 150].tolist() == [67, 37, 61] and abs(float(fr[5].depth[120, 160]) - 0.554) < 1e-6
    meta = json.loads((rec / "meta.json").read_text())
    assert meta["difficulty"] == "easy" and not any(meta["effects"].values())


def test_spec_effects_default_on_and_switch_off():
    s = SimSpec.parse("object=shape:box:1")
    e = s.effects()
    assert s.difficulty == "real" and all(e[k] > 0 for k in e)
    off = SimSpec.parse("object=shape:box:1,shadow=0,hand=0,blur=0.5")
    assert off.effects()["shadow"] == 0 and off.effects()["hand"] == 0 and off.effects()["blur"] == 0.5
    assert off.sensor().shadow == 0 and off.sensor().jitter == e["jitter"]
    assert SimSpec.parse("noise=0").sensor().axial == 0
    import pytest
    with pytest.raises(ValueError, match="difficulty=real"):
        SimSpec.parse("difficulty=easy,shadow=0")
    with pytest.raises(ValueError, match="difficulty"):
        SimSpec.parse("difficulty=hard")
    with pytest.raises(ValueError, match="number"):
        SimSpec.parse("shadow=wide")
    assert SimSpec.parse("object=shape:box:1,shadow=0").key() != SimSpec.parse("object=shape:box:1").key()


def test_stereo_shadow_is_the_band_the_second_view_cannot_see():
    from tracker.sim.sensor import stereo_shadow
    depth = np.full((40, 200), 1.0, np.float32)
    depth[10:30, 100:140] = 0.5  # a foreground block
    sh = stereo_shadow(depth, fx=600.0, baseline=0.06)
    band = 600.0 * 0.06 * (1 / 0.5 - 1 / 1.0)  # 36 px: where the block hides the background from +6 cm
    cols = np.where(sh[20])[0]
    assert abs(len(cols) - band) <= 1 and cols.max() == 99 and not sh[:10].any() and not sh[30:].any()
    assert not sh[20, 100:].any()  # the block itself and the background on the far side are seen
    # the second viewpoint on the other side shadows the other edge
    cols = np.where(stereo_shadow(depth, 600.0, -0.06)[20])[0]
    assert abs(len(cols) - band) <= 1 and cols.min() == 140
    # a slanted plane that both views see casts nothing
    slope = np.tile(np.linspace(0.6, 0.9, 200, dtype=np.float32), (10, 1))
    assert not stereo_shadow(slope, 600.0, 0.06).any()


def _flat(z, shape=(120, 160)):
    return np.full(shape, z, np.float32), np.tile(np.array([0, 0, -1], np.float32), shape + (1,))


def test_axial_noise_grows_with_z_squared_and_is_partly_smooth():
    from tracker.sim.sensor import NONE, SensorEffects, sensor_depth_real, unit_rays
    from dataclasses import replace
    K = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
    rays = unit_rays(K, 160, 120)
    fx = replace(NONE, axial=0.004, smooth=0.5)
    sd = {}
    for z in (0.5, 1.0):
        d, n = _flat(z)
        out = sensor_depth_real(d, n, rays, 150.0, fx, np.random.default_rng(1))
        sd[z] = float((out - z).std())
        assert abs(sd[z] - 0.004 * z * z) < 0.25 * 0.004 * z * z
    assert 3.0 < sd[1.0] / sd[0.5] < 5.5
    r = (out - 1.0)
    rho = np.corrcoef(r[:, :-6].ravel(), r[:, 6:].ravel())[0, 1]  # 6 px apart: only the smooth part correlates
    assert 0.25 < rho < 0.6
    white = sensor_depth_real(d, n, rays, 150.0, replace(fx, smooth=0.0), np.random.default_rng(1)) - 1.0
    assert abs(np.corrcoef(white[:, :-6].ravel(), white[:, 6:].ravel())[0, 1]) < 0.05
    assert SensorEffects().axial > 0


def test_depth_edges_are_jittered_by_about_half_a_pixel():
    from tracker.sim.sensor import jitter_depth
    depth = np.full((400, 100), 1.0, np.float32)
    depth[:, 50:] = 0.5
    out = jitter_depth(depth, np.random.default_rng(0), 0.5)
    edge = np.argmax(out < 0.75, axis=1)  # first near column per row
    assert 0.25 < edge.std() < 0.9 and abs(edge.mean() - 50) < 0.3
    assert set(np.unique(out)) <= {0.5, 1.0}  # nearest: no mixed depths


def test_colour_model_linear_pipeline():
    from tracker.sim.sensor import SensorEffects, camera_colour, drift, encode, to_working
    fx = SensorEffects()
    v = np.arange(256, dtype=np.uint8)
    assert (encode(to_working(v, fx), fx) == v).all()  # sRGB decode / encode round-trips every value
    g = drift(300, np.random.default_rng(0), 30.0, 0.2)
    assert g.min() >= 0.8 - 1e-9 and g.max() <= 1.2 + 1e-9 and g.max() - g.min() > 0.3
    assert np.abs(np.diff(g[:, 0])).max() < 0.02  # a drift, not flicker
    img = np.zeros((60, 80, 3), np.float32)
    img[:, :40] = 0.05
    img[:, 40:] = 0.6
    out = camera_colour(img, fx.off("blur", "vignette"), np.random.default_rng(0), np.ones(3)).astype(float)
    lin = to_working(out.astype(np.uint8), fx)
    # Poisson-Gaussian: noise variance in linear light grows with the signal
    assert lin[:, 45:].std() > 2 * lin[:, :35].std()
    vig = camera_colour(np.full((60, 80, 3), 0.5, np.float32), SensorEffects(photons=0, blur=0),
                        np.random.default_rng(0), np.ones(3), vignette_map=None)
    from tracker.sim.sensor import vignetting
    vm = vignetting(80, 60, 0.3)
    assert abs(vm[30, 40] - 1) < 0.01 and abs(vm[0, 0] - 0.7) < 0.02 and vig.std() == 0


def test_realistic_recording_has_every_effect_and_a_full_hand_cover(tmp_path):
    from tracker.sim.synthetic import generate
    spec = SimSpec.parse("object=sym:carton:3,frames=90,width=160,height=120,fx=150,profile=smooth,seed=5")
    rec = generate(spec, tmp_path / "real")
    meta = json.loads((rec / "meta.json").read_text())
    eff = meta["effects"]
    assert meta["difficulty"] == "real" and eff["shadow"] == 0.06 and eff["hand"] >= 40 and eff["gripper"] == 1
    assert eff["clutter"] >= 1 and meta["sensor"]["blur"] == 0.8 and meta["scene"]["table_pitch_deg"] > 0
    (a, b), = meta["full_occlusion"]
    assert b - a >= 40
    with open_source(f"replay:{rec}") as src:
        frames = list(src)
    name = next(iter(meta["objects"]))
    hidden = [f.index for f in frames if f.mask.sum() == 0]
    assert set(range(a, b)) <= set(hidden)
    moved = np.linalg.norm(frames[b - 1].gt[name][:3, 3] - frames[a].gt[name][:3, 3])
    assert moved > 0.01  # the object keeps moving under the hand
    z = [f.gt[name][2, 3] for f in frames]
    assert 0.4 <= min(z) and max(z) <= 0.9
    sa, sb = meta["scene"]["gripper_windows"][0]
    assert sb - sa == 24 and (sb <= a or sa >= b)
    # the background has structure: depth spans table, boxes and wall
    d = frames[0].depth
    assert np.ptp(d[d > 0]) > 0.5 and (d > 0).mean() > 0.7


def test_switching_an_effect_off_changes_only_that_effect(tmp_path):
    from tracker.sim.synthetic import generate
    base = "object=shape:box:2,frames=4,width=160,height=120,fx=150,seed=3"
    on = generate(SimSpec.parse(base), tmp_path / "on")
    off = generate(SimSpec.parse(base + ",shadow=0"), tmp_path / "off")
    with open_source(f"replay:{on}") as a, open_source(f"replay:{off}") as b:
        fa, fb = next(iter(a)), next(iter(b))
    assert (fa.rgb == fb.rgb).all()  # colour untouched
    assert (fa.depth == 0).sum() > (fb.depth == 0).sum() + 20  # the shadow band is gone
    assert json.loads((off / "meta.json").read_text())["effects"]["shadow"] == 0


def test_symmetric_objects_differ_only_by_texture():
    from tracker.core.geometry import make_T, rotvec_to_mat
    from tracker.sim.synthetic import object_mesh
    r = Renderer(threads=1)
    K = np.array([[300.0, 0, 79.5], [0, 300.0, 59.5], [0, 0, 1]])
    for kind, axis in (("can", [0, 0, 1]), ("box", [0, 0, 1]), ("carton", [0, 0, 1])):
        name, m = object_mesh(f"sym:{kind}:4")
        assert name == f"sym_{kind}_4"
        R0 = rotvec_to_mat([1.1, 0.3, 0.2])
        T0 = make_T(R0, [0, 0, 0.5])
        T1 = make_T(R0 @ rotvec_to_mat(np.pi * np.array(axis, float)), [0, 0, 0.5])
        a = r.render(m, T0, K, image_size=(160, 120), shade=False)
        b = r.render(m, T1, K, image_size=(160, 120), shade=False)
        both = a.mask[0] & b.mask[0]
        assert (a.mask[0] ^ b.mask[0]).sum() < 0.03 * a.mask[0].sum()  # same silhouette
        assert np.median(np.abs(a.depth[0][both] - b.depth[0][both])) < 1e-3  # same shape
        diff = np.abs(a.rgb[0][both].astype(int) - b.rgb[0][both].astype(int)).sum(axis=1)
        assert (diff > 60).mean() > 0.1, kind  # the texture tells the turns apart


def test_a_clip_too_short_for_the_hand_keeps_its_full_occlusion(tmp_path):
    from tracker.sim.synthetic import generate
    rec = generate(SimSpec.parse("object=shape:box:2,frames=30,width=160,height=120,fx=150,full_occlusion=8,seed=1"),
                   tmp_path / "short")
    meta = json.loads((rec / "meta.json").read_text())
    (a, b), = meta["full_occlusion"]
    assert b - a == 8 and meta["effects"]["hand"] == 0 and meta["effects"]["gripper"] == 0


def test_processes_making_the_same_recording_at_once_all_get_it(tmp_path):
    """Benches and tests run side by side share the synthetic cache: each writes its own part folder."""
    import subprocess
    import sys
    code = ("import sys; from tracker.sim.synthetic import resolve; "
            "print(resolve('object=shape:blob:1,frames=6,width=160,height=120,seed=9', root=sys.argv[1]))")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(3)]
    results = [(p.wait(timeout=300), p.stdout.read().strip(), p.stderr.read()) for p in procs]
    assert [rc for rc, _, _ in results] == [0, 0, 0], [err[-400:] for _, _, err in results]
    assert len({out for _, out, _ in results}) == 1
    assert [p.name for p in tmp_path.iterdir()] == [Path(results[0][1]).name]
    assert json.loads((Path(results[0][1]) / "meta.json").read_text())["complete"]
