"""Model-free against model-based tracking on the same frames: each sequence is registered from its
frame-0 mask with the `depth` shape (online fusion on, and off as an ablation) and with the metric CAD
(`cad:`), tracked, and scored anchor-relative (the model frame tied to the GT object frame at frame 0),
with the GT object's own points. Also the fused model's per-axis size error against the true box."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import trimesh


def _anchor_relative_run(rec: Path, shape_source, refiner, tcfg, fusion_cfg, min_visible_px: int):
    """Register on frame 0, track the rest; per-frame anchor-relative ADD/ADD-S (m) and the final model."""
    from devices import open_source
    from tracker.register.anchor import register
    from tracker.core.types import Observation
    from tracker.eval.metrics import add, adds
    from tracker.track.fusion import ModelFusion
    from tracker.model.object_model import load_mesh
    from tracker.track.tracker import Tracker
    meta = json.loads((rec / "meta.json").read_text())
    name = next(iter(meta["objects"]))
    true = load_mesh(rec / "object.glb", units="m")
    pts = np.asarray(trimesh.sample.sample_surface(true, 1000, seed=0)[0], float)
    rows, tracker, fusion, M = [], None, None, None
    t_reg = 0.0
    with open_source(f"replay:{rec}") as src:
        for f in src:
            gt = f.gt[name]
            if tracker is None:
                t = time.perf_counter()
                reg = register(Observation.of(f.rgb, f.depth, f.intrinsics.K, f.mask), shape_source, refiner, name=name)
                t_reg = time.perf_counter() - t
                M = np.linalg.inv(reg.T_cam_obj) @ gt          # GT object frame -> model frame
                fusion = ModelFusion(reg.model, fusion_cfg, prepare=Tracker.prepare_model) if fusion_cfg else None
                tracker = Tracker(reg.model, refiner, tcfg, fusion=fusion)
                tracker.init(reg.T_cam_obj, f.stamp_ns)
                model0 = reg.model
            was = tracker.state.value
            est = tracker.step(f)
            T = est.T_cam_obj @ M
            vis = int(f.mask.sum()) if f.mask is not None else -1
            rows.append({"add": add(T, gt, pts), "adds": adds(T, gt, pts), "state": est.state.value,
                         "reacquired": was == "LOST" and est.state.value == "TRACKING",
                         "confidence": est.confidence,
                         "visible_px": vis, "latency_ms": est.latency_ms})
    model = fusion.flush() if fusion is not None else tracker.model
    stats = fusion.stats if fusion is not None else None
    if fusion is not None:
        fusion.close()
    return rows, model0, model, M, true, stats, t_reg


def false_reacquisitions(rows: list[dict], diameter: float, min_visible_px: int) -> tuple[int, int]:
    """(re-acquisitions whose pose is off by an ADD above 0.1 x the diameter on their frame; frames the tracker
    reports TRACKING with such an ADD from a re-acquisition on until the next loss, of the frames the AUC
    scores: the object in view; a right re-acquisition that drifts as a hand covers the object counts here)."""
    events = sum(r["reacquired"] and r["add"] > 0.1 * diameter for r in rows)
    frames, after = 0, False
    for r in rows:
        if r["state"] != "TRACKING":
            after = False
            continue
        after = after or r["reacquired"]
        frames += after and r["visible_px"] >= min_visible_px and r["add"] > 0.1 * diameter
    return int(events), int(frames)


def size_error(mesh, M: np.ndarray, true_extents: np.ndarray) -> np.ndarray:
    """Signed per-axis error (fraction) of the model's box, expressed in the GT object frame."""
    Mi = np.linalg.inv(M)
    v = np.asarray(mesh.vertices) @ Mi[:3, :3].T + Mi[:3, 3]
    return (v.max(0) - v.min(0)) / true_extents - 1.0


def diameter(mesh) -> float:
    """The largest distance between two points of the mesh (over its convex hull)."""
    from scipy.spatial.distance import pdist
    return float(pdist(np.asarray(mesh.convex_hull.vertices)).max())


def run(recs: list[Path], refiner, tcfg, min_visible_px: int = 200) -> dict:
    """results.model_free, .model_free_no_fusion and .model_based_cad, on the same recordings."""
    from tracker.eval.metrics import auc_vocap
    from tracker.track.fusion import FusionConfig
    from dataclasses import replace
    from tracker.model.shape import CadShape, DepthShape
    tcfg = replace(tcfg, recovery="wait")   # offline evaluation: each LOST frame waits for its search, as fusion waits
    # the fusion worker is waited for, as a camera's pace would allow it to keep up: repeatable figures
    cases = {"model_free": (lambda rec: DepthShape(), FusionConfig(wait=True)),
             "model_free_no_fusion": (lambda rec: DepthShape(), None),
             "model_based_cad": (lambda rec: CadShape(str(rec / "object.glb")), None)}
    out: dict = {}
    for key, (shape_for, fcfg) in cases.items():
        acc = {"add": [], "adds": []}
        per, size0, size1, lat, false_reacq = {}, [], [], [], np.zeros(2, int)
        for rec in recs:
            rows, m0, m1, M, true, stats, t_reg = _anchor_relative_run(rec, shape_for(rec), refiner, tcfg, fcfg,
                                                                       min_visible_px)
            seen = [r for r in rows if r["visible_px"] >= min_visible_px]
            a = [r["add"] if r["state"] == "TRACKING" else np.inf for r in seen]
            s = [r["adds"] if r["state"] == "TRACKING" else np.inf for r in seen]
            acc["add"] += a
            acc["adds"] += s
            lat += [r["latency_ms"] for r in rows]
            e0, e1 = size_error(m0.mesh, M, true.extents), size_error(m1.mesh, M, true.extents)
            fr = false_reacquisitions(rows, diameter(true), min_visible_px)
            false_reacq += fr
            size0 += list(np.abs(e0))
            size1 += list(np.abs(e1))
            per[rec.name] = {"add_auc": float(auc_vocap(a)), "adds_auc": float(auc_vocap(s)),
                             "size_err_registration": np.round(e0, 4).tolist(), "size_err_final": np.round(e1, 4).tolist(),
                             "register_s": round(t_reg, 2), "tracking_frames": sum(r["state"] == "TRACKING" for r in rows),
                             "reacquisitions": sum(r["reacquired"] for r in rows), "false_reacquisitions": fr[0],
                             "false_reacquisition_frames": fr[1]}
            if stats is not None:
                per[rec.name]["fusion"] = {"keyframes": stats.keyframes, "dropped": stats.dropped,
                                           "version": stats.version, "map_mb": round(stats.map_mb, 1),
                                           "remesh_ms_last": round(stats.last_remesh_ms, 1)}
        from tracker.bench.common import latency
        out[key] = {"add_auc": float(auc_vocap(acc["add"])), "adds_auc": float(auc_vocap(acc["adds"])),
                    "size_err_median": float(np.median(size1)), "size_err_median_at_registration": float(np.median(size0)),
                    "false_reacquisitions": int(false_reacq[0]), "false_reacquisition_frames": int(false_reacq[1]),
                    "tracker_latency_ms": latency(lat), "per_sequence": per}
    return out
