"""`any6d record` from replay sources (native and BOP scene), its limits, errors and stop signals."""
import os

os.environ.setdefault("DEPTHAI_TELEMETRY", "0")

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from devices import formats, open_source
from devices.frame import Frame, Intrinsics
from devices.recorder import Recorder
from tracker.cli import main

REPO = Path(__file__).resolve().parents[1]
INTR = Intrinsics(50.0, 51.0, 19.5, 14.5, 40, 30)
PERIOD_NS = 33_333_333


def make_frames(n, seed=0):
    rng = np.random.default_rng(seed)
    for i in range(n):
        rgb = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
        mm = rng.integers(200, 3000, (30, 40)).astype(np.uint16)
        mm[:2] = 0
        mask = np.zeros((30, 40), bool)
        mask[10:20, 10:25] = True
        T = np.eye(4)
        T[:3, 3] = [0.01 * i, 0.0, 0.8]
        yield Frame(rgb, mm.astype(np.float32) / 1000, INTR, 1_000_000_000 + i * PERIOD_NS, i,
                    mask=mask if i == 0 else None, gt={"box": T})


@pytest.fixture
def native(tmp_path):
    def make(n, name="src"):
        root = tmp_path / name
        with Recorder(root, INTR, {"kind": "test"}) as rec:
            for f in make_frames(n):
                rec.write(f)
        return root
    return make


def read_all(path):
    with open_source(f"replay:{path}") as src:
        return list(src)


def test_records_a_native_replay_with_a_frame_limit(native, tmp_path):
    src = native(8)
    out = tmp_path / "out"
    assert main(["record", "--source", f"replay:{src}", "--out", str(out), "--frames", "3"]) == 0
    got, want = read_all(out), list(make_frames(3))
    assert len(got) == 3
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g.rgb, w.rgb)
        np.testing.assert_allclose(g.depth, w.depth, atol=1e-6)  # whole millimetres, up to float32 rounding
        assert g.intrinsics == INTR and g.stamp_ns == w.stamp_ns
        np.testing.assert_allclose(g.gt["box"], w.gt["box"])
    np.testing.assert_array_equal(got[0].mask, want[0].mask)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["complete"] is True and meta["frame_count"] == 3
    assert meta["device"]["kind"] == "replay" and meta["depth_units"] == "mm"


def test_converts_a_bop_scene(tmp_path):
    scene = tmp_path / "bop" / "000001"
    (scene / "rgb").mkdir(parents=True)
    (scene / "depth").mkdir()
    K = np.array([[600.0, 0, 19.5], [0, 601.0, 14.5], [0, 0, 1]])
    rng = np.random.default_rng(1)
    stored = {}
    for im_id in (0, 1, 2):
        cv2.imwrite(str(scene / "rgb" / f"{im_id:06d}.png"), rng.integers(0, 256, (30, 40, 3), dtype=np.uint8))
        raw = (rng.integers(20, 3000, (30, 40)) * 10).astype(np.uint16)  # 0.1 mm units, whole millimetres
        cv2.imwrite(str(scene / "depth" / f"{im_id:06d}.png"), raw)
        stored[im_id] = raw
    formats.write_bop_scene_camera(scene / "scene_camera.json", {i: (K, 0.1) for i in stored})
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.05, 0.7]
    formats.write_bop_scene_gt(scene / "scene_gt.json", {i: [(5, T)] for i in stored})
    out = tmp_path / "native"
    assert main(["record", "--source", f"replay:{scene}", "--out", str(out)]) == 0
    got = read_all(out)
    assert len(got) == 3
    for im_id, frame in enumerate(got):
        np.testing.assert_allclose(frame.depth, stored[im_id].astype(np.float64) * 0.1 / 1000, atol=1e-6)
        np.testing.assert_allclose(frame.intrinsics.K, K)
        np.testing.assert_allclose(frame.gt["obj_000005"], T, atol=1e-9)
    assert (out / "depth" / "000002.png").is_file()
    assert cv2.imread(str(out / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED).dtype == np.uint16


def test_seconds_limit_on_a_paced_replay(native, tmp_path):
    src = native(90)  # 3 s at 30 Hz
    out = tmp_path / "out"
    t0 = time.monotonic()
    assert main(["record", "--source", f"replay:{src}", "--out", str(out), "--seconds", "0.3", "--realtime"]) == 0
    assert time.monotonic() - t0 < 2.5
    assert 2 <= len(read_all(out)) <= 30


def test_errors_are_one_line_with_status_2(native, tmp_path, capsys):
    def err_line():
        err = capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.startswith("any6d record: ")]
        assert len(lines) == 1 and "Traceback" not in err
        return lines[0]
    assert main(["record", "--source", f"replay:{tmp_path / 'nowhere'}", "--out", str(tmp_path / "o")]) == 2
    assert "recording not found" in err_line()
    assert main(["record", "--source", "webcam:0", "--out", str(tmp_path / "o")]) == 2
    assert "unknown source spec 'webcam:0'" in err_line()
    src = native(2)
    assert main(["record", "--source", f"replay:{src}", "--out", str(src)]) == 2
    assert "not empty" in err_line()
    out = tmp_path / "again"
    out.mkdir()
    (out / "old.txt").write_text("x")
    assert main(["record", "--source", f"replay:{src}", "--out", str(out), "--overwrite"]) == 0
    assert len(read_all(out)) == 2 and not (out / "old.txt").exists()


@pytest.mark.parametrize("argv, message", [
    (["--frames", "0"], "must be positive"),
    (["--frames", "2", "--seconds", "1"], "not allowed with argument"),
    (["--seconds", "nan"], "must be a positive finite number"),
    (["--frames", "x"], "is not an integer"),
])
def test_bad_limits_are_usage_errors(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as info:
        main(["record", "--source", "oak", "--out", str(tmp_path / "o"), *argv])
    assert info.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=lambda s: s.name)
def test_a_stop_signal_leaves_a_complete_readable_recording(native, tmp_path, sig):
    src = native(300)  # 10 s when paced
    out = tmp_path / "out"
    env = {**os.environ, "DEPTHAI_TELEMETRY": "0", "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "tracker.cli", "record", "--source", f"replay:{src}",
                             "--out", str(out), "--realtime"], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 60
        while not ((out / "frames.csv").is_file() and len((out / "frames.csv").read_text().splitlines()) >= 4):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < end, "the recording never started"
            time.sleep(0.02)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert f"stopped by {sig.name}" in err
    meta = json.loads((out / "meta.json").read_text())
    frames = read_all(out)
    assert meta["complete"] is True and 3 <= meta["frame_count"] == len(frames) < 300
    want = list(make_frames(len(frames)))
    np.testing.assert_array_equal(frames[-1].rgb, want[-1].rgb)
    np.testing.assert_allclose(frames[-1].depth, want[-1].depth, atol=1e-6)
