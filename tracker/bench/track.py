"""Tracking accuracy (ADD / ADD-S AUC, recovery) on YCBInEOAT-like synthetic sequences, next to a
point-to-plane ICP tracker; pipeline latency by stage and RSS; optional 10k-frame soak."""
from __future__ import annotations

import json
import os
import resource
import time
from pathlib import Path

import numpy as np

from tracker.bench.common import emit, latency

OBJECTS = ("003_cracker_box", "004_sugar_box", "005_tomato_soup_can", "006_mustard_bottle", "010_potted_meat_can")


def add_arguments(p) -> None:
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--objects", type=int, default=len(OBJECTS))
    p.add_argument("--soak", action="store_true", help="also run 10,000 looped frames through the pipeline")
    p.add_argument("--soak-frames", type=int, default=10_000)
    p.add_argument("--no-refiner", action="store_true", help="track without the ONNX refiner (and skip the ablation)")
    p.add_argument("--sim", default="", metavar="EXTRA",
                   help="spec items appended to every sequence's synthetic spec, e.g. shadow=0 or difficulty=easy")


def spec_for(name: str, frames: int, seed: int, extra: str = "") -> str:
    return (f"object=ycb:{name},frames={frames},profile=mixed,occluders=2,full_occlusion=30,seed={seed},"
            f"distance=0.6" + (f",{extra.strip(',')}" if extra.strip(",") else ""))


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def track_sequence(rec: Path, tracker_factory, min_visible_px: int = 200):
    """Run a tracker over a recording from the GT pose of frame 0; per-frame errors and states."""
    from devices import open_source
    from tracker.eval.metrics import add, adds
    from tracker.object_model import ObjectModel, load_mesh
    meta = json.loads((rec / "meta.json").read_text())
    name = next(iter(meta["objects"]))
    model = ObjectModel(name, load_mesh(rec / "object.glb", units="m"))
    pts = model.sample_points(1000)
    tr = tracker_factory(model)
    rows = []
    with open_source(f"replay:{rec}") as src:
        for f in src:
            gt = f.gt[name]
            if f.index == 0:
                tr.init(gt, f.stamp_ns)
            est = tr.step(f)
            vis = int(f.mask.sum()) if f.mask is not None else -1
            rows.append({"index": f.index, "add": add(est.T_cam_obj, gt, pts), "adds": adds(est.T_cam_obj, gt, pts),
                         "state": est.state.value, "visible_px": vis, "latency_ms": est.latency_ms})
    return model, rows, meta


def score_rows(rows, model, meta, min_visible_px: int = 200) -> dict:
    from tracker.eval.metrics import auc_vocap
    seen = [r for r in rows if r["visible_px"] >= min_visible_px]
    # a LOST frame carries no pose a consumer may use: count it as a miss
    add_e = [r["add"] if r["state"] == "TRACKING" else np.inf for r in seen]
    adds_e = [r["adds"] if r["state"] == "TRACKING" else np.inf for r in seen]
    rec_frames = []
    for a, b in meta.get("full_occlusion", []):
        back = next((r["index"] for r in rows if r["index"] >= b - 5 and r["visible_px"] >= min_visible_px), None)
        if back is None:
            continue
        ok = next((r["index"] for r in rows if r["index"] >= back and r["state"] == "TRACKING"
                   and r["add"] < 0.1 * model.diameter), None)
        rec_frames.append((ok - back) if ok is not None else len(rows))
    return {"add_auc": float(auc_vocap(add_e)), "adds_auc": float(auc_vocap(adds_e)),
            "recovery_frames": rec_frames, "frames_scored": len(seen), "frames": len(rows),
            "tracking_fraction": float(np.mean([r["state"] == "TRACKING" for r in rows]))}


class IcpTracker:
    """The classical peer: point-to-plane ICP from the previous pose, every frame, no colour, no loss logic."""

    def __init__(self, model):
        from tracker.icp import IcpConfig
        self.model, self.T, self.cfg = model, None, IcpConfig(iterations=12)

    def init(self, T, stamp_ns=0):
        self.T = np.asarray(T, float).copy()

    def step(self, frame):
        from tracker.icp import icp
        from tracker.types import PoseEstimate, TrackState
        t0 = time.perf_counter()
        depth = np.where(np.isfinite(frame.depth), frame.depth, 0).astype(np.float32)
        res = icp(self.model, depth, frame.intrinsics.K, self.T, self.cfg)
        if np.isfinite(res.rmse_m):
            self.T = res.T
        return PoseEstimate(self.model.name, self.T.copy(), res.inlier_fraction, TrackState.TRACKING, frame.stamp_ns,
                            frame.index, (time.perf_counter() - t0) * 1e3)


def run(args) -> int:
    from tracker.pipeline import Pipeline, PipelineConfig, SinkConfig
    from tracker.refiner import Refiner
    from tracker.sim import resolve
    from tracker.track import Tracker, TrackerConfig
    refiner = None if args.no_refiner else Refiner()
    tcfg = TrackerConfig(use_refiner=refiner is not None)
    results: dict = {"accuracy": {"per_object": {}}, "peer_icp": {"per_object": {}}}
    if refiner is not None:
        results["ablation_no_refiner"] = {"per_object": {}}
    abl_all = {"add": [], "adds": []}
    recs = []
    for i, name in enumerate(OBJECTS[: args.objects]):
        recs.append(resolve(spec_for(name, args.frames, seed=100 + i, extra=args.sim)))
    ours_all, icp_all = {"add": [], "adds": []}, {"add": [], "adds": []}
    lat = []
    for rec in recs:
        model, rows, meta = track_sequence(rec, lambda m: Tracker(m, refiner, tcfg))
        s = score_rows(rows, model, meta)
        results["accuracy"]["per_object"][model.name] = s
        lat += [r["latency_ms"] for r in rows]
        model_p, rows_p, _ = track_sequence(rec, IcpTracker)
        sp = score_rows(rows_p, model_p, meta)
        results["peer_icp"]["per_object"][model.name] = sp
        pairs = [(ours_all, rows), (icp_all, rows_p)]
        if refiner is not None:
            _, rows_a, _ = track_sequence(rec, lambda m: Tracker(m, None, TrackerConfig(use_refiner=False)))
            results["ablation_no_refiner"]["per_object"][model.name] = score_rows(rows_a, model, meta)
            pairs.append((abl_all, rows_a))
        for acc, rr in pairs:
            seen = [r for r in rr if r["visible_px"] >= 200]
            acc["add"] += [r["add"] if r["state"] == "TRACKING" else np.inf for r in seen]
            acc["adds"] += [r["adds"] if r["state"] == "TRACKING" else np.inf for r in seen]
    from tracker.eval.metrics import auc_vocap
    for key, acc in (("accuracy", ours_all), ("peer_icp", icp_all), ("ablation_no_refiner", abl_all)):
        if key not in results:
            continue
        per = results[key]["per_object"]
        results[key]["add_auc"] = float(auc_vocap(acc["add"]))
        results[key]["adds_auc"] = float(auc_vocap(acc["adds"]))
        results[key]["recovery_frames_max"] = int(max((max(v["recovery_frames"], default=0) for v in per.values()),
                                                      default=0))
    # speed inside the pipeline, frame arrival to pose out, on the first sequence
    out = Path(os.environ.get("ANY6D_BENCH_OUT", "out/bench"))
    cfg = PipelineConfig(source=f"replay:{recs[0]}", model=None, shape=f"cad:{recs[0] / 'object.glb'}", mask="recording",
                         save_model=None, progress=False, tracker=tcfg,
                         sinks=SinkConfig(pose_log=str(out / "track_poses.jsonl"), video=None, zenoh=False))
    rss0 = _rss_mb()
    pipe = Pipeline(cfg, refiner=refiner)
    st = pipe.run()
    stages = {k: latency(v) for k, v in st.stages_ms.items()}
    results["speed"] = {"latency_ms": latency(st.latencies_ms[1:]), "rss_mb": _rss_mb(), "rss_mb_before": rss0,
                        "stages_ms": {k: {"p50": v["p50"], "p99": v["p99"]} for k, v in stages.items()},
                        "frames": st.frames, "tracker_only_latency_ms": latency(lat)}
    if args.soak:
        results["soak"] = soak(recs[0], tcfg, refiner, args.soak_frames, out)
    emit("track", {"objects": list(OBJECTS[: args.objects]), "frames": args.frames, "profile": "mixed (smooth, fast "
                   "up to 0.5 m/s and 180 deg/s, smooth, partial exit), 2 hand/gripper passes, one 30-frame full "
                   "occlusion, lighting change, stereo depth noise", "init": "GT pose at frame 0",
                   "refiner": refiner is not None, "scored_frames": "object visible >= 200 px; LOST frames count "
                   "as misses", "resolution": "640x480"}, results, args.json_path)
    return 0


def soak(rec: Path, tcfg, refiner, frames: int, out: Path) -> dict:
    """Loop the recording through the full pipeline for `frames` frames: RSS growth and lost poses."""
    from tracker.pipeline import Pipeline, PipelineConfig, SinkConfig
    from tracker.sinks.posefile import read_pose_log
    log = out / "soak_poses.jsonl"
    if log.exists():
        log.unlink()
    cfg = PipelineConfig(source=f"replay:{rec}", loop=True, shape=f"cad:{rec / 'object.glb'}", mask="recording",
                         save_model=None, progress=False, max_frames=frames, tracker=tcfg,
                         sinks=SinkConfig(pose_log=str(log), video=None, zenoh=False))
    samples = []

    class _Probe:
        def write(self, est, frame=None):
            if est.frame_index % 500 == 0:
                samples.append(_rss_mb())

        def update_status(self, s):
            pass

        def close(self):
            pass

    from tracker.pipeline import make_sinks
    sinks = make_sinks(cfg.sinks, []) + [_Probe()]
    st = Pipeline(cfg, sinks=sinks, refiner=refiner).run()
    n_log = len(read_pose_log(log))
    base = samples[min(2, len(samples) - 1)] if samples else _rss_mb()
    return {"frames": st.frames, "rss_mb_start": base, "rss_mb_end": _rss_mb(),
            "rss_growth": (_rss_mb() - base) / base if base else 0.0, "lost_poses": st.frames - n_log}
