"""Anchor registration: succeeds on a synthetic anchor; bad inputs raise clear errors and write nothing."""
import json

import numpy as np
import pytest
import trimesh

from devices import open_source
from tracker.register.anchor import RegistrationError, proper_rotations, register
from tracker.core.geometry import relative_pose
from tracker.register.masks import MaskError, mask_from_bbox, mask_from_click
from tracker.model.shape import CadShape, DepthShape, MeshShape
from tracker.core.types import Observation


def _obs(frame) -> Observation:
    return Observation.of(frame.rgb, frame.depth, frame.intrinsics.K, frame.mask)


@pytest.fixture(scope="module")
def anchor(short_sequence):
    meta = json.loads((short_sequence / "meta.json").read_text())
    name = next(iter(meta["objects"]))
    with open_source(f"replay:{short_sequence}") as src:
        frame = next(iter(src))
    return frame, name, short_sequence / "object.glb"


def test_24_proper_rotations():
    R = proper_rotations()
    assert len(R) == 24 and all(np.isclose(np.linalg.det(r), 1) for r in R)
    assert len({tuple(r.ravel()) for r in R}) == 24


def test_cad_registration_recovers_the_pose(anchor):
    frame, name, mesh_path = anchor
    reg = register(_obs(frame), CadShape(str(mesh_path), "m"), None)
    T_gt = frame.gt[name]
    pts = reg.model.sample_points(500)
    add = np.linalg.norm((pts @ reg.T_cam_obj[:3, :3].T + reg.T_cam_obj[:3, 3]) - (pts @ T_gt[:3, :3].T + T_gt[:3, 3]),
                         axis=1).mean()
    assert add < 0.1 * reg.model.diameter
    assert reg.confidence > 0.3


def test_mesh_registration_recovers_scale(anchor, tmp_path):
    frame, name, mesh_path = anchor
    gt = trimesh.load(str(mesh_path), force="mesh")
    damaged = gt.copy()
    damaged.vertices = damaged.vertices * 6.0 + [1.0, -2.0, 0.5]  # unknown scale and offset
    damaged.export(tmp_path / "o_n.glb")
    reg = register(_obs(frame), MeshShape(str(tmp_path / "o_n.glb")), None)
    diam_gt = np.linalg.norm(gt.extents)
    assert abs(np.linalg.norm(reg.model.extents) / diam_gt - 1) < 0.15
    saved = reg.model.save(tmp_path / "model")
    from tracker.model.object_model import ObjectModel
    back = ObjectModel.load(saved)
    assert np.allclose(back.T_anchor, reg.T_cam_obj) and np.allclose(back.extents, reg.model.extents, atol=1e-6)
    # relative pose convention: T_A->Q = T_Q @ inv(T_A) maps the anchor pose onto the query pose
    T_q = reg.T_cam_obj.copy()
    T_q[:3, 3] += [0.01, 0, 0]
    assert np.allclose(relative_pose(reg.T_cam_obj, T_q) @ reg.T_cam_obj, T_q)


def test_depth_shape_is_closed_and_metric(anchor):
    frame, name, _ = anchor
    reg = register(_obs(frame), DepthShape(), None)
    ext = np.sort(reg.model.extents)
    assert 0.01 < ext[-1] < 0.3
    assert reg.model.mesh.visual.kind == "vertex"


def test_bad_masks_raise(anchor):
    frame, _, mesh_path = anchor
    K = frame.intrinsics.K
    shape = CadShape(str(mesh_path), "m")
    with pytest.raises(RegistrationError, match="empty"):
        register(Observation.of(frame.rgb, frame.depth, K, np.zeros_like(frame.mask)), shape, None)
    few = np.zeros_like(frame.mask)
    ys, xs = np.nonzero(frame.mask & (frame.depth > 0))
    few[ys[:5], xs[:5]] = True
    with pytest.raises(RegistrationError, match="only 5 valid depth pixels"):
        register(Observation.of(frame.rgb, frame.depth, K, few), shape, None)
    with pytest.raises(RegistrationError, match="no depth on the object"):
        no_depth = np.where(frame.mask, 0, frame.depth).astype(np.float32)
        register(Observation.of(frame.rgb, no_depth, K, frame.mask), shape, None)
    with pytest.raises(RegistrationError, match="mask is 10x10"):
        register(Observation.of(frame.rgb, frame.depth, K, np.ones((10, 10), bool)), shape, None)
    with pytest.raises(MaskError, match="outside"):
        mask_from_bbox(frame.depth, K, (1000, 1000, 1100, 1100))
    with pytest.raises(MaskError, match="outside"):
        mask_from_click(frame.depth, K, (-5, 3))


def test_flat_mesh_is_rejected(anchor, tmp_path):
    frame, _, _ = anchor
    flat = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], [[0, 1, 2], [1, 3, 2]])
    flat.export(tmp_path / "flat.ply")
    with pytest.raises(RegistrationError, match="flat"):
        register(_obs(frame), MeshShape(str(tmp_path / "flat.ply")), None)
    assert not (tmp_path / "model").exists()


def test_mask_from_box_and_click_find_the_object(anchor):
    frame, _, _ = anchor
    K = frame.intrinsics.K
    ys, xs = np.nonzero(frame.mask)
    box = (xs.min() - 8, ys.min() - 8, xs.max() + 8, ys.max() + 8)
    m = mask_from_bbox(frame.depth, K, box)
    iou = (m & frame.mask).sum() / (m | frame.mask).sum()
    assert iou > 0.6
    c = mask_from_click(frame.depth, K, (int(np.median(xs)), int(np.median(ys))))
    assert (c & frame.mask).sum() / (c | frame.mask).sum() > 0.6
