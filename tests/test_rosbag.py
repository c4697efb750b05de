"""ROS 2 bag replay and recording: real bags written with the rosbags writer (MCAP and sqlite3), no ROS install."""
import json

import cv2
import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from devices import SourceError, open_source
from devices.bag_recorder import Messages
from devices.frame import Frame, Intrinsics
from devices.rosbag import detect_topics
from tracker.cli import main

INTR = Intrinsics(100.0, 101.0, 31.5, 23.5, 64, 48)
IMG, CMP, INFO = "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo"
RS = ("/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw", "/camera/color/camera_info")


def frames(n, intr=INTR, seed=0, period=33_333_333):
    rng = np.random.default_rng(seed)
    for i in range(n):
        rgb = rng.integers(0, 256, (intr.height, intr.width, 3), dtype=np.uint8)
        mm = rng.integers(250, 4000, (intr.height, intr.width)).astype(np.uint16)
        mm[:3] = 0
        yield Frame(rgb, mm.astype(np.float32) / 1000, intr, 5_000_000_000 + i * period, i)


def write_bag(path, items, storage="mcap"):
    """items: (topic, msgtype, stamp_ns, cdr bytes) in log order."""
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    m = Messages()
    conns = {}
    with Writer(path, version=9, storage_plugin=plugin) as w:
        for topic, msgtype, stamp, data in items:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=m.ts)
            w.write(conns[topic], stamp, data)
    return path


def rs_items(fs, rgb_enc="rgb8", depth="16UC1", topics=RS, info=True, depth_shift_ns=0, depth_frame=None):
    m = Messages()
    for f in fs:
        s = f.stamp_ns
        if info:
            yield topics[2], INFO, s, m.camera_info(f.intrinsics, s)
        if rgb_enc == "jpeg":
            yield topics[0], CMP, s, m.jpeg(f.rgb, s)
        else:
            alpha = np.full(f.rgb.shape[:2], 255, np.uint8)
            img = {"rgb8": f.rgb, "bgr8": f.rgb[..., ::-1], "bgra8": np.dstack([f.rgb[..., ::-1], alpha]),
                   "mono8": f.rgb[..., 1]}[rgb_enc]
            yield topics[0], IMG, s, m.image(img, rgb_enc, s)
        ds = s + depth_shift_ns
        kw = {} if depth_frame is None else {"frame_id": depth_frame}
        if depth == "16UC1":
            yield topics[1], IMG, ds, m.image(np.round(f.depth * 1000).astype(np.uint16), "16UC1", ds, **kw)
        elif depth == "32FC1":
            d = f.depth.copy()
            d[d == 0] = np.nan
            yield topics[1], IMG, ds, m.image(d, "32FC1", ds, **kw)
        elif depth == "compressedDepth":
            yield topics[1], CMP, ds, m.compressed_depth(f.depth, ds, **kw)


def read(spec, **kw):
    with open_source(spec, **kw) as src:
        out = list(src)
    return out, src


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
@pytest.mark.parametrize("compressed", [False, True], ids=["raw", "compressed"])
def test_record_bag_and_replay_it_matches_the_source(short_sequence, tmp_path, storage, compressed):
    bag = tmp_path / "bag"
    argv = ["record", "--source", f"replay:{short_sequence}", "--out", str(bag), "--format", "bag",
            "--bag-storage", storage] + (["--bag-compressed"] if compressed else [])
    assert main(argv) == 0
    assert (bag / "metadata.yaml").is_file() and list(bag.glob("*.mcap" if storage == "mcap" else "*.db3"))
    want, src_rec = read(f"replay:{short_sequence}")
    got, src = read(f"rosbag:{bag}")
    assert src.storage == storage and src.topics.driver == "realsense2_camera"
    assert len(got) == len(want) == 24 and src.bad_frames == 0 and src.unpaired_rgb == src.unpaired_depth == 0
    assert src.intrinsics == src_rec.intrinsics
    for g, w in zip(got, want):
        assert g.stamp_ns == w.stamp_ns and g.index == w.index and g.intrinsics == w.intrinsics
        if compressed:  # jpeg colour: close, not equal (the simulated sensor noise costs jpeg most); png depth: lossless
            assert np.abs(g.rgb.astype(int) - w.rgb).mean() < 8
        else:
            np.testing.assert_array_equal(g.rgb, w.rgb)
        np.testing.assert_array_equal(g.depth, w.depth)
    # and back: a bag records to the native format like any other source
    assert main(["record", "--source", f"rosbag:{bag}", "--out", str(tmp_path / "native")]) == 0
    back, _ = read(f"replay:{tmp_path / 'native'}")
    assert [b.stamp_ns for b in back] == [w.stamp_ns for w in want]
    np.testing.assert_array_equal(back[5].depth, want[5].depth)


@pytest.mark.parametrize("storage, compressed", [("mcap", False), ("sqlite3", True)])
def test_any6d_run_on_a_bag_tracks_against_the_source_ground_truth(short_sequence, tmp_path, storage, compressed,
                                                                   capsys):
    bag = tmp_path / "bag"
    assert main(["record", "--source", f"replay:{short_sequence}", "--out", str(bag), "--format", "bag",
                 "--bag-storage", storage] + (["--bag-compressed"] if compressed else [])) == 0
    with open_source(f"replay:{short_sequence}") as src:
        first = next(iter(src))
    cv2.imwrite(str(tmp_path / "mask.png"), first.mask.astype(np.uint8) * 255)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(json.dumps({"tracker": {"use_refiner": False}, "save_model": None}))
    out = tmp_path / "out"
    rc = main(["run", "--config", str(cfg), "--source", f"rosbag:{bag}",
               "--shape", f"cad:{short_sequence / 'object.glb'}",
               "--mask", str(tmp_path / "mask.png"), "--no-zenoh", "--no-video", "--no-progress", "--out", str(out)])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 24 and summary["bad_frames"] == 0
    assert summary["unpaired"] == {"unpaired_rgb": 0, "unpaired_depth": 0}
    from devices.formats import read_gt_jsonl
    from tracker.sinks.posefile import read_pose_log
    gt = {stamp: next(iter(objs.values())) for _, stamp, objs in read_gt_jsonl(short_sequence / "gt.jsonl")}
    poses = read_pose_log(out / "poses.jsonl")
    assert len(poses) == 24
    assert all(p.stamp_ns in gt for p in poses)  # every pose carries a stamp of the source recording
    err_mm = [np.linalg.norm(p.T_cam_obj[:3, 3] - gt[p.stamp_ns][:3, 3]) * 1000 for p in poses]
    assert np.median(err_mm) < 10.0


def test_raw_encodings_and_explicit_topics(tmp_path):
    fs = list(frames(4))
    oak = ("/oak/rgb/image_raw", "/oak/stereo/image_raw", "/oak/rgb/camera_info")
    for enc in ("bgr8", "bgra8", "mono8"):
        bag = write_bag(tmp_path / enc, rs_items(fs, rgb_enc=enc, depth="32FC1", topics=oak))
        got, src = read(f"rosbag:{bag}")
        assert src.topics.driver == "depthai-ros" and len(got) == 4
        want = fs[1].rgb if enc != "mono8" else np.repeat(fs[1].rgb[..., 1:2], 3, axis=2)
        np.testing.assert_array_equal(got[1].rgb, want)
        np.testing.assert_allclose(got[1].depth, fs[1].depth, atol=1e-6)  # 32FC1 metres; NaN -> 0
        assert got[1].depth[0, 0] == 0
    # explicit topics override detection (here: a namespace no driver uses)
    mine = ("/arm/cam/rgb", "/arm/cam/depth", "/arm/cam/info")
    bag = write_bag(tmp_path / "mine", rs_items(fs, topics=mine), storage="sqlite3")
    with pytest.raises(SourceError, match="no colour \\+ aligned-depth topic pair"):
        open_source(f"rosbag:{bag}")
    got, src = read(f"rosbag:{bag}?rgb=/arm/cam/rgb&depth=/arm/cam/depth&info=/arm/cam/info")
    assert len(got) == 4 and src.topics.driver == "explicit"
    np.testing.assert_array_equal(got[3].rgb, fs[3].rgb)


def test_driver_topic_detection():
    t = {"/camera/camera/color/image_raw": IMG, "/camera/camera/aligned_depth_to_color/image_raw": IMG,
         "/camera/camera/color/camera_info": INFO, "/camera/camera/depth/image_rect_raw": IMG}
    assert detect_topics(t).rgb == "/camera/camera/color/image_raw"  # realsense2_camera 4.x
    azure = {"/rgb/image_raw": IMG, "/depth_to_rgb/image_raw": IMG, "/rgb/camera_info": INFO, "/depth/image_raw": IMG}
    d = detect_topics(azure)
    assert (d.driver, d.depth) == ("Azure Kinect", "/depth_to_rgb/image_raw")
    both = {"/camera/color/image_raw": IMG, "/camera/color/image_raw/compressed": CMP,
            "/camera/aligned_depth_to_color/image_raw/compressedDepth": CMP, "/camera/color/camera_info": INFO}
    d = detect_topics(both)  # raw colour preferred; the depth only exists compressed
    assert (d.rgb, d.depth) == ("/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw/compressedDepth")
    with pytest.raises(SourceError, match="several cameras"):
        detect_topics({**t, **azure})


def test_pairing_by_stamp_counts_unpaired(tmp_path):
    fs = list(frames(6))
    items = list(rs_items(fs, depth_shift_ns=3_000_000))  # depth 3 ms after colour: within the 10 ms tolerance
    m = Messages()
    drop_depth = [i for i, it in enumerate(items) if it[0] == RS[1]][2]
    del items[drop_depth]                       # colour 2 has no depth
    extra = fs[5].stamp_ns + 200_000_000        # a depth with no colour, at the end
    items.append((RS[1], IMG, extra, m.image(np.zeros((48, 64), np.uint16), "16UC1", extra)))
    got, src = read(f"rosbag:{write_bag(tmp_path / 'b', items)}")
    assert [g.stamp_ns for g in got] == [f.stamp_ns for i, f in enumerate(fs) if i != 2]
    assert src.unpaired_rgb == 1 and src.unpaired_depth == 1
    got, src = read(f"rosbag:{tmp_path / 'b'}?tol_ms=1")  # tighter than the 3 ms offset: nothing pairs
    assert got == [] and src.unpaired_rgb == 6


def test_corrupt_compressed_frame_is_counted_and_skipped(tmp_path, caplog):
    fs = list(frames(8))
    items = list(rs_items(fs, rgb_enc="jpeg", depth="compressedDepth"))
    m = Messages()
    k = next(i for i, it in enumerate(items) if it[0] == RS[0] and it[2] == fs[3].stamp_ns)
    ok, jpg = cv2.imencode(".jpg", fs[3].rgb)
    cut = m.compressed(jpg.tobytes()[:200], "rgb8; jpeg compressed bgr8", fs[3].stamp_ns)
    items[k] = (RS[0], CMP, fs[3].stamp_ns, cut)
    k = next(i for i, it in enumerate(items) if it[0] == RS[1] and it[2] == fs[6].stamp_ns)
    items[k] = (RS[1], CMP, fs[6].stamp_ns, m.compressed(b"\0" * 12 + b"\x89PNG broken", "16UC1; compressedDepth png",
                                                         fs[6].stamp_ns))
    bag = write_bag(tmp_path / "b", items, storage="sqlite3")
    got, src = read(f"rosbag:{bag}")
    assert [g.stamp_ns for g in got] == [f.stamp_ns for i, f in enumerate(fs) if i not in (3, 6)]
    assert [g.index for g in got] == [0, 1, 2, 4, 5, 7]
    assert src.bad_frames == 2
    assert src.bad_frame_paths == [f"{bag}:{RS[0]}@{fs[3].stamp_ns}", f"{bag}:{RS[1]}@{fs[6].stamp_ns}"]
    assert caplog.text.count(f"@{fs[3].stamp_ns}") == 1
    np.testing.assert_allclose(got[0].depth, fs[0].depth, atol=1e-6)  # compressedDepth: lossless mm


def test_missing_camera_info_is_a_named_error(tmp_path, capsys):
    bag = write_bag(tmp_path / "b", rs_items(frames(3), info=False))
    with pytest.raises(SourceError, match="no camera info.*/camera/color/camera_info"):
        open_source(f"rosbag:{bag}")
    rc = main(["run", "--source", f"rosbag:{bag}", "--shape", "depth", "--bbox", "1,1,5,5", "--no-zenoh",
               "--no-video", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "no camera info" in err and "Traceback" not in err


def test_depth_not_aligned_is_a_named_error(tmp_path):
    small = Intrinsics(50.0, 50.0, 15.5, 11.5, 32, 24)
    m = Messages()
    items = []
    for f, d in zip(frames(3), frames(3, small)):
        s = f.stamp_ns
        items += [(RS[2], INFO, s, m.camera_info(f.intrinsics, s)), (RS[0], IMG, s, m.image(f.rgb, "rgb8", s)),
                  (RS[1], IMG, s, m.image(np.round(d.depth * 1000).astype(np.uint16), "16UC1", s))]
    bag = write_bag(tmp_path / "small", items)
    with pytest.raises(SourceError, match="depth on .* is 32x24 but colour on .* is 64x48: the depth is not aligned"):
        open_source(f"rosbag:{bag}")
    bag = write_bag(tmp_path / "frame", rs_items(frames(3), depth_frame="camera_depth_optical_frame"))
    with pytest.raises(SourceError, match="'camera_depth_optical_frame'.*not aligned"):
        open_source(f"rosbag:{bag}")
    got, _ = read(f"rosbag:{bag}?assume_aligned=1")
    assert len(got) == 3
    bag = write_bag(tmp_path / "rs", rs_items(frames(3), depth_frame="camera_aligned_depth_to_color_frame"))
    assert len(read(f"rosbag:{bag}")[0]) == 3  # realsense2_camera's own name for depth aligned to colour


def test_bad_specs_and_broken_bags(tmp_path):
    with pytest.raises(SourceError, match="bag not found"):
        open_source(f"rosbag:{tmp_path / 'none'}")
    with pytest.raises(SourceError, match="unknown option"):
        open_source(f"rosbag:{tmp_path}?colour=/x")
    (tmp_path / "notabag").mkdir()
    with pytest.raises(SourceError, match="not a ROS 2 bag"):
        open_source(f"rosbag:{tmp_path / 'notabag'}")
    bag = write_bag(tmp_path / "cut", rs_items(frames(20)))
    f = next(bag.glob("*.mcap"))
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(SourceError, match="interrupted .* before its first complete chunk"):
        open_source(f"rosbag:{bag}")
    # a bare path to a bag directory or storage file works too
    bag = write_bag(tmp_path / "plain", rs_items(frames(2)))
    assert len(read(str(bag))[0]) == 2 and len(read(f"rosbag:{next(bag.glob('*.mcap'))}")[0]) == 2


def test_realtime_bag_replay_paces_and_drops(tmp_path, slow_realtime_read):
    bag = write_bag(tmp_path / "b", rs_items(frames(10)))
    got, src = slow_realtime_read(f"rosbag:{bag}")  # 100 ms per frame at 30 Hz
    assert 1 < len(got) < 10 and src.dropped == 10 - len(got)
    src.close()
    with open_source(f"rosbag:{bag}", realtime=True) as src:  # the real clock: about 0.3 s for 10 frames at 30 Hz
        import time
        t0 = time.monotonic()
        assert len(list(src)) == 10
        assert 0.25 < time.monotonic() - t0 < 2.0


@pytest.mark.parametrize("keep_metadata", [True, False])
def test_an_interrupted_mcap_recording_replays_its_complete_part(tmp_path, keep_metadata):
    from devices.bag_recorder import BagRecorder
    big = Intrinsics(150.0, 150.0, 79.5, 59.5, 160, 120)
    fs = list(frames(40, big))
    bag = tmp_path / "b"
    with BagRecorder(bag, big) as rec:  # ~96 kB a frame: several 1 MiB chunks
        for f in fs:
            rec.write(f)
    f = next(bag.glob("*.mcap"))
    f.write_bytes(f.read_bytes()[: int(f.stat().st_size * 0.6)])  # killed mid-write: no summary, no footer
    if not keep_metadata:
        (bag / "metadata.yaml").unlink()  # rosbag2 writes it on close
    got, src = read(f"rosbag:{bag}")
    assert src.truncated and 5 < len(got) < 40
    assert [g.stamp_ns for g in got] == [f.stamp_ns for f in fs[: len(got)]]
    np.testing.assert_array_equal(got[-1].rgb, fs[len(got) - 1].rgb)


def test_a_corrupt_first_frame_does_not_stop_the_bag_opening(tmp_path):
    fs = list(frames(4))
    items = [(t, ty, s, d if not (t == RS[0] and s == fs[0].stamp_ns) else d[: len(d) // 2])  # cut short
             for t, ty, s, d in rs_items(fs)]
    got, src = read(f"rosbag:{write_bag(tmp_path / 'b', items)}")
    assert [g.stamp_ns for g in got] == [f.stamp_ns for f in fs[1:]] and src.bad_frames == 1


def test_an_unclosed_sqlite3_bag_without_metadata_still_replays(tmp_path):
    bag = write_bag(tmp_path / "b", rs_items(frames(5)), storage="sqlite3")
    (bag / "metadata.yaml").unlink()
    got, src = read(f"rosbag:{bag}")
    assert len(got) == 5 and src.truncated  # not closed by its recorder: the run reports an early end
