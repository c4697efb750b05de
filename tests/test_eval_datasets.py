"""Ground-truth and estimate readers on dataset layouts the tests write, and estimate matching."""
import argparse
import json
import math

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from devices import formats as F
from tracker.bench import metrics as bench_metrics
from tracker.eval import datasets as D


def _pose(seed, z=0.8):
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), z]
    return T


def test_symmetry_transforms_discrete_and_continuous():
    S = np.eye(4)
    S[:3, :3] = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    info = F.ModelInfo(1, 0.1, None, None, (S,), ((np.array([0, 0, 1.0]), np.array([0.01, 0, 0])),))
    syms = D.symmetry_transforms(info)
    n = math.ceil(math.pi / 0.01)
    assert len(syms) == 2 * n
    np.testing.assert_allclose(syms[0], np.eye(4))
    on_axis = np.array([0.01, 0.0, 0.03, 1.0])  # a point on the continuous axis (through the offset)
    for T in syms[:n]:
        np.testing.assert_allclose(T @ on_axis, on_axis, atol=1e-12)
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    # The continuous steps are 2 pi / n apart.
    step = Rotation.from_matrix(syms[1][:3, :3]).magnitude()
    assert step == pytest.approx(2 * math.pi / n)
    assert D.symmetry_transforms(F.ModelInfo(2, 0.1, None, None)) == [pytest.approx(np.eye(4))]


def _write_bop(root, n_images=2):
    """A tiny BOP dataset: models/ (a 4 x 6 x 8 cm box in mm, symmetric), test/000002/ with depth."""
    (root / "models").mkdir(parents=True)
    box = trimesh.creation.box(extents=(40.0, 60.0, 80.0))
    box.export(str(root / "models" / "obj_000003.ply"))
    S = np.eye(4)
    S[:3, :3] = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    (root / "models" / "models_info.json").write_text(json.dumps({"3": {
        "diameter": float(np.linalg.norm([40, 60, 80])), "min_x": -20, "min_y": -30, "min_z": -40, "size_x": 40,
        "size_y": 60, "size_z": 80, "symmetries_discrete": [S.reshape(-1).tolist()]}}))
    (root / "camera.json").write_text(json.dumps({"fx": 500, "fy": 500, "cx": 31.5, "cy": 23.5, "width": 64,
                                                  "height": 48, "depth_scale": 0.1}))
    scene = root / "test" / "000002"
    (scene / "depth").mkdir(parents=True)
    K = np.array([[500.0, 0, 31.5], [0, 500, 23.5], [0, 0, 1]])
    gts = {i: [(3, _pose(i))] for i in range(n_images)}
    F.write_bop_scene_gt(scene / "scene_gt.json", gts)
    F.write_bop_scene_camera(scene / "scene_camera.json", {i: (K, 0.1) for i in range(n_images)})
    (scene / "scene_gt_info.json").write_text(json.dumps({str(i): [{"visib_fract": 0.05 if i == 1 else 0.9}]
                                                          for i in range(n_images)}))
    for i in range(n_images):
        cv2.imwrite(str(scene / "depth" / f"{i:06d}.png"), np.full((48, 64), 8000, np.uint16))  # 800 mm
    return gts


def test_bop_dataset_round_trip(tmp_path):
    gts = _write_bop(tmp_path)
    for path in (tmp_path, tmp_path / "test", tmp_path / "test" / "000002"):
        gt = D.load_ground_truth(path)
        assert gt.kind == "bop" and len(gt.instances) == 2
        g = gt.instances[0]
        assert g.key == (2, 0) and g.obj == "obj_000003"
        np.testing.assert_allclose(g.T_cam_obj, gts[0][0][1], atol=1e-9)
        assert (g.width, g.height) == (64, 48)
        assert gt.instances[1].visib_fract == 0.05
        depth = D.read_depth_m(g.depth_path, g.depth_scale_m)
        assert depth.dtype == np.float32 and depth[0, 0] == pytest.approx(0.8)
    obj = gt.objects["obj_000003"]
    assert obj.diameter == pytest.approx(np.linalg.norm([0.04, 0.06, 0.08]))
    assert obj.symmetric and len(obj.symmetries) == 2
    assert np.abs(obj.points).max() == pytest.approx(0.04)  # metres


def test_bop_csv_estimates_match_ground_truth(tmp_path):
    gts = _write_bop(tmp_path)
    T0 = gts[0][0][1]
    F.write_bop_results_csv(tmp_path / "r.csv", [F.BopEstimate(2, 0, 3, 0.2, _pose(9), 1.0),
                                                 F.BopEstimate(2, 0, 3, 0.9, T0, 1.0),
                                                 F.BopEstimate(2, 7, 3, 0.9, T0, 1.0)])
    gt = D.load_ground_truth(tmp_path)
    pairs, notes = D.match(gt, D.load_estimates(tmp_path / "r.csv"))
    np.testing.assert_allclose(pairs[0][1].T_cam_obj, T0, atol=1e-6)  # the higher score wins
    assert pairs[1][1] is None
    assert any("no ground truth" in n for n in notes) and any("no estimate" in n for n in notes)


def test_ycbineoat_sequence(tmp_path):
    root = tmp_path / "mustard0"
    F.write_matrix_txt(root / "cam_K.txt", np.array([[300.0, 0, 32], [0, 300, 24], [0, 0, 1]]))
    (root / "rgb").mkdir(parents=True)
    for i in range(4):
        cv2.imwrite(str(root / "rgb" / f"{i:07d}.png"), np.zeros((48, 64, 3), np.uint8))
        if i != 2:
            F.write_matrix_txt(root / "annotated_poses" / f"{i:07d}.txt", _pose(i))
    gt = D.load_ground_truth(root)
    assert gt.kind == "ycbineoat" and gt.object_names == ["006_mustard_bottle"]
    assert [g.key for g in gt.instances] == [(None, 0), (None, 1), (None, 3)]  # index = position in rgb/
    assert (gt.instances[0].width, gt.instances[0].height) == (64, 48)
    np.testing.assert_allclose(gt.instances[2].T_cam_obj, _pose(3), atol=1e-8)


def test_native_recording_and_pose_log(tmp_path):
    rec = tmp_path / "rec"
    rec.mkdir()
    (rec / "meta.json").write_text(json.dumps({"intrinsics": {"fx": 400, "fy": 400, "cx": 32, "cy": 24,
                                                              "width": 64, "height": 48}}))
    with (rec / "gt.jsonl").open("w") as f:
        for i in range(3):
            f.write(json.dumps({"index": i, "stamp_ns": 1000 * i, "objects": {"box": _pose(i).tolist()}}) + "\n")
    log = tmp_path / "poses.jsonl"
    with log.open("w") as f:
        for i in range(3):
            T = None if i == 1 else _pose(i).tolist()
            f.write(json.dumps({"stamp_ns": 1000 * i, "frame_index": i, "object": "my_box", "T_cam_obj": T,
                                "confidence": 0.8, "state": "TRACKING" if i != 2 else "LOST"}) + "\n")
    gt = D.load_ground_truth(rec)
    assert gt.kind == "native" and gt.instances[0].K[0, 0] == 400
    est = D.load_estimates(log)
    pairs, notes = D.match(gt, est)
    assert any("'my_box'" in n for n in notes)  # one object each side: paired despite the names
    assert pairs[0][1].T_cam_obj is not None and pairs[1][1].T_cam_obj is None
    pairs, _ = D.match(gt, est, lost_as_missing=True)
    assert pairs[2][1].T_cam_obj is None


def test_pose_log_errors_name_the_file(tmp_path):
    p = tmp_path / "bad.jsonl"
    p.write_text('{"frame_index": 0, "T_cam_obj": [[1, 0], [0, 1]]}\n')
    with pytest.raises(ValueError, match="bad.jsonl.*4x4"):
        D.read_pose_jsonl(p)


def _write_ycbv(root, methods):
    pts = np.random.default_rng(0).uniform(-0.05, 0.05, (200, 3))
    (root / "points").mkdir(parents=True)
    np.savetxt(root / "points" / "025_mug.xyz", pts, fmt="%.6f")
    gts = [_pose(i) for i in range(20)]
    F.write_ycbv_pose_txt(root / "poses" / "ground_truth" / "0048_025_mug.txt", gts)
    for name, fn in methods.items():
        F.write_ycbv_pose_txt(root / "poses" / name / "0048_025_mug.txt", [fn(i, T) for i, T in enumerate(gts)])
    return gts


def test_bench_metrics_on_a_small_keyframe_set(tmp_path):
    def shifted(i, T):
        if i % 2:
            return None  # no estimate
        T = T.copy()
        T[:3, 3] += [0.0, 0.0, 0.01]  # 1 cm: ADD = ADD-S-ish 1 cm
        return T
    _write_ycbv(tmp_path, {"perfect": lambda i, T: T, "half": shifted})
    out = tmp_path / "m.json"
    args = argparse.Namespace(ycbv_keyframes=str(tmp_path), methods=None, per_object=True, workers=1,
                              json_path=str(out))
    assert bench_metrics.run(args) == 0
    doc = json.loads(out.read_text())
    assert doc["what"] == "metrics"
    r = doc["results"]
    assert r["perfect"]["add_auc"] == pytest.approx(100.0, abs=1e-3)
    assert r["perfect"]["adds_auc"] == pytest.approx(100.0, abs=1e-3)
    # Half missing, half at 1 cm ADD: VOCap gives 0.5 x 0.9 of the range plus the 0-1 cm step at 0.05.
    assert r["half"]["n_missing"] == 10
    assert r["half"]["add_auc"] == pytest.approx((0.01 * 0.05 + 0.09 * 0.5) * 1000, abs=0.05)
    assert r["half"]["adds_auc"] >= r["half"]["add_auc"]  # ADD-S <= ADD on every instance
    assert r["half"]["per_object"]["025_mug"]["n"] == 20


def _shifted(T, dx):
    T = T.copy()
    T[0, 3] += dx
    return T


def _write_bop_two_instances(root):
    """One image holding two instances of object 3 (BOP allows several of one obj_id) and one of object 4."""
    gts = _write_bop(root, n_images=1)
    box = trimesh.creation.box(extents=(40.0, 60.0, 80.0))
    box.export(str(root / "models" / "obj_000004.ply"))
    info = json.loads((root / "models" / "models_info.json").read_text())
    info["4"] = {k: v for k, v in info["3"].items() if k != "symmetries_discrete"}
    (root / "models" / "models_info.json").write_text(json.dumps(info))
    scene = root / "test" / "000002"
    a, b, c = _pose(0), _shifted(_pose(0), 0.2), _pose(5)
    F.write_bop_scene_gt(scene / "scene_gt.json", {0: [(3, a), (3, b), (4, c)]})
    (scene / "scene_gt_info.json").write_text(json.dumps({"0": [{"visib_fract": 0.9}] * 3}))
    return a, b, c


def test_bop_multi_instance_matching_is_greedy_by_score_and_error(tmp_path):
    a, b, c = _write_bop_two_instances(tmp_path)
    gt = D.load_ground_truth(tmp_path)
    assert [g.obj for g in gt.instances] == ["obj_000003", "obj_000003", "obj_000004"]
    near_b, near_a = _shifted(b, 0.002), _shifted(a, 0.004)
    est = [D.Estimate((2, 0), "obj_000003", near_b, 0.9),   # listed first, but it is B's estimate
           D.Estimate((2, 0), "obj_000003", near_a, 0.8),
           D.Estimate((2, 0), "obj_000003", _shifted(a, 0.001), 0.1),  # beyond n = 2 instances: not considered
           D.Estimate((2, 0), "obj_000004", c, 0.5)]
    pairs, notes = D.match(gt, est)
    np.testing.assert_allclose(pairs[0][1].T_cam_obj, near_a)
    np.testing.assert_allclose(pairs[1][1].T_cam_obj, near_b)
    np.testing.assert_allclose(pairs[2][1].T_cam_obj, c)
    assert any("multi-instance" in n and n.startswith("1 ") for n in notes)
    # The higher-scored estimate takes the instance nearest to it; one far from both takes none.
    far = _shifted(a, 1.0)
    pairs, notes = D.match(gt, [D.Estimate((2, 0), "obj_000003", far, 0.9),
                                D.Estimate((2, 0), "obj_000003", near_a, 0.5)])
    assert pairs[0][1].T_cam_obj is near_a and pairs[1][1] is None
    assert any(n.startswith("1 estimates") and "matched no instance" in n for n in notes)
    assert any(n.startswith("2 of 3 ground-truth instances") for n in notes)
    # a LOST estimate scored as missing takes no instance's slot
    lost = D.Estimate((2, 0), "obj_000003", _shifted(a, 0.001), 0.99, state="LOST")
    pairs, _ = D.match(gt, [lost, D.Estimate((2, 0), "obj_000003", near_b, 0.9),
                            D.Estimate((2, 0), "obj_000003", near_a, 0.8)], lost_as_missing=True)
    assert pairs[0][1].T_cam_obj is near_a and pairs[1][1].T_cam_obj is near_b


def test_multi_instance_scores_each_instance(tmp_path):
    from tracker.eval import report as cli
    a, b, c = _write_bop_two_instances(tmp_path)
    gt = D.load_ground_truth(tmp_path)
    est = [D.Estimate((2, 0), "obj_000003", b, 0.9), D.Estimate((2, 0), "obj_000003", a, 0.8),
           D.Estimate((2, 0), "obj_000004", c, 0.7)]
    res = cli.evaluate(gt, est)
    assert res.objects["obj_000003"]["n"] == 2 and res.objects["obj_000003"]["missing"] == 0
    assert res.objects["obj_000003"]["add_or_adds_01d"] == pytest.approx(100.0)
    # Before BOP matching, both instances took the same best-scored estimate: one of them was 20 cm off.
    assert all(r.adds < 1e-9 for r in res.instances)


def test_native_recording_with_several_objects_reads_each_mesh(tmp_path):
    rec = tmp_path / "rec"
    (rec / "objects").mkdir(parents=True)
    trimesh.creation.box(extents=(0.04, 0.06, 0.08)).export(str(rec / "objects" / "box.glb"))
    trimesh.creation.icosphere(radius=0.03).export(str(rec / "objects" / "ball.glb"))
    with (rec / "gt.jsonl").open("w") as f:
        f.write(json.dumps({"index": 0, "objects": {"box": _pose(0).tolist(), "ball": _pose(1).tolist()}}) + "\n")
    gt = D.load_ground_truth(rec)
    assert gt.object_names == ["ball", "box"]
    assert gt.objects["ball"].diameter == pytest.approx(0.06, rel=0.02)
    assert gt.objects["box"].diameter == pytest.approx(np.linalg.norm([0.04, 0.06, 0.08]))
