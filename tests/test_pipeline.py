"""The pipeline end to end: registration on the first frame, tracking, pose logs, bad input, signals."""
import json
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from tracker.pipeline import Pipeline, PipelineConfig, SinkConfig, load_config, summary
from tracker.sinks.posefile import read_pose_log, read_tum
from tracker.track.tracker import TrackerConfig

ROOT = Path(__file__).resolve().parents[1]


def _cfg(rec, out, **kw):
    sinks = SinkConfig(pose_log=str(out / "poses.jsonl"), bop_csv=str(out / "poses.csv"), tum=str(out / "poses.tum"),
                       video=None, zenoh=False)
    base = PipelineConfig(source=f"replay:{rec}", shape=f"cad:{rec / 'object.glb'}", mask="recording",
                          save_model=str(out / "model"), progress=False, tracker=TrackerConfig(use_refiner=False),
                          sinks=sinks)
    return replace(base, **kw)


def test_end_to_end_pose_logs_parse_back(short_sequence, tmp_path):
    st = Pipeline(_cfg(short_sequence, tmp_path)).run()
    s = summary(st)
    assert st.frames == 24 and s["states"]["TRACKING"] >= 20
    assert s["add_mm_median"] < 10.0
    poses = read_pose_log(tmp_path / "poses.jsonl")
    assert len(poses) == 24 and all(p.T_cam_obj.shape == (4, 4) for p in poses)
    tum = read_tum(tmp_path / "poses.tum")
    assert len(tum) == sum(1 for p in poses if p.state.value == "TRACKING")
    from devices.formats import read_bop_results_csv
    rows = read_bop_results_csv(tmp_path / "poses.csv")
    assert len(rows) == len(tum)
    assert np.allclose(rows[0].T_cam_obj[:3, 3], poses[0].T_cam_obj[:3, 3], atol=1e-6)
    # the registration was saved and can be reused without recomputation
    st2 = Pipeline(_cfg(short_sequence, tmp_path / "b", shape=None, model=str(tmp_path / "model"))).run()
    assert st2.frames == 24 and st2.register_failures == 0


def test_bad_frames_truncation_and_absent_object(short_sequence, tmp_path):
    rec = tmp_path / "rec"
    shutil.copytree(short_sequence, rec)
    blank = np.zeros((240, 320), np.uint8)
    cv2.imwrite(str(rec / "masks" / "000000.png"), blank)   # the object is absent from the first anchor
    for i in (6, 7):  # frames with no depth at all
        cv2.imwrite(str(rec / "depth" / f"{i:06d}.png"), np.zeros((240, 320), np.uint16))
    lines = (rec / "frames.csv").read_text().splitlines()
    (rec / "frames.csv").write_text("\n".join(lines[:19]) + "\n18,6")  # cut mid-row: truncated
    meta = json.loads((rec / "meta.json").read_text())
    meta["complete"] = False
    (rec / "meta.json").write_text(json.dumps(meta))
    st = Pipeline(_cfg(rec, tmp_path / "out")).run()
    assert st.register_failures == 1          # counted, then registered on the next frame
    assert st.bad_depth_frames == 2 and st.bad_frames == 0
    assert st.ended_early == "the recording is truncated"
    assert st.frames == 17                    # 18 complete frames, the first used only for the failed anchor
    assert len(read_pose_log(tmp_path / "out" / "poses.jsonl")) == 17


def test_changed_intrinsics_are_counted(short_sequence, tmp_path):
    from devices import formats, open_source
    bop = tmp_path / "bop"
    (bop / "rgb").mkdir(parents=True)
    (bop / "depth").mkdir()
    (bop / "mask").mkdir()
    cams, gts = {}, {}
    with open_source(f"replay:{short_sequence}:0:8") as src:
        for f in src:
            cv2.imwrite(str(bop / "rgb" / f"{f.index:06d}.png"), f.rgb[..., ::-1])
            cv2.imwrite(str(bop / "depth" / f"{f.index:06d}.png"), np.round(f.depth * 1000).astype(np.uint16))
            K = f.intrinsics.K.copy()
            if f.index >= 5:
                K[0, 0] *= 1.01
            cams[f.index] = (K, 1.0)
            gts[f.index] = [(1, next(iter(f.gt.values())))]
            if f.index == 0:
                cv2.imwrite(str(tmp_path / "mask.png"), f.mask.astype(np.uint8) * 255)
    formats.write_bop_scene_camera(bop / "scene_camera.json", cams)
    formats.write_bop_scene_gt(bop / "scene_gt.json", gts)
    st = Pipeline(_cfg(bop, tmp_path / "out", mask=str(tmp_path / "mask.png"),
                       shape=f"cad:{short_sequence / 'object.glb'}")).run()
    assert st.frames == 8 and st.intrinsics_changes == 1


def test_sigterm_flushes_the_pose_log(short_sequence, tmp_path):
    cfg = {"source": f"replay:{short_sequence}", "shape": f"cad:{short_sequence / 'object.glb'}", "mask": "recording",
           "realtime": True, "loop": True, "save_model": None, "tracker": {"use_refiner": False},
           "sinks": {"pose_log": str(tmp_path / "poses.jsonl"), "video": None, "zenoh": False}}
    (tmp_path / "c.yaml").write_text(json.dumps(cfg))
    p = subprocess.Popen([sys.executable, "-m", "tracker.cli", "run", "--config", str(tmp_path / "c.yaml"),
                          "--no-progress"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 60
    log = tmp_path / "poses.jsonl"
    while time.time() < deadline and (not log.exists() or log.stat().st_size == 0):
        time.sleep(0.1)
    time.sleep(1.5)  # looping replay: still running
    assert p.poll() is None
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err.decode()[-2000:]
    poses = read_pose_log(log)
    summary_doc = json.loads(out.decode()[out.decode().index("{"):])
    assert 0 < len(poses) == summary_doc["frames"]  # every pose reached the log


def test_default_config_loads():
    cfg = load_config(ROOT / "config" / "default.yaml")
    assert cfg.sinks.zenoh and cfg.source.startswith("synthetic:")
    with pytest.raises(ValueError, match="unknown key .tracker.warp_speed."):
        load_config(None, {"tracker": {"warp_speed": 9}})


def test_poses_reach_a_zenoh_subscriber(short_sequence, tmp_path):
    import socket
    from tracker.wire.client import PoseClient
    from tracker.wire.zenoh_config import ZenohSettings
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = _cfg(short_sequence, tmp_path, object="blob")
    cfg = replace(cfg, sinks=replace(cfg.sinks, zenoh=True, zenoh_port=port, tracker_id="pipetest"))
    with PoseClient(prefix="any6d/pipetest", settings=ZenohSettings.loopback(port)) as client:
        time.sleep(0.5)
        st = Pipeline(cfg).run()
        got = list(client.poses(timeout=3.0, count=st.frames))
    assert st.frames == 24
    assert len(got) >= 20 and {p.object for p in got} == {"blob"}
    assert all(len(p.orientation) == 4 for p in got)


@pytest.fixture(scope="module")
def occluded_sequence(tmp_path_factory):
    from tracker.sim.synthetic import SimSpec, generate
    spec = SimSpec(object="shape:box:5", frames=45, width=320, height=240, fx=300.0, profile="smooth",
                   occluders=0, full_occlusion=15, seed=4)
    return generate(spec, tmp_path_factory.mktemp("occp") / "rec")


def _recovery_threads():
    import threading
    return [t for t in threading.enumerate() if t.name.startswith("any6d-recovery")]


def test_recovery_worker_stops_with_the_pipeline(occluded_sequence, tmp_path):
    st = Pipeline(_cfg(occluded_sequence, tmp_path)).run()
    assert st.states["LOST"] >= 3          # the object was hidden: the worker ran
    assert st.frames == 45 and st.published_fraction() == 1.0
    assert not _recovery_threads(), "no recovery thread may outlive the pipeline"


def test_sigint_while_lost_exits_cleanly(occluded_sequence, tmp_path):
    """Ctrl-C with the recovery worker busy: exit code 0, every pose in the log, no hang."""
    cfg = {"source": f"replay:{occluded_sequence}", "shape": f"cad:{occluded_sequence / 'object.glb'}",
           "mask": "recording", "realtime": True, "loop": True, "save_model": None,
           "sinks": {"pose_log": str(tmp_path / "poses.jsonl"), "video": None, "zenoh": False}}
    (tmp_path / "c.yaml").write_text(json.dumps(cfg))
    p = subprocess.Popen([sys.executable, "-m", "tracker.cli", "run", "--config", str(tmp_path / "c.yaml"),
                          "--no-progress"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    log = tmp_path / "poses.jsonl"
    deadline = time.time() + 90
    lost = False
    while time.time() < deadline and not lost and p.poll() is None:
        time.sleep(0.2)
        lost = log.exists() and '"LOST"' in log.read_text()
    assert lost and p.poll() is None, "the looping run should be LOST at some point"
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err.decode()[-2000:]
    summary_doc = json.loads(out.decode()[out.decode().index("{"):])
    assert len(read_pose_log(log)) == summary_doc["frames"]
