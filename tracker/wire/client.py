"""A small client for your own programs: live poses, tracker status and liveliness from Zenoh.

    from tracker.wire.client import PoseClient
    with PoseClient() as client:
        for pose in client.poses():
            print(pose.object, pose.position, pose.orientation)   # metres, quaternion xyzw

By default it watches every tracker with the default prefix (`any6d/*`) on the loopback peer setup;
pass `prefix="any6d/robot1"` for one tracker and `settings=ZenohSettings(config_file="config/router.yaml")`
(or any ZenohSettings) for a routed network. Poses are buffered newest-first-kept: when your loop is
slower than the tracker, the oldest unread poses are dropped, never the session.
"""
from __future__ import annotations

import collections
import json
import logging
import threading
import time
from typing import Callable, Iterator

from tracker.wire.messages import PoseMessage, SchemaError, decode_pose, prefix_of, watch_key
from tracker.wire.zenoh_config import ZenohSettings, close_session, open_session, undeclare

log = logging.getLogger(__name__)

__all__ = ["PoseClient", "PoseMessage", "ZenohSettings"]


class PoseClient:
    """Subscribes to `<prefix>/*/pose` and to tracker liveliness; queries `<prefix>/status`."""

    def __init__(self, prefix: str = "any6d/*", settings: ZenohSettings | None = None, session=None,
                 objects: tuple[str, ...] | None = None, buffer: int = 1024,
                 on_pose: Callable[[PoseMessage], None] | None = None,
                 on_alive: Callable[[str, bool], None] | None = None):
        self.prefix = prefix.strip("/")
        self._own_session = session is None
        self.session = session if session is not None else open_session(settings)
        self._objects = set(objects) if objects else None
        self._buf: collections.deque[PoseMessage] = collections.deque(maxlen=max(1, buffer))
        self._cond = threading.Condition()
        self._latest: dict[tuple[str, str], PoseMessage] = {}
        self._alive: set[str] = set()
        self._on_pose = on_pose
        self._on_alive_cb = on_alive
        self.dropped = 0
        self.invalid = 0
        self._closed = False
        try:
            self._sub = self.session.declare_subscriber(watch_key(self.prefix, "*/pose"), self._on_sample)
            self._live = self.session.liveliness().declare_subscriber(watch_key(self.prefix, "alive"),
                                                                      self._on_alive, history=True)
        except Exception:
            if self._own_session:
                close_session(self.session)
            raise

    # -- callbacks (zenoh threads) --

    def _on_sample(self, sample) -> None:
        now = time.time_ns()
        key = str(sample.key_expr)
        try:
            msg = decode_pose(sample.payload.to_bytes(), key, now)
        except SchemaError as e:
            self.invalid += 1
            if self.invalid == 1:
                log.warning("ignoring invalid pose sample: %s", e)
            return
        if self._objects is not None and msg.object not in self._objects:
            return
        with self._cond:
            if len(self._buf) == self._buf.maxlen:
                self.dropped += 1
            self._buf.append(msg)
            self._latest[(prefix_of(key, 2), msg.object)] = msg
            self._cond.notify_all()
        if self._on_pose is not None:
            try:
                self._on_pose(msg)
            except Exception:
                log.exception("on_pose callback failed")

    def _on_alive(self, sample) -> None:
        import zenoh
        p = prefix_of(str(sample.key_expr), 1)
        up = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            (self._alive.add if up else self._alive.discard)(p)
            self._cond.notify_all()
        if self._on_alive_cb is not None:
            try:
                self._on_alive_cb(p, up)
            except Exception:
                log.exception("on_alive callback failed")

    # -- API --

    def poses(self, timeout: float | None = None, count: int | None = None) -> Iterator[PoseMessage]:
        """Yield poses as they arrive. Stops after `count` poses, after `timeout` seconds without a
        new one, or when the client closes; with neither bound it runs until you break."""
        n = 0
        while count is None or n < count:
            msg = self.next_pose(timeout)
            if msg is None:
                return
            n += 1
            yield msg

    def next_pose(self, timeout: float | None = None) -> PoseMessage | None:
        """The oldest unread pose, waiting up to `timeout` s (None: until one comes or close())."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while not self._buf:
                if self._closed:
                    return None
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                # Wake periodically so a KeyboardInterrupt is handled promptly.
                self._cond.wait(0.2 if left is None else min(left, 0.2))
            return self._buf.popleft()

    def latest(self, object_name: str | None = None) -> dict[tuple[str, str], PoseMessage] | PoseMessage | None:
        """Newest pose per (tracker prefix, object); with `object_name`, the newest for that object."""
        with self._cond:
            if object_name is None:
                return dict(self._latest)
            hits = [m for (_, o), m in self._latest.items() if o == object_name]
        return max(hits, key=lambda m: m.received_ns) if hits else None

    def alive(self) -> set[str]:
        """Prefixes of trackers whose liveliness token is currently present."""
        with self._cond:
            return set(self._alive)

    def wait_alive(self, timeout: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout
        with self._cond:
            while not self._alive:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.2))
            return True

    def status(self, timeout: float = 2.0) -> dict[str, dict]:
        """Query every matching tracker's status queryable: {prefix: status document}."""
        out = {}
        for reply in self.session.get(watch_key(self.prefix, "status"), timeout=timeout):
            if reply.ok is None:
                continue
            try:
                out[prefix_of(str(reply.ok.key_expr), 1)] = json.loads(reply.ok.payload.to_bytes())
            except ValueError:
                log.warning("ignoring non-JSON status reply on %s", reply.ok.key_expr)
        return out

    def close(self) -> None:
        if self._closed:
            return
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        undeclare(self._sub, self._live)
        if self._own_session:
            close_session(self.session)

    def __enter__(self) -> "PoseClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
