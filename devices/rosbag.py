"""Replay ROS 2 bags (MCAP or sqlite3 storage) as RGB-D frames, without a ROS installation.

Spec: `rosbag:PATH[?rgb=TOPIC&depth=TOPIC&info=TOPIC&tol_ms=MS&assume_aligned=1]`, PATH being a bag
directory (with metadata.yaml) or one .mcap / .db3 file. Without topics, the colour, aligned-depth and
camera-info topics of the usual ROS 2 drivers are found under any namespace (see DRIVERS).

Messages: sensor_msgs/msg/Image (rgb8, bgr8, rgba8, bgra8, mono8; depth 16UC1/mono16 in mm, 32FC1 in m),
sensor_msgs/msg/CompressedImage (jpeg or png colour; `compressedDepth` png depth, after its 12-byte
header) and sensor_msgs/msg/CameraInfo (K, D, width, height; the latest one applies to each frame).

Colour and depth are paired by header stamp within `tol_ms` (default 10 ms); messages left without a
partner are counted in `unpaired_rgb` / `unpaired_depth`. Depth at another size than colour, or in
another frame_id, is not aligned to it: that is an error, never guessed. The bag is streamed message
by message (a few messages are held for pairing), so memory does not grow with its size. A message
that does not decode is counted in `bad_frames`, logged as BAG:TOPIC@STAMP and skipped. An MCAP file
left without its summary and footer by an interrupted recording is read front to back up to its last
complete chunk (McapScan), and the source reports itself `truncated`.
"""
from __future__ import annotations

import logging
import struct
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator
from urllib.parse import parse_qs

import cv2
import numpy as np

from devices.base import BadFrameError, SourceBase, SourceError
from devices.frame import Frame, FrameError, Intrinsics
from devices.replay import paced

log = logging.getLogger(__name__)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"

#: (driver, colour topic, aligned depth topic, colour camera-info topic), relative to the camera namespace.
#: The namespace is matched as any prefix (realsense2_camera 4.x: /camera/camera/, 3.x: /camera/; depthai-ros:
#: /oak/; Azure Kinect: the root). Compressed variants (`/compressed`, `/compressedDepth`) are found too.
DRIVERS = (
    ("realsense2_camera", "color/image_raw", "aligned_depth_to_color/image_raw", "color/camera_info"),
    ("depthai-ros", "rgb/image_raw", "stereo/image_raw", "rgb/camera_info"),
    ("Azure Kinect", "rgb/image_raw", "depth_to_rgb/image_raw", "rgb/camera_info"),
)
SPEC_KEYS = ("rgb", "depth", "info", "tol_ms", "assume_aligned")
MAX_PENDING = 64  # messages held per topic while waiting for a partner
_PNG = b"\x89PNG"


def _rosbags():
    try:
        from rosbags.rosbag2 import Reader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise SourceError("rosbag sources need the rosbags library: pip install 'rosbags>=0.10,<1'") from None
    return Reader, get_typestore(Stores.LATEST)


def is_bag(path: Path) -> bool:
    """A ROS 2 bag directory (with metadata.yaml, or an interrupted one with only its storage file) or file."""
    return _storage_file(path) is not None or (path.is_dir() and (path / "metadata.yaml").is_file())


def _storage_file(path: Path) -> Path | None:
    """The one .mcap / .db3 file of a bag (None for a multi-file bag, or no bag)."""
    if path.is_file():
        return path if path.suffix in (".mcap", ".db3") else None
    if path.is_dir():
        files = sorted(path.glob("*.mcap")) + sorted(path.glob("*.db3"))
        return files[0] if len(files) == 1 else None
    return None


@dataclass(frozen=True)
class BagTopics:
    rgb: str
    depth: str
    info: str
    driver: str = "explicit"


@dataclass
class _Msg:
    """One undecoded message: its header stamp and raw CDR bytes."""

    stamp_ns: int
    raw: bytes
    topic: str
    msgtype: str


def parse_spec(spec: str) -> tuple[Path, dict[str, str]]:
    path, _, query = spec.partition("?")
    opts = {k: v[-1] for k, v in parse_qs(query, keep_blank_values=True).items()}
    bad = sorted(set(opts) - set(SPEC_KEYS))
    if bad:
        raise SourceError(f"rosbag:{spec}: unknown option(s) {', '.join(bad)}; known: {', '.join(SPEC_KEYS)}")
    return Path(path), opts


def header_stamp_ns(raw: bytes | memoryview) -> int:
    """The header stamp of a CDR message that starts with std_msgs/Header (all three types here)."""
    endian = "<" if raw[1] & 1 else ">"
    sec, nsec = struct.unpack_from(endian + "iI", raw, 4)
    return sec * 1_000_000_000 + nsec


def detect_topics(topics: dict[str, str]) -> BagTopics:
    """Find one camera's colour, aligned-depth and info topics among {topic: msgtype}."""
    found = []
    for name, rgb_rel, depth_rel, info_rel in DRIVERS:
        for topic in topics:
            for rgb_suffix, depth_suffixes in ((rgb_rel, (depth_rel, depth_rel + "/compressedDepth")),
                                               (rgb_rel + "/compressed", (depth_rel + "/compressedDepth", depth_rel))):
                at = len(topic) - len(rgb_suffix)
                if not topic.endswith(rgb_suffix) or (at > 0 and topic[at - 1] != "/"):
                    continue
                ns = topic[: len(topic) - len(rgb_suffix)]
                depth = next((ns + d for d in depth_suffixes if ns + d in topics), None)
                if depth is not None:
                    found.append(BagTopics(topic, depth, ns + info_rel, name))
                break
    raw_first: dict[str, BagTopics] = {}
    for t in found:  # one candidate per camera namespace, raw images preferred over compressed
        key = t.info
        if key not in raw_first or (raw_first[key].rgb.endswith("/compressed") and not t.rgb.endswith("/compressed")):
            raw_first[key] = t
    cands = list(raw_first.values())
    if len(cands) == 1:
        return cands[0]
    images = sorted(t for t, ty in topics.items() if ty in (IMAGE, COMPRESSED))
    if not cands:
        raise SourceError("no colour + aligned-depth topic pair of a known driver (" +
                          "; ".join(f"{n}: <ns>/{r} + <ns>/{d}" for n, r, d, _ in DRIVERS) +
                          f"); image topics in the bag: {images or 'none'}; name them with ?rgb=…&depth=…&info=…")
    raise SourceError("several cameras in the bag (" + ", ".join(c.rgb for c in cands) +
                      "); choose one with ?rgb=…&depth=…&info=…")


class RosbagSource(SourceBase):
    """Streams paired colour + depth frames out of a ROS 2 bag."""

    name = "rosbag"

    def __init__(self, path: Path, topics: BagTopics | None = None, tol_ms: float = 10.0, assume_aligned: bool = False,
                 realtime: bool = False, loop: bool = False, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        super().__init__()
        Reader, self._ts = _rosbags()
        if not path.exists():
            raise SourceError(f"{path}: bag not found")
        if not is_bag(path):
            raise SourceError(f"{path}: not a ROS 2 bag (a directory with metadata.yaml, or a .mcap / .db3 file)")
        self.path = path
        storage_file = _storage_file(path)
        target = path
        if path.is_dir() and not (path / "metadata.yaml").is_file():
            # rosbag2 writes metadata.yaml when it closes the bag: this recording was not closed
            target, self.truncated = storage_file, True
            log.warning("%s: no metadata.yaml (the recording was not closed); reading %s", path, storage_file.name)
        try:
            self._reader = Reader(target)
            self._reader.open()
        except Exception as e:  # rosbags raises its own errors, and yaml / sqlite / mcap ones under them
            if storage_file is not None and storage_file.suffix == ".mcap" and \
                    ("end magic" in str(e) or "footer" in str(e).lower()):
                self._reader = McapScan(storage_file)  # an interrupted recording: read what is complete
                self.truncated = True
                if not any(c.msgcount for c in self._reader.connections):
                    raise SourceError(f"{path}: the recording was interrupted ({e}) before its first complete "
                                      "chunk: there is nothing to replay") from None
                log.warning("%s: the recording was interrupted (%s); replaying its %d complete messages", path,
                            e, sum(c.msgcount for c in self._reader.connections))
            else:
                hint = "; the sqlite3 file is damaged" if "malformed" in str(e) else ""
                raise SourceError(f"{path}: cannot open the bag ({type(e).__name__}: {e}){hint}") from None
        self._open = True
        self.realtime, self.loop = realtime, loop
        self._clock, self._sleep = clock, sleep
        self.tol_ns = int(round(tol_ms * 1e6))
        self.unpaired_rgb = self.unpaired_depth = 0
        self.out_of_order = 0
        self.bad_infos = 0
        try:
            self._setup(topics, assume_aligned)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------------------------ opening
    def _setup(self, topics: BagTopics | None, assume_aligned: bool) -> None:
        conns: dict[str, list] = {}
        for c in self._reader.connections:
            conns.setdefault(c.topic, []).append(c)
        types = {t: cs[0].msgtype for t, cs in conns.items() if sum(c.msgcount for c in cs) > 0}
        self.topics = topics or detect_topics(types)
        t = self.topics
        for role, topic, allowed in (("colour", t.rgb, (IMAGE, COMPRESSED)), ("depth", t.depth, (IMAGE, COMPRESSED)),
                                     ("camera info", t.info, (CAMERA_INFO,))):
            if topic not in conns:
                what = "no camera info" if role == "camera info" else f"no {role} topic"
                raise SourceError(f"{self.path}: {what}: the bag has no topic {topic} "
                                  f"(topics: {sorted(conns)}); name the right one with ?{_key(role)}=TOPIC")
            if topic not in types:
                raise SourceError(f"{self.path}: {'no camera info' if role == 'camera info' else 'no ' + role}: "
                                  f"topic {topic} has no messages")
            if types[topic] not in allowed:
                raise SourceError(f"{self.path}: {role} topic {topic} is {types[topic]}, "
                                  f"expected {' or '.join(allowed)}")
        self._types = {t.rgb: types[t.rgb], t.depth: types[t.depth], t.info: CAMERA_INFO}
        self._conns = [c for topic in (t.rgb, t.depth, t.info) for c in conns[topic]]
        self.length = sum(c.msgcount for c in conns[t.rgb])
        self.storage = "mcap" if any(p.suffix == ".mcap" for p in ([self.path] + list(self.path.glob("*.mcap")))) \
            else "sqlite3"
        # the first message of each topic: intrinsics, and the alignment check before any frame is made
        first = {t.info: self._first(t.info, conns[t.info], None)}
        self._intrinsics = self._decode_info(first[t.info])
        (first[t.rgb], rgb), (first[t.depth], depth) = (self._first(t.rgb, conns[t.rgb], "colour"),
                                                        self._first(t.depth, conns[t.depth], "depth"))
        if depth.shape != rgb.shape[:2]:
            raise SourceError(f"{self.path}: depth on {t.depth} is {depth.shape[1]}x{depth.shape[0]} but colour on "
                              f"{t.rgb} is {rgb.shape[1]}x{rgb.shape[0]}: the depth is not aligned to the colour "
                              "image (record the driver's aligned depth, e.g. realsense align_depth:=true); "
                              "this replay does not guess the alignment")
        fr_rgb, fr_depth = self._frame_id(first[t.rgb]), self._frame_id(first[t.depth])
        # realsense2_camera names its aligned depth's frame <ns>_aligned_depth_to_color_frame (TF: identity to colour)
        aligned_name = "aligned_depth_to_" in fr_depth
        if fr_rgb and fr_depth and fr_rgb != fr_depth and not aligned_name and not assume_aligned:
            raise SourceError(f"{self.path}: depth on {t.depth} is in frame {fr_depth!r} but colour on {t.rgb} is in "
                              f"{fr_rgb!r}: the depth is not aligned to the colour image (record the driver's aligned "
                              "depth, or add ?assume_aligned=1 if it is aligned and only its frame_id differs)")
        try:
            self._intrinsics.check_fits(rgb.shape[1], rgb.shape[0], f"camera info on {t.info}")
        except FrameError as e:
            raise SourceError(f"{self.path}: {e}") from None
        log.info("%s: %s storage, %s topics: colour %s, depth %s, info %s (%d colour messages)", self.path,
                 self.storage, t.driver, t.rgb, t.depth, t.info, self.length)

    def _first(self, topic: str, conns, role: str | None):
        """The first message of a topic; with a role, the first that decodes, and its image (a bad one is skipped)."""
        gen = self._reader.messages(connections=conns)
        err = None
        try:
            for k, (c, _, raw) in enumerate(gen):
                m = _Msg(header_stamp_ns(raw), raw, topic, c.msgtype)
                if role is None:
                    return m
                try:
                    return m, self._decode(m, role)
                except BadFrameError as e:
                    err = err or e
                    if k >= 50:
                        break
        except Exception as e:
            raise SourceError(f"{self.path}: cannot read {topic} ({type(e).__name__}: {e})") from None
        finally:
            gen.close()
        if err is not None:
            raise SourceError(f"{self.path}: no readable {role} image at the start of {topic} ({err})")
        raise SourceError(f"{self.path}: topic {topic} has no messages")

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def describe(self) -> dict:
        t = self.topics
        return {"kind": "rosbag", "path": str(self.path), "storage": self.storage, "driver": t.driver,
                "topics": {"rgb": t.rgb, "depth": t.depth, "info": t.info}, "frames": self.length,
                "unpaired_rgb": self.unpaired_rgb, "unpaired_depth": self.unpaired_depth}

    def close(self) -> None:
        super().close()
        if getattr(self, "_open", False):
            self._open = False
            try:
                self._reader.close()
            except Exception:  # closing a half-read broken bag must not hide the error that ended it
                pass

    # ------------------------------------------------------------------------------------ decoding
    def _where(self, m: _Msg) -> str:
        return f"{self.path}:{m.topic}@{m.stamp_ns}"

    def _deserialize(self, m: _Msg):
        try:
            return self._ts.deserialize_cdr(m.raw, m.msgtype)
        except Exception as e:
            raise BadFrameError(self._where(m), f"message does not deserialize ({type(e).__name__}: {e})") from None

    def _frame_id(self, m: _Msg) -> str:
        return self._deserialize(m).header.frame_id

    def _decode_info(self, m: _Msg) -> Intrinsics:
        msg = self._deserialize(m)
        try:
            dist = tuple(float(d) for d in msg.d)
            return Intrinsics.from_K(np.asarray(msg.k, dtype=np.float64), int(msg.width), int(msg.height),
                                     dist if any(dist) else ())  # all-zero D: no distortion
        except (FrameError, ValueError) as e:
            raise SourceError(f"{self._where(m)}: bad camera info ({e})") from None

    def _decode(self, m: _Msg, role: str) -> np.ndarray:
        msg = self._deserialize(m)
        try:
            if m.msgtype == IMAGE:
                return _raw_colour(msg) if role == "colour" else _raw_depth(msg)
            return _compressed_colour(msg) if role == "colour" else _compressed_depth(msg)
        except _Undecodable as e:
            raise BadFrameError(self._where(m), f"{role} {e}") from None

    def _frame(self, c: _Msg, d: _Msg, index: int) -> Frame:
        rgb = self._decode(c, "colour")
        depth = self._decode(d, "depth")
        if depth.shape != rgb.shape[:2]:
            raise BadFrameError(self._where(d), f"depth is {depth.shape[1]}x{depth.shape[0]} but its colour image is "
                                f"{rgb.shape[1]}x{rgb.shape[0]}")
        try:
            return Frame(rgb=rgb, depth=depth, intrinsics=self._intrinsics, stamp_ns=c.stamp_ns, index=index)
        except FrameError as e:
            raise SourceError(f"{self._where(c)}: {e}") from None

    # ------------------------------------------------------------------------------------ streaming
    def _messages(self) -> Iterator[_Msg]:
        n = 0
        gen = self._reader.messages(connections=self._conns)
        try:
            while True:
                try:
                    c, _, raw = next(gen)
                except StopIteration:
                    return
                except Exception as e:
                    raise SourceError(f"{self.path}: the bag is unreadable after {n} messages "
                                      f"({type(e).__name__}: {e}); truncated or corrupt?") from None
                n += 1
                try:
                    stamp = header_stamp_ns(raw)
                except (struct.error, IndexError):
                    self.skip_bad(BadFrameError(f"{self.path}:{c.topic}#{n}", "message too short for a header"))
                    continue
                yield _Msg(stamp, raw, c.topic, c.msgtype)
        finally:
            gen.close()

    def pairs(self) -> Iterator[tuple[_Msg, _Msg]]:
        """Colour and depth messages paired by header stamp (nearest within tol), in stamp order."""
        t = self.topics
        cq: deque[_Msg] = deque()
        dq: deque[_Msg] = deque()
        last = {t.rgb: -1, t.depth: -1}
        tol = self.tol_ns

        def match(final: bool):
            while cq and dq:
                c, d = cq[0], dq[0]
                if d.stamp_ns < c.stamp_ns - tol:
                    dq.popleft()
                    self.unpaired_depth += 1
                elif c.stamp_ns < d.stamp_ns - tol:
                    cq.popleft()
                    self.unpaired_rgb += 1
                else:
                    gap = abs(c.stamp_ns - d.stamp_ns)
                    if len(dq) > 1 and abs(dq[1].stamp_ns - c.stamp_ns) < gap:
                        dq.popleft()
                        self.unpaired_depth += 1
                    elif len(cq) > 1 and abs(cq[1].stamp_ns - d.stamp_ns) < gap:
                        cq.popleft()
                        self.unpaired_rgb += 1
                    elif gap and not final and (len(dq) < 2 or len(cq) < 2):
                        return  # a closer partner may still come
                    else:
                        yield cq.popleft(), dq.popleft()

        for m in self._messages():
            if self._closed:
                return
            if m.topic == t.info:
                self._use_info(m)
                continue
            if m.stamp_ns <= last[m.topic]:
                self.out_of_order += 1
                if m.topic == t.rgb:
                    self.unpaired_rgb += 1
                else:
                    self.unpaired_depth += 1
                continue
            last[m.topic] = m.stamp_ns
            q = cq if m.topic == t.rgb else dq
            q.append(m)
            if len(q) > MAX_PENDING:  # the other topic has stopped: these will never pair
                q.popleft()
                if q is cq:
                    self.unpaired_rgb += 1
                else:
                    self.unpaired_depth += 1
            yield from match(False)
        yield from match(True)
        self.unpaired_rgb += len(cq)
        self.unpaired_depth += len(dq)

    def _use_info(self, m: _Msg) -> None:
        """The latest camera info applies to the frames after it; a bad one is logged and ignored."""
        try:
            self._intrinsics = self._decode_info(m)
        except SourceError as e:
            self.bad_infos += 1
            if self.bad_infos == 1:
                log.warning("ignoring a bad camera info message (keeping the previous intrinsics): %s", e)

    def __iter__(self) -> Iterator[Frame]:
        while True:
            index = 0
            pairs: Iterator = self.pairs()
            if self.realtime:
                pairs = paced(pairs, lambda p: p[0].stamp_ns, self._clock, self._sleep, self._on_drop,
                              lambda: self._closed)
            for c, d in pairs:  # index: the pair's place in the bag, so a skipped frame leaves a gap as in a replay
                index += 1
                try:
                    frame = self._frame(c, d, index - 1)
                except BadFrameError as e:
                    self.skip_bad(e)
                    continue
                yield frame
            if self.unpaired_rgb or self.unpaired_depth:
                log.warning("%s: %d colour and %d depth messages had no partner within %.1f ms", self.path,
                            self.unpaired_rgb, self.unpaired_depth, self.tol_ns / 1e6)
            if not self.loop or self._closed:
                return

    def _on_drop(self, _pair) -> None:
        self.dropped += 1


def _key(role: str) -> str:
    return {"colour": "rgb", "depth": "depth", "camera info": "info"}[role]


# ---------------------------------------------------------------------------------------- decoders
class _Undecodable(ValueError):
    pass


_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}


def _pixels(msg: Any, channels: int, dtype) -> np.ndarray:
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    item = np.dtype(dtype).itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if h <= 0 or w <= 0 or step < w * channels * item or data.size < h * step:
        raise _Undecodable(f"image of {w}x{h} (step {step}) has {data.size} bytes of data")
    rows = data[: h * step].reshape(h, step)[:, : w * channels * item]
    big = bool(msg.is_bigendian) and item > 1
    return np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(">" if big else "<")).reshape(h, w, channels)


def _raw_colour(msg: Any) -> np.ndarray:
    enc = msg.encoding.lower()
    if enc not in _CHANNELS:
        raise _Undecodable(f"encoding {msg.encoding!r} is not supported (rgb8, bgr8, rgba8, bgra8, mono8)")
    px = _pixels(msg, _CHANNELS[enc], np.uint8)
    if enc in ("rgb8", "8uc3"):
        return px if enc == "rgb8" else np.ascontiguousarray(px[..., ::-1])
    code = {"bgr8": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_RGBA2RGB, "bgra8": cv2.COLOR_BGRA2RGB,
            "mono8": cv2.COLOR_GRAY2RGB, "8uc1": cv2.COLOR_GRAY2RGB}[enc]
    return cv2.cvtColor(px, code)


def _raw_depth(msg: Any) -> np.ndarray:
    enc = msg.encoding.lower()
    if enc in ("16uc1", "mono16"):
        return _pixels(msg, 1, np.uint16)[..., 0].astype(np.float32) * np.float32(1e-3)
    if enc == "32fc1":
        return _clean_metres(_pixels(msg, 1, np.float32)[..., 0])
    raise _Undecodable(f"encoding {msg.encoding!r} is not a depth encoding (16UC1 mm, 32FC1 m)")


def _clean_metres(d: np.ndarray) -> np.ndarray:
    d = d.astype(np.float32, copy=True)
    d[~(d > 0) | ~np.isfinite(d)] = 0.0  # NaN, inf and non-positive mean no depth
    return d


def _compressed_colour(msg: Any) -> np.ndarray:
    fmt = msg.format.lower()
    if "compresseddepth" in fmt:
        raise _Undecodable(f"topic carries compressed depth ({msg.format!r}), not colour")
    img = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise _Undecodable(f"{msg.format or 'compressed'} image does not decode (corrupt or cut short)")
    if img.dtype != np.uint8:
        img = (img / 257).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    # image_transport encodes with OpenCV, so the bytes are BGR whatever the source encoding was
    return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)


def _compressed_depth(msg: Any) -> np.ndarray:
    """compressed_depth_image_transport: a 12-byte ConfigHeader (int32 format, float32 quantA, quantB), then PNG."""
    fmt = msg.format.lower()
    data = np.asarray(msg.data, dtype=np.uint8)
    if "compresseddepth" not in fmt:  # a plain png (e.g. image_transport "compressed" on a 16-bit image)
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        if img is None or img.ndim != 2:
            raise _Undecodable(f"{msg.format!r} depth does not decode to a single-channel image")
        return img.astype(np.float32) * (1e-3 if img.dtype == np.uint16 else 1.0)
    if "rvl" in fmt:
        raise _Undecodable(f"format {msg.format!r}: RVL compressed depth is not supported (use png)")
    buf = data.tobytes()
    off = 12 if buf[12:16] == _PNG else 0 if buf[:4] == _PNG else None
    if off is None:
        raise _Undecodable(f"{msg.format!r}: no PNG after the 12-byte compressedDepth header")
    img = cv2.imdecode(data[off:], cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2 or img.dtype != np.uint16:
        raise _Undecodable(f"{msg.format!r} depth PNG does not decode (corrupt or cut short)")
    if fmt.startswith("32fc1"):
        if off != 12:
            raise _Undecodable("32FC1 compressedDepth needs its header's quantisation parameters")
        _, qa, qb = struct.unpack_from("<iff", buf, 0)
        inv = img.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            d = np.where(img > 0, qa / (inv - qb), 0.0)
        return _clean_metres(d)
    return img.astype(np.float32) * np.float32(1e-3)


@dataclass
class ScanConnection:
    id: int
    topic: str
    msgtype: str
    msgcount: int = 0


class McapScan:
    """Reads an MCAP file front to back, without its summary or footer, up to its last complete record.

    Used for recordings that were interrupted (killed, power lost) before the writer closed them. It
    offers the part of the rosbags Reader interface RosbagSource uses: connections, messages(), close().
    """

    MAGIC = b"\x89MCAP0\r\n"

    def __init__(self, path: Path):
        self.path = path
        with path.open("rb") as f:
            if f.read(8) != self.MAGIC:
                raise SourceError(f"{path}: not an MCAP file (bad magic)")
        self._schemas: dict[int, str] = {}
        conns: dict[int, ScanConnection] = {}
        for op, body in self._records():
            if op == 0x03:
                sid, name = struct.unpack_from("<H", body)[0], _mcap_str(body, 2)[0]
                self._schemas[sid] = name
            elif op == 0x04:
                cid, sid = struct.unpack_from("<HH", body)
                topic, _ = _mcap_str(body, 4)
                conns[cid] = ScanConnection(cid, topic, self._schemas.get(sid, ""))
            elif op == 0x05:
                cid = struct.unpack_from("<H", body)[0]
                if cid in conns:
                    conns[cid].msgcount += 1
        self.connections = list(conns.values())

    def _records(self) -> Iterator[tuple[int, bytes]]:
        """(opcode, body) of every complete record, with the records inside chunks in place of the chunks."""
        with self.path.open("rb") as f:
            f.seek(8)
            while True:
                head = f.read(9)
                if len(head) < 9:
                    return
                op, n = struct.unpack("<BQ", head)
                body = f.read(n)
                if len(body) < n or op in (0x0F, 0x02):  # cut short; or data end / footer
                    return
                if op != 0x06:
                    yield op, body
                    continue
                try:
                    inner = _mcap_chunk(body)
                except Exception as e:
                    log.warning("%s: stopping at an unreadable chunk (%s)", self.path, e)
                    return
                k = 0
                while k + 9 <= len(inner):
                    iop, m = struct.unpack_from("<BQ", inner, k)
                    yield iop, inner[k + 9:k + 9 + m]
                    k += 9 + m

    def messages(self, connections=()) -> Iterator[tuple[ScanConnection, int, bytes]]:
        want = {c.id: c for c in (connections or self.connections)}
        for op, body in self._records():
            if op == 0x05:
                cid, _, log_time, _ = struct.unpack_from("<HIQQ", body)
                if cid in want:
                    yield want[cid], log_time, body[22:]

    def close(self) -> None:
        pass


def _mcap_str(buf: bytes, off: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, off)
    return buf[off + 4:off + 4 + n].decode(), off + 4 + n


def _mcap_chunk(body: bytes) -> bytes:
    _, _, size, crc = struct.unpack_from("<QQQI", body)
    compression, off = _mcap_str(body, 28)
    (n,) = struct.unpack_from("<Q", body, off)
    data = body[off + 8:off + 8 + n]
    if len(data) < n:
        raise ValueError("chunk cut short")
    from rosbags.rosbag2.storage_mcap import decompress  # none, lz4 or zstd, with the CRC check
    return decompress(data, compression, size, crc)


def open_rosbag(spec: str, realtime: bool = False, loop: bool = False, **options) -> RosbagSource:
    """Open `PATH[?rgb=…&depth=…&info=…&tol_ms=…&assume_aligned=1]` as a RosbagSource."""
    path, opts = parse_spec(spec)
    named = {k: opts[k] for k in ("rgb", "depth", "info") if opts.get(k)}
    topics = None
    if named:
        Reader, _ = _rosbags()
        if len(named) < 3:  # fill in the rest from the drivers' layout next to the named ones
            if not path.exists():
                raise SourceError(f"{path}: bag not found")
            with _opened(Reader, path) as r:
                types = {c.topic: c.msgtype for c in r.connections}
            auto = _try_detect(types)
            missing = [k for k in ("rgb", "depth", "info") if k not in named]
            if auto is None:
                raise SourceError(f"{path}: name {', '.join(missing)} too (no known driver layout to complete "
                                  f"{', '.join(named)} from)")
            named = {**{k: getattr(auto, k) for k in missing}, **named}
        topics = BagTopics(named["rgb"], named["depth"], named["info"])
    try:
        tol = float(opts.get("tol_ms", 10.0))
    except ValueError:
        raise SourceError(f"rosbag:{spec}: tol_ms must be a number, got {opts['tol_ms']!r}") from None
    aligned = opts.get("assume_aligned", "0").lower() in ("1", "true", "yes")
    return RosbagSource(path, topics, tol_ms=tol, assume_aligned=aligned, realtime=realtime, loop=loop, **options)


def _try_detect(types: dict[str, str]) -> BagTopics | None:
    try:
        return detect_topics(types)
    except SourceError:
        return None


class _opened:
    def __init__(self, Reader, path: Path):
        try:
            self.r = Reader(path)
            self.r.open()
        except Exception as e:
            raise SourceError(f"{path}: cannot open the bag ({type(e).__name__}: {e})") from None

    def __enter__(self):
        return self.r

    def __exit__(self, *exc):
        self.r.close()
