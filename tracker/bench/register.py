"""Anchor registration from damaged image-to-3D-like meshes (size, ADD-S, chamfer), relative pose across
large viewpoint changes (ADD / ADD-S AUC), the paper's ablations, timing, and the real DexYCB frame."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from tracker.bench.common import emit


def add_arguments(p) -> None:
    p.add_argument("--objects", type=int, default=8, help="held-out YCB meshes (plus 2 unseen procedural)")
    p.add_argument("--cases", type=int, default=2, help="anchors per object")
    p.add_argument("--pairs", type=int, default=2, help="relative-pose pairs per object")
    p.add_argument("--dexycb", default=None, help="../shared/data/real/dexycb_mustard")
    p.add_argument("--with-refiner", action="store_true", help="put the ONNX refiner in the stage (off by default)")
    p.add_argument("--seed", type=int, default=0)


def damage(mesh: trimesh.Trimesh, rng: np.random.Generator):
    """O_N as image-to-3D gives it: random frame, +-10% per-axis stretch, smoothing, vertex noise, [-1, 1].

    Returns the damaged mesh and the per-axis factors that turn it back into the metric object."""
    from tracker.geometry import random_rotation
    from tracker.shape import normalise
    R = random_rotation(rng)
    stretch = rng.uniform(0.9, 1.1, 3)
    m = mesh.copy()
    m.vertices = (np.asarray(m.vertices) @ R.T) * stretch
    try:
        trimesh.smoothing.filter_laplacian(m, iterations=2)
    except Exception:
        pass
    m.vertices += rng.normal(scale=0.003 * float(np.max(m.extents)), size=m.vertices.shape)
    n = normalise(m)
    k = 2.0 / float(np.max(m.extents))
    return n, 1.0 / (k * stretch)


def _posed(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def _adds_between(est_pts: np.ndarray, gt_pts: np.ndarray) -> float:
    return float(cKDTree(est_pts).query(gt_pts)[0].mean())


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    return 0.5 * float(cKDTree(a).query(b)[0].mean() + cKDTree(b).query(a)[0].mean())


def run(args) -> int:
    from tracker.anchor import RegisterConfig, estimate, register
    from tracker.bench._scenes import make_scene
    from tracker.geometry import inv_T, make_T, rotvec_to_mat
    from tracker.meshes import HELDOUT_SEED0, HELDOUT_YCB, textured_shape, textured_ycb
    from tracker.object_model import ObjectModel
    from tracker.refiner import Refiner
    from tracker.render import Renderer
    from tracker.shape import MeshShape
    from tracker.eval.metrics import auc_vocap

    rng = np.random.default_rng(args.seed)
    renderer = Renderer()
    refiner = Refiner(renderer=renderer) if args.with_refiner else None
    objs = [(n, textured_ycb(n, seed=11)) for n in HELDOUT_YCB[: args.objects]]
    objs += [(f"{k}_{HELDOUT_SEED0 + 20 + i}", textured_shape(k, HELDOUT_SEED0 + 20 + i))
             for i, k in enumerate(("box", "bottle"))]
    variants = {"full": RegisterConfig(use_refiner=refiner is not None), "coarse_only": RegisterConfig(coarse_keep=1, inplane_deg=(0.0,), viewpoints=0,
                                                                         use_refiner=False, use_icp=False,
                                                                         use_size_refinement=False),
                "no_axis_alignment": RegisterConfig(use_axis_alignment=False),
                "no_size_refinement": RegisterConfig(use_size_refinement=False)}
    stats = {v: {"size": [], "adds_ok": [], "chamfer": [], "time": []} for v in variants}
    rel_add, rel_adds, est_times = {v: [] for v in ("full",)}, {"full": []}, []
    tmp = Path("out/bench/register_meshes")
    tmp.mkdir(parents=True, exist_ok=True)
    for name, mesh in objs:
        gt_model = ObjectModel(name, mesh)
        gt_pts = gt_model.sample_points(1500)
        gt_ext = np.sort(trimesh.bounds.oriented_bounds(mesh.vertices)[1])
        d = gt_model.diameter
        for c in range(args.cases):
            sc = make_scene(mesh, rng, renderer, occlusion=(0.0, 0.15))
            o_n, _ = damage(mesh, rng)
            path = tmp / f"{name}_{c}.glb"
            o_n.export(str(path))
            for v, cfg in variants.items():
                t0 = time.perf_counter()
                reg = register(sc.rgb, sc.depth, sc.K, sc.visible, MeshShape(str(path)),
                               refiner if cfg.use_refiner else None, cfg)
                dt = time.perf_counter() - t0
                est_pts = _posed(reg.model.sample_points(1500), reg.T_cam_obj)
                gt_posed = _posed(gt_pts, sc.T_gt)
                s = stats[v]
                # per-axis size error: oriented-box extents of the registered model against the GT's
                ext = np.sort(trimesh.bounds.oriented_bounds(reg.model.mesh.vertices)[1])
                s["size"].append(float(np.median(np.abs(ext / gt_ext - 1))))
                s["adds_ok"].append(_adds_between(est_pts, gt_posed) < 0.1 * d)
                s["chamfer"].append(_chamfer(est_pts, gt_posed) * 1000)
                s["time"].append(dt)
                if v == "full":
                    full_reg, anchor = reg, sc
        # relative pose: anchor (registered above) -> a query seen from >= 90 deg away with 30% occlusion
        for _ in range(args.pairs):
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            R_q = rotvec_to_mat(axis * np.radians(rng.uniform(90, 150))) @ anchor.T_gt[:3, :3]
            T_q = make_T(R_q, anchor.T_gt[:3, 3] + rng.normal(scale=0.03, size=3))
            try:
                q = make_scene(mesh, rng, renderer, occlusion=(0.25, 0.35), T_gt=T_q)
            except RuntimeError:
                continue
            t0 = time.perf_counter()
            T_est, _ = estimate(full_reg.model, q.rgb, q.depth, q.K, q.visible, refiner)
            est_times.append(time.perf_counter() - t0)
            T_rel = T_est @ inv_T(full_reg.T_cam_obj)
            T_pred = T_rel @ anchor.T_gt  # the GT object carried by the estimated relative pose
            rel_add["full"].append(float(np.linalg.norm(_posed(gt_pts, T_pred) - _posed(gt_pts, q.T_gt), axis=1).mean()))
            rel_adds["full"].append(_adds_between(_posed(gt_pts, T_pred), _posed(gt_pts, q.T_gt)))
    res = {}
    for v, s in stats.items():
        res[v if v != "full" else "synthetic"] = {"size_err_median": float(np.median(s["size"])),
                                                  "adds_success": float(np.mean(s["adds_ok"])),
                                                  "chamfer_mm_median": float(np.median(s["chamfer"])),
                                                  "register_s_p50": float(np.median(s["time"])), "n": len(s["size"])}
    res["relative"] = {"adds_auc": float(auc_vocap(rel_adds["full"])), "add_auc": float(auc_vocap(rel_add["full"])),
                       "pairs": len(rel_add["full"]), "add_mm_median": float(np.median(rel_add["full"]) * 1000)}
    res["timing"] = {"register_s_p50": float(np.median(stats["full"]["time"])),
                     "estimate_s_p50": float(np.median(est_times)) if est_times else None}
    if args.dexycb:
        res["dexycb"] = dexycb(Path(args.dexycb), refiner)
    emit("register", {"objects": [n for n, _ in objs], "cases_per_object": args.cases, "refiner": refiner is not None,
                      "damage": "random frame, +-10% per-axis stretch, laplacian smoothing, vertex noise, [-1,1]",
                      "relative": ">= 90 deg viewpoint change, 25-35% query occlusion"}, res, args.json_path)
    return 0


def dexycb(root: Path, refiner) -> dict:
    """The real DexYCB frame: size and chamfer against the GT points for mesh: and depth shapes."""
    import cv2
    from devices.formats import read_xyz
    from tracker.anchor import register
    from tracker.shape import DepthShape, MeshShape
    rgb = cv2.cvtColor(cv2.imread(str(root / "color.png")), cv2.COLOR_BGR2RGB)
    depth = cv2.imread(str(root / "depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0
    lab = np.load(root / "labels.npz")
    seg = lab["seg"]
    ids = sorted(int(i) for i in np.unique(seg) if i not in (0, 255))
    T_gt = np.eye(4)
    T_gt[:3, :] = lab["pose_y"][ids.index(5)]
    K = np.array([[616.64, 0, 308.55], [0, 616.26, 248.52], [0, 0, 1]])
    pts_path = root.parent.parent / "metrics" / "ycbv_keyframes" / "points" / "006_mustard_bottle.xyz"
    gt_pts = _posed(read_xyz(pts_path), T_gt)
    gt_ext = np.sort(trimesh.bounds.oriented_bounds(read_xyz(pts_path))[1])
    out = {}
    for kind, shape in (("mesh", MeshShape(str(root / "mustard_image_to_3d.obj"))), ("depth", DepthShape())):
        t0 = time.perf_counter()
        reg = register(rgb, depth, K, seg == 5, shape, refiner)
        est = _posed(reg.model.sample_points(3000), reg.T_cam_obj)
        ext = np.sort(trimesh.bounds.oriented_bounds(reg.model.mesh.vertices)[1])
        out[kind] = {"size_err_per_axis": (ext / gt_ext - 1).round(3).tolist(),
                     "size_err_median": float(np.median(np.abs(ext / gt_ext - 1))),
                     "chamfer_mm": _chamfer(est, gt_pts) * 1000, "seconds": time.perf_counter() - t0,
                     "confidence": reg.confidence}
    return out
