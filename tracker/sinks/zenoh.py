"""Zenoh output: publishes PoseEstimates (JSON `any6d.pose_msg/1`, tracker/wire/messages.py), answers
status queries, announces the tracker with a liveliness token and, optionally, speaks ROS 2 (rmw_zenoh) PoseStamped.

Keys, under a prefix (default `any6d/<tracker_id>`):
  <prefix>/<object>/pose   pose samples: express, CongestionControl.DROP (a slow reader never stalls us)
  <prefix>/events          lifecycle and state changes: reliable, BLOCK (sent by a background thread)
  <prefix>/status          queryable (latest status) and a ~1 Hz reliable status sample
  <prefix>/alive           liveliness token: appears when the sink opens, vanishes when it closes/dies

The tracker thread only ever does DROP puts; everything that may block (BLOCK puts) runs on the
sink's own worker thread behind a bounded queue, so `write()` returns in microseconds whatever the
network does.
"""
from __future__ import annotations

import json
import logging
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import zenoh

from tracker.sinks.writer import BackgroundWriter
from tracker.core.types import PoseEstimate
from tracker.wire import ros2_cdr
from tracker.wire.messages import (EVENT_ENCODING, EVENT_SCHEMA, POSE_ENCODING, STATUS_ENCODING, STATUS_SCHEMA,
                                   alive_key, default_prefix, default_tracker_id, encode_pose, events_key,
                                   pose_key, status_key)
from tracker.wire.zenoh_config import ZenohSettings, close_session, open_session, undeclare

log = logging.getLogger(__name__)

# --- configuration -------------------------------------------------------------------------------

def _env_domain() -> int:
    try:
        return int(os.environ.get("ROS_DOMAIN_ID", "0"))
    except ValueError:
        return 0


@dataclass(frozen=True)
class Ros2Config:
    """ROS 2 interop over rmw_zenoh: one geometry_msgs/msg/PoseStamped topic per object.
    `topic` may use {tracker} and {object}; a relative topic joins `namespace`."""

    domain_id: int = field(default_factory=_env_domain)
    topic: str = "any6d/{tracker}/{object}/pose"
    namespace: str = "/"
    node_name: str = "any6d_tracker"
    depth: int = 5


@dataclass(frozen=True)
class ZenohSinkConfig:
    tracker_id: str = field(default_factory=default_tracker_id)
    prefix: str | None = None            # default any6d/<tracker_id>
    objects: tuple[str, ...] = ()        # declare these publishers up front (else on first pose)
    status_period_s: float = 1.0         # reliable status sample at most this often (0 = never)
    event_queue: int = 256               # bounded backlog of reliable samples for the worker
    ros2: Ros2Config | None = None       # None: no ROS 2 output

    @property
    def effective_prefix(self) -> str:
        p = (self.prefix or default_prefix(self.tracker_id)).strip("/")
        if not p or any(c in p for c in "*$?#"):
            raise ValueError(f"zenoh sink: prefix {p!r} must be a non-empty key expression without wildcards")
        try:
            zenoh.KeyExpr(p)
        except Exception as e:
            raise ValueError(f"zenoh sink: prefix {p!r} is not a valid key expression: {e}") from None
        return p


# --- ROS 2 ---------------------------------------------------------------------------------------

class _RosTopic:
    __slots__ = ("key", "publisher", "token", "token_key", "gid", "seq")

    def __init__(self, key, publisher, token, token_key, gid):
        self.key, self.publisher, self.token, self.token_key = key, publisher, token, token_key
        self.gid, self.seq = gid, 0


class _Ros2Output:
    """PoseStamped publishers on rmw_zenoh keys, plus the node and publisher graph tokens."""

    def __init__(self, session: zenoh.Session, cfg: Ros2Config, tracker_id: str):
        self.session, self.cfg, self.tracker_id = session, cfg, tracker_id
        self.zid = str(session.zid())
        self.namespace = "/" + ros2_cdr.ros_name(cfg.namespace).strip("/")
        self.node_name = ros2_cdr.ros_name(cfg.node_name).strip("/").replace("/", "_") or "any6d_tracker"
        self.node_key = ros2_cdr.node_token(cfg.domain_id, self.zid, 0, self.namespace, self.node_name)
        self.node_token = session.liveliness().declare_token(self.node_key)
        self.qos = ros2_cdr.qos_keyexpr(ros2_cdr.QOS_RELIABILITY_BEST_EFFORT, cfg.depth)
        self.topics: dict[str, _RosTopic] = {}
        self._next_eid = 1

    def topic_name(self, object_name: str) -> str:
        t = self.cfg.topic.format(tracker=ros2_cdr.ros_name(self.tracker_id),
                                  object=ros2_cdr.ros_name(object_name))
        return ros2_cdr.fully_qualified(t, self.namespace)

    def declare(self, object_name: str) -> _RosTopic:
        fq = self.topic_name(object_name)
        key = ros2_cdr.topic_key(self.cfg.domain_id, fq)
        pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                             express=True)
        tok_key = ros2_cdr.publisher_token(self.cfg.domain_id, self.zid, 0, self._next_eid, self.namespace,
                                           self.node_name, fq, self.qos)
        self._next_eid += 1
        tok = self.session.liveliness().declare_token(tok_key)
        t = _RosTopic(key, pub, tok, tok_key, ros2_cdr.gid_for(tok_key))
        self.topics[object_name] = t
        return t

    def write(self, est: PoseEstimate) -> None:
        t = self.topics.get(est.object_name) or self.declare(est.object_name)
        t.seq += 1
        payload = ros2_cdr.encode_pose_stamped(est.stamp_ns, est.frame_id, est.position, est.quaternion_xyzw)
        t.publisher.put(payload, attachment=ros2_cdr.pack_attachment(t.seq, time.time_ns(), t.gid))

    def close(self) -> None:
        undeclare(*(obj for t in self.topics.values() for obj in (t.token, t.publisher)), self.node_token)
        self.topics.clear()


# --- the sink ------------------------------------------------------------------------------------

class ZenohSink:
    """Sink publishing poses, status and liveliness over Zenoh (see the module docstring).

    Either pass `session` (shared, not closed by the sink) or `settings` (the sink opens and owns a
    session; default: loopback peer). `write()` never raises and never blocks on the network.
    """

    def __init__(self, config: ZenohSinkConfig | None = None, settings: ZenohSettings | None = None,
                 session: zenoh.Session | None = None):
        self.config = config or ZenohSinkConfig()
        self.prefix = self.config.effective_prefix
        self.tracker_id = self.config.tracker_id
        self._own_session = session is None
        self.session = session if session is not None else open_session(settings)
        self._lock = threading.Lock()
        self._closed = False
        self._t0 = time.monotonic()
        # Every status document carries these keys; the pipeline's update_status() fills them in.
        self._status: dict[str, Any] = {"state": "STARTING", "fps": None, "drops": None, "latency_ms": None,
                                        "device": None, "model": None}
        self._objects: dict[str, dict[str, Any]] = {}
        self._pubs: dict[str, Any] = {}
        self._seq: dict[str, int] = {}
        self.published = 0
        self.publish_errors = 0
        self.write_ms_max = 0.0
        self._last_error_log = 0.0
        try:
            s = self.session
            self._events_pub = s.declare_publisher(events_key(self.prefix), encoding=EVENT_ENCODING,
                                                   congestion_control=zenoh.CongestionControl.BLOCK)
            self._status_pub = s.declare_publisher(status_key(self.prefix), encoding=STATUS_ENCODING,
                                                   congestion_control=zenoh.CongestionControl.BLOCK)
            self._queryable = s.declare_queryable(status_key(self.prefix), self._on_query, complete=True)
            self._ros2 = _Ros2Output(s, self.config.ros2, self.tracker_id) if self.config.ros2 else None
            for name in self.config.objects:
                self._declare(name)
                self._objects[name] = {"state": None}  # the status lists every object from the start
            self._token = s.liveliness().declare_token(alive_key(self.prefix))
        except Exception:
            if self._own_session:
                close_session(self.session)
            raise
        self._worker = BackgroundWriter(self._publish, "zenoh-sink", self.config.event_queue, keep="newest",
                                        idle_s=self.config.status_period_s, on_idle=self._publish_status)
        self._event("start")
        log.info("zenoh sink: publishing under %s/ (zid %s)", self.prefix, self.session.zid())

    # -- Sink protocol --

    def write(self, est: PoseEstimate, frame=None) -> None:
        if self._closed:
            return
        t0 = time.perf_counter()
        name = est.object_name
        try:
            pub = self._pubs.get(name) or self._declare(name)
            seq = self._seq[name] = self._seq.get(name, 0) + 1
            pub.put(encode_pose(est, seq, self.tracker_id))
            if self._ros2 is not None:
                self._ros2.write(est)
            self.published += 1
        except Exception as e:
            self._error(f"pose for {name!r} not published: {e}")
        state = getattr(est.state, "value", str(est.state))
        with self._lock:
            o = self._objects.setdefault(name, {"state": None})
            prev = o["state"]
            o.update(state=state, confidence=float(est.confidence), seq=self._seq.get(name, 0),
                     frame_index=int(est.frame_index), stamp_ns=int(est.stamp_ns))
        if prev != state:
            self._event("state", object=name, previous=prev, state=state, frame_index=int(est.frame_index),
                        stamp_ns=int(est.stamp_ns), confidence=float(est.confidence))
        dt = (time.perf_counter() - t0) * 1e3
        if dt > self.write_ms_max:
            self.write_ms_max = dt

    def update_status(self, status: Mapping[str, Any]) -> None:
        if self._closed:
            return
        with self._lock:
            prev = self._status.get("state")
            self._status.update(dict(status))
            changed = self._status.get("state") != prev
        if changed:
            self._event("status", state=self._status.get("state"), previous=prev)
            self._enqueue(self._status_pub, self._status_bytes)

    def close(self) -> None:
        """Say goodbye (stop event, liveliness token gone), stop the worker, close an owned session."""
        if self._closed:
            return
        with self._lock:
            self._status["state"] = "STOPPED"
        self._event("stop")
        self._closed = True
        # The goodbye is best effort: a BLOCK put to a frozen peer may hold the worker for seconds.
        self._worker.close(timeout=0.5)
        undeclare(self._token, self._queryable, self._events_pub, self._status_pub, *self._pubs.values())
        if self._ros2 is not None:
            self._ros2.close()
        self._pubs.clear()
        if self._own_session:
            close_session(self.session)

    def __enter__(self) -> "ZenohSink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def has_subscribers(self, object_name: str) -> bool:
        """Whether any subscriber anywhere matches `object_name`'s pose key now."""
        pub = self._pubs.get(object_name)
        if pub is None:
            return False
        st = pub.matching_status  # an object with .matching in zenoh-python 1.x, whatever its stub says
        return bool(getattr(st, "matching", st))

    @property
    def events_dropped(self) -> int:
        """Reliable samples (events, status) dropped because the network fell behind."""
        return self._worker.dropped

    # -- status --

    def status(self) -> dict[str, Any]:
        """The document the status queryable returns."""
        with self._lock:
            doc = {"schema": STATUS_SCHEMA, "tracker": self.tracker_id, "prefix": self.prefix,
                   "zid": str(self.session.zid()), "uptime_s": round(time.monotonic() - self._t0, 3)}
            doc.update(self._status)
            doc["objects"] = {k: dict(v) for k, v in self._objects.items()}
            doc["zenoh"] = {"published": self.published, "publish_errors": self.publish_errors,
                            "events_dropped": self.events_dropped,
                            "write_ms_max": round(self.write_ms_max, 4)}
            if self._ros2 is not None:
                doc["ros2"] = {"domain_id": self._ros2.cfg.domain_id, "node": self._ros2.node_name,
                               "topics": {k: self._ros2.topic_name(k) for k in self._ros2.topics}}
        doc["stamp_ns"] = time.time_ns()
        return doc

    def _status_bytes(self) -> bytes:
        return json.dumps(self.status(), separators=(",", ":"), default=str).encode()

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(status_key(self.prefix), self._status_bytes(), encoding=STATUS_ENCODING)
        except Exception as e:  # the querier may be gone already
            log.debug("zenoh sink: status reply failed: %s", e)

    # -- internals --

    def _declare(self, name: str):
        pub = self.session.declare_publisher(pose_key(self.prefix, name), encoding=POSE_ENCODING,
                                             congestion_control=zenoh.CongestionControl.DROP, express=True)
        self._pubs[name] = pub
        if self._ros2 is not None and name not in self._ros2.topics:
            self._ros2.declare(name)
        return pub

    def _event(self, kind: str, **fields) -> None:
        doc = {"schema": EVENT_SCHEMA, "tracker": self.tracker_id, "event": kind, "wall_ns": time.time_ns(),
               **fields}
        self._enqueue(self._events_pub, json.dumps(doc, separators=(",", ":"), default=str).encode())

    def _enqueue(self, publisher, payload) -> None:
        self._worker.put((publisher, payload))

    def _publish(self, item) -> bool:
        """Worker side: one reliable put; True when it was the status sample (restarts its clock)."""
        publisher, payload = item
        try:
            publisher.put(payload() if callable(payload) else payload)
        except Exception as e:
            self._error(f"reliable sample not published: {e}")
        return publisher is self._status_pub

    def _publish_status(self) -> None:
        self._publish((self._status_pub, self._status_bytes))

    def _error(self, msg: str) -> None:
        self.publish_errors += 1
        now = time.monotonic()
        if now - self._last_error_log > 5.0:  # a dead session would otherwise log at frame rate
            self._last_error_log = now
            log.warning("zenoh sink: %s (%d errors so far)", msg, self.publish_errors)
