"""devices/oak.py without hardware: depthai's own host-side messages through a host-only pipeline.

No test here may discover or open a device (discovery broadcasts on the network): an autouse fixture
replaces dai.Device and the real link factory with ones that fail the test, and allows only
host-only pipelines. The one test double is the link factory handed to OakSource (the device boundary).
"""
import os

os.environ.setdefault("DEPTHAI_TELEMETRY", "0")

import json
import logging
import threading
import time
from datetime import timedelta
from pathlib import Path

import depthai as dai
import numpy as np
import pytest

from devices import open_source, oak
from devices.base import SourceError
from devices.frame import FrameError

REPO = Path(__file__).resolve().parents[1]
W, H = 32, 24
K = [[40.0, 0.0, 15.5], [0.0, 41.0, 11.5], [0.0, 0.0, 1.0]]
HOST_PIPELINE = dai.Pipeline


@pytest.fixture(autouse=True)
def no_devices(monkeypatch):
    def forbidden(*_a, **_k):
        raise AssertionError("a test tried to discover or open an OAK device")

    def host_only(*args, **kwargs):
        if args != (False,) or kwargs:
            raise AssertionError("only host-only pipelines (dai.Pipeline(False)) may be built in tests")
        return HOST_PIPELINE(False)

    monkeypatch.setattr(dai, "Device", forbidden)
    monkeypatch.setattr(dai, "DeviceBase", forbidden)
    monkeypatch.setattr(dai, "Pipeline", host_only)
    monkeypatch.setattr(oak, "open_device_link", forbidden)


def bgr_image(seed=0):
    rng = np.random.default_rng(seed)
    # 2x2 blocks of one colour, so NV12's chroma subsampling loses nothing but rounding
    blocks = rng.integers(0, 256, (H // 2, W // 2, 3), dtype=np.uint8)
    return np.repeat(np.repeat(blocks, 2, axis=0), 2, axis=1)


def color_msg(seq, t_s, bgr=None, kind=dai.ImgFrame.Type.RGB888i, K_=K, size=(W, H)):
    bgr = bgr_image(seq) if bgr is None else bgr
    f = dai.ImgFrame()
    f.setCvFrame(bgr, kind)  # setCvFrame takes BGR and converts to `kind`
    f.setSequenceNum(seq)
    f.setTimestamp(timedelta(seconds=t_s))
    f.setTimestampDevice(timedelta(seconds=t_s - 100))
    if K_ is not None:
        f.setTransformation(dai.ImgTransformation(size[0], size[1], K_))
    return f


def depth_msg(seq, t_s, mm=None, shape=(H, W)):
    if mm is None:
        mm = (np.arange(shape[0] * shape[1], dtype=np.uint16).reshape(shape) * 7 + 300).astype(np.uint16)
        mm[0, :5] = 0  # invalid pixels stay 0
    d = dai.ImgFrame()
    d.setFrame(mm)
    d.setType(dai.ImgFrame.Type.RAW16)
    d.setSize(mm.shape[1], mm.shape[0])
    d.setSequenceNum(seq)
    d.setTimestamp(timedelta(seconds=t_s))
    return d


class HostLink:
    """A host-only pipeline whose Sync node (run on the host) is fed through input queues."""

    def __init__(self, queue_size=4, imu=False, calibration_K=None, inputs=("rgb", "depth")):
        self.pipeline = dai.Pipeline(False)
        sync = self.pipeline.create(dai.node.Sync)
        sync.setRunOnHost(True)
        sync.setSyncThreshold(timedelta(milliseconds=10))
        self.inputs = {name: sync.inputs[name].createInputQueue() for name in inputs}
        self.out = sync.out.createOutputQueue(maxSize=queue_size, blocking=False)
        self.imu = dai.MessageQueue("imu", 50, False) if imu else None
        self.pipeline.start()
        self.stopped = False
        self.link = oak.OakLink(self.out, imu=self.imu, calibration_K=calibration_K,
                                info={"device_id": "host-only-test"}, close=self.stop)

    def send(self, seq, t_s, **kw):
        self.inputs["rgb"].send(color_msg(seq, t_s, **{k: v for k, v in kw.items() if k != "mm"}))
        self.inputs["depth"].send(depth_msg(seq, t_s, mm=kw.get("mm")))

    def wait_size(self, n, timeout=5.0):
        end = time.monotonic() + timeout
        while self.out.getSize() < n:
            if time.monotonic() > end:
                raise AssertionError(f"the host Sync node queued {self.out.getSize()} groups, not {n}")
            time.sleep(0.005)

    def stop(self):
        if not self.stopped:
            self.stopped = True
            oak.stop_pipeline(self.pipeline)


@pytest.fixture
def links():
    made = []

    def make(**kw):
        made.append(HostLink(**kw))
        return made[-1]

    yield make
    for link in made:
        link.stop()


def one_group(links, seq=0, t_s=1.0, **kw):
    link = links(**kw)
    link.send(seq, t_s)
    link.wait_size(1)
    return link.out.get()


# ---------------------------------------------------------------------------------------------------------
# conversion

def test_group_to_frame_colour_depth_intrinsics_and_stamps(links):
    link = links()
    t = 12.345678
    link.send(3, t)
    link.wait_size(1)
    group = link.out.get()
    assert isinstance(group, dai.MessageGroup)
    frame = oak.frame_from_group(group, 7)
    np.testing.assert_array_equal(frame.rgb, bgr_image(3)[..., ::-1])
    mm = depth_msg(3, t).getFrame()
    assert frame.depth.dtype == np.float32 and frame.depth.shape == (H, W)
    np.testing.assert_array_equal(frame.depth, mm.astype(np.float32) / np.float32(1000))
    assert (frame.depth[0, :5] == 0).all() and frame.depth[1, 0] == pytest.approx((W * 7 + 300) / 1000)
    i = frame.intrinsics
    assert (i.fx, i.fy, i.cx, i.cy, i.width, i.height, i.dist) == (40.0, 41.0, 15.5, 11.5, W, H, ())
    assert frame.stamp_ns == 12_345_678_000 and frame.index == 7
    assert frame.extras["seq"] == 3
    assert frame.extras["stamp_device_ns"] == 12_345_678_000 - 100_000_000_000
    assert frame.extras["depth_stamp_ns"] == frame.stamp_ns


@pytest.mark.parametrize("kind", [dai.ImgFrame.Type.NV12, dai.ImgFrame.Type.BGR888i, dai.ImgFrame.Type.BGR888p,
                                  dai.ImgFrame.Type.RGB888p])
def test_other_colour_types_decode_to_rgb(kind):
    bgr = bgr_image(5)
    rgb = oak.rgb_array(color_msg(0, 1.0, bgr=bgr, kind=kind))
    assert rgb.dtype == np.uint8 and rgb.shape == (H, W, 3)
    atol = 4 if kind == dai.ImgFrame.Type.NV12 else 0  # YUV rounding
    np.testing.assert_allclose(rgb.astype(int), bgr[..., ::-1].astype(int), atol=atol)


def test_depth_round_trips_millimetres_exactly():
    mm = np.array([[0, 1, 999], [1000, 4321, 65535]], dtype=np.uint16)
    m = oak.depth_metres(depth_msg(0, 1.0, mm=mm))
    assert m.dtype == np.float32
    np.testing.assert_array_equal(np.round(m.astype(np.float64) * 1000).astype(np.uint16), mm)


def test_distortion_kept_only_when_not_undistorted():
    f = color_msg(0, 1.0, K_=None)
    coeffs = [0.1, -0.2, 0.001, 0.002, 0.01]
    f.setTransformation(dai.ImgTransformation(W, H, K, dai.CameraModel.Perspective, coeffs))
    assert oak.intrinsics_of(f, undistorted=True).dist == ()
    np.testing.assert_allclose(oak.intrinsics_of(f, undistorted=False).dist, coeffs, rtol=1e-6)
    f.setTransformation(dai.ImgTransformation(W, H, K, dai.CameraModel.Fisheye, [0.1, 0, 0, 0]))
    with pytest.raises(FrameError, match="Fisheye"):
        oak.intrinsics_of(f, undistorted=False)


def test_conversion_errors_name_the_cause(links):
    with pytest.raises(FrameError, match="no valid ImgTransformation"):
        oak.intrinsics_of(color_msg(0, 1.0, K_=None))
    with pytest.raises(FrameError, match="ImgTransformation describes"):
        oak.intrinsics_of(color_msg(0, 1.0, size=(W * 2, H * 2)))
    gray = dai.ImgFrame()
    gray.setCvFrame(np.zeros((H, W), np.uint8), dai.ImgFrame.Type.GRAY8)
    with pytest.raises(FrameError, match="expected RAW16"):
        oak.depth_metres(gray)
    with pytest.raises(FrameError, match="carries no colour"):
        oak.rgb_array(gray)
    with pytest.raises(FrameError, match="not aligned to colour"):
        oak.frame_from_images(color_msg(0, 1.0), depth_msg(0, 1.0, shape=(H // 2, W // 2)), 0)
    link = links(inputs=("rgb", "disparity"))
    link.inputs["rgb"].send(color_msg(0, 1.0))
    link.inputs["disparity"].send(depth_msg(0, 1.0))
    link.wait_size(1)
    with pytest.raises(FrameError, match="lacks depth"):
        oak.frame_from_group(link.out.get(), 0)


def test_timedelta_ns_is_exact():
    assert oak.timedelta_ns(timedelta(days=2, seconds=3, microseconds=7)) == (2 * 86400 + 3) * 10**9 + 7000
    assert oak.timedelta_ns(timedelta(0)) == 0


def test_intrinsics_discrepancy():
    calib = np.array(K)
    assert oak.intrinsics_discrepancy(calib, calib, 0.02) is None
    off = calib.copy()
    off[0, 0] *= 1.05
    off[1, 2] += 0.5  # within 2% of fx
    msg = oak.intrinsics_discrepancy(off, calib, 0.02)
    assert "fx 42.00 vs calibration 40.00" in msg and "cy" not in msg


def imu_msg(stamps_s, accel=(0.1, 0.2, 9.8), gyro=(0.01, 0.02, 0.03)):
    msg = dai.IMUData()
    packets = []
    for s in stamps_s:
        p = dai.IMUPacket()
        a, g = dai.IMUReportAccelerometer(), dai.IMUReportGyroscope()
        a.x, a.y, a.z = accel
        g.x, g.y, g.z = gyro
        for rep in (a, g):
            ts = dai.Timestamp()
            ts.sec, ts.nsec = int(s), int(round((s - int(s)) * 1e9))
            rep.timestamp = ts
        p.acceleroMeter, p.gyroscope = a, g
        packets.append(p)
    msg.packets = packets
    return msg


def test_imu_buffer_hands_out_samples_up_to_each_frame():
    buf = oak.ImuBuffer()
    buf.add([imu_msg([1.000, 1.005, 1.010]), None, imu_msg([1.015, 1.020])])
    first = buf.take_until(1_010_000_000)
    np.testing.assert_array_equal(first["stamp_ns"], [1_000_000_000, 1_005_000_000, 1_010_000_000])
    np.testing.assert_allclose(first["accel"], [[0.1, 0.2, 9.8]] * 3, rtol=1e-6)
    np.testing.assert_allclose(first["gyro"][0], [0.01, 0.02, 0.03], rtol=1e-6)
    assert len(buf) == 2
    assert buf.take_until(1_012_000_000)["stamp_ns"].size == 0
    assert buf.take_until(2_000_000_000)["accel"].shape == (2, 3)
    buf.add([imu_msg([1.0]), imu_msg([5.0])])  # samples 2 s behind the newest are discarded
    assert len(buf) == 1


# ---------------------------------------------------------------------------------------------------------
# configuration

def test_shipped_yaml_matches_the_embedded_defaults():
    assert oak.OakConfig.load(REPO / "config" / "oak-d.yaml") == oak.OakConfig()


def test_presets_exist_in_depthai():
    for name in oak.DEPTH_PRESETS:
        assert hasattr(dai.node.StereoDepth.PresetMode, name)


@pytest.mark.parametrize("values, match", [
    ({"fsp": 30}, "unknown key.*fsp"),
    ({"width": 650}, "width=650 must be a multiple of 16"),
    ({"height": 481}, "height=481 must be even"),
    ({"fps": 0}, "fps=0 must be a positive number"),
    ({"fps": True}, "fps=True must be a positive number"),
    ({"width": 640.0}, "width=640.0 must be a positive integer"),
    ({"usb2": "yes"}, "usb2='yes' must be true or false"),
    ({"depth_preset": "FOO"}, "depth_preset='FOO' is not one of DEFAULT"),
    ({"reconnect_attempts": -1}, "reconnect_attempts=-1 must be an integer >= 0"),
    ({"device": ""}, "device='' must be a device id"),
    ({"reconnect_backoff_s": 2.0, "reconnect_backoff_max_s": 1.0}, "is below reconnect_backoff_s"),
])
def test_bad_config_values_are_named(values, match):
    with pytest.raises(SourceError, match=match):
        oak.OakConfig.from_mapping(values)


def test_bad_config_files_are_named(tmp_path):
    with pytest.raises(SourceError, match="file not found"):
        oak.OakConfig.load(tmp_path / "missing.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(SourceError, match="expected a mapping"):
        oak.OakConfig.load(tmp_path / "list.yaml")
    (tmp_path / "broken.yaml").write_text("fps: [30\n")
    with pytest.raises(SourceError, match="not valid YAML"):
        oak.OakConfig.load(tmp_path / "broken.yaml")


def test_open_source_routes_oak_specs_to_from_spec(links, monkeypatch, tmp_path):
    seen = []

    def factory(config):
        seen.append(config)
        link = links()
        link.send(0, 1.0)
        return link.link

    monkeypatch.setattr(oak, "open_device_link", factory)
    (tmp_path / "cam.yaml").write_text("fps: 15\nwidth: 320\nheight: 240\n")
    with open_source(f"oak:{tmp_path / 'cam.yaml'}", device="1944301011") as src:
        assert isinstance(src, oak.OakSource)
    assert (seen[0].fps, seen[0].width, seen[0].height, seen[0].device) == (15, 320, 240, "1944301011")
    with open_source("oak", usb2=True) as src:
        assert src.intrinsics.width == W
    assert seen[1] == oak.OakConfig(usb2=True)
    with pytest.raises(SourceError, match="unknown key.*colour"):
        open_source("oak", colour="red")


# ---------------------------------------------------------------------------------------------------------
# device-boundary failures

@pytest.mark.parametrize("error, match", [
    (RuntimeError("No available devices"), "no OAK device found when looking for an OAK device"),
    (RuntimeError("Cannot find any device with given deviceInfo"), "no OAK device found when looking for "
                                                                   "OAK device '1944301011'"),
    (dai.XLinkError("Failed to find device (1.2.3), error message: X_LINK_DEVICE_NOT_FOUND"), "no OAK device"),
    (RuntimeError('Insufficient permissions to communicate with X_LINK_UNBOOTED device having name "1.1"'),
     "install the Luxonis udev rules"),
    (RuntimeError("X_LINK_DEVICE_ALREADY_IN_USE"), "already in use by another process"),
])
def test_open_failure_names_the_cause(error, match):
    cfg = oak.OakConfig(device="1944301011") if "deviceInfo" in str(error) else oak.OakConfig()

    def factory(_config):
        raise error

    with pytest.raises(SourceError, match=match):
        oak.OakSource(cfg, link_factory=factory)


def test_link_fault_classification():
    assert oak.is_link_fault(dai.XLinkReadError("Couldn't read data from stream: 'rgb' (X_LINK_ERROR)"))
    assert oak.is_link_fault(RuntimeError("Communication exception - possible device error/misconfiguration. "
                                          "Original message 'Couldn't read data from stream: 'x' (X_LINK_ERROR)'"))
    assert oak.is_link_fault(oak.LinkStalled("no synced frame"))
    q = dai.MessageQueue("closed", 1, False)
    q.close()
    with pytest.raises(dai.MessageQueue.QueueException) as info:
        q.get()
    assert oak.is_link_fault(info.value)
    assert not oak.is_link_fault(RuntimeError("Camera socket not found on the connected device"))
    assert not oak.is_link_fault(ValueError("X_LINK in a value error is still a bug"))


def test_startup_without_frames_is_a_clear_error(links):
    link = links()
    with pytest.raises(SourceError, match="no synced colour \\+ depth frame within 0.2 s"):
        oak.OakSource(oak.OakConfig(startup_timeout_s=0.2), link_factory=lambda _c: link.link)
    assert link.out.isClosed()  # the link was closed


# ---------------------------------------------------------------------------------------------------------
# streaming

def test_streams_newest_frame_and_counts_drops(links):
    # Output queues here never overflow: evicting a message that Python created needs the GIL inside depthai,
    # which can deadlock against a polling test. Frames lost on the device show as sequence gaps instead.
    link = links(queue_size=8)
    link.send(0, 1.0)
    link.wait_size(1)
    src = oak.OakSource(oak.OakConfig(), link_factory=lambda _c: link.link)
    assert src.intrinsics.fx == 40.0 and src.intrinsics.width == W
    first = next(src)
    assert (first.index, first.extras["seq"], src.dropped) == (0, 0, 0)
    for seq in (1, 2, 3, 6):  # four frames queue up while the consumer is busy; 4 and 5 never arrived
        link.send(seq, 1.0 + seq / 30)
    link.wait_size(4)
    newest = next(src)
    assert (newest.index, newest.extras["seq"]) == (1, 6)
    assert src.drained == 3 and src.dropped == 5  # 3 drained on the host + 2 lost before the queue
    np.testing.assert_array_equal(newest.rgb, bgr_image(6)[..., ::-1])
    link.send(7, 2.0)
    nxt = next(src)
    assert (nxt.index, nxt.extras["seq"], src.dropped) == (2, 7, 5)
    assert nxt.stamp_ns == 2_000_000_000 and nxt.extras["received_ns"] > 0
    d = src.describe()
    assert d["kind"] == "oak" and d["device_id"] == "host-only-test" and d["dropped"] == 5
    src.close()
    src.close()
    assert link.out.isClosed()
    with pytest.raises(StopIteration):
        next(src)


def test_imu_samples_attach_to_the_frame_they_precede(links):
    link = links(imu=True)
    link.imu.send(imu_msg([0.990, 0.995, 1.000, 1.005]))
    link.send(0, 1.0)
    link.wait_size(1)
    with oak.OakSource(oak.OakConfig(imu=True), link_factory=lambda _c: link.link) as src:
        f0 = next(src)
        np.testing.assert_array_equal(f0.extras["imu"]["stamp_ns"], [990_000_000, 995_000_000, 1_000_000_000])
        link.imu.send(imu_msg([1.010, 1.030]))
        link.send(1, 1.02)
        f1 = next(src)
        np.testing.assert_array_equal(f1.extras["imu"]["stamp_ns"], [1_005_000_000, 1_010_000_000])
        assert f1.extras["imu"]["gyro"].shape == (2, 3)


def test_intrinsics_checked_against_calibration(links, caplog):
    good = links(calibration_K=np.array(K))
    good.send(0, 1.0)
    with oak.OakSource(link_factory=lambda _c: good.link) as src:
        assert src.describe()["intrinsics_check"] == "ok"
    calib = np.array(K)
    calib[0, 0] = 50.0
    bad = links(calibration_K=calib)
    bad.send(0, 1.0)
    with caplog.at_level(logging.WARNING, logger="devices.oak"):
        with oak.OakSource(link_factory=lambda _c: bad.link) as src:
            assert "fx 40.00 vs calibration 50.00" in src.describe()["intrinsics_check"]
            assert src.intrinsics.fx == 40.0  # the ImgTransformation stays authoritative
    assert "disagree with the device calibration" in caplog.text


def test_unusable_frame_mid_stream_raises(links):
    link = links()
    link.send(0, 1.0)
    with oak.OakSource(link_factory=lambda _c: link.link) as src:
        next(src)
        link.inputs["rgb"].send(color_msg(1, 1.1))
        link.inputs["depth"].send(depth_msg(1, 1.1, shape=(H // 2, W // 2)))
        with pytest.raises(SourceError, match="frame 1 is unusable.*not aligned to colour"):
            next(src)


# ---------------------------------------------------------------------------------------------------------
# reconnection (fault injected at the device boundary)

FAST = dict(reconnect_backoff_s=0.01, reconnect_backoff_max_s=0.04, frame_timeout_s=0.3)


class FlakyFactory:
    """The device boundary: hands out links, or raises the errors depthai raises when a device is gone."""

    def __init__(self, outcomes):
        self.outcomes = list(outcomes)
        self.configs = []

    def __call__(self, config):
        self.configs.append(config)
        outcome = self.outcomes.pop(0)
        if isinstance(outcome, BaseException):
            raise outcome
        return outcome() if callable(outcome) else outcome


def test_reconnects_with_backoff_and_resumes_the_stream(links, caplog):
    first = links()
    first.send(0, 1.0)

    later = []

    def second_link():  # a fresh device session: sequence numbers restart
        later.append(links())
        later[0].send(0, 5.0)
        return later[0].link

    factory = FlakyFactory([first.link, dai.XLinkError("X_LINK_DEVICE_NOT_FOUND"),
                            RuntimeError("No available devices"), second_link])
    cfg = oak.OakConfig(reconnect_attempts=4, **FAST)
    waits = []
    with caplog.at_level(logging.INFO, logger="devices.oak"):
        with oak.OakSource(cfg, link_factory=factory, sleep=lambda s: (waits.append(s), time.sleep(s))) as src:
            assert next(src).index == 0
            first.stop()  # the device goes away: depthai closes the queues
            resumed = next(src)
            assert resumed.index == 1 and resumed.stamp_ns == 5_000_000_000
            assert src.reconnects == 1 and src.outage_s > 0
            assert src.describe()["config"]["usb2"] is True and src.config.usb2 is False
            later[0].send(1, 5.033)
            assert next(src).index == 2
            assert src.dropped == 0  # sequence numbers restarted with the new link: no false gap
    assert [c.usb2 for c in factory.configs] == [False, False, True, True]  # USB2 from the 2nd attempt on
    text = caplog.text
    assert "OAK link lost (QueueException" in text
    assert "reconnection attempt 1/4 failed: X_LINK_DEVICE_NOT_FOUND" in text
    assert "reconnection attempt 2/4 failed: No available devices" in text
    assert "falling back to USB2" in text
    assert "reconnected after 3 attempt(s)" in text
    assert waits == pytest.approx([0.01, 0.02, 0.04])  # the back-off doubles


def test_reconnection_gives_up_after_the_bounded_attempts(links):
    first = links()
    first.send(0, 1.0)
    err = dai.XLinkError("X_LINK_DEVICE_NOT_FOUND")
    factory = FlakyFactory([first.link, err, err, err])
    src = oak.OakSource(oak.OakConfig(reconnect_attempts=3, usb2_fallback=False, **FAST), link_factory=factory)
    next(src)
    first.stop()
    t0 = time.monotonic()
    with pytest.raises(SourceError, match="3 reconnection attempts failed; last error: XLinkError: "
                                          "X_LINK_DEVICE_NOT_FOUND"):
        next(src)
    assert time.monotonic() - t0 >= 0.01 + 0.02 + 0.04
    assert [c.usb2 for c in factory.configs] == [False] * 4
    with pytest.raises(StopIteration):
        next(src)


def test_reconnection_can_be_turned_off(links):
    first = links()
    first.send(0, 1.0)
    factory = FlakyFactory([first.link])
    with oak.OakSource(oak.OakConfig(reconnect_attempts=0, **FAST), link_factory=factory) as src:
        next(src)
        first.stop()
        with pytest.raises(SourceError, match="reconnection is off"):
            next(src)
    assert len(factory.configs) == 1


def test_a_stalled_stream_counts_as_a_lost_link(links, caplog):
    first = links()
    first.send(0, 1.0)

    def second_link():
        link = links()
        link.send(0, 3.0)
        return link.link

    factory = FlakyFactory([first.link, second_link])
    with caplog.at_level(logging.WARNING, logger="devices.oak"):
        with oak.OakSource(oak.OakConfig(**FAST), link_factory=factory) as src:
            next(src)
            assert next(src).stamp_ns == 3_000_000_000
    assert "LinkStalled: no synced frame for 0.3 s" in caplog.text
    assert first.out.isClosed()  # the stalled link was closed before reconnecting


def test_non_link_errors_while_reconnecting_are_not_retried(links):
    first = links()
    first.send(0, 1.0)
    factory = FlakyFactory([first.link, ValueError("bad pipeline"), first.link])
    with oak.OakSource(oak.OakConfig(**FAST), link_factory=factory) as src:
        next(src)
        first.stop()
        with pytest.raises(SourceError, match="non-link error: ValueError: bad pipeline"):
            next(src)
    assert len(factory.configs) == 2


# ---------------------------------------------------------------------------------------------------------
# recording from the OAK source

class Camera:
    """Streams frames into a HostLink at `fps` from a thread, like a device would."""

    def __init__(self, link, fps=30.0, t0=10.0):
        self.link, self.fps, self.t0 = link, fps, t0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        seq = 0
        while not self._stop.is_set():
            self.link.send(seq, self.t0 + seq / self.fps)
            seq += 1
            time.sleep(1 / self.fps)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def test_any6d_record_from_oak_writes_aligned_depth_and_intrinsics(links, monkeypatch, tmp_path):
    from tracker.cli import main

    link = links(queue_size=64)  # never overflows (see test_streams_newest_frame_and_counts_drops)
    monkeypatch.setattr(oak, "open_device_link", lambda _config: link.link)
    out = tmp_path / "rec"
    with Camera(link):
        assert main(["record", "--source", "oak", "--out", str(out), "--frames", "5"]) == 0
    with open_source(f"replay:{out}") as rec:
        frames = list(rec)
        assert rec.intrinsics.K.tolist() == K
    assert len(frames) == 5
    stamps = [f.stamp_ns for f in frames]
    assert stamps == sorted(stamps)
    for f in frames:
        seq = round((f.stamp_ns - 10_000_000_000) / 1e9 * 30)
        np.testing.assert_array_equal(f.rgb, bgr_image(seq)[..., ::-1])
        np.testing.assert_array_equal(np.round(f.depth * 1000).astype(np.uint16), depth_msg(seq, 0).getFrame())
    meta = json.loads((out / "meta.json").read_text())
    assert meta["device"]["kind"] == "oak" and meta["device"]["device_id"] == "host-only-test"
    assert meta["device"]["config"]["fps"] == 30.0


# ---------------------------------------------------------------------------------------------------------
# first-run measurements

def scene(shift=(0, 0)):
    """A near box in front of a far wall, in colour and in depth; depth displaced by `shift` px."""
    rgb = np.full((120, 160, 3), 40, np.uint8)
    rgb[30:90, 50:110] = 220
    depth = np.full((120, 160), 2.0, np.float32)
    dx, dy = shift
    depth[30 + dy:90 + dy, 50 + dx:110 + dx] = 1.0
    return rgb, depth


@pytest.mark.parametrize("shift", [(0, 0), (3, -2), (-5, 4)])
def test_edge_alignment_finds_the_depth_offset(shift):
    a = oak.edge_alignment(*scene(shift))
    assert (a["dx_px"], a["dy_px"]) == shift
    assert a["mean_dist_px"] < 0.5 and (shift == (0, 0) or a["mean_dist_at_zero_px"] > 1.5)


def test_edge_alignment_needs_depth_edges():
    rgb, _ = scene()
    assert oak.edge_alignment(rgb, np.full((120, 160), 1.5, np.float32)) is None
    assert not oak.depth_edges(np.zeros((4, 4), np.float32)).any()  # invalid pixels make no edges


def test_measure_reports_first_run_numbers(links, tmp_path):
    link = links(queue_size=64)
    with Camera(link, fps=30.0):
        link.wait_size(1)
        with oak.OakSource(link_factory=lambda _c: link.link) as src:
            report = oak.measure(src, seconds=0.5, overlay=tmp_path / "overlay.png")
    assert report["frames"] >= 5
    assert 20 <= report["fps"] <= 31  # stamps are 1/30 s apart; host-side drops only lower it
    assert report["latency_ms"]["p50"] is not None and report["color_depth_skew_ms"]["p99"] == 0.0
    mm = depth_msg(0, 0).getFrame()
    assert report["depth_fill"]["mean"] == pytest.approx((mm > 0).mean())
    assert report["intrinsics"]["fx"] == 40.0
    assert report["intrinsics"]["hfov_deg"] == pytest.approx(np.degrees(2 * np.arctan(W / 80)))
    assert report["intrinsics_check"] == "ok" and report["reconnects"] == 0
    assert 0 <= report["drop_fraction"] < 1
    assert (tmp_path / "overlay.png").is_file()
    json.dumps(report, default=str)
