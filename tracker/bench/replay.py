"""Replay read-and-decode throughput at 640x480 on one core: native, BOP, ROS 2 bags (raw and compressed, MCAP
and sqlite3); and the memory used while streaming a bag of about 1 GB. Data is generated in a temporary
directory and deleted afterwards."""
from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

from tracker.bench.common import emit, latency

TARGET_FPS = {"raw": 200.0, "compressed": 60.0}


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _one_core() -> int | None:
    try:
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
    except (AttributeError, OSError):
        cpu = None
    import cv2
    cv2.setNumThreads(1)
    return cpu


def _replay(spec: str, min_seconds: float) -> dict:
    """Read and decode every frame of `spec`, as many passes as fill min_seconds (after one warm pass)."""
    from devices import open_source
    with open_source(spec) as src:  # warm pass: page cache, lazy imports
        n = sum(1 for _ in src)
    lat, frames, t_total, cpu_total = [], 0, 0.0, 0.0
    while t_total < min_seconds:
        with open_source(spec) as src:
            it = iter(src)
            c0 = time.process_time()
            t0 = time.perf_counter()
            while True:
                t = time.perf_counter()
                f = next(it, None)
                if f is None:
                    break
                lat.append((time.perf_counter() - t) * 1e3)
                frames += 1
            t_total += time.perf_counter() - t0
            cpu_total += time.process_time() - c0
        if src.bad_frames:
            raise RuntimeError(f"{spec}: {src.bad_frames} bad frames in a bench replay")
    # fps: wall clock on the pinned core; fps_cpu: per CPU-second of this process (what a free core would give)
    return {"fps": frames / t_total, "fps_cpu": frames / max(cpu_total, 1e-9), "latency_ms": latency(lat),
            "frames_per_pass": n, "frames_timed": frames, "cpu_fraction": cpu_total / t_total}


def _bop(native: Path, out: Path) -> Path:
    from devices import formats
    from devices.replay import open_replay
    (out / "rgb").mkdir(parents=True)
    (out / "depth").mkdir()
    with open_replay(str(native)) as src:
        K = src.intrinsics.K
        n = src.length
    for i in range(n):  # the same PNG files: BOP depth in mm with depth_scale 1
        shutil.copy(native / "rgb" / f"{i:06d}.png", out / "rgb" / f"{i:06d}.png")
        shutil.copy(native / "depth" / f"{i:06d}.png", out / "depth" / f"{i:06d}.png")
    formats.write_bop_scene_camera(out / "scene_camera.json", {i: (K, 1.0) for i in range(n)})
    return out


def _bag(native: Path, out: Path, storage: str, compressed: bool, min_bytes: int = 0) -> tuple[Path, int]:
    """Write the native recording as a bag, looping it (with advancing stamps) until it holds min_bytes."""
    from dataclasses import replace

    from devices.bag_recorder import BagRecorder
    from devices.replay import open_replay
    with open_replay(str(native)) as src:
        frames = list(src)
    period = frames[1].stamp_ns - frames[0].stamp_ns
    per_frame = frames[0].rgb.nbytes + frames[0].depth.size * 2
    n = max(len(frames), -(-min_bytes // per_frame))
    with BagRecorder(out, frames[0].intrinsics, storage=storage, compressed=compressed) as rec:
        for i in range(n):
            rec.write(replace(frames[i % len(frames)], stamp_ns=i * period, index=i))
    return out, n


def _memory(native: Path, tmp: Path, gb: float, storage: str) -> dict:
    from devices import open_source
    t = time.perf_counter()
    bag, n = _bag(native, tmp / "big", storage, False, int(gb * 2**30))
    write_s = time.perf_counter() - t
    size = sum(p.stat().st_size for p in bag.iterdir())
    rss0 = _rss_mb()
    peak, samples = rss0, []
    t = time.perf_counter()
    with open_source(f"rosbag:{bag}") as src:
        rss_open = _rss_mb()
        for k, _ in enumerate(src):
            if k % 10 == 0:
                r = _rss_mb()
                samples.append(r)
                peak = max(peak, r)
        frames = k + 1
    secs = time.perf_counter() - t
    shutil.rmtree(bag)
    return {"bag_mb": size / 2**20, "frames": frames, "write_s": write_s, "fps": frames / secs,
            "rss_before_mb": rss0, "rss_after_open_mb": rss_open, "rss_peak_mb": peak,
            "rss_growth_mb": peak - rss0, "rss_growth_fraction_of_bag": (peak - rss0) / (size / 2**20),
            "rss_last_mb": samples[-1] if samples else rss0}


def run(args) -> int:
    import logging

    from tracker.sim.synthetic import SimSpec, generate
    logging.getLogger("devices.rosbag").setLevel(logging.WARNING)  # one line per opened bag is noise here
    cpu = _one_core()
    results: dict = {}
    with tempfile.TemporaryDirectory(prefix="any6d-bench-replay-", dir=args.tmp) as d:
        tmp = Path(d)
        spec = SimSpec(object="ycb:006_mustard_bottle", frames=max(args.frames, 2), width=640, height=480, fx=600.0,
                       profile="mixed", occluders=1, seed=0)
        t = time.perf_counter()
        native = generate(spec, tmp / "native")
        gen_s = time.perf_counter() - t
        results["native_640x480"] = _replay(f"replay:{native}", args.seconds)
        results["bop_640x480"] = _replay(f"replay:{_bop(native, tmp / 'bop')}", args.seconds)
        for storage in ("mcap", "sqlite3"):
            for kind in ("raw", "compressed"):
                bag, _ = _bag(native, tmp / f"{kind}-{storage}", storage, kind == "compressed")
                r = _replay(f"rosbag:{bag}", args.seconds)
                r["bag_mb"] = sum(p.stat().st_size for p in bag.iterdir()) / 2**20
                r["target_fps"] = TARGET_FPS[kind]
                r["meets_target"] = r["fps"] >= TARGET_FPS[kind]
                r["meets_target_cpu"] = r["fps_cpu"] >= TARGET_FPS[kind]
                results[f"rosbag_{kind}_{storage}"] = r
                shutil.rmtree(bag)
        if args.big_gb > 0:
            for storage in ("mcap", "sqlite3"):
                results[f"rosbag_raw_{storage}_1gb_memory"] = _memory(native, tmp, args.big_gb, storage)
    cfg = {"width": 640, "height": 480, "distinct_frames": spec.frames, "min_seconds_per_case": args.seconds,
           "pinned_cpu": cpu, "opencv_threads": 1, "generate_s": gen_s, "big_gb": args.big_gb,
           "bag_images": {"raw": "Image rgb8 + 16UC1", "compressed": "CompressedImage jpeg q90 + compressedDepth png"},
           "measures": "open_source(spec) iterated to the end: file/bag read, deserialisation, decode, Frame build"}
    emit("replay", cfg, results, args.json_path)
    return 0
