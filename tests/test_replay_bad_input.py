"""`any6d run` on bad recordings: corrupt frames are skipped and reported; early ends, missing input exit non-0."""
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from devices import open_source

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def seq30(tmp_path_factory):
    from tracker.sim.synthetic import SimSpec, generate
    spec = SimSpec(object="shape:blob:3", frames=30, width=320, height=240, fx=300.0, profile="smooth", occluders=0,
                   seed=2)
    return generate(spec, tmp_path_factory.mktemp("seq30") / "rec")


def _ycbineoat(rec, out):
    """The recording in the YCBInEOAT layout: rgb/, depth/ (mm), masks/, cam_K.txt, annotated_poses/."""
    for d in ("rgb", "depth", "masks", "annotated_poses"):
        (out / d).mkdir(parents=True)
    with open_source(f"replay:{rec}") as src:
        for f in src:
            name = f"{f.index:04d}"
            cv2.imwrite(str(out / "rgb" / f"{name}.png"), f.rgb[..., ::-1])
            cv2.imwrite(str(out / "depth" / f"{name}.png"), np.round(f.depth * 1000).astype(np.uint16))
            if f.index == 0:
                cv2.imwrite(str(out / "masks" / f"{name}.png"), f.mask.astype(np.uint8) * 255)
            np.savetxt(out / "annotated_poses" / f"{name}.txt", next(iter(f.gt.values())))
        np.savetxt(out / "cam_K.txt", src.intrinsics.K)
    return out


def _cut(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])


def _run(tmp_path, source, shape):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(json.dumps({"tracker": {"use_refiner": False}, "save_model": None}))
    return subprocess.run([sys.executable, "-m", "tracker.cli", "run", "--config", str(cfg), "--source", source,
                           "--shape", shape, "--mask", "recording", "--no-zenoh", "--no-video", "--no-progress",
                           "--out", str(tmp_path / "out")], cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={"DEPTHAI_TELEMETRY": "0", "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})


def _summary(stdout):
    return json.loads(stdout[stdout.index("{"):])


def test_two_corrupt_frames_of_thirty_give_28_poses_and_exit_0(seq30, tmp_path):
    y = _ycbineoat(seq30, tmp_path / "ycb")
    _cut(y / "rgb" / "0010.png")
    _cut(y / "depth" / "0012.png")
    p = _run(tmp_path, f"replay:{y}", f"cad:{seq30 / 'object.glb'}")
    assert p.returncode == 0, p.stderr[-3000:]
    s = _summary(p.stdout)
    assert s["frames"] == 28 and s["bad_frames"] == 2 and s["ended_early"] is None
    assert [Path(x).relative_to(y).as_posix() for x in s["bad_frame_paths"]] == ["rgb/0010.png", "depth/0012.png"]
    assert s["bad_depth_frames"] == 0
    from tracker.sinks.posefile import read_pose_log
    poses = read_pose_log(tmp_path / "out" / "poses.jsonl")
    assert len(poses) == 28 and 10 not in {p.frame_index for p in poses} and 12 not in {p.frame_index for p in poses}
    assert p.stderr.count("0010.png") == 1  # logged once, with its path


def test_a_truncated_recording_exits_non_zero(seq30, tmp_path):
    import shutil
    rec = tmp_path / "rec"
    shutil.copytree(seq30, rec)
    lines = (rec / "frames.csv").read_text().splitlines()
    (rec / "frames.csv").write_text("\n".join(lines[:16]) + "\n15,5")  # interrupted mid-row
    meta = json.loads((rec / "meta.json").read_text())
    meta["complete"] = False
    (rec / "meta.json").write_text(json.dumps(meta))
    p = _run(tmp_path, f"replay:{rec}", f"cad:{seq30 / 'object.glb'}")
    assert p.returncode == 1, p.stderr[-3000:]
    s = _summary(p.stdout)
    assert s["frames"] == 15 and s["ended_early"] == "the recording is truncated"
    assert "ended early" in p.stderr


def test_a_missing_recording_is_one_line_and_exit_2(tmp_path):
    for spec in (f"replay:{tmp_path / 'nothing'}", f"rosbag:{tmp_path / 'nothing.mcap'}"):
        p = _run(tmp_path, spec, "depth")
        assert p.returncode == 2
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and "not found" in lines[0] and "Traceback" not in p.stderr


def test_the_status_reports_bad_frames_with_their_paths(seq30, tmp_path):
    from tracker.pipeline import Pipeline, PipelineConfig, SinkConfig
    from tracker.track.tracker import TrackerConfig
    y = _ycbineoat(seq30, tmp_path / "ycb")
    _cut(y / "rgb" / "0003.png")
    cfg = PipelineConfig(source=f"replay:{y}", shape=f"cad:{seq30 / 'object.glb'}", mask="recording", save_model=None,
                         progress=False, max_frames=6, tracker=TrackerConfig(use_refiner=False),
                         sinks=SinkConfig(pose_log=str(tmp_path / "p.jsonl"), video=None, zenoh=False))
    p = Pipeline(cfg)
    st = p.run()
    status = p.status(final=True)
    assert st.frames == 6 and status["bad_frames"] == 1 and status["bad_frame_paths"] == [str(y / "rgb" / "0003.png")]
    assert status["ended_early"] is None
