"""PoseLogSink on real files: JSONL / BOP CSV / TUM round trips, interrupted writers, failing disks."""
import json
import logging
import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from devices.formats import read_bop_results_csv
from tracker.sinks import Sink
from tracker.sinks.posefile import (SCHEMA, PoseLogError, PoseLogSink, pose_log_to_bop, read_pose_log, read_tum,
                                    read_tum_arrays)
from tracker.core.types import PoseEstimate, TrackState

REPO = Path(__file__).resolve().parents[1]
STAMP0 = 1_712_345_678_123_456_789  # a realistic epoch stamp: float seconds cannot hold it to the ns


def _est(i, state=TrackState.TRACKING, name="obj_000005", T=None):
    rng = np.random.default_rng(i)
    if T is None:
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        T[:3, 3] = rng.uniform(-0.2, 0.2, 3) + [0, 0, 0.7]
    return PoseEstimate(name, T, confidence=float(rng.uniform(0.5, 1)), state=state, stamp_ns=STAMP0 + i * 33_333_333,
                        frame_index=i, latency_ms=float(rng.uniform(5, 15)), size_m=(0.1, 0.06, 0.2),
                        stages_ms={"render": 1.5, "infer": 4.25})


def _seq():
    ests = [_est(i) for i in range(6)]
    ests.append(_est(6, TrackState.LOST, T=np.full((4, 4), np.nan)))
    ests.append(_est(7, TrackState.LOST))  # a pose the tracker does not believe: JSONL only
    ests.append(_est(8, TrackState.TRACKING))
    return ests


def _same(a: PoseEstimate, b: PoseEstimate):
    assert (a.object_name, a.state, a.stamp_ns, a.frame_index, a.frame_id) == (
        b.object_name, b.state, b.stamp_ns, b.frame_index, b.frame_id)
    np.testing.assert_allclose(a.T_cam_obj, b.T_cam_obj, atol=1e-12)
    assert a.confidence == pytest.approx(b.confidence)
    assert a.latency_ms == pytest.approx(b.latency_ms)
    assert a.size_m == pytest.approx(b.size_m)
    assert a.stages_ms == pytest.approx(b.stages_ms)


def test_jsonl_bop_tum_round_trip(tmp_path):
    ests = _seq()
    sink = PoseLogSink(tmp_path / "poses.jsonl", bop_path=tmp_path / "res.csv", tum_path=tmp_path / "traj.txt",
                       bop_scene_id=3)
    assert isinstance(sink, Sink)
    for e in ests:
        sink.write(e)
    sink.close()
    sink.close()  # idempotent
    assert sink.stats() == {"received": 9, "lost_poses": 0, "written": {"jsonl": 9, "bop": 7, "tum": 7},
                            "errors": {"jsonl": 0, "bop": 0, "tum": 0}}

    rec = json.loads((tmp_path / "poses.jsonl").read_text().splitlines()[0])
    assert rec["schema"] == SCHEMA and rec["object"] == "obj_000005" and len(rec["orientation_xyzw"]) == 4
    np.testing.assert_allclose(rec["position"], ests[0].T_cam_obj[:3, 3])
    np.testing.assert_allclose(rec["orientation_xyzw"], ests[0].quaternion_xyzw)
    back = read_pose_log(tmp_path / "poses.jsonl")
    assert len(back) == len(ests)
    for a, b in zip(ests, back):
        if np.all(np.isfinite(a.T_cam_obj)):
            _same(a, b)
    assert back[6].state == TrackState.LOST and np.all(np.isnan(back[6].T_cam_obj))

    believed = [e for e in ests if e.state == TrackState.TRACKING]
    bop = read_bop_results_csv(tmp_path / "res.csv")
    assert [(r.scene_id, r.im_id, r.obj_id) for r in bop] == [(3, e.frame_index, 5) for e in believed]
    for r, e in zip(bop, believed):
        np.testing.assert_allclose(r.T_cam_obj, e.T_cam_obj, atol=1e-7)
        assert r.score == pytest.approx(e.confidence) and r.time == pytest.approx(e.latency_ms / 1000)

    tum = read_tum(tmp_path / "traj.txt")
    assert [s for s, _ in tum] == [e.stamp_ns for e in believed]  # exact to the nanosecond
    for (_, T), e in zip(tum, believed):
        np.testing.assert_allclose(T, e.T_cam_obj, atol=1e-12)
    stamps, Ts = read_tum_arrays(tmp_path / "traj.txt")
    assert stamps.dtype == np.int64 and Ts.shape == (len(believed), 4, 4)

    # the JSONL alone is enough to rebuild the BOP file, e.g. after an interrupted run
    assert pose_log_to_bop(tmp_path / "poses.jsonl", tmp_path / "res2.csv", scene_id=3) == len(believed)
    for r, r2 in zip(bop, read_bop_results_csv(tmp_path / "res2.csv")):
        np.testing.assert_allclose(r.T_cam_obj, r2.T_cam_obj, atol=1e-9)


def test_tum_one_file_per_object(tmp_path):
    with PoseLogSink(tmp_path / "p.jsonl", tum_path=tmp_path / "traj_{object}.txt") as sink:
        for i in range(3):
            sink.write(_est(i, name="mug"))
            sink.write(_est(i, name="can"))
    assert len(read_tum(tmp_path / "traj_mug.txt")) == 3 and len(read_tum(tmp_path / "traj_can.txt")) == 3
    assert {e.object_name for e in read_pose_log(tmp_path / "p.jsonl")} == {"mug", "can"}


_KILLED_WRITER = """
import os, sys
sys.path.insert(0, sys.argv[2])
from tests.test_sinks_posefile import _est
from tracker.sinks.posefile import PoseLogSink
sink = PoseLogSink(sys.argv[1] + "/p.jsonl", tum_path=sys.argv[1] + "/t.txt")
for i in range(20):
    sink.write(_est(i))
os._exit(3)  # killed: no close, no interpreter shutdown, no buffer flush
"""


def test_killed_writer_keeps_every_line(tmp_path):
    r = subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(tmp_path), str(REPO)], cwd=REPO, timeout=60)
    assert r.returncode == 3
    assert [e.frame_index for e in read_pose_log(tmp_path / "p.jsonl")] == list(range(20))
    assert len(read_tum(tmp_path / "t.txt")) == 20


def test_unclosed_writer_readable_and_cut_last_line_skipped(tmp_path, caplog):
    sink = PoseLogSink(tmp_path / "p.jsonl")
    for i in range(5):
        sink.write(_est(i))
    assert len(read_pose_log(tmp_path / "p.jsonl")) == 5  # not closed, nothing lost
    with open(tmp_path / "p.jsonl", "a") as f:  # what a crash mid-line would leave
        f.write('{"schema": "any6d.pose/1", "object": "obj_0')
    with caplog.at_level(logging.WARNING):
        assert len(read_pose_log(tmp_path / "p.jsonl")) == 5
    assert "cut off" in caplog.text
    sink.close()


def test_reader_rejects_a_corrupt_middle_line(tmp_path):
    p = tmp_path / "p.jsonl"
    lines = [json.dumps({"schema": SCHEMA, "object": "a", "stamp_ns": 1, "frame_index": 0, "state": "TRACKING",
                         "confidence": 1.0, "T_cam_obj": np.eye(4).tolist()}), "{not json", ""]
    p.write_text("\n".join(lines))
    with pytest.raises(PoseLogError, match="line 2"):
        read_pose_log(p)
    assert len(read_pose_log(p, strict=False)) == 1
    (tmp_path / "t.txt").write_text("1.0 0 0 0 0 0 0\n")
    with pytest.raises(PoseLogError, match="line 1"):
        read_tum(tmp_path / "t.txt")


@pytest.mark.parametrize("schema, readable", [(SCHEMA, True), ("any6d.pose/1", True),  # the log's old name
                                              ("any6d.pose_msg/1", False)])  # a Zenoh message is not a log line
def test_reader_takes_the_pose_log_schema_under_its_old_name_too(tmp_path, schema, readable):
    p = tmp_path / "p.jsonl"
    p.write_text(json.dumps({"schema": schema, "object": "a", "stamp_ns": 1, "frame_index": 0, "state": "TRACKING",
                             "confidence": 1.0, "T_cam_obj": np.eye(4).tolist()}) + "\n")
    assert SCHEMA == "any6d.pose_log/1"
    if readable:
        assert [e.object_name for e in read_pose_log(p)] == ["a"]
    else:
        with pytest.raises(PoseLogError, match="schema"):
            read_pose_log(p)


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_disk_full_is_counted_and_logged(caplog):
    with caplog.at_level(logging.ERROR):
        sink = PoseLogSink("/dev/full")
        for i in range(250):
            sink.write(_est(i))
        sink.close()
    assert sink.lost_poses == 250 and sink.errors == 250 and sink.written == 0
    assert "No space left" in caplog.text and "closed with failed writes" in caplog.text
    assert len(caplog.records) < 10  # counted, not one log line per pose


def test_partial_write_is_truncated_and_the_log_recovers(tmp_path, caplog):
    """A file-size limit makes os.write stop mid-line, then fail; the half line must not survive."""
    p = tmp_path / "p.jsonl"
    sink = PoseLogSink(p)
    for i in range(3):
        sink.write(_est(i))
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    old = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    try:
        resource.setrlimit(resource.RLIMIT_FSIZE, (p.stat().st_size + 100, hard))
        with caplog.at_level(logging.ERROR):
            sink.write(_est(3))
            sink.write(_est(4))
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old)
    sink.write(_est(5))
    sink.close()
    assert sink.lost_poses == 2 and sink.written == 4
    assert "write failed" in caplog.text
    assert [e.frame_index for e in read_pose_log(p)] == [0, 1, 2, 5]  # strict: no corrupt line left behind


def test_write_after_close_is_counted(tmp_path):
    sink = PoseLogSink(tmp_path / "p.jsonl")
    sink.close()
    sink.write(_est(0))
    assert sink.lost_poses == 1
