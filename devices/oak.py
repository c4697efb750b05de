"""Live RGB-D from a Luxonis OAK (depthai 3.x): colour CAM_A with stereo depth aligned to it.

The device boundary is `open_device_link(config) -> OakLink` (open the device, build and start the
pipeline); `OakSource` takes any such factory, so everything after it (draining, frame conversion,
drop counting, reconnection) runs the same against a host-only depthai pipeline in tests.
"""
from __future__ import annotations

import os

os.environ.setdefault("DEPTHAI_TELEMETRY", "0")  # must precede the depthai import

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import cv2
import depthai as dai
import numpy as np

from devices.base import SourceBase, SourceError
from devices.frame import Frame, FrameError, Intrinsics

log = logging.getLogger(__name__)

DEPTH_PRESETS = ("DEFAULT", "FAST_ACCURACY", "FAST_DENSITY", "FACE", "HIGH_DETAIL", "ROBOTICS", "DENSITY",
                 "ACCURACY")
RGB_NAME, DEPTH_NAME = "rgb", "depth"
MM_PER_M = np.float32(1000.0)
IMU_KEEP_NS = 2_000_000_000  # IMU samples older than this behind the newest are discarded

# Substrings of depthai's RuntimeError messages that mean "the link or the device went away": worth a
# reconnection attempt, unlike configuration errors.
_LINK_FAULT_TEXT = ("X_LINK", "Communication exception", "Device already closed or disconnected",
                    "Is the device already closed", "No available devices", "Cannot find any device",
                    "Failed to find device", "Failed to connect", "ping was missed")


@dataclass(frozen=True)
class OakConfig:
    """Everything `config/oak-d.yaml` can set. Defaults here are the embedded ones."""

    device: str | None = None       # device id (MxID), IP address or USB port name; None = first found
    width: int = 640                # colour (and aligned depth) size
    height: int = 480
    fps: float = 30.0
    mono_width: int = 640           # stereo pair input size
    mono_height: int = 400
    depth_preset: str = "DEFAULT"   # StereoDepth.PresetMode name
    undistort: bool = True          # undistort colour on the device; frames then carry no distortion
    fixed_focus: bool = True        # hold the colour lens at its calibration position
    usb2: bool = False              # force USB2 (480 Mbps) from the start
    usb2_fallback: bool = True      # reconnect at USB2 when a link fault repeats
    imu: bool = False
    imu_rate_hz: int = 200
    queue_size: int = 4
    startup_timeout_s: float = 10.0
    frame_timeout_s: float = 2.0    # no frame for this long counts as a lost link
    reconnect_attempts: int = 5
    reconnect_backoff_s: float = 0.5
    reconnect_backoff_max_s: float = 8.0
    intrinsics_tolerance: float = 0.02  # relative; frame vs calibration intrinsics

    def __post_init__(self) -> None:
        def bad(field: str, why: str) -> SourceError:
            return SourceError(f"OAK config: {field}={getattr(self, field)!r} {why}")

        if self.device is not None and (not isinstance(self.device, str) or not self.device.strip()):
            raise bad("device", "must be a device id, IP address or USB port name, or null")
        for name in ("width", "height", "mono_width", "mono_height", "imu_rate_hz", "queue_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise bad(name, "must be a positive integer")
        for name in ("undistort", "fixed_focus", "usb2", "usb2_fallback", "imu"):
            if not isinstance(getattr(self, name), bool):
                raise bad(name, "must be true or false")
        for name in ("fps", "startup_timeout_s", "frame_timeout_s", "reconnect_backoff_s",
                     "reconnect_backoff_max_s", "intrinsics_tolerance"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise bad(name, "must be a positive number")
        if isinstance(self.reconnect_attempts, bool) or not isinstance(self.reconnect_attempts, int) \
                or self.reconnect_attempts < 0:
            raise bad("reconnect_attempts", "must be an integer >= 0")
        if self.width % 16:
            # RVC2 aligns depth only to widths that are a multiple of 16
            raise bad("width", "must be a multiple of 16 (depth alignment on RVC2 needs it)")
        if self.height % 2:
            raise bad("height", "must be even (NV12 colour)")
        if self.depth_preset not in DEPTH_PRESETS:
            raise bad("depth_preset", f"is not one of {', '.join(DEPTH_PRESETS)}")
        if self.reconnect_backoff_max_s < self.reconnect_backoff_s:
            raise bad("reconnect_backoff_max_s", f"is below reconnect_backoff_s={self.reconnect_backoff_s}")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], where: str = "options") -> "OakConfig":
        known = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise SourceError(f"OAK config ({where}): unknown key(s) {', '.join(unknown)}; "
                              f"known keys: {', '.join(known)}")
        return cls(**dict(values))

    @classmethod
    def load(cls, path: str | Path, **overrides) -> "OakConfig":
        import yaml

        path = Path(path)
        if not path.is_file():
            raise SourceError(f"OAK config {path}: file not found")
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            raise SourceError(f"OAK config {path}: not valid YAML ({e})") from None
        if not isinstance(data, dict):
            raise SourceError(f"OAK config {path}: expected a mapping of keys to values, got {type(data).__name__}")
        return cls.from_mapping({**data, **overrides}, where=str(path))


class LinkStalled(RuntimeError):
    """The pipeline is up but no synced frame arrived in time."""


class OakLink:
    """One started pipeline on one device: its output queues and what the device reported."""

    def __init__(self, frames: dai.MessageQueue, *, imu: dai.MessageQueue | None = None,
                 calibration_K: np.ndarray | None = None, info: Mapping[str, Any] | None = None,
                 close: Callable[[], None] | None = None) -> None:
        self.frames = frames
        self.imu = imu
        self.calibration_K = None if calibration_K is None else np.asarray(calibration_K, float).reshape(3, 3)
        self.info = dict(info or {})
        self._close = close
        self._closed = False

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._close is not None:
            try:
                self._close()
            except Exception as e:  # a dead device may refuse to close; nothing more to release
                log.debug("closing the OAK link raised %s: %s", type(e).__name__, e)


LinkFactory = Callable[[OakConfig], OakLink]


# ---------------------------------------------------------------------------------------------------------
# Host-side conversion: pure functions of depthai messages.

def timedelta_ns(td: timedelta) -> int:
    """A depthai timestamp (timedelta, microsecond resolution) as integer nanoseconds."""
    return ((td.days * 86_400 + td.seconds) * 1_000_000 + td.microseconds) * 1_000


def rgb_array(img: dai.ImgFrame) -> np.ndarray:
    """Colour ImgFrame (NV12, RGB/BGR interleaved or planar, ...) -> RGB uint8 HxWx3 (a copy)."""
    t = img.getType()
    if t == dai.ImgFrame.Type.RGB888i:
        rgb = np.array(img.getFrame(), dtype=np.uint8, copy=True)
    else:
        bgr = img.getCvFrame()  # depthai converts any colour type to BGR (or gray) here
        if bgr.ndim == 2:
            raise FrameError(f"colour frame has type {t.name}, which carries no colour")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if rgb.ndim != 3 or rgb.shape[:2] != (img.getHeight(), img.getWidth()):
        raise FrameError(f"colour frame of type {t.name} decoded to {rgb.shape}, expected "
                         f"{img.getHeight()}x{img.getWidth()}x3")
    return rgb


def depth_metres(img: dai.ImgFrame) -> np.ndarray:
    """StereoDepth output (RAW16, uint16 millimetres, 0 = invalid) -> float32 metres."""
    t = img.getType()
    if t != dai.ImgFrame.Type.RAW16:
        raise FrameError(f"depth frame has type {t.name}; expected RAW16 millimetres from StereoDepth")
    mm = np.asarray(img.getFrame())
    if mm.dtype != np.uint16 or mm.shape != (img.getHeight(), img.getWidth()):
        raise FrameError(f"depth frame decoded to {mm.shape} {mm.dtype}, expected "
                         f"{img.getHeight()}x{img.getWidth()} uint16")
    return mm.astype(np.float32) / MM_PER_M


def intrinsics_of(img: dai.ImgFrame, undistorted: bool = True) -> Intrinsics:
    """Pinhole intrinsics of the image as delivered, from its ImgTransformation."""
    tr = img.getTransformation()
    w, h = img.getWidth(), img.getHeight()
    if not tr.isValid():
        raise FrameError("colour frame carries no valid ImgTransformation, so its intrinsics are unknown")
    if tuple(tr.getSize()) != (w, h):
        raise FrameError(f"colour frame is {w}x{h} but its ImgTransformation describes {tr.getSize()}")
    dist: tuple[float, ...] = ()
    if not undistorted:
        if tr.getDistortionModel() != dai.CameraModel.Perspective:
            raise FrameError(f"colour frame uses the {tr.getDistortionModel().name} lens model, which OpenCV "
                             "pinhole distortion cannot express; enable undistort")
        dist = tuple(float(c) for c in tr.getDistortionCoefficients())
    return Intrinsics.from_K(np.asarray(tr.getIntrinsicMatrix(), dtype=np.float64), w, h, dist)


def frame_from_images(rgb: dai.ImgFrame, depth: dai.ImgFrame, index: int, *, undistorted: bool = True,
                      extras: Mapping[str, Any] | None = None) -> Frame:
    """Colour + aligned depth ImgFrames -> Frame stamped with the colour frame's host-synced time."""
    colour = rgb_array(rgb)
    metres = depth_metres(depth)
    if metres.shape != colour.shape[:2]:
        raise FrameError(f"depth {metres.shape[1]}x{metres.shape[0]} is not aligned to colour "
                         f"{colour.shape[1]}x{colour.shape[0]} (same size expected)")
    info = {
        "seq": int(rgb.getSequenceNum()),
        "stamp_device_ns": timedelta_ns(rgb.getTimestampDevice()),
        "depth_stamp_ns": timedelta_ns(depth.getTimestamp()),
        "lens_position": int(rgb.getLensPosition()),
        "exposure_us": timedelta_ns(rgb.getExposureTime()) // 1000,
    }
    info.update(extras or {})
    return Frame(colour, metres, intrinsics_of(rgb, undistorted), timedelta_ns(rgb.getTimestamp()), int(index),
                 extras=info)


def frame_from_group(group: dai.MessageGroup, index: int, *, undistorted: bool = True,
                     extras: Mapping[str, Any] | None = None) -> Frame:
    """A Sync node's MessageGroup {"rgb", "depth"} -> Frame."""
    names = set(group.getMessageNames())
    missing = {RGB_NAME, DEPTH_NAME} - names
    if missing:
        raise FrameError(f"synced group lacks {', '.join(sorted(missing))} (has {', '.join(sorted(names))})")
    return frame_from_images(group[RGB_NAME], group[DEPTH_NAME], index, undistorted=undistorted, extras=extras)


def intrinsics_discrepancy(frame_K: np.ndarray, calib_K: np.ndarray, tolerance: float) -> str | None:
    """None when the frame's intrinsics agree with the calibration's within `tolerance` (relative to fx)."""
    fK, cK = np.asarray(frame_K, float), np.asarray(calib_K, float)
    scale = abs(cK[0, 0])
    parts = []
    for name, (r, c) in {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}.items():
        if abs(fK[r, c] - cK[r, c]) > tolerance * scale:
            parts.append(f"{name} {fK[r, c]:.2f} vs calibration {cK[r, c]:.2f}")
    return "; ".join(parts) or None


class ImuBuffer:
    """IMU samples from IMUData packets, handed out per frame: those at or before the frame's stamp."""

    def __init__(self) -> None:
        self._rows: list[tuple[int, float, float, float, float, float, float]] = []

    def __len__(self) -> int:
        return len(self._rows)

    def add(self, messages: Iterable[dai.IMUData | None]) -> None:
        for msg in messages:
            if msg is None:
                continue
            for p in msg.packets:
                a, g = p.acceleroMeter, p.gyroscope
                self._rows.append((timedelta_ns(a.getTimestamp()), a.x, a.y, a.z, g.x, g.y, g.z))
        if self._rows:
            self._rows.sort(key=lambda r: r[0])
            newest = self._rows[-1][0]
            self._rows = [r for r in self._rows if r[0] >= newest - IMU_KEEP_NS]

    def take_until(self, stamp_ns: int) -> dict[str, np.ndarray]:
        """Remove and return the samples stamped <= stamp_ns: stamp_ns (N,), accel m/s² (N,3), gyro rad/s (N,3)."""
        n = 0
        while n < len(self._rows) and self._rows[n][0] <= stamp_ns:
            n += 1
        rows, self._rows = self._rows[:n], self._rows[n:]
        arr = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
        return {"stamp_ns": np.asarray([r[0] for r in rows], dtype=np.int64), "accel": arr[:, 1:4],
                "gyro": arr[:, 4:7]}


def is_link_fault(exc: BaseException) -> bool:
    """Whether an exception means the device link went away (worth reconnecting), not a misconfiguration."""
    if isinstance(exc, (dai.XLinkError, dai.MessageQueue.QueueException, LinkStalled)):
        return True
    return isinstance(exc, RuntimeError) and any(s in str(exc) for s in _LINK_FAULT_TEXT)


def open_failure_message(exc: BaseException, config: OakConfig) -> str:
    """A SourceError message naming why opening the OAK failed, with the next thing to check."""
    msg = str(exc)
    who = f"OAK device {config.device!r}" if config.device else "an OAK device"
    if any(s in msg for s in ("No available devices", "Cannot find any device", "X_LINK_DEVICE_NOT_FOUND",
                              "Failed to find device")):
        return (f"no OAK device found when looking for {who}: check the cable and power, that `lsusb` lists "
                "a 03e7 device (USB) or the camera answers on the network (PoE), and that a container has "
                f"/dev/bus/usb mounted (depthai: {msg})")
    if "Insufficient permissions" in msg or "X_LINK_INSUFFICIENT_PERMISSIONS" in msg:
        return f"no permission to open {who}: install the Luxonis udev rules (depthai: {msg})"
    if "X_LINK_DEVICE_ALREADY_IN_USE" in msg or "already in use" in msg:
        return f"{who} is already in use by another process (depthai: {msg})"
    return f"could not open {who}: {type(exc).__name__}: {msg}"


# ---------------------------------------------------------------------------------------------------------
# The device boundary.

def _open_device(config: OakConfig) -> dai.Device:
    speed = dai.UsbSpeed.HIGH if config.usb2 else dai.UsbSpeed.SUPER_PLUS
    if config.device:
        return dai.Device(dai.DeviceInfo(config.device), speed)
    return dai.Device(speed)


def open_device_link(config: OakConfig) -> OakLink:
    """Open the device, build the colour + aligned-depth + Sync (+ IMU) pipeline and start it."""
    device = _open_device(config)
    try:
        # OakSource owns reconnection (bounded, logged, with stream resume); depthai's would hide faults.
        device.setMaxReconnectionAttempts(0)
        pipeline = dai.Pipeline(device)
        frames, imu, calib_K, focus = _build_pipeline(pipeline, device, config)
        pipeline.start()
    except BaseException:
        device.close()
        raise
    info = {"device_id": device.getDeviceId(), "name": device.getDeviceName(),
            "platform": device.getPlatformAsString(), "focus": focus}
    try:
        info["usb_speed"] = device.getUsbSpeed().name
    except RuntimeError:  # PoE devices have no USB speed
        pass

    def close() -> None:
        try:
            stop_pipeline(pipeline)
        finally:
            device.close()

    return OakLink(frames, imu=imu, calibration_K=calib_K, info=info, close=close)


def stop_pipeline(pipeline: dai.Pipeline) -> None:
    """Stop and join a pipeline. Joining here matters: depthai's destructor joins its threads while holding
    the GIL, and deadlocks when one of them needs it (seen with host-side queues, ~1 in 500 stops)."""
    pipeline.stop()
    pipeline.wait()


def _build_pipeline(pipeline: dai.Pipeline, device: dai.Device, config: OakConfig):
    cam_a = dai.CameraBoardSocket.CAM_A
    calib = device.readCalibration()
    colour_cam = pipeline.create(dai.node.Camera).build(cam_a)
    focus: Any = "auto"
    if config.fixed_focus:
        features = {f.socket: f for f in device.getConnectedCameraFeatures()}
        if cam_a in features and features[cam_a].hasAutofocus:
            lens = int(calib.getLensPosition(cam_a))
            colour_cam.initialControl.setManualFocus(lens)
            focus = lens
        else:
            focus = "fixed-focus module"
    colour = colour_cam.requestOutput((config.width, config.height), type=dai.ImgFrame.Type.NV12,
                                    resizeMode=dai.ImgResizeMode.CROP, fps=config.fps,
                                    enableUndistortion=config.undistort)
    mono = (config.mono_width, config.mono_height)
    left = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B)
    right = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C)
    stereo = pipeline.create(dai.node.StereoDepth).build(
        left.requestOutput(mono, fps=config.fps), right.requestOutput(mono, fps=config.fps),
        presetMode=getattr(dai.node.StereoDepth.PresetMode, config.depth_preset))
    stereo.setRectifyEdgeFillColor(0)
    if device.getPlatform() == dai.Platform.RVC4:
        align = pipeline.create(dai.node.ImageAlign)
        align.setOutputSize(config.width, config.height)
        stereo.depth.link(align.input)
        colour.link(align.inputAlignTo)
        depth = align.outputAligned
    else:
        stereo.setOutputSize(config.width, config.height)
        colour.link(stereo.inputAlignTo)
        depth = stereo.depth
    sync = pipeline.create(dai.node.Sync)
    sync.setSyncThreshold(timedelta(seconds=0.5 / config.fps))
    colour.link(sync.inputs[RGB_NAME])
    depth.link(sync.inputs[DEPTH_NAME])
    frames = sync.out.createOutputQueue(maxSize=config.queue_size, blocking=False)
    imu = None
    if config.imu:
        imu_node = pipeline.create(dai.node.IMU)
        imu_node.enableIMUSensor([dai.IMUSensor.ACCELEROMETER_RAW, dai.IMUSensor.GYROSCOPE_RAW],
                                 config.imu_rate_hz)
        imu_node.setBatchReportThreshold(1)
        imu_node.setMaxBatchReports(10)
        imu = imu_node.out.createOutputQueue(maxSize=50, blocking=False)
    calib_K = np.asarray(calib.getCameraIntrinsics(cam_a, config.width, config.height), dtype=np.float64)
    return frames, imu, calib_K, focus


# ---------------------------------------------------------------------------------------------------------

class OakSource(SourceBase):
    """Live OAK frames: newest synced colour + aligned depth per step, reconnecting on link faults.

    Opening connects and waits for the first frame, so `intrinsics` are the delivered image's own.
    `dropped` counts frames the camera produced that were never delivered (host-side draining and queue
    overflow, from sequence gaps); `reconnects` and `outage_s` describe link faults survived.
    """

    name = "oak"

    def __init__(self, config: OakConfig | None = None, *, link_factory: LinkFactory | None = None,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        super().__init__()
        self.config = config or OakConfig()
        self._factory = link_factory or open_device_link
        self._sleep = sleep  # the reconnection back-off waits through it
        self._link_config = self.config
        self.reconnects = 0
        self.drained = 0
        self.outage_s = 0.0
        self.intrinsics_check: str | None = None
        self._next_index = 0
        self._last_seq: int | None = None
        self._imu = ImuBuffer()
        self._checked_link: OakLink | None = None
        try:
            self._link = self._factory(self.config)
        except Exception as e:
            if isinstance(e, SourceError):
                raise
            if is_link_fault(e) or isinstance(e, RuntimeError):  # depthai raises RuntimeError for all of these
                raise SourceError(open_failure_message(e, self.config)) from e
            raise
        log.info("OAK connected: %s", self._link.info or "(no device info)")
        try:
            self._pending: Frame | None = self._read(self.config.startup_timeout_s)
        except Exception as e:
            self._link.close()
            self._closed = True
            if isinstance(e, FrameError):
                raise SourceError(f"OAK started but its first frame is unusable: {e}") from e
            if is_link_fault(e):
                raise SourceError(f"OAK started but delivered no synced colour + depth frame within "
                                  f"{self.config.startup_timeout_s:g} s ({e})") from e
            raise
        self._intrinsics: Intrinsics = self._pending.intrinsics

    @classmethod
    def from_spec(cls, arg: str | None = None, **options) -> "OakSource":
        """"oak" -> embedded defaults; "oak:CONFIG.yaml" -> that file; options override single keys."""
        if arg:
            config = OakConfig.load(arg, **options)
        else:
            config = OakConfig.from_mapping(options)
        return cls(config)

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def describe(self) -> dict:
        return {"kind": self.name, **self._link.info, "config": dataclasses.asdict(self._link_config),
                "dropped": self.dropped, "reconnects": self.reconnects,
                "intrinsics_check": self.intrinsics_check or "ok"}

    def __iter__(self):
        return self

    def __next__(self) -> Frame:
        if self._closed:
            raise StopIteration
        if self._pending is not None:
            frame, self._pending = self._pending, None
            return frame
        while True:
            try:
                return self._read(self.config.frame_timeout_s)
            except Exception as e:
                if self._closed:
                    raise StopIteration from None
                if isinstance(e, FrameError):
                    raise SourceError(f"OAK frame {self._next_index} is unusable: {e}") from e
                if not is_link_fault(e):
                    raise
                self._reconnect(e)

    def close(self) -> None:
        if not self._closed:
            self._link.close()
        super().close()

    # -- internals ---------------------------------------------------------------------------------------

    def _read(self, timeout_s: float) -> Frame:
        q = self._link.frames
        msgs = [m for m in q.tryGetAll() if m is not None]
        if not msgs:
            first = q.get(timedelta(seconds=timeout_s))
            if first is None:
                raise LinkStalled(f"no synced frame for {timeout_s:g} s")
            msgs = [first] + [m for m in q.tryGetAll() if m is not None]
        group, stale = msgs[-1], len(msgs) - 1
        extras: dict[str, Any] = {"received_ns": time.monotonic_ns()}
        if self._link.imu is not None and RGB_NAME in group.getMessageNames():
            self._imu.add(self._link.imu.tryGetAll())
            extras["imu"] = self._imu.take_until(timedelta_ns(group[RGB_NAME].getTimestamp()))
        frame = frame_from_group(group, self._next_index, undistorted=self.config.undistort, extras=extras)
        self._count_drops(frame.extras["seq"], stale)
        self._check_intrinsics(frame)
        self._next_index += 1
        return frame

    def _count_drops(self, seq: int, stale: int) -> None:
        self.drained += stale
        gap = seq - self._last_seq - 1 if self._last_seq is not None and seq > self._last_seq else 0
        self.dropped += max(gap, stale)
        self._last_seq = seq

    def _check_intrinsics(self, frame: Frame) -> None:
        if self._next_index > 0 and frame.intrinsics != self._intrinsics:
            log.warning("OAK intrinsics changed after reconnection: %s -> %s", self._intrinsics, frame.intrinsics)
            self._intrinsics = frame.intrinsics
        calib_K = self._link.calibration_K
        if calib_K is None or self._checked_link is self._link:
            return
        self._checked_link = self._link
        self.intrinsics_check = intrinsics_discrepancy(frame.intrinsics.K, calib_K, self.config.intrinsics_tolerance)
        if self.intrinsics_check:
            log.warning("OAK colour intrinsics disagree with the device calibration beyond %.0f%%: %s "
                        "(frames keep the ImgTransformation's)", 100 * self.config.intrinsics_tolerance,
                        self.intrinsics_check)

    def _reconnect(self, cause: BaseException) -> None:
        cfg = self.config
        lost_at = time.monotonic()
        log.warning("OAK link lost (%s: %s); reconnecting, up to %d attempts", type(cause).__name__, cause,
                    cfg.reconnect_attempts)
        self._link.close()
        delay, last = cfg.reconnect_backoff_s, cause
        for attempt in range(1, cfg.reconnect_attempts + 1):
            if attempt == 2 and cfg.usb2_fallback and not self._link_config.usb2:
                self._link_config = dataclasses.replace(self._link_config, usb2=True)
                log.warning("OAK: falling back to USB2 (480 Mbps) for the rest of this session; expect a lower "
                            "frame rate at high resolutions")
            log.info("OAK reconnection attempt %d/%d in %.2f s", attempt, cfg.reconnect_attempts, delay)
            self._sleep(delay)
            if self._closed:
                raise StopIteration
            try:
                link = self._factory(self._link_config)
            except Exception as e:
                if not (is_link_fault(e) or isinstance(e, RuntimeError)):
                    self._closed = True
                    raise SourceError(f"OAK reconnection failed on a non-link error: {type(e).__name__}: {e}") from e
                log.warning("OAK reconnection attempt %d/%d failed: %s", attempt, cfg.reconnect_attempts, e)
                last = e
                delay = min(2 * delay, cfg.reconnect_backoff_max_s)
                continue
            self._link = link
            self._last_seq = None
            self.reconnects += 1
            self.outage_s += time.monotonic() - lost_at
            log.warning("OAK reconnected after %d attempt(s), %.1f s without frames: %s", attempt,
                        time.monotonic() - lost_at, link.info or "(no device info)")
            return
        self._closed = True
        if cfg.reconnect_attempts == 0:
            raise SourceError(f"OAK link lost ({type(cause).__name__}: {cause}); reconnection is off "
                              "(reconnect_attempts: 0)") from cause
        raise SourceError(f"OAK link lost ({type(cause).__name__}: {cause}) and {cfg.reconnect_attempts} "
                          f"reconnection attempts failed; last error: {type(last).__name__}: {last}") from last


# ---------------------------------------------------------------------------------------------------------
# First-run measurements (docs/OAK.md): `any6d oak [--config CONFIG.yaml] [--seconds S]`.

def _jumps(img: np.ndarray, valid: np.ndarray, threshold: np.ndarray | float, relative: bool) -> np.ndarray:
    """Pixels whose right or lower neighbour differs by more than `threshold` (both valid)."""
    d = img.astype(np.float64)
    out = np.zeros(d.shape, bool)
    for sl_a, sl_b in ((np.s_[:, :-1], np.s_[:, 1:]), (np.s_[:-1, :], np.s_[1:, :])):
        a, b = d[sl_a], d[sl_b]
        limit = threshold * np.minimum(a, b) if relative else threshold
        out[sl_a] |= valid[sl_a] & valid[sl_b] & (np.abs(a - b) > limit)
    return out


def depth_edges(depth: np.ndarray, jump: float = 0.05) -> np.ndarray:
    """Pixels where valid depth jumps by more than `jump` (relative) to a right or lower neighbour."""
    return _jumps(depth, depth > 0, jump, relative=True)


def edge_alignment(rgb: np.ndarray, depth: np.ndarray, max_shift: int = 6) -> dict[str, Any] | None:
    """How far depth edges sit from colour edges: dx/dy_px = (0, 0) when depth is aligned to colour.

    Tries every shift up to `max_shift` px and keeps the one that brings depth-edge pixels closest to
    colour edges (mean distance, capped at max_shift); None when the frame has too few depth edges to
    judge (a flat or empty scene).
    """
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    colour_edges = _jumps(gray, np.ones(gray.shape, bool), 12.0, relative=False)
    ys, xs = np.nonzero(depth_edges(depth))
    if ys.size < 50 or not colour_edges.any():
        return None
    dist = cv2.distanceTransform((~colour_edges).astype(np.uint8), cv2.DIST_L2, 3)
    dist = np.minimum(dist, max_shift)
    h, w = gray.shape
    shifts = sorted(((dx, dy) for dx in range(-max_shift, max_shift + 1) for dy in range(-max_shift, max_shift + 1)),
                    key=lambda s: abs(s[0]) + abs(s[1]))  # on ties the smallest shift wins
    cost = {}
    for dx, dy in shifts:
        y, x = ys - dy, xs - dx
        inside = (y >= 0) & (y < h) & (x >= 0) & (x < w)
        cost[(dx, dy)] = float(dist[y[inside], x[inside]].mean()) if inside.any() else float(max_shift)
    dx, dy = min(shifts, key=lambda s: cost[s])
    return {"dx_px": dx, "dy_px": dy, "mean_dist_px": cost[(dx, dy)], "mean_dist_at_zero_px": cost[(0, 0)]}


def _pcts(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    a = np.asarray(values, dtype=np.float64)
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)), "p99": float(np.percentile(a, 99))}


def measure(source: "OakSource", seconds: float = 10.0, overlay: str | Path | None = None) -> dict[str, Any]:
    """Stream for `seconds` and report what docs/OAK.md asks to check on a first run."""
    n, first, last = 0, None, None
    latency, skew, fill, imu_samples, offsets = [], [], [], 0, []
    dropped0 = source.dropped
    t_end = time.monotonic() + seconds
    for frame in source:
        n += 1
        first = first or frame
        last = frame
        latency.append((frame.extras["received_ns"] - frame.stamp_ns) / 1e6)
        skew.append(abs(frame.extras["depth_stamp_ns"] - frame.stamp_ns) / 1e6)
        fill.append(float((frame.depth > 0).mean()))
        if "imu" in frame.extras:
            imu_samples += int(frame.extras["imu"]["stamp_ns"].size)
        if n % 10 == 1:
            a = edge_alignment(frame.rgb, frame.depth)
            if a is not None:
                offsets.append((a["dx_px"], a["dy_px"]))
        if time.monotonic() >= t_end:
            break
    if last is None:
        raise SourceError("the OAK delivered no frames to measure")
    span_s = (last.stamp_ns - first.stamp_ns) / 1e9
    dropped = source.dropped - dropped0
    i = last.intrinsics
    report: dict[str, Any] = {
        "device": source.describe(),
        "frames": n,
        "fps": (n - 1) / span_s if span_s > 0 else None,
        "dropped": dropped,
        "drop_fraction": dropped / (dropped + n),
        "latency_ms": _pcts(latency),
        "color_depth_skew_ms": _pcts(skew),
        "depth_fill": {"mean": float(np.mean(fill)), "min": float(np.min(fill))},
        "intrinsics": i.to_dict() | {"hfov_deg": math.degrees(2 * math.atan(i.width / (2 * i.fx))),
                                     "vfov_deg": math.degrees(2 * math.atan(i.height / (2 * i.fy)))},
        "intrinsics_check": source.intrinsics_check or "ok",
        "alignment_offset_px": (None if not offsets else
                                {"dx": float(np.median([o[0] for o in offsets])),
                                 "dy": float(np.median([o[1] for o in offsets])), "frames": len(offsets)}),
        "imu_hz": imu_samples / span_s if imu_samples and span_s > 0 else None,
        "reconnects": source.reconnects,
    }
    if overlay is not None:
        d = last.depth
        valid = d > 0
        lo, hi = (np.percentile(d[valid], [2, 98]) if valid.any() else (0.0, 1.0))
        norm = np.clip((d - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
        colour = cv2.applyColorMap(norm, cv2.COLORMAP_TURBO)
        colour[~valid] = 0
        blend = cv2.addWeighted(cv2.cvtColor(last.rgb, cv2.COLOR_RGB2BGR), 0.5, colour, 0.5, 0)
        if not cv2.imwrite(str(overlay), blend):
            raise SourceError(f"{overlay}: could not write the overlay image")
        report["overlay"] = str(overlay)
    return report
