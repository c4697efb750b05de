"""Several objects through one run: `objects:` / repeated --object groups, registration of each object on the
same anchor frame, and every output per object (Zenoh topics and one status, JSONL, BOP CSV, eval)."""
import argparse
import json
import socket
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from devices.formats import read_bop_results_csv
from tracker import pipeline as P
from tracker.cli import main
from tracker.cli import run as run_cli
from tracker.core.config import ConfigError
from tracker.eval import report as eval_cli
from tracker.eval import datasets as D
from tracker.register.masks import MaskError, load_label_mask
from tracker.sinks.posefile import read_pose_log
from tracker.track.tracker import TrackerConfig


@pytest.fixture(scope="module")
def two_objects(tmp_path_factory):
    """A 16-frame recording of a box and a blob crossing (tracker/sim/multi.py), masks as one label image."""
    from tracker.sim.multi import MultiSpec, generate
    spec = MultiSpec.parse("objects=shape:box:5+shape:blob:3,frames=16,hidden=0,width=320,height=240,fx=300,seed=2")
    return generate(spec, tmp_path_factory.mktemp("multi") / "rec")


def _parse(argv):
    p = argparse.ArgumentParser()
    run_cli.add_arguments(p)
    return p.parse_args(argv)


def test_label_mask_picks_one_object(tmp_path):
    lab = np.zeros((6, 8), np.uint16)
    lab[1:3, 1:3] = 1
    lab[4:, 5:] = 7
    cv2.imwrite(str(tmp_path / "l.png"), lab)
    m = load_label_mask(str(tmp_path / "l.png"), (6, 8), 7)
    assert m.dtype == bool and m.sum() == 6 and m[5, 7]
    with pytest.raises(MaskError, match=r"no pixel has label 3 \(labels present: \[1, 7\]\)"):
        load_label_mask(str(tmp_path / "l.png"), (6, 8), 3)
    with pytest.raises(MaskError, match="frame is 10x6"):
        load_label_mask(str(tmp_path / "l.png"), (6, 10), 1)
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((6, 8, 3), np.uint8))
    with pytest.raises(MaskError, match="one channel"):
        load_label_mask(str(tmp_path / "rgb.png"), (6, 8), 1)


def test_repeated_object_groups_and_the_objects_list(tmp_path):
    args = _parse(["--object", "mug", "--shape", "cad:mug.ply", "--mask", "l.png", "--label", "2",
                   "--obj-id", "5", "--object", "box", "--model", "out/box", "--object", "tool", "--shape", "depth",
                   "--bbox", "1,2,30,40"])
    cfg = run_cli.config_from_args(args)
    assert [o.name for o in cfg.objects] == ["mug", "box", "tool"]
    assert cfg.objects[0] == P.ObjectSpec("mug", None, "cad:mug.ply", "l.png", 2, None, None, 5)
    assert cfg.objects[1].model == "out/box" and cfg.objects[2].bbox == (1, 2, 30, 40)
    # one group is today's one-object command
    one = run_cli.config_from_args(_parse(["--object", "mug", "--shape", "depth", "--click", "3,4"]))
    assert one.objects == () and one.object == "mug" and one.click == (3, 4)
    assert [o.name for o in P.object_specs(one)] == ["mug"]
    # the YAML list
    (tmp_path / "c.yaml").write_text(json.dumps({"objects": [
        {"name": "mug", "shape": "cad:mug.ply", "mask": "l.png", "label": 1, "obj_id": 5},
        {"name": "box", "model": "out/box"}]}))
    cfg = P.load_config(tmp_path / "c.yaml")
    assert [(o.name, o.label, o.obj_id) for o in cfg.objects] == [("mug", 1, 5), ("box", None, None)]


@pytest.mark.parametrize("objects, why", [
    ([{"name": "a", "shape": "depth"}, {"name": "a", "shape": "depth"}], "unique"),
    ([{"name": "a"}], "give a model"),
    ([{"shape": "depth"}], "needs a name"),
    ([{"name": "a", "shape": "depth", "mask": "m.png", "bbox": [0, 0, 5, 5]}], "one of mask, bbox and click"),
    ([{"name": "a", "shape": "depth", "label": 2}], "needs mask: a multi-label PNG"),
    ([{"name": "a", "shape": "depth", "colour": "red"}], r"unknown key 'objects\[0\]\.colour'"),
])
def test_bad_objects_are_named(tmp_path, objects, why):
    (tmp_path / "c.yaml").write_text(json.dumps({"objects": objects}))
    with pytest.raises(ConfigError, match=why):
        P.load_config(tmp_path / "c.yaml")


def test_bad_object_flags_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        _parse(["--object", "a", "--mask", "m.png", "--bbox", "0,0,4,4"])
    assert e.value.code == 2
    assert "--bbox: not allowed with argument --mask" in capsys.readouterr().err
    assert main(["run", "--shape", "depth", "--object", "a", "--object", "b", "--shape", "depth"]) == 2
    assert "before the first --object" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        _parse(["--object", "a", "--shape", "depth", "--object", "b", "--shape", "depth", "--bbox", "1,2"])
    assert e.value.code == 2 and "'1,2': expected 4" in capsys.readouterr().err


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_objects_end_to_end_over_zenoh(two_objects, tmp_path):
    """One run, two objects registered on frame 0 (one from the recording's own mask, one from a label of the
    label PNG): both Zenoh topics, one status listing both, one JSONL line per object per frame, a BOP CSV
    with each object's obj_id, per-object scores in the summary and in `any6d eval`."""
    from tracker.wire.client import PoseClient
    from tracker.wire.zenoh_config import ZenohSettings
    rec = Path(two_objects)
    meta = json.loads((rec / "meta.json").read_text())
    labels = meta["mask_labels"]
    assert set(labels) == {"box_5", "blob_3"}
    port = _free_port()
    out = tmp_path / "out"
    cfg = P.PipelineConfig(
        source=f"replay:{rec}", save_model=str(out / "model"), progress=False,
        tracker=TrackerConfig(use_refiner=False),
        objects=(P.ObjectSpec("box_5", shape=f"cad:{rec / 'objects' / 'box_5.glb'}", mask="recording", obj_id=5),
                 P.ObjectSpec("blob_3", shape=f"cad:{rec / 'objects' / 'blob_3.glb'}", mask=str(rec / "masks" /
                              "000000.png"), label=labels["blob_3"], obj_id=3)),
        sinks=P.SinkConfig(pose_log=str(out / "poses.jsonl"), bop_csv=str(out / "poses.csv"), video=None,
                           zenoh=True, zenoh_port=port, tracker_id="mt"))
    statuses = []
    with PoseClient(prefix="any6d/mt", settings=ZenohSettings.loopback(port)) as client:
        sub = client.session.declare_subscriber("any6d/mt/status",
                                                lambda s: statuses.append(json.loads(s.payload.to_bytes())))
        time.sleep(0.5)
        st = P.Pipeline(cfg).run()
        got = list(client.poses(timeout=3.0, count=2 * st.frames))
        sub.undeclare()
    assert st.frames == 16 and st.register_failures == 0
    # Zenoh: one topic per object, one status for the run that lists both
    assert {p.key for p in got} == {"any6d/mt/box_5/pose", "any6d/mt/blob_3/pose"}
    assert len(got) >= 2 * st.frames - 4
    assert statuses, "no status sample arrived"
    last = statuses[-1]
    assert set(last["objects"]) == {"box_5", "blob_3"} and last["model"] == "box_5,blob_3"
    assert all(o["seq"] > 0 for o in last["objects"].values())
    # JSONL: one line per object per frame, frames in order
    poses = read_pose_log(out / "poses.jsonl")
    assert len(poses) == 2 * st.frames
    assert [p.object_name for p in poses[:4]] == ["box_5", "blob_3", "box_5", "blob_3"]
    assert [p.frame_index for p in poses[::2]] == [p.frame_index for p in poses[1::2]]
    # BOP CSV: each object's obj_id, believed (TRACKING) poses only
    rows = read_bop_results_csv(out / "poses.csv")
    tracking = [p for p in poses if p.state.value == "TRACKING"]
    assert len(rows) == len(tracking) and {r.obj_id for r in rows} == {5, 3}
    # each model was saved on its own
    assert (out / "model" / "box_5" / "model.json").is_file() and (out / "model" / "blob_3" / "model.json").is_file()
    # the saved registrations start a second run of both objects, with no registration
    again = P.Pipeline(P.PipelineConfig(
        source=f"replay:{rec}", save_model=None, progress=False, max_frames=4, tracker=TrackerConfig(use_refiner=False),
        objects=tuple(P.ObjectSpec(n, model=str(out / "model" / n)) for n in ("box_5", "blob_3")),
        sinks=P.SinkConfig(pose_log=str(tmp_path / "again.jsonl"), video=None, zenoh=False))).run()
    assert again.frames == 4 and again.register_failures == 0 and again.register_s is None
    assert [p.object_name for p in read_pose_log(tmp_path / "again.jsonl")] == ["box_5", "blob_3"] * 4
    # the run's own per-object scores, and `any6d eval` on its log: per-object ADD / ADD-S AUC
    s = P.summary(st)
    assert set(s["per_object"]) == {"box_5", "blob_3"}
    assert s["per_object"]["box_5"]["add_auc"] > 80
    assert all(o["latency_ms_p50"] > 0 and sum(o["states"].values()) == 16 for o in s["per_object"].values())
    res = eval_cli.evaluate(D.load_ground_truth(rec), D.load_estimates(out / "poses.jsonl"))
    assert set(res.objects) == {"box_5", "blob_3"}
    assert res.objects["box_5"]["n"] == 16 and res.objects["box_5"]["add_auc"] > 80
    for name in ("box_5", "blob_3"):
        assert res.objects[name]["adds_auc"] == pytest.approx(s["per_object"][name]["adds_auc"], abs=5)


def test_assigned_obj_ids_are_distinct():
    from tracker.sinks.posefile import assign_obj_ids
    assert assign_obj_ids(["003_cracker_box", "004_sugar_box", "006_mustard_bottle"]) == \
        {"003_cracker_box": 1, "004_sugar_box": 2, "006_mustard_bottle": 3}   # no trailing digits: 1, 2, 3
    assert assign_obj_ids(["box_5", "blob_3"]) == {"box_5": 5, "blob_3": 3}
    assert assign_obj_ids(["a", "b_1", "c"], {"a": 1}) == {"a": 1, "b_1": 2, "c": 3}   # given first, then free ones


def test_a_multi_object_bop_csv_is_scored_per_object(two_objects, tmp_path, capsys):
    """`any6d run` of two objects with obj_ids unrelated to their names writes the BOP CSV and its obj_id
    sidecar; `any6d eval` of that CSV against the recording's ground truth scores each object as its JSONL log
    does. Without the sidecar, an obj_id that a ground-truth name ends in still finds its object."""
    import shutil
    from devices.formats import bop_obj_ids_path, read_bop_obj_ids
    rec = Path(two_objects)
    label = json.loads((rec / "meta.json").read_text())["mask_labels"]["blob_3"]
    out = tmp_path / "out"
    rc = main(["run", "--source", f"replay:{rec}", "--out", str(out), "--bop-csv", str(out / "poses.csv"),
               "--no-zenoh", "--no-video", "--no-progress",
               "--object", "box_5", "--shape", f"cad:{rec / 'objects' / 'box_5.glb'}", "--mask", "recording",
               "--obj-id", "2",
               "--object", "blob_3", "--shape", f"cad:{rec / 'objects' / 'blob_3.glb'}",
               "--mask", str(rec / "masks" / "000000.png"), "--label", str(label), "--obj-id", "7"])
    assert rc == 0
    assert {r.obj_id for r in read_bop_results_csv(out / "poses.csv")} == {2, 7}
    assert read_bop_obj_ids(out / "poses.csv") == {2: "box_5", 7: "blob_3"}
    capsys.readouterr()
    # the CSV holds the believed (TRACKING) poses: the log scored with the others as misses
    by_log = eval_cli.evaluate(D.load_ground_truth(rec), D.load_estimates(out / "poses.jsonl"), lost_as_missing=True)
    rc = main(["eval", "--run", str(out / "poses.csv"), "--gt", str(rec), "--out", str(tmp_path / "ev"), "--vsd", "off"])
    assert rc == 0
    table = capsys.readouterr().out
    assert "| box_5 |" in table and "| blob_3 |" in table and "obj_0000" not in table
    summary = json.loads((tmp_path / "ev" / "summary.json").read_text())
    by_csv = summary["objects"] if "objects" in summary else summary
    for name in ("box_5", "blob_3"):
        assert by_csv[name]["add_auc"] == pytest.approx(by_log.objects[name]["add_auc"], abs=1e-6)
        assert by_log.objects[name]["n"] == 16
    # the CSV alone, its obj_ids renamed to the digits the ground-truth names end in: matched by them
    plain = tmp_path / "plain.csv"
    rows = read_bop_results_csv(out / "poses.csv")
    from devices.formats import write_bop_results_csv
    from dataclasses import replace as _replace
    write_bop_results_csv(plain, [_replace(r, obj_id={2: 5, 7: 3}[r.obj_id]) for r in rows])
    assert not bop_obj_ids_path(plain).exists()
    res = eval_cli.evaluate(D.load_ground_truth(rec), D.load_estimates(plain))
    assert set(res.objects) == {"box_5", "blob_3"}
    assert any("obj_000005 -> 'box_5'" in n for n in res.notes)
    assert res.objects["blob_3"]["add_auc"] == pytest.approx(by_log.objects["blob_3"]["add_auc"], abs=1e-6)
    # a sidecar that says two objects are one id is the user's file: a clear error, exit 2
    shutil.copy(out / "poses.csv", tmp_path / "bad.csv")
    bop_obj_ids_path(tmp_path / "bad.csv").write_text(json.dumps({"obj_ids": {"a": 2, "b": 2}}))
    assert main(["eval", "--run", str(tmp_path / "bad.csv"), "--gt", str(rec), "--vsd", "off",
                 "--out", str(tmp_path / "ev2")]) == 2
    assert "share one obj_id" in capsys.readouterr().err


def test_register_one_object_of_a_label_png(two_objects, tmp_path, capsys):
    """`any6d register --mask LABELS.png --label K`: the object with that id, at its ground-truth pose."""
    from devices import formats as F
    rec = Path(two_objects)
    label = json.loads((rec / "meta.json").read_text())["mask_labels"]["box_5"]
    rc = main(["register", "--anchor", f"{rec}:0", "--mask", str(rec / "masks" / "000000.png"), "--label",
               str(label), "--shape", f"cad:{rec / 'objects' / 'box_5.glb'}@m", "--name", "box", "--out",
               str(tmp_path / "box")])
    assert rc == 0
    T = np.asarray(json.loads(capsys.readouterr().out)["T_cam_obj_anchor"]["T"])
    gt = F.read_gt_jsonl(rec / "gt.jsonl")[0][2]["box_5"]
    assert np.linalg.norm(T[:3, 3] - gt[:3, 3]) < 0.01
    rc = main(["register", "--anchor", f"{rec}:0", "--mask", str(rec / "masks" / "000000.png"), "--label", "9",
               "--shape", "depth", "--out", str(tmp_path / "none")])
    assert rc == 2 and "no pixel has label 9" in capsys.readouterr().err
