"""Anchor registration from damaged image-to-3D-like meshes (size, ADD-S, chamfer), relative pose across
large viewpoint changes (ADD / ADD-S AUC), the paper's ablations, timing, symmetric-shape / asymmetric-
texture twins (rotation error, confidence gap right vs wrong twin), and the real frames behind explicit
paths: DexYCB (mesh: size), YCB-V frame 2 (object 9, textured cad:), LM-O scene 2 frame 3 (cad: per object)."""
from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from tracker.bench.common import emit


def damage(mesh: trimesh.Trimesh, rng: np.random.Generator):
    """O_N as image-to-3D gives it: random frame, +-10% per-axis stretch, smoothing, vertex noise, [-1, 1].

    Returns the damaged mesh and the per-axis factors that turn it back into the metric object."""
    from tracker.core.geometry import random_rotation
    from tracker.model.shape import normalise
    R = random_rotation(rng)
    stretch = rng.uniform(0.9, 1.1, 3)
    m = mesh.copy()
    # STL meshes load as triangle soups: merge first, or the vertex noise shatters them into loose triangles
    m.merge_vertices(merge_tex=True, merge_norm=True)
    m.vertices = (np.asarray(m.vertices) @ R.T) * stretch
    try:
        trimesh.smoothing.filter_laplacian(m, iterations=2)
    except Exception:
        pass
    m.vertices += rng.normal(scale=0.003 * float(np.max(m.extents)), size=m.vertices.shape)
    n = normalise(m)
    k = 2.0 / float(np.max(m.extents))
    return n, 1.0 / (k * stretch)


def _register(*a, **kw):
    """register(), but a refusal below the confidence floor still yields its pose for the figures:
    (registration, refused)."""
    from tracker.register import anchor
    refusal = getattr(anchor, "LowConfidenceError", None) or ()  # older code had no floor
    try:
        return anchor.register(*a, **kw), False
    except refusal as e:
        return e.registration, True


def _posed(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def _adds_between(est_pts: np.ndarray, gt_pts: np.ndarray) -> float:
    return float(cKDTree(est_pts).query(gt_pts)[0].mean())


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    return 0.5 * float(cKDTree(a).query(b)[0].mean() + cKDTree(b).query(a)[0].mean())


def run(args) -> int:
    from tracker.stage.refiner import Refiner
    from tracker.stage.render import Renderer

    rng = np.random.default_rng(args.seed)
    renderer = Renderer()
    refiner = Refiner(renderer=renderer) if args.with_refiner else None
    only = set((args.only or "synthetic,twins,real").split(","))
    res = {}
    if "synthetic" in only:
        res.update(synthetic(args, rng, renderer, refiner))
    if "twins" in only and args.twins > 0:
        res["twins"] = twins_case(args.twins, np.random.default_rng(args.seed + 1), renderer)
    if "real" in only:
        if args.dexycb:
            res["dexycb"] = dexycb(Path(args.dexycb), refiner)
        if args.ycbv_frame:
            res["ycbv_frame2"] = ycbv_frame(Path(args.ycbv_frame), args.ycbv_mesh, renderer)
        if args.lmo:
            res["lmo"] = lmo_frame(Path(args.lmo), renderer)
    emit("register", {"objects": [n for n, _ in _synthetic_objects(args)], "cases_per_object": args.cases,
                      "refiner": refiner is not None, "cases": sorted(only), "twins_anchors": args.twins,
                      "twins_objects": [n for n, _ in twins_objects()],
                      "twins_camera": "blur 0.8-1.8 px, gamma 0.7-1.4, exposure x0.7-1.3, white balance, glare band, noise",
                      "damage": "random frame, +-10% per-axis stretch, laplacian smoothing, vertex noise, [-1,1]",
                      "relative": ">= 90 deg viewpoint change, 25-35% query occlusion"}, res, args.json_path)
    return 0


def _synthetic_objects(args):
    from tracker.model.meshes import HELDOUT_SEED0, HELDOUT_YCB, textured_shape, textured_ycb
    objs = [(n, textured_ycb(n, seed=11)) for n in HELDOUT_YCB[: args.objects]]
    objs += [(f"{k}_{HELDOUT_SEED0 + 20 + i}", textured_shape(k, HELDOUT_SEED0 + 20 + i))
             for i, k in enumerate(("box", "bottle"))]
    return objs


def synthetic(args, rng, renderer, refiner) -> dict:
    from tracker.register.anchor import RegisterConfig, alignment_stage, estimate, register
    from tracker.core.types import Observation
    from tracker.bench._scenes import make_scene
    from tracker.core.geometry import inv_T, make_T, rotvec_to_mat
    from tracker.model.object_model import ObjectModel
    from tracker.model.shape import MeshShape
    from tracker.eval.metrics import auc_vocap
    objs = _synthetic_objects(args)
    variants = {"full": RegisterConfig(use_refiner=refiner is not None), "coarse_only": RegisterConfig(coarse_keep=1, inplane_deg=(0.0,), viewpoints=0,
                                                                         use_refiner=False, use_icp=False,
                                                                         use_size_refinement=False),
                "no_axis_alignment": RegisterConfig(use_axis_alignment=False),
                "no_size_refinement": RegisterConfig(use_size_refinement=False)}
    stats = {v: {"size": [], "adds_ok": [], "chamfer": [], "time": [], "refused": []} for v in variants}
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
                reg, refused = _register(Observation.of(sc.rgb, sc.depth, sc.K, sc.visible), MeshShape(str(path)),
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
                s["refused"].append(refused)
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
            q_obs = Observation.of(q.rgb, q.depth, q.K, q.visible)
            T_est, _ = estimate(alignment_stage(full_reg.model, refiner), q_obs)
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
                                                  "register_s_p50": float(np.median(s["time"])), "n": len(s["size"]),
                                                  "refused": float(np.mean(s["refused"]))}
    res["relative"] = {"adds_auc": float(auc_vocap(rel_adds["full"])), "add_auc": float(auc_vocap(rel_add["full"])),
                       "pairs": len(rel_add["full"]), "add_mm_median": float(np.median(rel_add["full"]) * 1000)}
    res["timing"] = {"register_s_p50": float(np.median(stats["full"]["time"])),
                     "estimate_s_p50": float(np.median(est_times)) if est_times else None}
    return res


def dexycb(root: Path, refiner) -> dict:
    """The real DexYCB frame: size and chamfer against the GT points for mesh: and depth shapes."""
    import cv2
    from devices.formats import read_xyz
    from tracker.register.anchor import register
    from tracker.core.types import Observation
    from tracker.model.shape import DepthShape, MeshShape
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
        reg, refused = _register(Observation.of(rgb, depth, K, seg == 5), shape, refiner)
        est = _posed(reg.model.sample_points(3000), reg.T_cam_obj)
        ext = np.sort(trimesh.bounds.oriented_bounds(reg.model.mesh.vertices)[1])
        out[kind] = {"size_err_per_axis": (ext / gt_ext - 1).round(3).tolist(),
                     "size_err_median": float(np.median(np.abs(ext / gt_ext - 1))),
                     "chamfer_mm": _chamfer(est, gt_pts) * 1000, "seconds": time.perf_counter() - t0,
                     "confidence": reg.confidence, "refused": refused}
    return out


def twins_objects():
    """Shapes with symmetries (cans, boxes, cartons, procedural cylinders and boxes) under asymmetric
    procedural textures: only the texture tells a pose from its twins."""
    from tracker.model.meshes import HELDOUT_SEED0, textured_shape, textured_ycb
    objs = [(n, textured_ycb(n, seed=31 + i)) for i, n in enumerate(
        ("002_master_chef_can", "005_tomato_soup_can", "007_tuna_fish_can", "010_potted_meat_can",
         "003_cracker_box", "004_sugar_box", "036_wood_block", "061_foam_brick"))]
    objs += [(f"{k}_{HELDOUT_SEED0 + 40 + i}", textured_shape(k, HELDOUT_SEED0 + 40 + i))
             for i, k in enumerate(("box", "cylinder", "box", "cylinder"))]
    return objs


def camera_look(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """What a real camera adds on top of the simulator's image: defocus / motion blur, a tone curve
    (gamma), exposure and white-balance gains, a soft specular-like glare band, and noise."""
    import cv2
    img = rgb.astype(np.float32) / 255.0
    sig = rng.uniform(0.8, 1.8)
    img = cv2.GaussianBlur(img, (0, 0), sig)
    img = np.clip(img * rng.uniform(0.7, 1.3) * rng.uniform(0.85, 1.15, 3), 0, 1) ** rng.uniform(0.7, 1.4)
    h, w = img.shape[:2]
    yy, xx = np.mgrid[:h, :w]
    ang = rng.uniform(0, np.pi)
    band = np.cos(ang) * (xx - rng.uniform(0, w)) + np.sin(ang) * (yy - rng.uniform(0, h))
    img = img + rng.uniform(0.05, 0.25) * np.exp(-(band / rng.uniform(10, 40)) ** 2)[..., None]
    img = img + rng.normal(0, 0.015, img.shape)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def twin_gap(model, sc, renderer) -> float:
    """Registration confidence at the right pose minus the best of its 180 deg twins (each polished
    the way registration polishes): how well the confidence separates the right twin from the wrong."""
    from tracker.register.anchor import alignment_stage, polished
    from tracker.stage.twins import box_turns, twins_of
    from tracker.core.types import Observation
    stage, obs = alignment_stage(model, None, renderer), Observation.of(sc.rgb, sc.depth, sc.K, sc.visible)
    s = stage.score(obs, polished(stage, obs, twins_of(sc.T_gt, box_turns(model.mesh))))
    return float(s[0] - np.max(s[1:]))


def twins_case(n: int, rng: np.random.Generator, renderer) -> dict:
    from tracker.register.anchor import register
    from tracker.core.types import Observation
    from tracker.bench._scenes import make_scene
    from tracker.core.geometry import rotation_error_deg
    from tracker.model.object_model import ObjectModel
    from tracker.model.shape import CadShape
    objs = twins_objects()
    tmp = Path("out/bench/register_twins")
    tmp.mkdir(parents=True, exist_ok=True)
    rot, trans, gaps, amb, times, names = [], [], [], [], [], []
    n_refused = 0
    for i in range(n):
        name, mesh = objs[i % len(objs)]
        path = tmp / f"{name}.glb"
        if not path.is_file():
            mesh.export(str(path))
        sc = make_scene(mesh, rng, renderer, occlusion=(0.0, 0.15))
        sc = replace(sc, rgb=camera_look(sc.rgb, rng))
        t0 = time.perf_counter()
        reg, refused = _register(Observation.of(sc.rgb, sc.depth, sc.K, sc.visible), CadShape(str(path)), None)
        n_refused += refused
        times.append(time.perf_counter() - t0)
        rot.append(rotation_error_deg(reg.T_cam_obj[:3, :3], sc.T_gt[:3, :3]))
        trans.append(float(np.linalg.norm(reg.T_cam_obj[:3, 3] - sc.T_gt[:3, 3])) * 1000)
        gaps.append(twin_gap(ObjectModel(name, mesh), sc, renderer))
        amb.append(bool(getattr(reg, "ambiguous", False)))
        names.append(name)
    rot = np.array(rot)
    return {"rot_success": float(np.mean(rot < 10.0)), "rot_err_deg_median": float(np.median(rot)),
            "flips": int(np.sum(rot > 90.0)), "trans_err_mm_median": float(np.median(trans)),
            "conf_gap_median": float(np.median(gaps)), "conf_gap_min": float(np.min(gaps)),
            "ambiguous": float(np.mean(amb)), "refused": n_refused / n, "register_s_p50": float(np.median(times)), "n": n,
            "failures": [{"object": names[i], "rot_err_deg": round(float(rot[i]), 1)} for i in np.nonzero(rot >= 10)[0]]}


def _bop_frame(root: Path, frame_id: str):
    import json
    import cv2
    rgb = cv2.cvtColor(cv2.imread(str(root / "rgb.png")), cv2.COLOR_BGR2RGB)
    cam = json.loads((root / "camera.json").read_text())
    depth = cv2.imread(str(root / "depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) * float(
        cam.get("depth_scale", 1.0)) / 1000.0
    K = np.array(cam["cam_K"], float).reshape(3, 3)
    gts = {}
    for g in json.loads((root / "scene_gt.json").read_text())[frame_id]:
        T = np.eye(4)
        T[:3, :3] = np.array(g["cam_R_m2c"], float).reshape(3, 3)
        T[:3, 3] = np.array(g["cam_t_m2c"], float) / 1000.0
        gts[int(g["obj_id"])] = T
    return rgb, depth, K, gts


def _mask(root: Path, oid: int) -> np.ndarray:
    import cv2
    return cv2.imread(str(root / "masks" / f"obj_{oid:06d}.png"), cv2.IMREAD_GRAYSCALE) > 0


def _register_real(rgb, depth, K, mask, shape):
    t0 = time.perf_counter()
    from tracker.core.types import Observation
    reg, refused = _register(Observation.of(rgb, depth, K, mask), shape, None)
    return reg, time.perf_counter() - t0, refused


def ycbv_frame(root: Path, mesh_path: str | None, renderer) -> dict:
    """YCB-V frame 2, object 9 (potted meat can) with its textured cm mesh, as `cad:MESH@cm`."""
    from tracker.core.geometry import rotation_error_deg
    from tracker.model.shape import CadShape
    mesh_path = mesh_path or str(root.parent.parent / "meshes" / "ycb_textured" / "010_potted_meat_can" /
                                 "textured.obj")
    rgb, depth, K, gts = _bop_frame(root, "2")
    reg, dt, refused = _register_real(rgb, depth, K, _mask(root, 9), CadShape(mesh_path, units="cm"))
    T_gt = gts[9]
    return {"object": 9, "rot_err_deg": rotation_error_deg(reg.T_cam_obj[:3, :3], T_gt[:3, :3]),
            "trans_err_mm": float(np.linalg.norm(reg.T_cam_obj[:3, 3] - T_gt[:3, 3]) * 1000),
            "confidence": reg.confidence, "ambiguous": bool(getattr(reg, "ambiguous", False)), "refused": refused,
            "seconds": dt}


def lmo_frame(root: Path, renderer) -> dict:
    """LM-O scene 2 frame 3: every object registered from its visible mask with its mm model; ADD (ADD-S
    for the symmetric 10 and 11) against 0.1 d, and the visible fraction of each."""
    from tracker.eval.metrics import add, adds
    from tracker.core.geometry import rotation_error_deg
    from tracker.model.object_model import ObjectModel, load_mesh
    from tracker.model.shape import CadShape
    rgb, depth, K, gts = _bop_frame(root, "3")
    out = {}
    ok = []
    for oid in sorted(gts):
        mp = root / "models" / f"obj_{oid:06d}.ply"
        if not mp.is_file() or not (root / "masks" / f"obj_{oid:06d}.png").is_file():
            continue
        mask = _mask(root, oid)
        gt_model = ObjectModel(str(oid), load_mesh(mp, units="mm"))
        full = renderer.render(gt_model.mesh, gts[oid], K, image_size=(rgb.shape[1], rgb.shape[0]), shade=False).mask[0]
        visible = float(mask.sum() / max(full.sum(), 1))
        pts = gt_model.sample_points(2000)
        sym = oid in (10, 11)
        try:
            reg, dt, refused = _register_real(rgb, depth, K, mask, CadShape(str(mp), units="mm"))
        except Exception as e:  # a refusal is a result here
            out[str(oid)] = {"visible": visible, "error": f"{type(e).__name__}: {e}"}
            if visible >= 0.4:
                ok.append(False)
            continue
        err = (adds if sym else add)(reg.T_cam_obj, gts[oid], pts)
        d = gt_model.diameter
        good = bool(err < 0.1 * d)
        out[str(oid)] = {"visible": round(visible, 3), "metric": "ADD-S" if sym else "ADD",
                         "err_mm": err * 1000, "within_0.1d": good, "diameter_mm": d * 1000,
                         "rot_err_deg": rotation_error_deg(reg.T_cam_obj[:3, :3], gts[oid][:3, :3]),
                         "confidence": reg.confidence, "ambiguous": bool(getattr(reg, "ambiguous", False)),
                         "refused": refused, "seconds": dt}
        if visible >= 0.4:
            ok.append(good)
    return {"objects": out, "success_visible40": float(np.mean(ok)) if ok else None}
