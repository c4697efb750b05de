"""Write Frames as a ROS 2 bag (MCAP by default, or sqlite3) that any ROS 2 tool can read.

Topics, in the realsense2_camera layout that devices/rosbag.py finds by itself:
  /camera/color/image_raw                    sensor_msgs/msg/Image rgb8
  /camera/aligned_depth_to_color/image_raw   sensor_msgs/msg/Image 16UC1 (millimetres, 0 = invalid)
  /camera/color/camera_info                  sensor_msgs/msg/CameraInfo (plumb_bob, one per frame)
With `compressed=True` the images go as sensor_msgs/msg/CompressedImage instead:
  /camera/color/image_raw/compressed                        jpeg ("rgb8; jpeg compressed bgr8")
  /camera/aligned_depth_to_color/image_raw/compressedDepth  png ("16UC1; compressedDepth png", 12-byte header)
Header stamps and log times are the frames' stamp_ns; every header's frame_id is the colour optical frame.
The message builders are public so tests can write bags with deliberate faults.
"""
from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import cv2
import numpy as np

from devices.base import SourceError
from devices.frame import Frame, Intrinsics
from devices.recorder import Recorder, check_next_frame, depth_to_mm

NS = "/camera"
RGB_TOPIC = f"{NS}/color/image_raw"
DEPTH_TOPIC = f"{NS}/aligned_depth_to_color/image_raw"
INFO_TOPIC = f"{NS}/color/camera_info"
FRAME_ID = "camera_color_optical_frame"


def _lib():
    try:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise SourceError("writing bags needs the rosbags library: pip install 'rosbags>=0.10,<1'") from None
    return Writer, StoragePlugin, get_typestore(Stores.LATEST)


class Messages:
    """Builds CDR-serialised sensor_msgs messages with one typestore."""

    def __init__(self, typestore=None):
        self.ts = typestore or _lib()[2]
        t = self.ts.types
        self.Image, self.Compressed, self.Info = (t["sensor_msgs/msg/Image"], t["sensor_msgs/msg/CompressedImage"],
                                                  t["sensor_msgs/msg/CameraInfo"])
        self._Header, self._Time = t["std_msgs/msg/Header"], t["builtin_interfaces/msg/Time"]
        self._Roi = t["sensor_msgs/msg/RegionOfInterest"]

    def header(self, stamp_ns: int, frame_id: str = FRAME_ID):
        return self._Header(stamp=self._Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)),
                            frame_id=frame_id)

    def _ser(self, msg) -> bytes:
        return self.ts.serialize_cdr(msg, msg.__msgtype__)

    def image(self, img: np.ndarray, encoding: str, stamp_ns: int, frame_id: str = FRAME_ID) -> bytes:
        img = np.ascontiguousarray(img)
        h, w = img.shape[:2]
        return self._ser(self.Image(header=self.header(stamp_ns, frame_id), height=h, width=w, encoding=encoding,
                                    is_bigendian=0, step=int(img.strides[0]),
                                    data=img.reshape(-1).view(np.uint8)))

    def compressed(self, data: bytes, fmt: str, stamp_ns: int, frame_id: str = FRAME_ID) -> bytes:
        return self._ser(self.Compressed(header=self.header(stamp_ns, frame_id), format=fmt,
                                         data=np.frombuffer(data, dtype=np.uint8)))

    def jpeg(self, rgb: np.ndarray, stamp_ns: int, quality: int = 90, frame_id: str = FRAME_ID) -> bytes:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise SourceError("jpeg encoding failed")
        return self.compressed(buf.tobytes(), "rgb8; jpeg compressed bgr8", stamp_ns, frame_id)

    def compressed_depth(self, depth_m: np.ndarray, stamp_ns: int, frame_id: str = FRAME_ID) -> bytes:
        """16UC1 compressedDepth: the ConfigHeader (int32 PNG = 0, two unused float32 params), then a PNG."""
        ok, buf = cv2.imencode(".png", depth_to_mm(depth_m), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise SourceError("png encoding failed")
        return self.compressed(struct.pack("<iff", 0, 0.0, 0.0) + buf.tobytes(), "16UC1; compressedDepth png",
                               stamp_ns, frame_id)

    def camera_info(self, intr: Intrinsics, stamp_ns: int, frame_id: str = FRAME_ID) -> bytes:
        K = intr.K
        P = np.zeros((3, 4))
        P[:, :3] = K
        d = list(intr.dist) or [0.0] * 5
        return self._ser(self.Info(header=self.header(stamp_ns, frame_id), height=intr.height, width=intr.width,
                                   distortion_model="plumb_bob" if len(d) <= 5 else "rational_polynomial",
                                   d=np.asarray(d, dtype=np.float64), k=K.reshape(-1).astype(np.float64),
                                   r=np.eye(3).reshape(-1), p=P.reshape(-1), binning_x=0, binning_y=0,
                                   roi=self._Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)))


class BagRecorder:
    """Context manager that appends Frames to a new ROS 2 bag directory (the Recorder interface)."""

    def __init__(self, out_dir: str | Path, intrinsics: Intrinsics, device: dict | None = None,
                 overwrite: bool = False, storage: str = "mcap", compressed: bool = False):
        Writer, StoragePlugin, ts = _lib()
        self.root = Path(out_dir)
        if self.root.exists() and (self.root.is_file() or any(self.root.iterdir())):
            if not overwrite:
                raise SourceError(f"{self.root}: output exists and is not empty (pass overwrite to replace it)")
            shutil.rmtree(self.root) if self.root.is_dir() else self.root.unlink()
        elif self.root.exists():
            self.root.rmdir()  # rosbags creates the bag directory itself
        plugins = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
        if storage not in plugins:
            raise SourceError(f"bag storage must be one of {sorted(plugins)}, got {storage!r}")
        self.intrinsics, self.compressed, self.storage = intrinsics, compressed, storage
        self.device = dict(device or {})
        self.msgs = Messages(ts)
        try:
            self._w = Writer(self.root, version=9, storage_plugin=plugins[storage])
            self._w.open()
        except Exception as e:  # rosbags' WriterError, or an OSError under it
            raise SourceError(f"{self.root}: cannot create the bag ({type(e).__name__}: {e})") from None
        self._w.set_custom_data("any6d.source", json.dumps(self.device, default=str))
        img_t, cmp_t = self.msgs.Image.__msgtype__, self.msgs.Compressed.__msgtype__
        if compressed:
            self._rgb = self._w.add_connection(RGB_TOPIC + "/compressed", cmp_t, typestore=ts)
            self._depth = self._w.add_connection(DEPTH_TOPIC + "/compressedDepth", cmp_t, typestore=ts)
        else:
            self._rgb = self._w.add_connection(RGB_TOPIC, img_t, typestore=ts)
            self._depth = self._w.add_connection(DEPTH_TOPIC, img_t, typestore=ts)
        self._info = self._w.add_connection(INFO_TOPIC, self.msgs.Info.__msgtype__, typestore=ts)
        self.frames_written = 0
        self._last_stamp: int | None = None
        self._closed = False

    def write(self, frame: Frame) -> None:
        check_next_frame(self.root, frame, self.intrinsics, self._last_stamp, self._closed)
        s = int(frame.stamp_ns)
        m = self.msgs
        if self.compressed:
            rgb, depth = m.jpeg(frame.rgb, s), m.compressed_depth(frame.depth, s)
        else:
            rgb, depth = m.image(frame.rgb, "rgb8", s), m.image(depth_to_mm(frame.depth), "16UC1", s)
        self._w.write(self._info, s, m.camera_info(frame.intrinsics, s))
        self._w.write(self._rgb, s, rgb)
        self._w.write(self._depth, s, depth)
        self._last_stamp = s
        self.frames_written += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._w.close()

    def __enter__(self) -> "BagRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def recorder_for(fmt: str = "native", storage: str = "mcap", compressed: bool = False):
    """The recorder factory (out_dir, intrinsics, device, overwrite=) of an output format: "native" or "bag"."""
    if fmt == "native":
        return Recorder
    if fmt != "bag":
        raise SourceError(f"recording format must be 'native' or 'bag', got {fmt!r}")

    def bag(out_dir, intrinsics, device=None, overwrite=False):
        return BagRecorder(out_dir, intrinsics, device, overwrite=overwrite, storage=storage, compressed=compressed)
    return bag
