"""Frames, recorder and replay readers: round trips and the bad inputs that must name their cause."""
import json

import cv2
import numpy as np
import pytest

from devices import Frame, FrameError, Intrinsics, SourceError, open_source
from devices import formats
from devices.recorder import Recorder, frames_on_disk, record


def _frames(n, intr, gt=True, start_stamp=0):
    rng = np.random.default_rng(0)
    for i in range(n):
        rgb = rng.integers(0, 255, (intr.height, intr.width, 3), dtype=np.uint8)
        depth = rng.uniform(0.3, 2.0, (intr.height, intr.width)).astype(np.float32)
        depth[0, :5] = 0
        mask = np.zeros((intr.height, intr.width), bool)
        mask[10:20, 10:30] = True
        T = np.eye(4)
        T[:3, 3] = [0.01 * i, 0, 0.5]
        yield Frame(rgb, depth, intr, start_stamp + i * 33_000_000, i, mask=mask, gt={"thing": T} if gt else None)


@pytest.fixture
def intr():
    return Intrinsics(100.0, 100.0, 31.5, 23.5, 64, 48)


def test_native_round_trip(tmp_path, intr):
    frames = list(_frames(5, intr))
    with Recorder(tmp_path / "rec", intr, {"kind": "test"}) as rec:
        for f in frames:
            rec.write(f)
    meta = json.loads((tmp_path / "rec" / "meta.json").read_text())
    assert meta["frame_count"] == 5 and meta["complete"] and meta["depth_units"] == "mm"
    with open_source(f"replay:{tmp_path / 'rec'}") as src:
        assert src.length == 5 and src.intrinsics == intr
        back = list(src)
    for a, b in zip(frames, back):
        assert np.array_equal(a.rgb, b.rgb)
        assert np.abs(a.depth - b.depth).max() <= 0.0005 + 1e-6  # millimetre quantisation
        assert a.stamp_ns == b.stamp_ns and a.index == b.index
        assert np.array_equal(a.mask, b.mask)
        assert np.allclose(a.gt["thing"], b.gt["thing"])
    # a range selects frames
    with open_source(f"replay:{tmp_path / 'rec'}:1:3") as src:
        assert [f.index for f in src] == [1, 2]


def test_record_from_a_source_and_interrupted_recording(tmp_path, intr):
    src_dir = tmp_path / "a"
    with Recorder(src_dir, intr) as rec:
        for f in _frames(6, intr):
            rec.write(f)
    with open_source(f"replay:{src_dir}") as src:
        result = record(src, tmp_path / "b", max_frames=4)
    assert (result.frames, result.stopped_by) == (4, "frames") and frames_on_disk(tmp_path / "b") == 4
    # an interrupted recording: a half-written csv row and no final meta
    rec = Recorder(tmp_path / "c", intr)
    for f in _frames(3, intr):
        rec.write(f)
    with open(tmp_path / "c" / "frames.csv", "a") as csv:
        csv.write("3,99")  # the crash happened mid-row
    with open_source(f"replay:{tmp_path / 'c'}") as src:
        assert [f.index for f in src] == [0, 1, 2]


def test_bop_and_ycbineoat_layouts(tmp_path, intr):
    frames = list(_frames(3, intr))
    bop = tmp_path / "bop"
    (bop / "rgb").mkdir(parents=True)
    (bop / "depth").mkdir()
    cams, gts = {}, {}
    for f in frames:
        cv2.imwrite(str(bop / "rgb" / f"{f.index:06d}.png"), f.rgb[..., ::-1])
        cv2.imwrite(str(bop / "depth" / f"{f.index:06d}.png"), np.round(f.depth * 10000).astype(np.uint16))  # 0.1 mm
        cams[f.index] = (intr.K, 0.1)
        gts[f.index] = [(3, f.gt["thing"])]
    formats.write_bop_scene_camera(bop / "scene_camera.json", cams)
    formats.write_bop_scene_gt(bop / "scene_gt.json", gts)
    with open_source(f"replay:{bop}") as src:
        back = list(src)
    assert len(back) == 3 and np.abs(back[1].depth - frames[1].depth).max() < 2e-4
    assert np.allclose(back[2].gt["obj_000003"], frames[2].gt["thing"])

    y = tmp_path / "ycb"
    for d in ("rgb", "depth", "masks", "annotated_poses"):
        (y / d).mkdir(parents=True)
    np.savetxt(y / "cam_K.txt", intr.K)
    for f in frames:
        name = f"{f.index:04d}"
        cv2.imwrite(str(y / "rgb" / f"{name}.png"), f.rgb[..., ::-1])
        cv2.imwrite(str(y / "depth" / f"{name}.png"), np.round(f.depth * 1000).astype(np.uint16))
        cv2.imwrite(str(y / "masks" / f"{name}.png"), f.mask.astype(np.uint8) * 255)
        np.savetxt(y / "annotated_poses" / f"{name}.txt", f.gt["thing"])
    with open_source(f"replay:{y}") as src:
        back = list(src)
    assert len(back) == 3 and back[0].mask.sum() == frames[0].mask.sum()
    assert np.allclose(back[1].gt["object"], frames[1].gt["thing"])


def _native(tmp_path, intr, n=3):
    root = tmp_path / "rec"
    with Recorder(root, intr) as rec:
        for f in _frames(n, intr):
            rec.write(f)
    return root


def test_missing_png_is_counted_named_and_skipped(tmp_path, intr, caplog):
    root = _native(tmp_path, intr)
    (root / "depth" / "000001.png").unlink()
    with open_source(f"replay:{root}") as src:
        assert [f.index for f in src] == [0, 2]
    assert src.bad_frames == 1 and src.bad_frame_paths == [str(root / "depth" / "000001.png")]
    assert "000001.png: depth image is missing" in caplog.text


def test_corrupt_png_is_counted_named_and_skipped(tmp_path, intr, caplog):
    root = _native(tmp_path, intr, n=5)
    (root / "rgb" / "000002.png").write_bytes(b"not a png at all")
    good = (root / "depth" / "000003.png").read_bytes()
    (root / "depth" / "000003.png").write_bytes(good[: len(good) // 3])  # cut short
    with open_source(f"replay:{root}") as src:
        assert [f.index for f in src] == [0, 1, 4]
    assert src.bad_frames == 2 and [p.rsplit("/", 2)[-2:] for p in src.bad_frame_paths] == \
        [["rgb", "000002.png"], ["depth", "000003.png"]]
    assert caplog.text.count("000002.png") == 1  # logged once


def test_depth_rgb_size_mismatch_is_a_bad_frame(tmp_path, intr):
    root = _native(tmp_path, intr)
    cv2.imwrite(str(root / "depth" / "000000.png"), np.zeros((10, 10), np.uint16))
    with open_source(f"replay:{root}") as src:
        assert [f.index for f in src] == [1, 2]
    assert src.bad_frames == 1


def test_realtime_replay_skips_bad_frames_too(tmp_path, intr):
    root = _native(tmp_path, intr, n=4)
    (root / "rgb" / "000001.png").write_bytes(b"")
    clock = {"t": 0.0}
    src = open_source(f"replay:{root}", realtime=True, clock=lambda: clock["t"],
                      sleep=lambda s: clock.__setitem__("t", clock["t"] + s))
    assert [f.index for f in src] == [0, 2, 3] and src.bad_frames == 1 and src.dropped == 0


def test_non_monotonic_stamps(tmp_path, intr):
    root = _native(tmp_path, intr)
    (root / "frames.csv").write_text("index,stamp_ns\n0,100\n1,50\n2,200\n")
    with pytest.raises(SourceError, match="not increasing at frame 1"):
        open_source(f"replay:{root}")


def test_intrinsics_that_do_not_fit(tmp_path, intr):
    root = _native(tmp_path, intr)
    meta = json.loads((root / "meta.json").read_text())
    meta["intrinsics"]["width"] = 640
    (root / "meta.json").write_text(json.dumps(meta))
    with open_source(f"replay:{root}") as src, pytest.raises(SourceError, match="intrinsics are for 640x48"):
        next(iter(src))
    with pytest.raises(FrameError, match="principal point"):
        Intrinsics(100, 100, 500.0, 20.0, 64, 48).check_fits(64, 48)


def test_unknown_and_missing_sources(tmp_path):
    with pytest.raises(SourceError, match="not found"):
        open_source(f"replay:{tmp_path / 'nothing'}")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="not a recognised recording"):
        open_source(f"replay:{tmp_path / 'empty'}")
    with pytest.raises(SourceError, match="unknown source spec"):
        open_source("webcam:0")


def test_realtime_replay_drops_stale_frames(tmp_path, intr, slow_realtime_read):
    got, src = slow_realtime_read(f"replay:{_native(tmp_path, intr, n=10)}")  # 100 ms per frame at 30 Hz
    assert got[0] == 0 and len(got) < 10 and src.dropped == 10 - len(got)
    assert got == sorted(got)


def test_unreadable_mesh(tmp_path):
    from tracker.model.object_model import MeshError, load_mesh
    bad = tmp_path / "bad.obj"
    bad.write_text("this is not a mesh\n")
    with pytest.raises(MeshError, match="bad.obj"):
        load_mesh(bad)
    with pytest.raises(MeshError, match="not found"):
        load_mesh(tmp_path / "none.ply")
    import trimesh
    flat = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], [[0, 1, 2], [1, 3, 2]])
    flat.export(tmp_path / "flat.ply")
    with pytest.raises(MeshError, match="flat"):
        load_mesh(tmp_path / "flat.ply")


def test_mesh_units_detected(tmp_path):
    import trimesh
    from tracker.model.object_model import load_mesh
    trimesh.creation.box(extents=(100, 50, 30)).export(tmp_path / "mm.ply")
    assert np.allclose(load_mesh(tmp_path / "mm.ply").extents, [0.1, 0.05, 0.03])
    assert np.allclose(load_mesh(tmp_path / "mm.ply", units="cm").extents, [1.0, 0.5, 0.3])
