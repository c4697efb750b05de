"""Zenoh pose stream on loopback: loss and publish-to-receive latency at 30 and 200 Hz, and how long
the tracker's publish call takes when the subscriber is slow, frozen or gone.

Two processes: this one publishes through ZenohSink (5 objects); a child subscribes and records the
receive time of every sample against the `sent_ns` wall clock stamped in it. Cases:
  hz30, hz200        0 lost and p99 latency <= 5 ms is the target
  block_slow         the subscriber sleeps in its callback (a slow reader)
  block_frozen       the subscriber process is SIGSTOPped (a vanished peer that keeps its socket)
  block_gone         the subscriber process is SIGKILLed mid-stream
results.publish_block_ms_max is the longest ZenohSink.write() over the three block cases (target <= 1 ms).

The same module is also a standalone synthetic publisher/subscriber (`python -m tracker.bench.zenoh
pub|sub ...`), which the Zenoh tests use as their second process.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np

from tracker.bench import common
from tracker.core.geometry import make_T, rotvec_to_mat
from tracker.core.types import PoseEstimate, TrackState
from tracker.wire.zenoh_config import ZenohSettings

OBJECTS = ("obj0", "obj1", "obj2", "obj3", "obj4")
TRACKER_ID = "bench"
READY_KEY = "any6d-bench/subscriber/ready"
FILLER_MB = 32


def synthetic_estimate(obj_index: int, name: str, n: int, stamp_ns: int | None = None) -> PoseEstimate:
    """A deterministic pose for object `obj_index` at step `n` (tests recompute it to check payloads)."""
    R = rotvec_to_mat([0.0, 0.0, 0.01 * n + 0.5 * obj_index])
    t = [0.1 * obj_index, 0.001 * (n % 1000), 0.5 + 0.05 * obj_index]
    state = TrackState.INIT if n == 0 else TrackState.TRACKING
    return PoseEstimate(name, make_T(R, t), 0.9, state, time.time_ns() if stamp_ns is None else stamp_ns, n,
                        latency_ms=10.0 + obj_index, size_m=(0.1, 0.08, 0.12))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _settings(args) -> ZenohSettings:
    return ZenohSettings(mode=args.mode, connect=tuple(args.connect or ()), listen=tuple(args.listen or ()),
                         config_file=args.zenoh_config, port=args.port)


def _add_session_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port", type=int, default=7447)
    p.add_argument("--mode", default=None)
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--zenoh-config", default=None)


# --- child roles ---------------------------------------------------------------------------------

def publisher_main(argv: list[str]) -> int:
    """Synthetic tracker: publish poses for --objects at --rate until --seconds/--count or SIGTERM,
    then print a JSON summary line."""
    from tracker.sinks.zenoh import Ros2Config, ZenohSink, ZenohSinkConfig

    p = argparse.ArgumentParser(prog="tracker.bench.zenoh pub")
    _add_session_flags(p)
    p.add_argument("--tracker-id", default=TRACKER_ID)
    p.add_argument("--objects", default=",".join(OBJECTS[:2]))
    p.add_argument("--rate", type=float, default=30.0)
    p.add_argument("--seconds", type=float, default=120.0, help="hard stop, so a lost child cannot linger")
    p.add_argument("--count", type=int, default=None)
    p.add_argument("--ros2", action="store_true")
    p.add_argument("--status-period", type=float, default=1.0)
    a = p.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    names = [n for n in a.objects.split(",") if n]
    cfg = ZenohSinkConfig(tracker_id=a.tracker_id, objects=tuple(names), status_period_s=a.status_period,
                          ros2=Ros2Config(domain_id=0) if a.ros2 else None)
    sink = ZenohSink(cfg, settings=_settings(a))
    sink.update_status({"state": "TRACKING", "fps": a.rate, "drops": 0, "device": "synthetic",
                        "model": "none", "latency_ms": 10.0})
    print(json.dumps({"ready": True, "zid": str(sink.session.zid()), "prefix": sink.prefix}), flush=True)
    period = 1.0 / a.rate
    t_next = time.perf_counter()
    end = time.monotonic() + a.seconds
    n = 0
    while not stop.is_set() and (a.count is None or n < a.count) and time.monotonic() < end:
        for i, name in enumerate(names):
            sink.write(synthetic_estimate(i, name, n))
        n += 1
        t_next += period
        time.sleep(max(0.0, t_next - time.perf_counter()))
    summary = {"steps": n, "published": sink.published, "publish_errors": sink.publish_errors,
               "write_ms_max": sink.write_ms_max}
    sink.close()
    print(json.dumps(summary), flush=True)
    return 0


def subscriber_main(argv: list[str]) -> int:
    """Bench subscriber: record (object, seq, sent_ns, recv_ns) for every pose until 'end' on stdin,
    then print them as one JSON line. --slow-ms makes the callback sleep (a slow reader)."""
    import zenoh

    from tracker.wire.zenoh_config import open_session

    p = argparse.ArgumentParser(prog="tracker.bench.zenoh sub")
    _add_session_flags(p)
    p.add_argument("--key", default=f"any6d/{TRACKER_ID}/*/pose")
    p.add_argument("--slow-ms", type=float, default=0.0)
    a = p.parse_args(argv)
    session = open_session(_settings(a))
    rows: list[tuple[str, int, int, int]] = []
    slow = a.slow_ms / 1e3

    def on_sample(sample: zenoh.Sample) -> None:
        now = time.time_ns()
        d = json.loads(sample.payload.to_bytes())
        if "seq" in d:  # not the bench's filler
            rows.append((d["object"], d["seq"], d["sent_ns"], now))
        if slow:
            time.sleep(slow)

    sub = session.declare_subscriber(a.key, on_sample)
    token = session.liveliness().declare_token(READY_KEY)
    print("ready", flush=True)
    for line in sys.stdin:
        if line.strip() == "end":
            break
    time.sleep(0.3)  # stragglers still in flight
    out = list(rows)
    token.undeclare()
    sub.undeclare()
    session.close()
    sys.stdout.write(json.dumps({"rows": out}) + "\n")
    sys.stdout.flush()
    return 0


def router_main(argv: list[str]) -> int:
    """A Zenoh router in Python (what CI uses instead of zenohd): loopback only, until SIGTERM."""
    from tracker.wire.zenoh_config import open_session

    p = argparse.ArgumentParser(prog="tracker.bench.zenoh router")
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--seconds", type=float, default=120.0, help="hard stop, so a lost child cannot linger")
    a = p.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = open_session(ZenohSettings(mode="router", port=a.port))
    print(json.dumps({"ready": True, "zid": str(session.zid())}), flush=True)
    stop.wait(a.seconds)
    session.close()
    return 0


def start_child(role: str, argv: list[str], ready_timeout: float = 30.0) -> tuple[subprocess.Popen, dict]:
    """Start `python -m tracker.bench.zenoh <role> ...` and wait for its JSON ready line."""
    import select

    env = dict(os.environ)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.Popen([sys.executable, "-m", "tracker.bench.zenoh", role, *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    ready, _, _ = select.select([proc.stdout], [], [], ready_timeout)
    line = proc.stdout.readline() if ready else ""
    try:
        info = json.loads(line)
    except ValueError:
        proc.kill()
        _, err = proc.communicate(timeout=10)
        raise RuntimeError(f"{role} child did not start: {line!r} {err[-2000:]}") from None
    return proc, info


def stop_child(proc: subprocess.Popen, timeout: float = 15.0) -> tuple[int, dict | None, str]:
    """SIGTERM a child, wait; returns (returncode, its last JSON line or None, stderr)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    last = None
    for line in reversed(out.strip().splitlines()):
        try:
            last = json.loads(line)
            break
        except ValueError:
            continue
    return proc.returncode, last, err


# --- the bench -----------------------------------------------------------------------------------

class _Child:
    def __init__(self, argv: list[str]):
        env = dict(os.environ)
        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
        self.proc = subprocess.Popen([sys.executable, "-m", "tracker.bench.zenoh", *argv], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, env=env)
        line = self.proc.stdout.readline()
        if line.strip() != "ready":
            self.proc.kill()
            raise RuntimeError(f"bench subscriber failed to start ({line!r})")

    def finish(self, timeout: float = 60.0) -> list:
        try:
            out, _ = self.proc.communicate("end\n", timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise RuntimeError("bench subscriber did not finish") from None
        return json.loads(out.strip().splitlines()[-1])["rows"]

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()


def _wait_matched(sink, names, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if all(sink.has_subscribers(n) for n in names):
            return
        time.sleep(0.02)
    raise RuntimeError("the bench subscriber never matched the publishers")


def _nivcsw() -> int:
    return resource.getrusage(resource.RUSAGE_THREAD).ru_nivcsw


def _stream(sink, names, rate: float, seconds: float, on_tick=None) -> tuple[np.ndarray, np.ndarray, int]:
    """Publish every object at `rate` for `seconds`; returns per-write durations (ms), whether each
    write was preempted by the OS (an involuntary context switch inside it), and the step count."""
    period = 1.0 / rate
    steps = int(round(rate * seconds))
    dur = np.zeros(steps * len(names))
    pre = np.zeros(steps * len(names), dtype=bool)
    k = 0
    t_next = time.perf_counter()
    for n in range(steps):
        if on_tick is not None:
            on_tick(n)
        for i, name in enumerate(names):
            est = synthetic_estimate(i, name, n)
            c0 = _nivcsw()
            t0 = time.perf_counter_ns()
            sink.write(est)
            dur[k] = (time.perf_counter_ns() - t0) / 1e6
            pre[k] = _nivcsw() != c0
            k += 1
        t_next += period
        time.sleep(max(0.0, t_next - time.perf_counter()))
    return dur, pre, steps


def _write_stats(dur: np.ndarray, pre: np.ndarray) -> dict:
    clean = dur[~pre]
    return {"write_ms": common.latency(dur), "write_ms_max": float(dur.max()) if dur.size else float("nan"),
            "write_ms_max_not_preempted": float(clean.max()) if clean.size else float("nan"),
            "writes_over_1ms": int((dur > 1.0).sum()), "writes_over_1ms_preempted": int(((dur > 1.0) & pre).sum()),
            "writes": int(dur.size)}


def _rate_case(port: int, names, rate: float, seconds: float) -> dict:
    from tracker.sinks.zenoh import ZenohSink, ZenohSinkConfig

    st = ZenohSettings.loopback(port)
    with ZenohSink(ZenohSinkConfig(tracker_id=TRACKER_ID, objects=tuple(names)), settings=st) as sink:
        child = _Child(["sub", "--port", str(port)])
        try:
            _wait_matched(sink, names)
            dur, pre, steps = _stream(sink, names, rate, seconds)
            rows = child.finish()
        finally:
            child.kill()
    lat = []
    lost = 0
    dup = 0
    for name in names:
        seqs = [r[1] for r in rows if r[0] == name]
        got = set(seqs)
        lost += sum(1 for s in range(1, steps + 1) if s not in got)
        dup += len(seqs) - len(got)
    lat = [(r[3] - r[2]) / 1e6 for r in rows]
    return {"rate_hz": rate, "seconds": seconds, "objects": len(names), "sent": steps * len(names),
            "received": len(rows), "lost": lost, "duplicates": dup, "latency_ms": common.latency(lat),
            "latency_ms_max": float(max(lat)) if lat else float("nan"), **_write_stats(dur, pre)}


def _block_case(port: int, names, how: str, seconds: float, rate: float = 200.0) -> dict:
    import zenoh

    from tracker.sinks.zenoh import ZenohSink, ZenohSinkConfig

    sink = ZenohSink(ZenohSinkConfig(tracker_id=TRACKER_ID, objects=tuple(names)),
                     settings=ZenohSettings.loopback(port))
    child = None
    try:
        child = _Child(["sub", "--port", str(port)] + (["--slow-ms", "20"] if how == "slow" else []))
        _wait_matched(sink, names)
        steps_total = int(round(rate * seconds))

        filler = sink.session.declare_publisher(f"any6d/{TRACKER_ID}/filler/pose",
                                                congestion_control=zenoh.CongestionControl.DROP)
        blob = json.dumps({"filler": "x" * 32000}).encode()  # under one 64 KiB batch: no fragments
        filled = {}

        def on_tick(n: int) -> None:
            # A tenth of the way in, so the stream is flowing when the peer goes bad.
            if n != steps_total // 10:
                return
            if how == "frozen":
                child.proc.send_signal(signal.SIGSTOP)
            elif how == "gone":
                child.proc.kill()
            if how in ("slow", "frozen"):
                # Socket buffers hold ~10 MB on loopback: 20 s of poses. Fill them now so that the
                # rest of the case publishes into a full transmit queue, the state under test.
                t0 = time.perf_counter()
                for _ in range(FILLER_MB * 32):
                    filler.put(blob)
                filled["s"] = round(time.perf_counter() - t0, 3)

        dur, pre, _ = _stream(sink, names, rate, seconds, on_tick)
        stats = _write_stats(dur, pre)
        stats.update(rate_hz=rate, seconds=seconds, publish_errors=sink.publish_errors,
                     filler_mb=FILLER_MB if filled else 0, filler_s=filled.get("s"))
        filler.undeclare()
        t0 = time.perf_counter()
        sink.close()  # with the frozen peer still frozen: closing must not hang either
        stats["close_s"] = round(time.perf_counter() - t0, 3)
    finally:
        sink.close()
        if child is not None:
            if how == "frozen":
                child.proc.send_signal(signal.SIGCONT)
            child.kill()
    return stats


def run(args) -> int:
    names = OBJECTS[:args.objects] if args.objects <= len(OBJECTS) else tuple(f"obj{i}" for i in range(args.objects))
    port = args.port or free_port()
    results = {}
    for label, rate in (("hz30", 30.0), ("hz200", 200.0)):
        print(f"bench zenoh: {label}, {len(names)} objects, {args.seconds:g} s ...", file=sys.stderr)
        results[label] = _rate_case(port, names, rate, args.seconds)
    for how in ("slow", "frozen", "gone"):
        print(f"bench zenoh: block_{how}, {args.block_seconds:g} s ...", file=sys.stderr)
        results[f"block_{how}"] = _block_case(port, names, how, args.block_seconds)
    block = [results[f"block_{h}"] for h in ("slow", "frozen", "gone")]
    results["publish_block_ms_max"] = max(b["write_ms_max"] for b in block)
    results["publish_block_ms_max_not_preempted"] = max(b["write_ms_max_not_preempted"] for b in block)
    config = {"objects": len(names), "seconds": args.seconds, "block_seconds": args.block_seconds,
              "transport": "tcp/127.0.0.1 peer-to-peer, multicast scouting off", "express": True,
              "congestion_control": "DROP", "payload": "any6d.pose_msg/1 JSON"}
    common.emit("zenoh", config, results, args.json_path)
    return 0


if __name__ == "__main__":
    role, rest = (sys.argv[1], sys.argv[2:]) if len(sys.argv) > 1 else ("", [])
    if role == "pub":
        sys.exit(publisher_main(rest))
    if role == "sub":
        sys.exit(subscriber_main(rest))
    if role == "router":
        sys.exit(router_main(rest))
    print("usage: python -m tracker.bench.zenoh pub|sub|router [options]  (or: any6d bench zenoh)", file=sys.stderr)
    sys.exit(2)
