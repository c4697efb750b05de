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

MODEL_FREE_OBJECTS = ("003_cracker_box", "004_sugar_box", "006_mustard_bottle")
OBJECTS = ("003_cracker_box", "004_sugar_box", "005_tomato_soup_can", "006_mustard_bottle", "010_potted_meat_can")


def spec_for(name: str, frames: int, seed: int, extra: str = "") -> str:
    return (f"object=ycb:{name},frames={frames},profile=mixed,occluders=2,full_occlusion=30,seed={seed},"
            f"distance=0.6" + (f",{extra.strip(',')}" if extra.strip(",") else ""))


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


DECISIONS = ("lost", "low", "retry", "ok")


def decision(conf: float, tcfg) -> str:
    """Which way a confidence sends the tracker: below hard, below soft, below the refiner retry, or fine."""
    if conf < tcfg.hard_conf:
        return "lost"
    if conf < tcfg.soft_conf:
        return "low"
    if conf < tcfg.retry_conf:
        return "retry"
    return "ok"


def _full_silhouette_px(model, T, intr, renderer) -> int:
    return int(renderer.render(model.mesh, T, intr, shade=False).mask[0].sum())


def track_sequence(rec: Path, tracker_factory, init: str = "register", pace: bool = True, check_scores=None,
                   refiner=None):
    """Run a tracker over a recording, initialised from a registration on frame 0's mask (init="register",
    cad: of the recording's mesh) or from the GT pose (init="gt"). With pace, frames are handed over at
    the recording's camera rate (never dropped: a late frame goes in at once). Per-frame errors, states,
    latency; with check_scores (a TrackerConfig) the sparse and dense confidence of each tracked pose."""
    from devices import open_source
    from tracker.register.anchor import register
    from tracker.core.types import Observation
    from tracker.eval.metrics import add, adds
    from tracker.model.object_model import ObjectModel, load_mesh
    from tracker.stage.render import default_renderer
    from tracker.model.shape import parse_shape
    meta = json.loads((rec / "meta.json").read_text())
    name = next(iter(meta["objects"]))
    model = ObjectModel(name, load_mesh(rec / "object.glb", units="m"))
    pts = model.sample_points(1000)
    renderer = default_renderer()
    ends = [b for _, b in meta.get("full_occlusion", [])]
    rows, info, silhouettes = [], {}, []
    tr = None
    with open_source(f"replay:{rec}") as src:
        t_wall = s0 = None
        cpu0 = None
        check_cpu = 0.0
        for f in src:
            gt = f.gt[name]
            if tr is None:
                if init == "gt":
                    tr = tracker_factory(model)
                    tr.init(gt, f.stamp_ns)
                else:
                    t = time.perf_counter()
                    reg = register(Observation.of(f.rgb, f.depth, f.intrinsics.K, f.mask),
                                   parse_shape(f"cad:{rec / 'object.glb'}"),
                                   refiner, name=name, stamp_ns=f.stamp_ns)
                    info["register_s"] = time.perf_counter() - t
                    info["register_add_mm"] = add(reg.T_cam_obj, gt, pts) * 1e3
                    model = reg.model
                    tr = tracker_factory(model)
                    tr.init(reg.T_cam_obj, f.stamp_ns)
                cpu0 = time.process_time()
                t_wall, s0 = time.perf_counter(), f.stamp_ns
            elif pace:
                due = t_wall + (f.stamp_ns - s0) * 1e-9
                now = time.perf_counter()
                if now < due:
                    time.sleep(due - now)
            was = tr.state.value if hasattr(tr, "state") else "TRACKING"
            c_step = time.thread_time()
            est = tr.step(f)
            c_step = (time.thread_time() - c_step) * 1e3
            vis = int(f.mask.sum()) if f.mask is not None else -1
            row = {"index": f.index, "add": add(est.T_cam_obj, gt, pts), "adds": adds(est.T_cam_obj, gt, pts),
                   "state": est.state.value, "was": was, "visible_px": vis, "latency_ms": est.latency_ms,
                   "step_cpu_ms": c_step,
                   "stages": dict(est.stages_ms)}
            if any(b - 5 <= f.index <= b + 45 for b in ends):
                silhouettes.append((row, gt, f.intrinsics))   # rendered after the run: not on its clock
            if check_scores is not None and was == "TRACKING":
                c_chk = time.process_time()
                from tracker.stage.score import score_poses
                from tracker.stage.sparse import sparse_score
                K = f.intrinsics.K
                from tracker.core.types import clean_depth
                depth = clean_depth(f.depth)
                row["conf_sparse"] = sparse_score(model, f.rgb, depth, K, est.T_cam_obj).confidence
                row["conf_dense"] = score_poses(model, f.rgb, depth, K, est.T_cam_obj)[0].confidence
                check_cpu += time.process_time() - c_chk   # the bench's own check is not the tracker's CPU
            rows.append(row)
        info["cpu_s"] = time.process_time() - cpu0 - check_cpu if cpu0 is not None else 0.0
    if hasattr(tr, "close"):
        tr.close()
    for row, gt, intr in silhouettes:
        row["full_px"] = _full_silhouette_px(model, gt, intr, renderer)
    if hasattr(tr, "stats"):
        info["tracker_stats"] = {k: v for k, v in vars(tr.stats).items() if isinstance(v, (int, float))}
    return model, rows, meta, info


def score_rows(rows, model, meta, min_visible_px: int = 200, visible_again: float = 0.3) -> dict:
    """AUCs over frames where the object is visible (LOST counts as a miss); recovery frames from the
    first frame the object is >= visible_again of its silhouette visible after a full occlusion to the
    first TRACKING frame within 0.1 d; false re-acquisitions: LOST -> TRACKING onto a pose with ADD > 0.1 d."""
    from tracker.eval.metrics import auc_vocap
    d = model.diameter
    seen = [r for r in rows if r["visible_px"] >= min_visible_px]
    # a LOST frame carries no pose a consumer may use: count it as a miss
    add_e = [r["add"] if r["state"] == "TRACKING" else np.inf for r in seen]
    adds_e = [r["adds"] if r["state"] == "TRACKING" else np.inf for r in seen]
    rec_frames = []
    for a, b in meta.get("full_occlusion", []):
        back = next((r["index"] for r in rows if r["index"] >= b - 5 and r.get("full_px", 0) > 0
                     and r["visible_px"] >= visible_again * r["full_px"]), None)
        if back is None:
            continue
        ok = next((r["index"] for r in rows if r["index"] >= back and r["state"] == "TRACKING"
                   and r["add"] < 0.1 * d), None)
        rec_frames.append((ok - back) if ok is not None else len(rows))
    false_re = sum(1 for r in rows if r["was"] == "LOST" and r["state"] == "TRACKING" and r["add"] > 0.1 * d)
    wrong = sum(1 for r in rows if r["state"] == "TRACKING" and r["add"] > 0.1 * d and r["visible_px"] >= min_visible_px)
    out = {"add_auc": float(auc_vocap(add_e)), "adds_auc": float(auc_vocap(adds_e)),
           "recovery_frames": rec_frames, "false_reacquisitions": false_re, "tracking_wrong_frames": wrong,
           "frames_scored": len(seen), "frames": len(rows),
           "tracking_fraction": float(np.mean([r["state"] == "TRACKING" for r in rows]))}
    return out


def agreement(rows, tcfg) -> dict:
    """Decision agreement of the sparse and the dense score on the tracked poses."""
    pairs = [(decision(r["conf_sparse"], tcfg), decision(r["conf_dense"], tcfg)) for r in rows if "conf_sparse" in r]
    if not pairs:
        return {"frames": 0}
    same = float(np.mean([a == b for a, b in pairs]))
    # what the tracker decides: the sparse score, re-checked densely within score_margin of a threshold
    rows_s = [r for r in rows if "conf_sparse" in r]
    recheck = [min(abs(r["conf_sparse"] - t) for t in tcfg.thresholds) < tcfg.score_margin for r in rows_s]
    used = [r["conf_dense"] if c else r["conf_sparse"] for r, c in zip(rows_s, recheck)]
    same_used = float(np.mean([decision(u, tcfg) == decision(r["conf_dense"], tcfg) for u, r in zip(used, rows_s)]))
    diff = np.abs([r["conf_sparse"] - r["conf_dense"] for r in rows if "conf_sparse" in r])
    return {"frames": len(pairs), "same_decision": same, "same_decision_with_recheck": same_used,
            "dense_recheck_fraction": float(np.mean(recheck)), "abs_diff_median": float(np.median(diff)),
            "abs_diff_p99": float(np.percentile(diff, 99)),
            "confusion": {f"{a}->{b}": sum(1 for p in pairs if p == (a, b)) for a in DECISIONS for b in DECISIONS
                          if sum(1 for p in pairs if p == (a, b))}}


class IcpTracker:
    """The classical peer: point-to-plane ICP from the previous pose, every frame, no colour, no loss logic."""

    def __init__(self, model):
        from tracker.stage.icp import IcpConfig
        self.model, self.T, self.cfg = model, None, IcpConfig(iterations=12)

    def init(self, T, stamp_ns=0):
        self.T = np.asarray(T, float).copy()

    def step(self, frame):
        from tracker.stage.icp import icp
        from tracker.core.types import PoseEstimate, TrackState, clean_depth
        t0 = time.perf_counter()
        depth = clean_depth(frame.depth)
        res = icp(self.model, depth, frame.intrinsics.K, self.T, self.cfg)
        if np.isfinite(res.rmse_m):
            self.T = res.T
        return PoseEstimate(self.model.name, self.T.copy(), res.inlier_fraction, TrackState.TRACKING, frame.stamp_ns,
                            frame.index, (time.perf_counter() - t0) * 1e3)


def _case(recs, factory, refiner, init, pace, check=None) -> tuple[dict, list, dict]:
    """Track every recording with one tracker kind; per-object figures, pooled AUCs, all frame rows."""
    from tracker.eval.metrics import auc_vocap
    per, pooled, all_rows, cpu, regs = {}, {"add": [], "adds": []}, [], 0.0, []
    stats: dict = {}
    for rec in recs:
        model, rows, meta, info = track_sequence(rec, factory, init=init, pace=pace, check_scores=check,
                                                 refiner=refiner)
        s = score_rows(rows, model, meta)
        s.update({k: v for k, v in info.items() if k in ("register_s", "register_add_mm")})
        per[model.name] = s
        for k, v in info.get("tracker_stats", {}).items():
            stats[k] = stats.get(k, 0) + v
        seen = [r for r in rows if r["visible_px"] >= 200]
        pooled["add"] += [r["add"] if r["state"] == "TRACKING" else np.inf for r in seen]
        pooled["adds"] += [r["adds"] if r["state"] == "TRACKING" else np.inf for r in seen]
        all_rows += rows
        cpu += info["cpu_s"]
        if "register_s" in info:
            regs.append(info["register_s"])
    out = {"add_auc": float(auc_vocap(pooled["add"])), "adds_auc": float(auc_vocap(pooled["adds"])),
           "recovery_frames_max": int(max((max(v["recovery_frames"], default=0) for v in per.values()), default=0)),
           "false_reacquisitions": int(sum(v["false_reacquisitions"] for v in per.values())),
           "tracking_wrong_frames": int(sum(v["tracking_wrong_frames"] for v in per.values())),
           "per_object": per, "tracker_stats": stats}
    if regs:
        out["register_s_median"] = float(np.median(regs))
    sp = _speed(all_rows)
    sp["cpu_ms_per_frame"] = cpu * 1e3 / max(len(all_rows), 1)
    return out, all_rows, sp


def _speed(rows) -> dict:
    lat = [r["latency_ms"] for r in rows]
    states = {}
    for r in rows:
        for k, v in r["stages"].items():
            states.setdefault(k, []).append(v)
    lost = [r["latency_ms"] for r in rows if r["state"] == "LOST" or r["was"] == "LOST"]
    cpu = [r["step_cpu_ms"] for r in rows]
    return {"latency_ms": dict(latency(lat), max=float(max(lat)) if lat else float("nan")),
            # CPU time of the frame loop's thread in the step: what the step costs when it has a core
            "step_cpu_ms": dict(latency(cpu), max=float(max(cpu)) if cpu else float("nan")),
            "latency_ms_lost_frames": dict(latency(lost), max=float(max(lost)) if lost else float("nan")),
            "stages_ms": {k: {"p50": latency(v)["p50"], "p99": latency(v)["p99"], "max": float(max(v)),
                              "frames": len(v)} for k, v in sorted(states.items())},
            "frames": len(rows)}


def run(args) -> int:
    from dataclasses import replace
    from tracker.pipeline import Pipeline, PipelineConfig, SinkConfig
    from tracker.stage.refiner import Refiner
    from tracker.core.config import SpecError
    from tracker.sim.synthetic import resolve
    from tracker.stage.threads import pin_threads
    from tracker.track.tracker import Tracker, TrackerConfig
    pinned = pin_threads()
    load0 = os.getloadavg()[0]
    refiner = None if args.no_refiner else Refiner()
    tcfg = TrackerConfig(use_refiner=refiner is not None)
    dense = replace(tcfg, polish="dense", score="dense")
    pace = not args.no_pace
    if args.objects_per_frame > 1:
        import sys
        from tracker.bench._multi import config as multi_config, run as multi
        try:
            results = multi(args, refiner, tcfg)
        except ValueError as e:   # a spec the multi-object simulator refuses (too few frames, --sim keys)
            print(f"any6d bench track: {e}", file=sys.stderr)
            return 2
        emit("track", dict(multi_config(args), threads=pinned, refiner=refiner is not None), results, args.json_path)
        return 0
    recs = [resolve(spec_for(name, args.frames, seed=100 + i, extra=args.sim))
            for i, name in enumerate(OBJECTS[: args.objects])]
    results: dict = {}
    acc, rows, speed = _case(recs, lambda m: Tracker(m, refiner, tcfg), None, "register", pace, check=tcfg)
    acc["score_agreement"] = agreement(rows, tcfg)
    results["accuracy"] = acc
    results["speed"] = speed
    abl, _, speed_d = _case(recs, lambda m: Tracker(m, refiner, dense), None, "register", pace)
    abl["speed"] = speed_d
    results["ablation_dense"] = abl
    if not args.no_gt_init:
        g, _, _ = _case(recs, lambda m: Tracker(m, refiner, tcfg), None, "gt", pace)
        results["accuracy_gt_init"] = g
    # offline evaluation: each LOST frame waits for its search (what the tracker can do when time is free)
    w, _, _ = _case(recs, lambda m: Tracker(m, refiner, replace(tcfg, recovery="wait")), None, "register", False)
    results["accuracy_offline_wait"] = w
    # the worker at a fixed cost (each search's result handed over recovery_lag_frames frames after its own frame):
    # what the paced case measures, without its dependence on the machine's load, the same run to run
    g, _, _ = _case(recs, lambda m: Tracker(m, refiner, replace(tcfg, recovery="lag")), None, "register", False)
    g["lag_frames"] = tcfg.recovery_lag_frames
    results["accuracy_lag"] = g
    if "difficulty" not in args.sim:
        # the easy simulator (difficulty=easy, the figures before the realistic one) on the same objects and seeds,
        # so that the old figures sit beside the new ones in one run; not where --sim sets an effect the easy
        # simulator does not have (shadow=0: the effect table's rows), which its spec parser refuses
        try:
            easy = [resolve(spec_for(name, args.frames, seed=100 + i, extra=f"{args.sim},difficulty=easy"))
                    for i, name in enumerate(OBJECTS[: args.objects])]
        except SpecError:
            pass
        else:
            e, _, _ = _case(easy, lambda m: Tracker(m, refiner, tcfg), None, "register", pace)
            results["accuracy_easy"] = e
    p, _, speed_p = _case(recs, IcpTracker, None, "gt", False)
    p["speed"] = {"latency_ms": speed_p["latency_ms"], "cpu_ms_per_frame": speed_p["cpu_ms_per_frame"]}
    results["peer_icp"] = p
    if args.model_free:
        # turns of 360 deg and more about the vertical axis, where the anchor's hidden side comes into view
        from tracker.bench._model_free import run as model_free
        mf_recs = [resolve(f"object=ycb:{name},frames={args.frames},profile=turn,occluders=1,seed={100 + i},"
                           f"distance=0.6" + (f",{args.sim.strip(',')}" if args.sim.strip(",") else ""))
                   for i, name in enumerate(MODEL_FREE_OBJECTS[: args.model_free])]
        results.update(model_free(mf_recs, refiner, tcfg))
    # the whole pipeline (frame arrival to pose out, sinks included) on the first sequence, in real time
    out = Path(os.environ.get("ANY6D_BENCH_OUT", "out/bench"))
    cfg = PipelineConfig(source=f"replay:{recs[0]}", realtime=True, model=None, shape=f"cad:{recs[0] / 'object.glb'}",
                         mask="recording", save_model=None, progress=False, tracker=tcfg,
                         sinks=SinkConfig(pose_log=str(out / "track_poses.jsonl"), video=None, zenoh=False))
    rss0 = _rss_mb()
    st = Pipeline(cfg, refiner=refiner).run()
    results["speed"]["pipeline_realtime"] = {
        "latency_ms": dict(latency(st.latencies_ms), max=float(max(st.latencies_ms, default=float("nan")))),
        "frames": st.frames, "dropped_after_registration": st.dropped - st.dropped_at_register,
        "published_fraction": st.published_fraction(), "register_s": st.register_s,
        "stages_ms": {k: {"p50": latency(v)["p50"], "p99": latency(v)["p99"]} for k, v in st.stages_ms.items()}}
    # wall-clock figures depend on what else runs: the 1-minute load average at the start and the end
    results["speed"]["load_average"] = [load0, os.getloadavg()[0]]
    results["speed"]["rss_mb"] = _rss_mb()
    results["speed"]["rss_mb_before"] = rss0
    if args.soak:
        results["soak"] = soak(recs[0], tcfg, refiner, args.soak_frames, out, realtime=not args.no_pace)
    emit("track", {"objects": list(OBJECTS[: args.objects]), "frames": args.frames, "profile": "mixed (smooth, fast "
                   "up to 0.5 m/s and 180 deg/s, smooth, partial exit), 2 hand/gripper passes, one 30-frame full "
                   "occlusion, lighting change, stereo depth noise",
                   "init": "registration on frame 0's mask (cad: of the recording's mesh); accuracy_gt_init: GT pose",
                   "paced": "frames handed over at the camera rate (30 fps), never dropped" if pace else "no",
                   "tracker": {"polish": tcfg.polish, "score": tcfg.score, "recovery": tcfg.recovery},
                   "threads": pinned, "refiner": refiner is not None,
                   "scored_frames": "object visible >= 200 px; LOST frames count as misses",
                   "recovery_frames": "from the first frame >= 30% of the silhouette is visible after a full "
                   "occlusion to the first TRACKING frame within 0.1 d", "resolution": "640x480"},
         results, args.json_path)
    return 0


def soak(rec: Path, tcfg, refiner, frames: int, out: Path, realtime: bool = True) -> dict:
    """Loop the recording through the full pipeline for `frames` frames (at the camera rate, dropping
    stale frames, with the recovery worker on): RSS growth, lost poses, states, leftover threads."""
    from tracker.pipeline import Pipeline, PipelineConfig, SinkConfig
    from tracker.sinks.posefile import read_pose_log
    log = out / "soak_poses.jsonl"
    if log.exists():
        log.unlink()
    cfg = PipelineConfig(source=f"replay:{rec}", loop=True, realtime=realtime, shape=f"cad:{rec / 'object.glb'}",
                         mask="recording",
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
    import threading
    left = [t.name for t in threading.enumerate() if t.name.startswith("any6d-recovery")]
    return {"frames": st.frames, "rss_mb_start": base, "rss_mb_end": _rss_mb(),
            "rss_growth": (_rss_mb() - base) / base if base else 0.0, "lost_poses": st.frames - n_log,
            "states": st.states, "dropped": st.dropped, "recovery_threads_left": left}
