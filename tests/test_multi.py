"""Several objects on one camera: the multi-object recording, known occluders, MultiTracker end to end."""
import json

import numpy as np
import pytest

from devices import Frame, open_source
from devices.frame import Intrinsics
from devices.recorder import Recorder
from tracker.core.geometry import make_T, rotvec_to_mat
from tracker.model.object_model import ObjectModel
from tracker.sim.multi import MultiSpec, generate, load_models
from tracker.stage.occlusion import occluder_masks
from tracker.stage.render import Renderer
from tracker.track.multi import MultiTracker
from tracker.track.tracker import Tracker, TrackerConfig
from tracker.core.types import TrackState

CFG = TrackerConfig(recovery="wait")   # each LOST frame waits for its search: deterministic


def _refiner():
    from tracker.stage.refiner import Refiner
    return Refiner()


@pytest.fixture(scope="module")
def crossing(tmp_path_factory):
    spec = MultiSpec.parse("objects=ycb:003_cracker_box+ycb:005_tomato_soup_can+ycb:006_mustard_bottle,frames=56,"
                           "hidden=10,width=320,height=240,fx=300,seed=3")
    return generate(spec, tmp_path_factory.mktemp("multi") / "rec")


def test_recording_reads_back_per_object_gt_and_masks(crossing, short_sequence):
    meta = json.loads((crossing / "meta.json").read_text())
    names = list(meta["objects"])
    assert len(names) == 3 and set(meta["mask_labels"]) == set(names)
    hidden = [nm for nm in names if meta["objects"][nm]["full_occlusion"]]
    assert hidden == ["005_tomato_soup_can"]
    (a, b), = meta["objects"]["005_tomato_soup_can"]["full_occlusion"]
    assert b - a >= 10
    models = load_models(crossing)
    with open_source(f"replay:{crossing}") as src:
        for f in src:
            assert set(f.gt) == set(names) and set(f.extras["masks"]) == set(names)
            union = np.logical_or.reduce([f.extras["masks"][nm] for nm in names])
            assert np.array_equal(union, f.mask)
            vis = f.extras["masks"]["005_tomato_soup_can"].sum()
            assert (vis == 0) == (a <= f.index < b)
            if f.index == 0:   # the GT poses put the meshes where the masks are
                ren = Renderer().render(models["003_cracker_box"].mesh, f.gt["003_cracker_box"], f.intrinsics)
                m = f.extras["masks"]["003_cracker_box"]
                assert (ren.mask[0] & m).sum() >= 0.95 * m.sum()
    # a single-object recording reads exactly as before: one bool mask, no per-object masks
    with open_source(f"replay:{short_sequence}") as src:
        f = next(iter(src))
        assert f.mask is not None and f.mask.dtype == bool and "masks" not in f.extras


def _scene(intr: Intrinsics, models, poses, frames: int = 4):
    """Frames of the models at fixed poses in front of a flat textured wall (depth and colour rendered)."""
    import trimesh
    from tracker.model.meshes import apply_texture, random_texture
    r = Renderer()
    wall = apply_texture(trimesh.creation.box(extents=(3.0, 3.0, 0.01)), random_texture(np.random.default_rng(1), 256))
    layers = [r.render(wall, make_T(np.eye(3), [0, 0, 1.2]), intr, shade=False)]
    layers += [r.render(m.mesh, T, intr, shade=False) for m, T in zip(models, poses)]
    z = np.stack([np.where(o.mask[0], o.depth[0], np.inf) for o in layers])
    who = np.argmin(z, axis=0)
    depth = np.take_along_axis(z, who[None], 0)[0].astype(np.float32)
    rgb = np.choose(who[..., None], [o.rgb[0] for o in layers]).astype(np.uint8)
    return [Frame(rgb=rgb, depth=depth, intrinsics=intr, stamp_ns=i * 33_333_333, index=i) for i in range(frames)]


def _two_objects():
    from tracker.model.meshes import textured_ycb
    return [ObjectModel("a", textured_ycb("003_cracker_box", seed=1)),
            ObjectModel("b", textured_ycb("005_tomato_soup_can", seed=2))]


def test_occluders_come_from_depth_order(small_intr):
    a, b = _two_objects()
    R = rotvec_to_mat([0.2, 0.5, 0.1])
    T_a, T_b = make_T(R, [0.0, 0.0, 0.8]), make_T(R, [0.05, 0.02, 0.55])   # b in front of a, overlapping
    masks = occluder_masks(Renderer(), [a, b], [T_a, T_b], small_intr.K, (240, 320))
    ren = Renderer().render(b.mesh, T_b, small_intr)
    on_a = Renderer().render(a.mesh, T_a, small_intr).mask[0] & ren.mask[0]   # where b hides a
    assert on_a.sum() > 500
    assert masks[1] is None                       # nothing is in front of b
    assert masks[0] is not None and (masks[0] & on_a).sum() >= 0.9 * on_a.sum()
    assert (masks[0] & ~ren.mask[0]).sum() <= 0.15 * masks[0].sum()   # only where b is (coarse grid edges)
    # an object without a pose (LOST) must not be found where the others are: all of b's silhouette
    lost = occluder_masks(Renderer(), [a, b], [None, T_b], small_intr.K, (240, 320))
    assert lost[0] is not None and (lost[0] & ren.mask[0]).sum() >= 0.9 * ren.mask[0].sum()
    far = occluder_masks(Renderer(), [a, b], [make_T(R, [-0.25, 0, 0.9]), make_T(R, [0.25, 0, 0.9])],
                         small_intr.K, (240, 320))
    assert far == [None, None]


def test_objects_apart_track_exactly_as_alone(small_intr):
    a, b = _two_objects()
    R = rotvec_to_mat([0.3, 0.4, 0.0])
    poses = [make_T(R, [-0.25, 0.0, 0.9]), make_T(R, [0.25, 0.0, 0.9])]
    frames = _scene(small_intr, [a, b], poses)
    refiner = _refiner()
    with MultiTracker.build({"a": a, "b": b}, refiner, CFG) as mt:
        for nm, T in zip("ab", poses):
            mt.init(nm, T, 0)
        together = [mt.step(f) for f in frames[1:]]
        assert mt.stats.occluded_steps == 0
    for nm, m, T in zip("ab", (a, b), poses):
        with Tracker(m, refiner, CFG) as tr:
            tr.init(T, 0)
            alone = [tr.step(f) for f in frames[1:]]
        for x, y in zip(together, alone):
            assert x[nm].state == y.state == TrackState.TRACKING
            np.testing.assert_array_equal(x[nm].T_cam_obj, y.T_cam_obj)


def test_hidden_object_goes_lost_and_comes_back_while_the_others_track(crossing):
    from tracker.eval.metrics import add
    meta = json.loads((crossing / "meta.json").read_text())
    models = load_models(crossing)
    names = list(models)
    (a, b), = meta["objects"]["005_tomato_soup_can"]["full_occlusion"]
    pts = {nm: m.sample_points(300) for nm, m in models.items()}
    rows = []
    with open_source(f"replay:{crossing}") as src, MultiTracker.build(models, _refiner(), CFG) as mt:
        assert mt.names == tuple(names)
        for f in src:
            if f.index == 0:
                for nm in names:
                    mt.init(nm, f.gt[nm], f.stamp_ns)
                continue
            est = mt.step(f)
            assert list(est) == names and all(e.frame_index == f.index for e in est.values())
            rows.append((f.index, {nm: (e.state, add(e.T_cam_obj, f.gt[nm], pts[nm]) / models[nm].diameter,
                                        int(f.extras["masks"][nm].sum())) for nm, e in est.items()}))
        assert mt.stats.occluded_steps > 0
    for nm in ("003_cracker_box", "006_mustard_bottle"):
        states = [r[nm][0] for _, r in rows]
        assert all(s == TrackState.TRACKING for s in states), nm
        assert np.mean([r[nm][1] < 0.1 for _, r in rows]) >= 0.9, nm
    hid = {i: r["005_tomato_soup_can"] for i, r in rows}
    assert all(hid[i][0] == TrackState.LOST for i in range(a + 2, b))   # never TRACKING while unseen
    back = next(i for i in range(b, max(hid) + 1) if hid[i][2] >= 300)
    ok = next((i for i in range(back, max(hid) + 1) if hid[i][0] == TrackState.TRACKING and hid[i][1] < 0.1), None)
    assert ok is not None and ok - back <= 10, (back, ok)
    assert all(hid[i][1] < 0.1 for i in range(ok, max(hid) + 1) if hid[i][0] == TrackState.TRACKING)


def test_recorder_writes_per_object_masks_as_labels(tmp_path, small_intr):
    h, w = 240, 320
    m1 = np.zeros((h, w), bool)
    m1[10:50, 10:60] = True
    m2 = np.zeros((h, w), bool)
    m2[100:140, 200:260] = True
    with Recorder(tmp_path / "rec", small_intr) as rec:
        for i in range(2):
            rec.write(Frame(rgb=np.zeros((h, w, 3), np.uint8), depth=np.ones((h, w), np.float32), intrinsics=small_intr,
                            stamp_ns=i + 1, index=i, mask=m1 | m2, gt={"x": np.eye(4), "y": np.eye(4)},
                            extras={"masks": {"x": m1, "y": m2}}))
    with open_source(f"replay:{tmp_path / 'rec'}") as src:
        frames = list(src)
    assert len(frames) == 2
    for f in frames:
        assert np.array_equal(f.extras["masks"]["x"], m1) and np.array_equal(f.extras["masks"]["y"], m2)
        assert np.array_equal(f.mask, m1 | m2) and set(f.gt) == {"x", "y"}


def test_a_lost_object_searches_on_the_worker_while_the_others_track(crossing):
    import threading
    models = load_models(crossing)
    names = list(models)
    with open_source(f"replay:{crossing}:0:20") as src:
        frames = list(src)
    with MultiTracker.build(models, _refiner(), TrackerConfig(recovery="worker")) as mt:
        for nm in names:
            T = frames[0].gt[nm].copy()
            T[:3, 3] += [0.3, 0.0, 0.0] if nm == "005_tomato_soup_can" else 0.0   # wrong: it goes LOST
            mt.init(nm, T, frames[0].stamp_ns)
        states = [mt.step(f) for f in frames[1:]]
        assert states[2]["005_tomato_soup_can"].state == TrackState.LOST
        assert all(s[nm].state == TrackState.TRACKING for s in states for nm in ("003_cracker_box",
                                                                                "006_mustard_bottle"))
        assert any(t.name.startswith("any6d-recovery") for t in threading.enumerate())
    assert not any(t.name.startswith("any6d-recovery") and t.is_alive() for t in threading.enumerate())


def test_the_objects_periodic_twin_checks_fall_on_different_frames(crossing):
    """Every twin_every frames each object checks its pose's symmetric twins (~10 ms on a worker): the
    MultiTracker shifts each object's schedule, so no frame carries two objects' checks. The checks a confidence
    drop calls for (twin_drop) are not on a schedule: off here."""
    models = load_models(crossing)
    names = list(models)
    with open_source(f"replay:{crossing}:0:31") as src:
        frames = list(src)
    checked = {nm: [] for nm in names}
    with MultiTracker.build(models, _refiner(), TrackerConfig(recovery="wait", twin_every=12, twin_drop=0.0)) as mt:
        for nm in names:
            mt.init(nm, frames[0].gt[nm], frames[0].stamp_ns)
        for f in frames[1:]:
            before = {nm: mt.trackers[nm].stats.twin_checks for nm in names}
            mt.step(f)
            for nm in names:
                if mt.trackers[nm].stats.twin_checks > before[nm]:
                    checked[nm].append(f.index)
    assert len(checked["003_cracker_box"]) >= 2 and len(checked["006_mustard_bottle"]) >= 2
    frames_checked = [i for v in checked.values() for i in v]
    assert len(frames_checked) == len(set(frames_checked)), checked
