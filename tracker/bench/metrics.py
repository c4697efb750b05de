"""Reproduce the published ADD / ADD-S AUC of YCB-Video keyframe results, to validate tracker.eval.metrics.

Every method folder under poses/ (except ground_truth) is scored on the 14,025 keyframe instances of the 56
test object-sequences: ADD for all objects, ADD-S for all objects, AUC over 0-10 cm with the YCB-Video
toolbox's VOCap integration. All-zero lines (no estimate) count as failures.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from tracker.bench import common
from tracker.eval import datasets as D
from tracker.eval import metrics as M

# (ADD AUC, ADD-S AUC) from the PoseCNN paper (RSS 2018), all objects.
PUBLISHED = {"posecnn_rss2018": (53.7, 75.9), "posecnn_icp_rss2018": (79.3, 93.0)}
TOLERANCE = 0.2


def score_method(gt: D.GroundTruth, estimates: list[D.Estimate], workers: int = 1) -> dict:
    """ADD and ADD-S errors of one method, pooled and per object, with their AUCs."""
    pairs, _ = D.match(gt, estimates)
    by_obj: dict[str, list[tuple[np.ndarray, np.ndarray | None]]] = {}
    for g, e in pairs:
        by_obj.setdefault(g.obj, []).append((g.T_cam_obj, None if e is None else e.T_cam_obj))
    add_all, adds_all, adds_or_add, per_obj = [], [], [], {}
    for name, rows in sorted(by_obj.items()):
        obj = gt.objects.get(name)
        if obj is None:
            raise ValueError(f"{gt.root}: no model points for {name} (points/{name}.xyz)")
        Tg = np.stack([r[0] for r in rows])
        Te = np.stack([np.full((4, 4), np.nan) if r[1] is None else r[1] for r in rows])
        a = M.add_batch(Te, Tg, obj.points)
        s = M.adds_batch(Te, Tg, obj.points, workers=workers)
        add_all.append(a)
        adds_all.append(s)
        adds_or_add.append(s if obj.symmetric else a)
        per_obj[name] = {"n": len(rows), "add_auc": M.auc_vocap(a), "adds_auc": M.auc_vocap(s)}
    a, s, x = (np.concatenate(v) for v in (add_all, adds_all, adds_or_add))
    return {"add_auc": M.auc_vocap(a), "adds_auc": M.auc_vocap(s),
            "add_auc_trapz": M.auc_trapezoid(a), "adds_auc_trapz": M.auc_trapezoid(s),
            "add_or_adds_auc": M.auc_vocap(x), "adds_lt_2cm": M.recall(s, 0.02),
            "n_instances": int(a.size), "n_missing": int(np.count_nonzero(~np.isfinite(a))),
            "per_object": per_obj}


def run(args) -> int:
    root = Path(args.ycbv_keyframes)
    if not (root / "poses" / "ground_truth").is_dir():
        print(f"bench metrics: {root}/poses/ground_truth not found", flush=True)
        return 2
    gt = D.read_ycbv_keyframes(root)
    methods = sorted(p.name for p in (root / "poses").iterdir() if p.is_dir() and p.name != "ground_truth")
    if args.methods:
        unknown = set(args.methods) - set(methods)
        if unknown:
            print(f"bench metrics: no method folder {sorted(unknown)} under {root / 'poses'}", flush=True)
            return 2
        methods = [m for m in methods if m in args.methods]
    results, failed = {}, []
    for m in methods:
        t0 = time.perf_counter()
        r = score_method(gt, D.read_ycbv_estimates(root / "poses" / m), args.workers)
        r["seconds"] = round(time.perf_counter() - t0, 1)
        if not args.per_object:
            r.pop("per_object")
        if m in PUBLISHED:
            pa, ps = PUBLISHED[m]
            r["published_add_auc"], r["published_adds_auc"] = pa, ps
            r["matches_published"] = bool(abs(r["add_auc"] - pa) <= TOLERANCE and abs(r["adds_auc"] - ps) <= TOLERANCE)
            if not r["matches_published"]:
                failed.append(m)
        results[m] = r
    config = {"ycbv_keyframes": str(root), "max_threshold_m": 0.1, "auc": "YCB-Video toolbox VOCap (add_auc, adds_auc);"
              " FoundationPose 1 mm trapezoid (*_trapz)", "missing_estimate": "failure (infinite error)",
              "add_or_adds_symmetric": sorted(D.YCBV_SYMMETRIC), "tolerance": TOLERANCE,
              "instances": len(gt.instances)}
    common.emit("metrics", config, results, args.json_path)
    return 1 if failed else 0
