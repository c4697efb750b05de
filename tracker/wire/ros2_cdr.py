"""ROS 2 interop without ROS: `geometry_msgs/msg/PoseStamped` in CDR, and the rmw_zenoh wire details
(data key, 33-byte attachment, graph liveliness tokens, GID), so a node using rmw_zenoh_cpp can
subscribe to our poses with no bridge. Follows ros2/rmw_zenoh docs/design.md.

CDR here is plain little-endian XCDR1 as ROS 2 uses it: a 4-byte encapsulation header
(00 01 00 00) and then fields aligned to their size, counted from the end of that header.
"""
from __future__ import annotations

import hashlib
import re
import struct
from dataclasses import dataclass

POSE_STAMPED_TYPE = "geometry_msgs/msg/PoseStamped"
# DDS-mangled type name and REP-2016 type hash (rosidl, ROS 2 Jazzy and later).
POSE_STAMPED_DDS_TYPE = "geometry_msgs::msg::dds_::PoseStamped_"
POSE_STAMPED_HASH = "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"

_CDR_LE_HEADER = b"\x00\x01\x00\x00"
GID_SIZE = 16
ATTACHMENT_SIZE = 8 + 8 + 1 + GID_SIZE

# rmw QoS enum values, as rmw/types.h numbers them; rmw_zenoh writes only values that differ from
# its defaults (RELIABLE, VOLATILE, KEEP_LAST, depth 42, infinite durations).
QOS_RELIABILITY_BEST_EFFORT = 2


def _pad(buf: bytearray, align: int) -> None:
    # Alignment is relative to the first byte after the encapsulation header.
    rem = (len(buf) - len(_CDR_LE_HEADER)) % align
    if rem:
        buf.extend(b"\x00" * (align - rem))


def encode_pose_stamped(stamp_ns: int, frame_id: str, position, orientation_xyzw) -> bytes:
    """CDR (little endian) bytes of a PoseStamped; `stamp_ns` becomes header.stamp sec/nanosec."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    if not -(2 ** 31) <= sec < 2 ** 31:
        raise ValueError(f"stamp_ns {stamp_ns} does not fit builtin_interfaces/Time (int32 seconds)")
    name = frame_id.encode("utf-8") + b"\x00"
    buf = bytearray(_CDR_LE_HEADER)
    buf += struct.pack("<iII", sec, nanosec, len(name))
    buf += name
    _pad(buf, 8)
    buf += struct.pack("<7d", *(float(v) for v in position), *(float(v) for v in orientation_xyzw))
    return bytes(buf)


@dataclass(frozen=True)
class PoseStampedMsg:
    stamp_ns: int
    frame_id: str
    position: tuple[float, float, float]
    orientation_xyzw: tuple[float, float, float, float]


def decode_pose_stamped(data: bytes) -> PoseStampedMsg:
    """Inverse of encode_pose_stamped (little-endian CDR only)."""
    data = bytes(data)
    if data[:4] != _CDR_LE_HEADER:
        raise ValueError(f"not little-endian CDR (header {data[:4].hex()})")
    sec, nanosec, n = struct.unpack_from("<iII", data, 4)
    off = 16
    frame_id = data[off:off + n - 1].decode("utf-8")
    off += n
    off += (-(off - 4)) % 8
    vals = struct.unpack_from("<7d", data, off)
    return PoseStampedMsg(sec * 1_000_000_000 + nanosec, frame_id, tuple(vals[:3]), tuple(vals[3:]))


# --- rmw_zenoh ----------------------------------------------------------------------------------

def pack_attachment(seq: int, stamp_ns: int, gid: bytes) -> bytes:
    """The rmw_zenoh attachment: int64 LE sequence number, int64 LE source timestamp (ns since the
    UNIX epoch), then the GID as a length-prefixed byte sequence (1 byte, always 16)."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"GID must be {GID_SIZE} bytes, got {len(gid)}")
    return struct.pack("<qqB", seq, stamp_ns, GID_SIZE) + bytes(gid)


def unpack_attachment(data: bytes) -> tuple[int, int, bytes]:
    data = bytes(data)
    if len(data) != ATTACHMENT_SIZE or data[16] != GID_SIZE:
        raise ValueError(f"not an rmw_zenoh attachment ({len(data)} bytes)")
    seq, stamp = struct.unpack_from("<qq", data, 0)
    return seq, stamp, data[17:]


_ROS_NAME_BAD = re.compile(r"[^A-Za-z0-9_/]")


def ros_name(text: str) -> str:
    """Make `text` a legal ROS 2 name (letters, digits, '_', '/'; no leading digit per token)."""
    out = _ROS_NAME_BAD.sub("_", text)
    out = re.sub(r"/+", "/", out)
    out = "/".join(("_" + t if t[:1].isdigit() else t) for t in out.split("/"))
    return out


def fully_qualified(topic: str, namespace: str = "/") -> str:
    """ROS 2 fully qualified topic name: absolute topics stay, relative ones join the namespace."""
    topic = ros_name(topic)
    if not topic.startswith("/"):
        ns = ros_name(namespace).rstrip("/")
        topic = f"{ns}/{topic}"
    return topic.rstrip("/") or "/"


def mangle(name: str) -> str:
    """rmw_zenoh's liveliness mangling: every '/' becomes '%' (so an empty namespace is '%')."""
    return name.replace("/", "%")


def topic_key(domain_id: int, fq_topic: str, dds_type: str = POSE_STAMPED_DDS_TYPE,
              type_hash: str = POSE_STAMPED_HASH) -> str:
    """Data key expression: `<domain>/<topic without outer slashes>/<dds type>/<type hash>`."""
    return f"{domain_id}/{fq_topic.strip('/')}/{dds_type}/{type_hash}"


def qos_keyexpr(reliability: int | None = QOS_RELIABILITY_BEST_EFFORT, depth: int | None = 5) -> str:
    """Compact QoS chunk of a liveliness token. Fields left at rmw_zenoh's default are empty:
    `<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<s>,<ns>`."""
    rel = "" if reliability in (None, 1) else str(reliability)
    dep = "" if depth in (None, 42) else str(depth)
    return f"{rel}::,{dep}:,:,:,,"


def node_token(domain_id: int, zid: str, node_id: int, namespace: str, node_name: str,
               enclave: str = "/") -> str:
    """`@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node>` (mangled)."""
    return (f"@ros2_lv/{domain_id}/{zid}/{node_id}/{node_id}/NN/{mangle(enclave)}/{mangle(namespace)}/"
            f"{mangle(node_name)}")


def publisher_token(domain_id: int, zid: str, node_id: int, entity_id: int, namespace: str,
                    node_name: str, fq_topic: str, qos: str, enclave: str = "/",
                    dds_type: str = POSE_STAMPED_DDS_TYPE, type_hash: str = POSE_STAMPED_HASH) -> str:
    """`@ros2_lv/<domain>/<zid>/<nid>/<eid>/MP/<enclave>/<ns>/<node>/<topic>/<type>/<hash>/<qos>`."""
    return (f"@ros2_lv/{domain_id}/{zid}/{node_id}/{entity_id}/MP/{mangle(enclave)}/{mangle(namespace)}/"
            f"{mangle(node_name)}/{mangle(fq_topic)}/{dds_type}/{type_hash}/{qos}")


def gid_for(token_key: str) -> bytes:
    """A 16-byte publisher GID derived from its liveliness key. rmw_zenoh uses XXH3-128 of the same
    string; any stable, unique 16 bytes serve subscribers, and blake2b needs no extra dependency."""
    return hashlib.blake2b(token_key.encode("utf-8"), digest_size=GID_SIZE).digest()
