"""`any6d eval` end to end on a native recording the test writes, with an injected analytic depth renderer."""
import json

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from tracker.cli import main
from tracker.eval import report
from tracker.eval import datasets as D

W, H = 80, 60
K = np.array([[120.0, 0, 39.5], [0, 120.0, 29.5], [0, 0, 1]])
HALF = np.array([0.03, 0.02, 0.04])  # a 6 x 4 x 8 cm box


def box_depth(model, T, K_, w, h):
    """Ray-cast an axis-aligned box (the model's bounds) with the slab method: HxW depth in metres."""
    lo, hi = np.asarray(model.mesh.bounds[0]), np.asarray(model.mesh.bounds[1])
    R, t = T[:3, :3], T[:3, 3]
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    d = np.stack([(uu - K_[0, 2]) / K_[0, 0], (vv - K_[1, 2]) / K_[1, 1], np.ones_like(uu)], -1)
    o = -R.T @ t
    dr = d @ R
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / dr, (hi - o) / dr
    tn = np.nanmax(np.minimum(t1, t2), axis=-1)
    tf = np.nanmin(np.maximum(t1, t2), axis=-1)
    hit = (tf >= tn) & (tn > 0)
    return np.where(hit, tn, 0.0).astype(np.float32)  # ray z component is 1: the parameter is the depth


def _poses(n=12):
    out = []
    for i in range(n):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", [0.2 + 0.05 * i, 0.3, 0.1 * i]).as_matrix()
        T[:3, 3] = [0.01 * np.sin(i), 0.0, 0.5]
        out.append(T)
    return out


@pytest.fixture()
def recording(tmp_path):
    rec = tmp_path / "rec"
    (rec / "depth").mkdir(parents=True)
    (rec / "meta.json").write_text(json.dumps({"intrinsics": {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2],
                                                              "cy": K[1, 2], "width": W, "height": H},
                                               "depth_units": "mm"}))
    mesh = trimesh.creation.box(extents=2 * HALF)
    mesh.export(str(rec / "object.glb"))
    model = D.object_from_mesh("box", mesh).model()
    with (rec / "gt.jsonl").open("w") as f:
        for i, T in enumerate(_poses()):
            f.write(json.dumps({"index": i, "stamp_ns": i * 33_000_000, "objects": {"box": T.tolist()}}) + "\n")
            d = box_depth(model, T, K, W, H)
            cv2.imwrite(str(rec / "depth" / f"{i:06d}.png"), np.round(d * 1000).astype(np.uint16))
    log = tmp_path / "run.jsonl"
    rng = np.random.default_rng(0)
    with log.open("w") as f:
        for i, T in enumerate(_poses()):
            E = T.copy()
            E[:3, 3] += rng.normal(0, 0.002 * (1 + i % 4), 3)
            state = "LOST" if i in (7, 8) else "TRACKING"
            f.write(json.dumps({"stamp_ns": i * 33_000_000, "frame_index": i, "object": "box",
                                "T_cam_obj": None if i == 8 else E.tolist(), "confidence": 0.9 - 0.05 * i,
                                "state": state}) + "\n")
    return rec, log


def test_evaluate_with_injected_renderer_writes_report_and_plots(recording, tmp_path):
    rec, log = recording
    gt = D.load_ground_truth(rec)
    assert "box" in gt.objects and gt.objects["box"].mesh is not None
    res = report.evaluate(gt, D.load_estimates(log), render_depth=box_depth)
    assert res.vsd_available
    o = res.objects["box"]
    assert o["n"] == 12 and o["missing"] == 1
    assert 0 < o["ar_vsd"] <= 100 and 0 < o["adds_auc"] <= 100 and 0 < o["ar"] <= 100
    # The perfect-pose control: VSD error 0 where the estimate equals the ground truth.
    perfect = [D.Estimate((None, i), "box", T) for i, T in enumerate(_poses())]
    res0 = report.evaluate(gt, perfect, render_depth=box_depth, auc="trapezoid")
    assert res0.objects["box"]["ar_vsd"] == pytest.approx(100.0)
    assert res0.objects["box"]["add_auc"] == pytest.approx(100.0)
    out = tmp_path / "report"
    files = report.write_report(res, out, "test run", str(log), str(rec))
    names = {p.name for p in files}
    assert {"report.md", "per_instance.csv", "summary.json", "recall_add.png", "recall_adds.png",
            "errors_box.png"} <= names
    for p in files:
        assert p.stat().st_size > 0
    for png in out.glob("*.png"):
        im = cv2.imread(str(png))
        assert im is not None and im.shape[0] > 100 and im.std() > 0
    md = (out / "report.md").read_text()
    assert "| Object | ADD-S | ADD | AR | MSSD | MSPD | VSD |" in md and "**Mean**" in md
    summary = json.loads((out / "summary.json").read_text())
    assert summary["objects"]["box"]["missing"] == 1


def test_cli_run_without_renderer_notes_missing_vsd(recording, tmp_path, capsys):
    rec, log = recording
    out = tmp_path / "o"
    assert main(["eval", "--run", str(log), "--gt", str(rec), "--out", str(out), "--vsd", "off",
                 "--lost-as-missing"]) == 0
    text = capsys.readouterr().out
    assert "VSD skipped" in text and "| box |" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["objects"]["box"]["missing"] == 2  # the LOST frames count as failures
    assert summary["objects"]["box"]["ar_vsd"] is None  # NaN is written as null
    assert (out / "errors_box.png").stat().st_size > 0


def test_cli_reports_bad_input(tmp_path, capsys):
    assert main(["eval", "--run", str(tmp_path / "none.jsonl"), "--gt", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "any6d eval:" in err and "Traceback" not in err


def test_multi_object_run_scored_per_object(tmp_path):
    """A pose log of a two-object run (one line per object per frame) against a two-object recording."""
    rec = tmp_path / "rec"
    (rec / "objects").mkdir(parents=True)
    trimesh.creation.box(extents=2 * HALF).export(str(rec / "objects" / "box.glb"))
    trimesh.creation.box(extents=(0.05, 0.05, 0.05)).export(str(rec / "objects" / "cube.glb"))
    log = tmp_path / "run.jsonl"
    with (rec / "gt.jsonl").open("w") as g, log.open("w") as f:
        for i, T in enumerate(_poses()):
            U = T.copy()
            U[0, 3] += 0.15
            g.write(json.dumps({"index": i, "objects": {"box": T.tolist(), "cube": U.tolist()}}) + "\n")
            off = U.copy()
            off[:3, 3] += [0.0, 0.03, 0.0]  # the cube's estimate is 3 cm off, the box's exact
            for name, E in (("box", T), ("cube", off)):
                f.write(json.dumps({"frame_index": i, "object": name, "T_cam_obj": E.tolist(),
                                    "confidence": 0.9, "state": "TRACKING"}) + "\n")
    res = report.evaluate(D.load_ground_truth(rec), D.load_estimates(log), auc="trapezoid")
    assert set(res.objects) == {"box", "cube"}
    assert res.objects["box"]["n"] == res.objects["cube"]["n"] == 12
    assert res.objects["box"]["add_auc"] == pytest.approx(100.0)
    assert res.objects["cube"]["add_auc"] == pytest.approx(70.0, abs=0.6)  # 1 - 3 cm / 10 cm
    assert res.mean["add_auc"] == pytest.approx(85.0, abs=0.3)
