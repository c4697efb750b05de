"""Round trips and error messages of devices/formats.py on files the tests write."""
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from devices import formats as F


def _pose(seed):
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-0.3, 0.3, 3) + [0, 0, 1.0]
    return T


def test_bop_scene_gt_round_trip_in_metres(tmp_path):
    gt = {0: [(1, _pose(0)), (5, _pose(1))], 7: [(2, _pose(2))]}
    F.write_bop_scene_gt(tmp_path / "scene_gt.json", gt)
    raw = json.loads((tmp_path / "scene_gt.json").read_text())
    assert raw["0"][0]["cam_t_m2c"][2] == pytest.approx(gt[0][0][1][2, 3] * 1000)  # mm on disk
    back = F.read_bop_scene_gt(tmp_path / "scene_gt.json")
    assert sorted(back) == [0, 7]
    for im_id, anns in gt.items():
        for (oid, T), (oid2, T2) in zip(anns, back[im_id]):
            assert oid == oid2
            np.testing.assert_allclose(T, T2, atol=1e-9)


def test_bop_scene_camera_and_camera_json(tmp_path):
    K = np.array([[600.0, 0, 320], [0, 601, 240], [0, 0, 1]])
    F.write_bop_scene_camera(tmp_path / "scene_camera.json", {3: (K, 0.1)})
    cams = F.read_bop_scene_camera(tmp_path / "scene_camera.json")
    np.testing.assert_allclose(cams[3][0], K)
    assert cams[3][1] == 0.1
    (tmp_path / "camera.json").write_text(json.dumps({"fx": 600, "fy": 601, "cx": 320, "cy": 240, "width": 640,
                                                      "height": 480, "depth_scale": 1.0}))
    cam = F.read_bop_camera(tmp_path / "camera.json")
    np.testing.assert_allclose(cam.K, K)
    assert (cam.width, cam.height) == (640, 480)


def test_models_info_symmetries_in_metres(tmp_path):
    S = np.eye(4)
    S[:3, :3] = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    S[:3, 3] = [0, 0, 10.0]  # mm
    doc = {"1": {"diameter": 100.0, "min_x": -10, "min_y": -20, "min_z": -30, "size_x": 20, "size_y": 40,
                 "size_z": 60, "symmetries_discrete": [S.reshape(-1).tolist()]},
           "2": {"diameter": 50.0, "symmetries_continuous": [{"axis": [0, 0, 2], "offset": [0, 0, 0]}]},
           "3": {"diameter": 80.0}}
    (tmp_path / "models_info.json").write_text(json.dumps(doc))
    info = F.read_bop_models_info(tmp_path / "models_info.json")
    assert info[1].diameter == pytest.approx(0.1)
    np.testing.assert_allclose(info[1].size_xyz, [0.02, 0.04, 0.06])
    assert info[1].symmetries_discrete[0][2, 3] == pytest.approx(0.01)
    np.testing.assert_allclose(info[2].symmetries_continuous[0][0], [0, 0, 1])
    assert info[1].symmetric and info[2].symmetric and not info[3].symmetric
    F.write_bop_models_info(tmp_path / "again.json", info)
    again = F.read_bop_models_info(tmp_path / "again.json")
    np.testing.assert_allclose(again[1].symmetries_discrete[0], info[1].symmetries_discrete[0])


def test_bop_results_csv_round_trip(tmp_path):
    rows = [F.BopEstimate(48, 1, 2, 0.9, _pose(3), 0.25), F.BopEstimate(48, 2, 2, 0.5, _pose(4), -1.0)]
    F.write_bop_results_csv(tmp_path / "r.csv", rows)
    back = F.read_bop_results_csv(tmp_path / "r.csv")
    assert [(r.scene_id, r.im_id, r.obj_id) for r in back] == [(48, 1, 2), (48, 2, 2)]
    np.testing.assert_allclose(back[0].T_cam_obj, rows[0].T_cam_obj, atol=1e-6)
    assert back[1].time == -1.0


def test_ycbineoat_files(tmp_path):
    K = np.array([[3.0e2, 0, 1.6e2], [0, 3.0e2, 1.2e2], [0, 0, 1]])
    F.write_matrix_txt(tmp_path / "cam_K.txt", K)
    np.testing.assert_allclose(F.read_ycbineoat_cam_K(tmp_path / "cam_K.txt"), K)
    for i in range(3):
        F.write_matrix_txt(tmp_path / "annotated_poses" / f"{i:07d}.txt", _pose(i))
    poses = F.read_ycbineoat_poses(tmp_path / "annotated_poses")
    assert list(poses) == ["0000000", "0000001", "0000002"]
    np.testing.assert_allclose(poses["0000002"], _pose(2), atol=1e-8)


def test_ycbv_txt_quaternion_order_and_missing(tmp_path):
    T = _pose(5)
    F.write_ycbv_pose_txt(tmp_path / "s.txt", [T, None])
    line = (tmp_path / "s.txt").read_text().splitlines()[0].split()
    q_xyzw = Rotation.from_matrix(T[:3, :3]).as_quat()
    np.testing.assert_allclose(np.abs([float(x) for x in line[:4]]), np.abs(np.roll(q_xyzw, 1)), atol=1e-6)
    back = F.read_ycbv_pose_txt(tmp_path / "s.txt")
    assert back[1] is None
    np.testing.assert_allclose(back[0], T, atol=1e-5)


def test_gt_jsonl_keeps_complete_lines(tmp_path):
    p = tmp_path / "gt.jsonl"
    line = json.dumps({"index": 0, "stamp_ns": 5, "objects": {"mug": _pose(0).tolist()}})
    p.write_text(line + "\n" + line.replace('"index": 0', '"index": 1')[:40])
    rows = F.read_gt_jsonl(p)
    assert len(rows) == 1 and rows[0][0] == 0 and "mug" in rows[0][2]


@pytest.mark.parametrize("name,content,needle", [
    ("scene_gt.json", '{"0": [{"cam_R_m2c": [1, 0, 0], "cam_t_m2c": [0, 0, 1], "obj_id": 1}]}', "expected 9"),
    ("scene_gt.json", "{not json", "not valid JSON"),
    ("scene_camera.json", '{"x": {"cam_K": [1,0,0,0,1,0,0,0,1]}}', "not an integer"),
    ("models_info.json", '{"1": {"size_x": 3}}', "diameter"),
])
def test_bad_content_names_the_file(tmp_path, name, content, needle):
    p = tmp_path / name
    p.write_text(content)
    reader = {"scene_gt.json": F.read_bop_scene_gt, "scene_camera.json": F.read_bop_scene_camera,
              "models_info.json": F.read_bop_models_info}[name]
    with pytest.raises(ValueError) as e:
        reader(p)
    assert str(p) in str(e.value) and needle in str(e.value)


def test_bad_pose_txt(tmp_path):
    p = tmp_path / "0.txt"
    p.write_text("1 0 0\n0 1 0\n")
    with pytest.raises(ValueError, match="expected 16"):
        F.read_ycbineoat_pose(p)
