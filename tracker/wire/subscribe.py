"""Watch live poses (`any6d subscribe`) over Zenoh, one line per object with rate and latency, plus the
trackers' liveliness, status and events.

    any6d subscribe                      # every tracker under any6d/* on this machine, live table
    any6d subscribe --key any6d/robot1 --json --count 100
    any6d subscribe -c config/router.yaml --seconds 10

`--json` prints one JSON object per line ({"type": "pose" | "alive" | "status" | "event", ...});
`--table` (the default) redraws a table. `--count`/`--seconds` bound the run (exit 1 when --count
poses did not arrive in time).
"""
from __future__ import annotations

import collections
import json
import queue
import sys
import time
from dataclasses import dataclass

from tracker.wire.zenoh_config import ZenohSettings, close_session, open_session

_WINDOW_S = 2.0
_BLOCK_END = "=" * 40  # ends each table refresh when stdout is not a terminal


@dataclass(frozen=True)
class WatchOptions:
    key: str = "any6d/*"                  # tracker prefix, wildcards allowed
    as_json: bool = False                 # one JSON object per line, else a live table
    count: int | None = None              # stop after this many poses
    seconds: float | None = None          # stop after this many seconds
    interval: float = 0.5                 # table refresh period, seconds
    objects: tuple[str, ...] | None = None  # only these objects


class _ObjectStats:
    """Receive times and latencies over a sliding window, for rate and latency columns."""

    def __init__(self):
        self.t = collections.deque()
        self.transport = collections.deque()
        self.count = 0
        self.gaps = 0
        self.last = None

    def add(self, msg, now: float) -> None:
        if self.last is not None and msg.seq > self.last.seq + 1 and msg.tracker == self.last.tracker:
            self.gaps += msg.seq - self.last.seq - 1
        self.last = msg
        self.count += 1
        self.t.append(now)
        self.transport.append(msg.transport_ms)
        while self.t and now - self.t[0] > _WINDOW_S:
            self.t.popleft()
            self.transport.popleft()

    def rate(self, now: float) -> float:
        while self.t and now - self.t[0] > _WINDOW_S:
            self.t.popleft()
            self.transport.popleft()
        if len(self.t) < 2:
            return 0.0
        return (len(self.t) - 1) / max(self.t[-1] - self.t[0], 1e-6)

    def transport_ms(self) -> float:
        vals = sorted(v for v in self.transport if v == v)
        return vals[len(vals) // 2] if vals else float("nan")


def _emit(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj, separators=(",", ":")) + "\n")
    sys.stdout.flush()


def _table(stats: dict, alive: set, status: dict, events: collections.deque, now: float) -> str:
    lines = []
    for p in sorted(set(status) | alive):
        st = status.get(p, {})
        bits = [f"{k}={st[k]}" for k in ("state", "fps", "drops", "device", "model") if k in st]
        if "uptime_s" in st:
            bits.append(f"up={st['uptime_s']:.0f}s")
        lines.append(f"{p}: {'ALIVE' if p in alive else 'GONE '}  {' '.join(bits)}")
    if not lines:
        lines.append("(no tracker seen yet)")
    hdr = f"{'tracker/object':<32} {'state':<9} {'conf':>5} {'rate_hz':>8} {'net_ms':>7} {'trk_ms':>7} " \
          f"{'lost':>5}  position [m]"
    lines += ["", hdr, "-" * len(hdr)]
    for (p, obj), s in sorted(stats.items()):
        m = s.last
        pos = " ".join(f"{v:+.3f}" for v in m.position)
        lines.append(f"{(p + '/' + obj)[-32:]:<32} {m.state:<9} {m.confidence:5.2f} {s.rate(now):8.1f} "
                     f"{s.transport_ms():7.2f} {m.latency_ms:7.1f} {s.gaps:5d}  {pos}")
    if events:
        lines += ["", "recent events:"] + [f"  {e}" for e in events]
    return "\n".join(lines)


def watch(settings: ZenohSettings, args: WatchOptions) -> int:
    """Print poses, liveliness, status and events until the bounds in `args`; 1 when --count fell short."""
    from tracker.wire.client import PoseClient
    from tracker.wire.messages import watch_key

    session = open_session(settings)
    as_json = bool(args.as_json)
    notes: queue.SimpleQueue = queue.SimpleQueue()  # (type, payload) from zenoh threads
    stats: dict[tuple[str, str], _ObjectStats] = {}
    alive: set[str] = set()
    status: dict[str, dict] = {}
    events: collections.deque = collections.deque(maxlen=5)
    got = 0
    start = time.monotonic()
    deadline = start + args.seconds if args.seconds is not None else None
    client = None
    try:
        client = PoseClient(args.key, session=session, objects=tuple(args.objects) if args.objects else None,
                            on_alive=lambda p, up: notes.put(("alive", {"prefix": p, "alive": up})))

        def on_side(sample) -> None:
            try:
                doc = json.loads(sample.payload.to_bytes())
            except ValueError:
                return
            kind = "event" if str(sample.key_expr).endswith("/events") else "status"
            notes.put((kind, {"key": str(sample.key_expr), **doc}))

        side = [session.declare_subscriber(watch_key(args.key, "events"), on_side),
                session.declare_subscriber(watch_key(args.key, "status"), on_side)]
        # A late joiner still learns the current status: ask the queryables once.
        for p, doc in client.status(timeout=1.0).items():
            notes.put(("status", {"key": f"{p}/status", **doc}))
        next_draw = time.monotonic()
        while True:
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                break
            if args.count is not None and got >= args.count:
                break
            while True:
                try:
                    kind, doc = notes.get_nowait()
                except queue.Empty:
                    break
                if kind == "alive":
                    (alive.add if doc["alive"] else alive.discard)(doc["prefix"])
                elif kind == "status":
                    status[doc["key"].rsplit("/", 1)[0]] = doc
                else:
                    events.append(f"{doc.get('tracker', '?')}: {doc.get('event')} "
                                  + " ".join(f"{k}={doc[k]}" for k in ("object", "previous", "state") if k in doc))
                if as_json:
                    _emit({"type": kind, **doc})
            wait = 0.1 if deadline is None else max(0.0, min(0.1, deadline - now))
            msg = client.next_pose(timeout=wait)
            if msg is not None:
                got += 1
                key = (msg.key.rsplit("/", 2)[0], msg.object)
                s = stats.setdefault(key, _ObjectStats())
                t = time.monotonic()
                s.add(msg, t)
                if as_json:
                    _emit({"type": "pose", "key": msg.key, "tracker": msg.tracker, "object": msg.object,
                           "seq": msg.seq, "stamp_ns": msg.stamp_ns, "frame_index": msg.frame_index,
                           "frame_id": msg.frame_id, "position": msg.position, "orientation": msg.orientation,
                           "size": msg.size, "confidence": msg.confidence, "state": msg.state,
                           "latency_ms": msg.latency_ms, "transport_ms": round(msg.transport_ms, 4),
                           "rate_hz": round(s.rate(t), 2)})
            if not as_json and time.monotonic() >= next_draw:
                next_draw = time.monotonic() + args.interval
                text = _table(stats, alive, status, events, time.monotonic())
                if sys.stdout.isatty():
                    sys.stdout.write("\x1b[H\x1b[2J" + text + "\n")
                else:
                    sys.stdout.write(text + "\n" + _BLOCK_END + "\n")
                sys.stdout.flush()
        if not as_json:
            sys.stdout.write(_table(stats, alive, status, events, time.monotonic()) + "\n" + _BLOCK_END + "\n")
        for s in side:
            s.undeclare()
    except KeyboardInterrupt:
        pass
    finally:
        if client is not None:
            client.close()
        close_session(session)
    if args.count is not None and got < args.count:
        print(f"any6d subscribe: got {got} of {args.count} poses", file=sys.stderr)
        return 1
    return 0
