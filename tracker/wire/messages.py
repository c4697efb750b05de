"""The Zenoh wire format: key expressions under a tracker's prefix and the JSON documents sent on them
(pose message, status, event); the encoder the sink uses and the validating decoder clients use.

The pose message was called `any6d.pose/1` before the pose log got a name of its own; `decode_pose`
still accepts that name.
"""
from __future__ import annotations

import json
import math
import re
import socket
import time
from dataclasses import dataclass

import zenoh

from devices.rotation import mat_to_quat_xyzw
from tracker.core.types import PoseEstimate

POSE_SCHEMA = "any6d.pose_msg/1"
LEGACY_POSE_SCHEMA = "any6d.pose/1"  # the name up to 0.x; readers still accept it
STATUS_SCHEMA = "any6d.status/1"
EVENT_SCHEMA = "any6d.event/1"
POSE_ENCODING = zenoh.Encoding.APPLICATION_JSON.with_schema(POSE_SCHEMA)
STATUS_ENCODING = zenoh.Encoding.APPLICATION_JSON.with_schema(STATUS_SCHEMA)
EVENT_ENCODING = zenoh.Encoding.APPLICATION_JSON.with_schema(EVENT_SCHEMA)


class SchemaError(ValueError):
    """A payload that is not a valid pose message (or status/event) document."""


# --- keys ----------------------------------------------------------------------------------------

_CHUNK_BAD = re.compile(r"[/*$?#\s]")


def key_chunk(name: str) -> str:
    """`name` as one key-expression chunk (no '/', wildcards or blanks)."""
    chunk = _CHUNK_BAD.sub("_", str(name))
    if not chunk:
        raise ValueError("empty name cannot be a key chunk")
    return chunk


def default_tracker_id() -> str:
    """This machine's short hostname as a key chunk, so trackers on different robots never collide."""
    return key_chunk(socket.gethostname().split(".")[0] or "tracker")


def default_prefix(tracker_id: str) -> str:
    return f"any6d/{key_chunk(tracker_id)}"


def pose_key(prefix: str, object_name: str) -> str:
    return f"{prefix}/{key_chunk(object_name)}/pose"


def status_key(prefix: str) -> str:
    return f"{prefix}/status"


def events_key(prefix: str) -> str:
    return f"{prefix}/events"


def alive_key(prefix: str) -> str:
    return f"{prefix}/alive"


def watch_key(prefix_expr: str, suffix: str) -> str:
    """Key expression for `suffix` under a prefix that may hold wildcards (`any6d/*`, `**`)."""
    return str(zenoh.KeyExpr.autocanonize(f"{prefix_expr.strip('/')}/{suffix}"))


def prefix_of(key: str, suffix_chunks: int) -> str:
    """The tracker prefix of a received key, dropping its last `suffix_chunks` chunks."""
    return "/".join(str(key).split("/")[:-suffix_chunks])


# --- the pose message ----------------------------------------------------------------------------

def _finite_list(values, n: int, what: str) -> list[float]:
    out = [float(v) for v in values]
    if len(out) != n or not all(math.isfinite(v) for v in out):
        raise SchemaError(f"{what} must be {n} finite numbers, got {values!r}")
    return out


def pose_document(est: PoseEstimate, seq: int, tracker_id: str, sent_ns: int | None = None) -> dict:
    """The pose message of one estimate."""
    T = est.T_cam_obj.tolist()
    return {
        "schema": POSE_SCHEMA,
        "tracker": tracker_id,
        "object": est.object_name,
        "seq": int(seq),
        "stamp_ns": int(est.stamp_ns),
        "frame_index": int(est.frame_index),
        "frame_id": est.frame_id,
        "position": [T[0][3], T[1][3], T[2][3]],
        "orientation": mat_to_quat_xyzw(T),
        "size": [float(v) for v in est.size_m],
        "confidence": float(est.confidence),
        "state": getattr(est.state, "value", str(est.state)),
        "latency_ms": float(est.latency_ms),
        "sent_ns": int(time.time_ns() if sent_ns is None else sent_ns),
    }


def encode_pose(est: PoseEstimate, seq: int, tracker_id: str, sent_ns: int | None = None) -> bytes:
    return json.dumps(pose_document(est, seq, tracker_id, sent_ns), separators=(",", ":")).encode()


@dataclass(frozen=True)
class PoseMessage:
    """A received pose message. `position` in metres, `orientation` quaternion xyzw,
    `T_cam_obj` the 4x4 object->camera transform; `sent_ns`/`received_ns` are wall-clock ns."""

    tracker: str
    object: str
    seq: int
    stamp_ns: int
    frame_index: int
    frame_id: str
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]
    size: tuple[float, float, float]
    confidence: float
    state: str
    latency_ms: float
    sent_ns: int
    key: str = ""
    received_ns: int = 0

    @property
    def T_cam_obj(self):
        import numpy as np
        from tracker.core.geometry import quat_xyzw_to_mat
        T = np.eye(4)
        T[:3, :3] = quat_xyzw_to_mat(np.asarray(self.orientation))
        T[:3, 3] = self.position
        return T

    @property
    def transport_ms(self) -> float:
        """Publish-to-receive time (meaningful on one machine or with synchronised clocks)."""
        return (self.received_ns - self.sent_ns) / 1e6 if self.received_ns and self.sent_ns else float("nan")


_REQUIRED = ("object", "stamp_ns", "frame_index", "frame_id", "position", "orientation", "size",
             "confidence", "state", "latency_ms")


def decode_pose(payload: bytes | str, key: str = "", received_ns: int | None = None) -> PoseMessage:
    """Parse and validate a pose message (either schema name); raises SchemaError naming what is wrong."""
    try:
        doc = json.loads(payload)
    except (ValueError, TypeError) as e:
        raise SchemaError(f"pose payload on {key or '?'} is not JSON: {e}") from None
    if not isinstance(doc, dict) or doc.get("schema") not in (POSE_SCHEMA, LEGACY_POSE_SCHEMA):
        got = doc.get("schema") if isinstance(doc, dict) else type(doc).__name__
        raise SchemaError(f"payload on {key or '?'} is not {POSE_SCHEMA} (schema {got!r})")
    missing = [k for k in _REQUIRED if k not in doc]
    if missing:
        raise SchemaError(f"{POSE_SCHEMA} on {key or '?'} lacks {', '.join(missing)}")
    try:
        return PoseMessage(
            tracker=str(doc.get("tracker", "")), object=str(doc["object"]), seq=int(doc.get("seq", -1)),
            stamp_ns=int(doc["stamp_ns"]), frame_index=int(doc["frame_index"]), frame_id=str(doc["frame_id"]),
            position=tuple(_finite_list(doc["position"], 3, "position")),
            orientation=tuple(_finite_list(doc["orientation"], 4, "orientation")),
            size=tuple(_finite_list(doc["size"], 3, "size")), confidence=float(doc["confidence"]),
            state=str(doc["state"]), latency_ms=float(doc["latency_ms"]), sent_ns=int(doc.get("sent_ns", 0)),
            key=str(key), received_ns=int(time.time_ns() if received_ns is None else received_ns))
    except SchemaError:
        raise
    except (TypeError, ValueError) as e:
        raise SchemaError(f"{POSE_SCHEMA} on {key or '?'}: bad field value: {e}") from None
