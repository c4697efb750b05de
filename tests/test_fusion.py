"""Online model completion: the TSDF map, occluder rejection, the background thread, the better prior."""
import json
import threading

import numpy as np
import pytest
import trimesh

from devices.frame import Intrinsics
from tracker.track.fusion import FusionConfig, ModelFusion, TsdfMap, surface_pixels
from tracker.core.geometry import make_T, rotvec_to_mat
from tracker.model.object_model import ObjectModel, observed_vertices
from tracker.stage.render import Renderer
from tracker.model.shape import DepthShape
from tracker.core.types import Observation

INTR = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)


def _views(n: int, z: float = 0.45):
    """Poses that turn the object a full circle about the camera's vertical axis, with a tilt."""
    return [make_T(rotvec_to_mat([0.0, a, 0.0]) @ rotvec_to_mat([0.5, 0.0, 0.0]), [0.0, 0.0, z])
            for a in np.linspace(0, 2 * np.pi, n, endpoint=False)]


def _observe(renderer, mesh, T):
    r = renderer.render(mesh, T, INTR)
    return r.depth[0], r.rgb[0]


def _fuse(true_mesh, prior_mesh, poses, occluder=None, cfg=FusionConfig()):
    renderer = Renderer(threads=1)
    tsdf = TsdfMap(prior_mesh, cfg)
    model = ObjectModel("obj", prior_mesh)
    K = INTR.K
    for T in poses:
        depth, rgb = _observe(renderer, true_mesh, T)
        if occluder is not None:
            od, orgb = _observe(renderer, occluder, np.eye(4))
            front = (od > 0) & ((od < depth) | (depth == 0))
            depth, rgb = np.where(front, od, depth), np.where(front[..., None], orgb, rgb)
        side = 200
        win = np.array([60, 20, side, side], float)
        ren = renderer.render(model.mesh, T, K, window=win, size=(side, side), image_size=(320, 240), shade=False)
        ok = surface_pixels(depth, ren.depth[0], ren.mask[0], win, model.diameter, K, cfg)
        tsdf.integrate(depth, rgb, K, T, ok)
    return tsdf


def test_the_map_of_an_unobserved_prior_is_the_prior():
    box = trimesh.creation.box((0.06, 0.1, 0.14))
    m = TsdfMap(box).mesh()
    voxel = 0.14 * 1.6 / FusionConfig().voxels
    assert np.allclose(m.extents, box.extents, atol=1.5 * voxel)
    assert m.is_watertight


def test_fusion_grows_a_too_thin_prior_and_carves_a_too_fat_one():
    true = trimesh.creation.box((0.06, 0.1, 0.14))
    for prior_ext in ((0.035, 0.1, 0.14), (0.09, 0.1, 0.14)):
        prior = trimesh.creation.box(prior_ext)
        m = _fuse(true, prior, _views(24)).mesh()
        err = np.abs(m.extents / true.extents - 1)
        assert err.max() < 0.08, (prior_ext, m.extents)


def test_an_occluder_in_front_is_not_fused():
    true = trimesh.creation.box((0.06, 0.1, 0.14))
    plate = trimesh.creation.box((0.05, 0.05, 0.005))
    plate.apply_translation([0.0, 0.0, 0.36])          # 9 cm in front of the object, in the camera frame
    m = _fuse(true, true.copy(), _views(12), occluder=plate).mesh()
    assert np.allclose(m.extents, true.extents, atol=0.01), m.extents


def test_the_map_stays_within_its_memory_bound():
    tsdf = TsdfMap(trimesh.creation.box((0.3, 0.2, 0.1)))
    assert tsdf.nbytes < 50 * 2**20


def test_model_fusion_publishes_versions_and_stops_its_thread():
    true = trimesh.creation.box((0.06, 0.1, 0.14))
    prior = trimesh.creation.box((0.035, 0.1, 0.14))
    model = ObjectModel("obj", prior)
    renderer = Renderer(threads=1)
    before = set(threading.enumerate())
    fusion = ModelFusion(model, FusionConfig(remesh_interval_s=0.0))
    offered = 0
    for T in _views(16):
        depth, rgb = _observe(renderer, true, T)
        fusion._queue.join()                  # a camera's pace: the worker keeps up
        offered += fusion.offer(Observation(rgb, depth, INTR.K), T, confidence=0.9)
    assert not fusion.offer(Observation(rgb, depth, INTR.K), T, confidence=0.2)   # not believed: never fused
    fused = fusion.flush()
    fusion.close()
    assert offered >= 10 and fused.version >= 1 and fused.name == "obj"
    assert np.abs(fused.extents / true.extents - 1).max() < 0.1
    assert fusion.stats.keyframes == offered
    assert set(threading.enumerate()) <= before


def test_depth_prior_of_a_face_on_box_is_not_paper_thin():
    renderer = Renderer(threads=1)
    box = trimesh.creation.box((0.1, 0.14, 0.04))
    T = make_T(np.eye(3), [0.0, 0.0, 0.5])                  # the 4 cm side along the view
    r = renderer.render(box, T, INTR)
    shape = DepthShape().build(r.rgb[0], r.depth[0], INTR.K, r.mask[0])
    assert sorted(shape.mesh.extents)[0] >= 0.4 * 0.1 * 0.9


def test_depth_prior_reaches_the_silhouette_outline():
    # the front is cut from an eroded mask on a grid; its rim is moved back out to the outline
    renderer = Renderer(threads=1)
    box = trimesh.creation.box((0.1, 0.14, 0.04))
    for rv in ([0.0, 0.0, 0.0], [0.0, 0.0, 0.6]):
        T = make_T(rotvec_to_mat(rv), [0.0, 0.0, 0.5])
        r = renderer.render(box, T, INTR)
        shape = DepthShape().build(r.rgb[0], r.depth[0], INTR.K, r.mask[0])
        A = np.linalg.inv(T) @ shape.T_cam_obj                # model frame -> box frame
        v = shape.mesh.vertices @ A[:3, :3].T + A[:3, 3]
        assert np.all(np.abs((v.max(0) - v.min(0))[:2] / box.extents[:2] - 1) < 0.04), rv


def test_depth_prior_closes_down_to_the_table():
    renderer = Renderer(threads=1)
    box = trimesh.creation.box((0.08, 0.06, 0.12))
    box.apply_translation([0, 0, 0.06])                          # standing on z = 0
    table = trimesh.creation.box((1.0, 1.0, 0.01))
    table.apply_translation([0, 0, -0.005])
    scene = trimesh.util.concatenate([box, table])
    # a camera 0.5 m from the box centre, looking down at it at 50 degrees
    target = np.array([0.0, 0.0, 0.06])
    el = np.radians(50)
    C = target + 0.5 * np.array([0.0, -np.cos(el), np.sin(el)])
    z = (target - C) / np.linalg.norm(target - C)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R_world_cam = np.stack([x, np.cross(z, x), z], axis=1)
    T = np.linalg.inv(make_T(R_world_cam, C))                   # world (= box frame) -> camera
    r = renderer.render(scene, T, INTR)
    obj = renderer.render(box, T, INTR)
    mask = obj.mask[0] & (np.abs(obj.depth[0] - r.depth[0]) < 1e-4)
    shape = DepthShape().build(r.rgb[0], r.depth[0], INTR.K, mask)
    A = np.linalg.inv(T) @ shape.T_cam_obj                    # model frame -> world (box) frame
    v = shape.mesh.vertices @ A[:3, :3].T + A[:3, 3]
    assert v[:, 2].min() < 0.01                                 # the back reaches the table
    assert np.all(np.abs((v.max(0) - v.min(0)) / np.array([0.08, 0.06, 0.12]) - 1) < 0.25)


def test_a_model_free_run_saves_the_fused_model(short_sequence, tmp_path):
    from tracker.pipeline import Pipeline, PipelineConfig, SinkConfig
    before = set(threading.enumerate())
    cfg = PipelineConfig(source=f"replay:{short_sequence}", shape="depth", mask="recording",
                         save_model=str(tmp_path / "model"), progress=False,
                         fusion=FusionConfig(novelty_deg=1.0, remesh_interval_s=0.0, min_confidence=0.3),
                         sinks=SinkConfig(pose_log=str(tmp_path / "poses.jsonl"), video=None, zenoh=False))
    st = Pipeline(cfg).run()
    assert st.frames == 24
    info = json.loads((tmp_path / "model" / "model.json").read_text())
    assert info["version"] >= 1 and info["provenance"]["shape_source"] == "depth"
    loaded = ObjectModel.load(tmp_path / "model")
    assert loaded.version == info["version"]
    seen = observed_vertices(loaded.mesh)   # which surface was observed survives mesh.glb (re-acquisition needs it)
    assert seen is not None and 0 < seen.mean() < 1
    assert {t for t in threading.enumerate() if t.name.startswith("fusion")} - before == set()


def test_a_depth_priors_unseen_side_is_plain_not_a_copy_of_the_front():
    renderer = Renderer(threads=1)
    true = trimesh.creation.box((0.06, 0.1, 0.14))
    true.visual = trimesh.visual.ColorVisuals(true, vertex_colors=np.tile([40, 200, 40, 255], (len(true.vertices), 1)))
    prior = trimesh.creation.box((0.06, 0.1, 0.14)).subdivide().subdivide()
    stripes = np.where((prior.vertices[:, 1] > 0)[:, None], [255, 0, 0, 255], [0, 0, 255, 255])
    prior.visual = trimesh.visual.ColorVisuals(prior, vertex_colors=stripes.astype(np.uint8))
    T = make_T(np.eye(3), [0.0, 0.0, 0.45])                      # the camera sees the -z face only
    depth, rgb = _observe(renderer, true, T)
    kept, plain = TsdfMap(prior), TsdfMap(prior, prior_colours=False)
    for tsdf in (kept, plain):
        tsdf.integrate(depth, rgb, INTR.K, T, depth > 0)
    far = lambda m: np.asarray(m.visual.vertex_colors)[m.vertices[:, 2] > 0.05, :3].astype(float)
    assert np.ptp(far(kept.mesh()), axis=0).max() > 100             # the prior's stripes stay
    hidden = far(plain.mesh())
    assert np.ptp(hidden, axis=0).max() < 1 and hidden[0, 1] > hidden[0, 0]   # one plain colour, the observed green
    m = plain.mesh()
    seen = observed_vertices(m)          # ...marked as never observed, the face the camera saw as observed
    assert not seen[m.vertices[:, 2] > 0.05].any() and seen[m.vertices[:, 2] < -0.065].mean() > 0.9
    assert observed_vertices(kept.mesh()) is None   # a prior whose colours stand for the unseen side has no mark
