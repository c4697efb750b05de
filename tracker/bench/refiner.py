"""Refiner accuracy and latency on held-out meshes: the stage (refiner then the dense or the tracker's sparse
polish), each part alone, wide inits, real LM-O.

Scenes use the realistic sensor model (tracker/sim/sensor.py) by default; `--sensor easy` renders them with the
easy simulator's sensor, as the figures before SIM_VERSION 4 were."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from tracker.bench.common import emit, latency


def _errors(T, T_gt):
    from tracker.core.geometry import rotation_error_deg
    return rotation_error_deg(T[:3, :3], T_gt[:3, :3]), float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3]) * 1000)


def _summary(errs: list, per_obj: dict | None = None) -> dict:
    e = np.asarray(errs, float).reshape(-1, 2)
    ok = (e[:, 0] <= 5) & (e[:, 1] <= 5)
    out = {"median_rot_deg": float(np.median(e[:, 0])), "median_trans_mm": float(np.median(e[:, 1])),
           "success_5deg_5mm": float(ok.mean()), "n": int(len(e))}
    if per_obj is not None:
        out["per_object"] = {k: _summary(v) for k, v in per_obj.items()}
    return out


def run(args) -> int:
    from tracker.bench._scenes import make_scene, perturb
    from tracker.stage.icp import icp
    from tracker.model.meshes import HELDOUT_SEED0, HELDOUT_YCB, textured_shape, textured_ycb
    from tracker.model.object_model import ObjectModel
    from tracker.stage.refiner import Refiner
    from tracker.stage.render import Renderer

    from tracker.sim.sensor import SensorEffects
    effects = SensorEffects() if args.sensor == "real" else None
    rng = np.random.default_rng(args.seed)
    renderer = Renderer()
    refiner = Refiner(args.model, renderer=renderer)
    objects = [(n, textured_ycb(n, seed=7)) for n in HELDOUT_YCB[: args.objects]]
    objects += [(f"{k}_{HELDOUT_SEED0 + i}", textured_shape(k, HELDOUT_SEED0 + i))
                for i, k in enumerate(("bottle", "superquadric", "blob"))]
    # stage = the refiner, then the dense polish (ICP with the photometric term, registration's polish kind);
    # tracker_stage = the refiner, then the sparse polish, as the tracker's retries and recovery run it
    from tracker.core.types import Observation
    from tracker.stage.stage import Stage
    from tracker.track.tracker import TrackerConfig
    tracker_stage_cfg = TrackerConfig(use_refiner=True).stage()
    methods = ("stage", "refiner_only", "icp", "polish", "stage_wide", "icp_wide", "polish_wide", "tracker_stage",
               "tracker_stage_wide")
    errs = {m: [] for m in methods}
    per = {m: {} for m in methods}
    stage_ms = []
    occl = []
    for name, mesh in objects:
        model = ObjectModel(name, mesh)
        d = model.diameter
        tracker_stage = Stage(model, tracker_stage_cfg, refiner, renderer)
        for _ in range(args.cases):
            sc = make_scene(mesh, rng, renderer, effects=effects)
            occl.append(sc.occlusion)
            inits = {"n": perturb(rng, sc.T_gt, 15.0, 0.1 * d), "w": perturb(rng, sc.T_gt, 30.0, 0.2 * d)}
            for m in methods:
                T0 = inits["w" if m.endswith("wide") else "n"]
                t = time.perf_counter()
                if m.startswith("tracker_stage"):
                    T = tracker_stage.run(Observation.of(sc.rgb, sc.depth, sc.K), T0, refine_iters=args.iters,
                                          score=None).poses[0]
                elif m.startswith("stage"):
                    T = refiner.refine(model, sc.rgb, sc.depth, sc.K, T0, iterations=args.iters)
                    T = icp(model, sc.depth, sc.K, T, renderer=renderer, rgb=sc.rgb).T
                    if m == "stage":
                        stage_ms.append((time.perf_counter() - t) * 1e3)
                elif m.startswith("polish"):
                    T = icp(model, sc.depth, sc.K, T0, renderer=renderer, rgb=sc.rgb).T
                elif m == "refiner_only":
                    T = refiner.refine(model, sc.rgb, sc.depth, sc.K, T0, iterations=5)
                else:  # plain point-to-plane ICP, depth only
                    T = icp(model, sc.depth, sc.K, T0, renderer=renderer).T
                e = _errors(T, sc.T_gt)
                errs[m].append(e)
                per[m].setdefault(name, []).append(e)
    results = {
        "heldout": _summary(errs["stage"], per["stage"]),
        "refiner_only": _summary(errs["refiner_only"], per["refiner_only"]),
        "icp": _summary(errs["icp"], per["icp"]),
        "polish_only": _summary(errs["polish"], per["polish"]),
        "heldout_wide": _summary(errs["stage_wide"], per["stage_wide"]),
        "icp_wide": _summary(errs["icp_wide"], per["icp_wide"]),
        "polish_only_wide": _summary(errs["polish_wide"], per["polish_wide"]),
        "tracker_stage": _summary(errs["tracker_stage"], per["tracker_stage"]),
        "tracker_stage_wide": _summary(errs["tracker_stage_wide"], per["tracker_stage_wide"]),
        "stage_ms_per_hypothesis": latency(stage_ms),
    }
    # network latency at batch 1 and 32 on the configured threads
    S, C = refiner.S, refiner.contract.C
    for b in (1, 32):
        x = np.random.default_rng(0).random((b, C, S, S), dtype=np.float32)
        for _ in range(5):
            refiner.infer(x, x)
        ts = []
        for _ in range(60 if b == 1 else 15):
            t = time.perf_counter()
            refiner.infer(x, x)
            ts.append((time.perf_counter() - t) * 1e3)
        results[f"latency_b{b}"] = {"latency_ms": latency(ts), "per_pair_ms": float(np.median(ts)) / b}
    if args.lmo:
        results["lmo_real"] = lmo(args.lmo, refiner, renderer, args.iters, rng)
    cfg = {"model": str(refiner.path), "S": S, "sensor": args.sensor, "cases_per_object": args.cases, "objects": [n for n, _ in objects],
           "occlusion_range": [0.2, 0.4], "occlusion_mean": float(np.mean(occl)), "init": "15 deg / 0.1 diameter",
           "init_wide": "30 deg / 0.2 diameter",
           "stage": f"refiner x{args.iters}, then the dense polish (point-to-plane ICP + photometric term)",
           "tracker_stage": f"refiner x{args.iters}, then the tracker's polish ({tracker_stage_cfg.polish})",
           "polish_only": "the polish alone", "refiner_only": "refiner x5",
           "threads": refiner.session.get_session_options().intra_op_num_threads}
    emit("refiner", cfg, results, args.json_path)
    return 0


def lmo(path: str, refiner, renderer, iters: int, rng) -> dict:
    """ADD on the real LM-O frame from 10 deg / 15 mm off the ground truth: the stage, the polish alone, ICP."""
    from devices import open_source
    from tracker.bench._scenes import perturb
    from tracker.eval.metrics import add
    from tracker.stage.icp import icp
    from tracker.model.object_model import ObjectModel, load_mesh
    root = Path(path)
    with open_source(f"replay:{root}") as src:
        frame = next(iter(src))
    out = {}
    for oid in (5, 6, 8, 9, 12):
        name = f"obj_{oid:06d}"
        T_gt = frame.gt[name]
        model = ObjectModel(name, load_mesh(root / "models" / f"{name}.ply", units="mm"))
        pts = model.sample_points(2000)
        vals, icp_vals, ref_vals = [], [], []
        for k in range(5):
            T0 = perturb(rng, T_gt, 10.0, 0.015, exact=True)
            T = icp(model, frame.depth, frame.intrinsics.K, T0, renderer=renderer, rgb=frame.rgb).T
            T_r = refiner.refine(model, frame.rgb, frame.depth, frame.intrinsics.K, T0, iterations=iters)
            T_r = icp(model, frame.depth, frame.intrinsics.K, T_r, renderer=renderer, rgb=frame.rgb).T
            ref_vals.append(add(T_r, T_gt, pts) * 1000)
            vals.append(add(T, T_gt, pts) * 1000)
            icp_vals.append(add(icp(model, frame.depth, frame.intrinsics.K, T0, renderer=renderer).T, T_gt, pts) * 1000)
        out[str(oid)] = {"add_mm": float(np.median(ref_vals)), "icp_add_mm": float(np.median(icp_vals)),
                         "polish_only_add_mm": float(np.median(vals))}
    return out
