"""Ground truth, object models and pose estimates for evaluation, on top of devices/formats.py.

Ground truth comes from a native recording (gt.jsonl), a BOP dataset / split / scene / single frame, a
YCBInEOAT sequence, or the YCB-Video keyframe result layout (poses/ground_truth + points/). Estimates come
from the tracker's JSON-lines pose log, a BOP19 results CSV, or YCB-Video per-sequence txt files.
Everything is metres; a key is (sequence, frame) with sequence None where a source has only one.
"""
from __future__ import annotations

import json
import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from devices import formats as F
from tracker.eval import metrics as M

log = logging.getLogger(__name__)

Key = tuple[Any, int]

# YCBInEOAT video names -> YCB-Video object names (the sequences of the FoundationPose benchmark).
YCBINEOAT_OBJECTS = {
    "bleach0": "021_bleach_cleanser", "bleach_hard_00_03_chaitanya": "021_bleach_cleanser",
    "cracker_box_reorient": "003_cracker_box", "cracker_box_yalehand0": "003_cracker_box",
    "mustard0": "006_mustard_bottle", "mustard_easy_00_02": "006_mustard_bottle",
    "sugar_box1": "004_sugar_box", "sugar_box_yalehand0": "004_sugar_box",
    "tomato_soup_can_yalehand0": "005_tomato_soup_can",
}

# The objects PoseCNN / the YCB-Video toolbox treat as symmetric for ADD(-S).
YCBV_SYMMETRIC = frozenset({"024_bowl", "036_wood_block", "051_large_clamp", "052_extra_large_clamp",
                            "061_foam_brick"})

MAX_MODEL_POINTS = 5000


# --------------------------------------------------------------------------------------- objects
def symmetry_transforms(info: F.ModelInfo, max_disc_step: float = 0.01) -> list[np.ndarray]:
    """All symmetry transforms of a models_info entry, identity first (4x4, metres).

    Continuous symmetries are sampled so that the point farthest from the axis moves at most
    max_disc_step x diameter between samples (BOP's discretisation), then composed with the discrete ones.
    """
    disc = [np.eye(4)] + [np.asarray(S, float) for S in info.symmetries_discrete]
    cont = [np.eye(4)]
    for axis, offset in info.symmetries_continuous:
        n = int(math.ceil(math.pi / max_disc_step))
        for i in range(1, n):
            S = np.eye(4)
            S[:3, :3] = _axis_angle(axis, 2.0 * math.pi * i / n)
            S[:3, 3] = offset - S[:3, :3] @ offset  # rotation about an axis through `offset`
            cont.append(S)
    return [C @ D for D in disc for C in cont]


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


@dataclass
class ObjectInfo:
    """What the metrics need of one object: model points (object frame, metres), diameter, symmetries."""

    name: str
    points: np.ndarray
    diameter: float
    symmetries: list[np.ndarray] = field(default_factory=lambda: [np.eye(4)])
    symmetric: bool = False  # ADD(-S) takes ADD-S when True
    mesh: Any = None  # trimesh.Trimesh when known, for rendering (VSD)

    def model(self):
        """An ObjectModel for renderers, or None without a mesh."""
        if self.mesh is None:
            return None
        from tracker.model.object_model import ObjectModel
        return ObjectModel(name=self.name, mesh=self.mesh, symmetry="discrete" if self.symmetric else "none")


def _subsample(pts: np.ndarray, n: int = MAX_MODEL_POINTS) -> np.ndarray:
    if len(pts) <= n:
        return pts
    return pts[np.random.default_rng(0).choice(len(pts), n, replace=False)]


def diameter_of(pts: np.ndarray) -> float:
    """Largest distance between two points (exact on the convex hull)."""
    from scipy.spatial import ConvexHull
    p = np.asarray(pts, float)
    try:
        p = p[ConvexHull(p).vertices]
    except Exception:  # degenerate point sets: fall back to all points
        pass
    p = _subsample(p, 4000)
    return float(np.sqrt(max(np.max(np.sum((p[i:i + 512, None] - p[None]) ** 2, axis=-1))
                             for i in range(0, len(p), 512))))


def object_from_mesh(name: str, mesh, symmetries: Sequence[np.ndarray] | None = None,
                     symmetric: bool | None = None, diameter: float | None = None) -> ObjectInfo:
    """ObjectInfo from a metric trimesh (vertices as model points, like BOP)."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    syms = [np.eye(4)] if not symmetries else list(symmetries)
    return ObjectInfo(name, _subsample(v), diameter_of(v) if diameter is None else diameter, syms,
                      len(syms) > 1 if symmetric is None else symmetric, mesh)


def load_objects(path: str | Path, names: Iterable[str] = ()) -> dict[str, ObjectInfo]:
    """Objects from --models: a mesh file (one object; named after `names` if exactly one), a registered
    ObjectModel directory (mesh.glb + model.json), or a directory of those / of meshes / of NAME/textured.obj.
    Meshes go through load_mesh's unit detection."""
    from tracker.model.object_model import ObjectModel, load_mesh
    path = Path(path)
    names = list(names)
    if path.is_file():
        if path.suffix == ".xyz":
            pts = F.read_xyz(path)
            name = names[0] if len(names) == 1 else path.stem
            return {name: ObjectInfo(name, pts, diameter_of(pts))}
        name = names[0] if len(names) == 1 else path.stem
        return {name: object_from_mesh(name, load_mesh(path))}
    if not path.is_dir():
        raise ValueError(f"{path}: no such model file or directory")
    if (path / "model.json").is_file():
        m = ObjectModel.load(path)
        name = names[0] if len(names) == 1 else m.name
        return {name: object_from_mesh(name, m.mesh, symmetric=m.symmetry != "none")}
    out: dict[str, ObjectInfo] = {}
    for p in sorted(path.iterdir()):
        if p.is_dir() and (p / "model.json").is_file():
            m = ObjectModel.load(p)
            out[p.name] = object_from_mesh(p.name, m.mesh, symmetric=m.symmetry != "none")
        elif p.is_dir():
            for cand in ("textured.obj", "textured_simple.obj", "google_16k/textured.obj", "mesh.glb",
                         "nontextured.ply"):
                if (p / cand).is_file():
                    out[p.name] = object_from_mesh(p.name, load_mesh(p / cand))
                    break
        elif p.suffix.lower() in (".obj", ".ply", ".stl", ".glb", ".gltf", ".off"):
            out[p.stem] = object_from_mesh(p.stem, load_mesh(p))
        elif p.suffix == ".xyz":
            pts = F.read_xyz(p)
            out[p.stem] = ObjectInfo(p.stem, pts, diameter_of(pts))
    if not out:
        raise ValueError(f"{path}: holds no meshes")
    return out


def load_bop_objects(models_dir: str | Path, obj_ids: Iterable[int] | None = None) -> dict[str, ObjectInfo]:
    """BOP models/ (obj_NNNNNN.ply in mm, models_info.json) -> {"obj_NNNNNN": ObjectInfo}.

    Without models_info.json the diameter comes from the mesh and no symmetry is assumed.
    """
    from tracker.model.object_model import load_mesh
    d = Path(models_dir)
    infos = F.read_bop_models_info(d / "models_info.json") if (d / "models_info.json").is_file() else {}
    if obj_ids is None:
        obj_ids = set(infos) or {int(p.stem[4:]) for p in d.glob("obj_*.ply") if p.stem[4:].isdigit()}
    out = {}
    for oid in sorted(set(obj_ids)):
        name = f"obj_{oid:06d}"
        ply = d / f"{name}.ply"
        if not ply.is_file():
            raise ValueError(f"{ply}: model missing (the metrics need the model points)")
        mesh = load_mesh(ply, units="mm")
        info = infos.get(oid)
        if info is None:
            if infos:
                raise ValueError(f"{d / 'models_info.json'}: has no entry for object {oid}")
            out[name] = object_from_mesh(name, mesh)
        else:
            out[name] = object_from_mesh(name, mesh, symmetry_transforms(info), info.symmetric, info.diameter)
    return out


# ---------------------------------------------------------------------------------- ground truth
@dataclass(frozen=True)
class GtInstance:
    key: Key
    obj: str
    T_cam_obj: np.ndarray
    K: np.ndarray | None = None
    width: int | None = None
    height: int | None = None
    stamp_ns: int | None = None
    depth_path: Path | None = None
    depth_scale_m: float = 1e-3  # metres per stored depth unit
    visib_fract: float | None = None


@dataclass
class GroundTruth:
    kind: str  # "native" | "bop" | "ycbineoat" | "ycbv"
    root: Path
    instances: list[GtInstance]
    objects: dict[str, ObjectInfo] = field(default_factory=dict)
    tracking: bool = True  # frames form sequences (per-frame error plots make sense)

    @property
    def object_names(self) -> list[str]:
        return sorted({i.obj for i in self.instances})

    @property
    def sequences(self) -> list[Any]:
        return sorted({i.key[0] for i in self.instances}, key=lambda s: (s is not None, str(s)))


def read_depth_m(path: Path, scale_m: float) -> np.ndarray:
    """A uint16 depth PNG -> float32 metres."""
    import cv2
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"{path}: unreadable depth image")
    if raw.ndim == 3:
        raw = raw[..., 0]
    return (raw.astype(np.float32) * np.float32(scale_m)).astype(np.float32)


def _image_size(path: Path) -> tuple[int, int] | None:
    import cv2
    if not path.is_file():
        return None
    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return None if im is None else (im.shape[1], im.shape[0])


def load_ground_truth(path: str | Path, models: str | Path | None = None) -> GroundTruth:
    """Detect the layout of `path` and read its ground truth (and its object models when it has them)."""
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{p}: no such ground-truth path")
    if p.is_file() and p.name == "gt.jsonl":
        p = p.parent
    if (p / "gt.jsonl").is_file():
        gt = read_native_gt(p)
    elif (p / "annotated_poses").is_dir() and (p / "cam_K.txt").is_file():
        gt = read_ycbineoat(p)
    elif (p / "poses" / "ground_truth").is_dir() or (p.name == "ground_truth" and any(p.glob("*.txt"))):
        gt = read_ycbv_keyframes(p if (p / "poses").is_dir() else p.parent.parent)
    elif _bop_scene_dirs(p):
        gt = read_bop(p)
    else:
        raise ValueError(f"{p}: not a known ground-truth layout (native recording with gt.jsonl, BOP dataset/scene, "
                         "YCBInEOAT sequence with annotated_poses/ + cam_K.txt, or YCB-Video keyframes)")
    if models is not None:
        gt.objects.update(load_objects(models, gt.object_names))
    return gt


def read_native_gt(root: str | Path) -> GroundTruth:
    """A native recording: gt.jsonl, intrinsics from meta.json, depth/NNNNNN.png in mm."""
    root = Path(root)
    K = w = h = None
    scale = 1e-3
    if (root / "meta.json").is_file():
        try:
            meta = json.loads((root / "meta.json").read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{root / 'meta.json'}: not valid JSON ({e})") from None
        intr = meta.get("intrinsics") or {}
        if {"fx", "fy", "cx", "cy"} <= set(intr):
            K = np.array([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1.0]])
            w, h = intr.get("width"), intr.get("height")
        if meta.get("depth_units", "mm") == "m":
            scale = 1.0
        scale = float(meta.get("depth_scale_m", scale))
    inst = []
    for index, stamp, objs in F.read_gt_jsonl(root / "gt.jsonl"):
        dp = root / "depth" / f"{index:06d}.png"
        for name, T in objs.items():
            inst.append(GtInstance((None, index), name, T, K, w, h, stamp, dp if dp.is_file() else None, scale))
    gt = GroundTruth("native", root, inst)
    # tracker/sim recordings carry their objects' meshes: object.glb (one object) or objects/NAME.glb
    for name in gt.object_names:
        mesh = root / "objects" / f"{name}.glb"
        if not mesh.is_file() and len(gt.object_names) == 1:
            mesh = root / "object.glb"
        if mesh.is_file():
            from tracker.model.object_model import load_mesh
            gt.objects[name] = object_from_mesh(name, load_mesh(mesh, units="m"))
    return gt


def read_ycbineoat(root: str | Path, object_name: str | None = None) -> GroundTruth:
    """A YCBInEOAT sequence: cam_K.txt, annotated_poses/*.txt, rgb/*.png, depth/*.png (mm).

    The frame index is the position in the sorted rgb/ list (what devices/replay yields).
    """
    root = Path(root)
    K = F.read_ycbineoat_cam_K(root / "cam_K.txt")
    poses = F.read_ycbineoat_poses(root / "annotated_poses")
    if not poses:
        raise ValueError(f"{root / 'annotated_poses'}: no pose files")
    stems = sorted(p.stem for p in (root / "rgb").glob("*.png")) if (root / "rgb").is_dir() else []
    index = {s: i for i, s in enumerate(stems or sorted(poses))}
    size = _image_size(root / "rgb" / f"{stems[0]}.png") if stems else None
    name = object_name or YCBINEOAT_OBJECTS.get(root.name) or "object"
    inst = []
    for stem, T in poses.items():
        if stem not in index:
            raise ValueError(f"{root / 'annotated_poses' / (stem + '.txt')}: no rgb/{stem}.png for this pose")
        dp = root / "depth" / f"{stem}.png"
        inst.append(GtInstance((None, index[stem]), name, T, K, *(size or (None, None)), None,
                               dp if dp.is_file() else None, 1e-3))
    inst.sort(key=lambda g: g.key[1])
    return GroundTruth("ycbineoat", root, inst)


def _bop_scene_dirs(p: Path) -> list[Path]:
    """Scene folders under a BOP dataset root, split folder or scene folder (or a single-frame folder)."""
    if (p / "scene_gt.json").is_file() and ((p / "scene_camera.json").is_file() or (p / "camera.json").is_file()):
        return [p]
    scenes = sorted(d for d in p.iterdir() if d.is_dir() and (d / "scene_gt.json").is_file()) if p.is_dir() else []
    if scenes:
        return scenes
    for split in ("test", "test_primesense", "val", "train_pbr"):
        if (p / split).is_dir():
            s = sorted(d for d in (p / split).iterdir() if d.is_dir() and (d / "scene_gt.json").is_file())
            if s:
                return s
    return []


def _bop_root_for(scene: Path) -> Path | None:
    for cand in (scene, scene.parent, scene.parent.parent):
        if (cand / "models" / "models_info.json").is_file():
            return cand
    return None


def read_bop(path: str | Path, with_models: bool = True) -> GroundTruth:
    """A BOP dataset root, split folder, one scene folder or a single-frame folder (camera.json + rgb.png).

    Keys are (scene_id, im_id), scene_id None where the folder name is not a number.
    Models come from the dataset's models/ folder when there is one.
    """
    path = Path(path)
    scenes = _bop_scene_dirs(path)
    if not scenes:
        raise ValueError(f"{path}: no BOP scene (scene_gt.json) found")
    inst = []
    for sdir in scenes:
        seq = int(sdir.name) if sdir.name.isdigit() else None
        gts = F.read_bop_scene_gt(sdir / "scene_gt.json")
        info = F.read_bop_scene_gt_info(sdir / "scene_gt_info.json") if (sdir / "scene_gt_info.json").is_file() else {}
        size = _bop_image_size(sdir)
        if (sdir / "scene_camera.json").is_file():
            cams = F.read_bop_scene_camera(sdir / "scene_camera.json")
            single = False
        else:
            cam = F.read_bop_camera(sdir / "camera.json")
            cams = {im: (cam.K, cam.depth_scale) for im in gts}
            single = True
            if cam.width:
                size = (cam.width, cam.height)
        for im_id, anns in gts.items():
            if im_id not in cams:
                raise ValueError(f"{sdir / 'scene_camera.json'}: no camera for image {im_id}")
            K, ds = cams[im_id]
            dp = sdir / "depth.png" if single else sdir / "depth" / f"{im_id:06d}.png"
            for j, (oid, T) in enumerate(anns):
                vf = None
                rows = info.get(im_id)
                if rows and j < len(rows):
                    vf = rows[j].get("visib_fract")
                inst.append(GtInstance((seq, im_id), f"obj_{oid:06d}", T, K, *(size or (None, None)), None,
                                       dp if dp.is_file() else None, ds * 1e-3, vf))
    gt = GroundTruth("bop", path, inst, tracking=False)
    root = _bop_root_for(scenes[0])
    if root is None and (scenes[0] / "models").is_dir():
        root = scenes[0]
    if with_models and root is not None:
        ids = {int(n[4:]) for n in gt.object_names}
        gt.objects.update(load_bop_objects(root / "models", ids))
    return gt


def _bop_image_size(sdir: Path) -> tuple[int, int] | None:
    root = _bop_root_for(sdir) or sdir.parent
    for cand in sorted(root.glob("camera*.json")):
        try:
            c = F.read_bop_camera(cand)
        except ValueError:
            continue
        if c.width:
            return c.width, c.height
    for sub in ("depth", "rgb", "gray"):
        imgs = sorted((sdir / sub).glob("*.png"))[:1] if (sdir / sub).is_dir() else []
        if imgs:
            return _image_size(imgs[0])
    return _image_size(sdir / "rgb.png")


_YCBV_FILE = re.compile(r"^(\d{4})_(\d{3}_.+)\.txt$")


def read_ycbv_keyframes(root: str | Path) -> GroundTruth:
    """The YCB-Video keyframe result layout: poses/ground_truth/SSSS_NNN_name.txt, points/NNN_name.xyz,
    ycbv_models_info.json. Keys are (sequence "SSSS", line number); YCB-Video's intrinsics for K."""
    root = Path(root)
    gdir = root / "poses" / "ground_truth"
    inst = []
    for f in sorted(gdir.glob("*.txt")):
        m = _YCBV_FILE.match(f.name)
        if not m:
            raise ValueError(f"{f}: name is not SSSS_NNN_name.txt")
        for i, T in enumerate(F.read_ycbv_pose_txt(f)):
            if T is None:
                raise ValueError(f"{f}: line {i + 1} is all zeros; ground truth cannot be missing")
            inst.append(GtInstance((m.group(1), i), m.group(2), T, YCBV_K, 640, 480))
    if not inst:
        raise ValueError(f"{gdir}: no SSSS_NNN_name.txt files")
    gt = GroundTruth("ycbv", root, inst, tracking=False)
    infos = F.read_bop_models_info(root / "ycbv_models_info.json") if (root / "ycbv_models_info.json").is_file() else {}
    for p in sorted((root / "points").glob("*.xyz")):
        pts = F.read_xyz(p)
        # BOP ycbv object ids follow the YCB-Video class order: 002_master_chef_can -> 1 ... 061 -> 21.
        bop_id = YCBV_CLASSES.index(p.stem) + 1 if p.stem in YCBV_CLASSES else None
        info = infos.get(bop_id) if bop_id else None
        syms = symmetry_transforms(info) if info else [np.eye(4)]
        diam = info.diameter if info else diameter_of(pts)
        gt.objects[p.stem] = ObjectInfo(p.stem, pts, diam, syms, p.stem in YCBV_SYMMETRIC)
    return gt


YCBV_CLASSES = ["002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can",
                "006_mustard_bottle", "007_tuna_fish_can", "008_pudding_box", "009_gelatin_box",
                "010_potted_meat_can", "011_banana", "019_pitcher_base", "021_bleach_cleanser", "024_bowl", "025_mug",
                "035_power_drill", "036_wood_block", "037_scissors", "040_large_marker", "051_large_clamp",
                "052_extra_large_clamp", "061_foam_brick"]
YCBV_K = np.array([[1066.778, 0.0, 312.9869], [0.0, 1067.487, 241.3109], [0.0, 0.0, 1.0]])


# ------------------------------------------------------------------------------------- estimates
@dataclass(frozen=True)
class Estimate:
    key: Key
    obj: str
    T_cam_obj: np.ndarray | None  # None: no estimate (counts as a failure)
    score: float = 1.0
    stamp_ns: int | None = None
    state: str | None = None
    time_s: float | None = None


def read_pose_jsonl(path: str | Path) -> list[Estimate]:
    """The tracker's pose log: one JSON object per line with stamp_ns, frame_index, object, T_cam_obj (4x4 or
    null), confidence, state."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: file not found")
    out = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
        except json.JSONDecodeError:
            raise ValueError(f"{path}: line {lineno} is not valid JSON") from None
        if not isinstance(d, dict) or "frame_index" not in d:
            raise ValueError(f"{path}: line {lineno} needs frame_index")
        T = d.get("T_cam_obj")
        if T is not None:
            T = np.asarray(T, dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise ValueError(f"{path}: line {lineno}: T_cam_obj must be a finite 4x4 nested list")
        conf = d.get("confidence")
        lat = d.get("latency_ms")
        out.append(Estimate((d.get("scene_id"), int(d["frame_index"])), str(d.get("object", "object")), T,
                            1.0 if conf is None else float(conf), d.get("stamp_ns"), d.get("state"),
                            None if lat is None else float(lat) / 1e3))
    return out


def read_bop_estimates(path: str | Path) -> list[Estimate]:
    """A BOP results CSV; each obj_id named by the run's sidecar (poses.obj_ids.json, devices/formats.py) when
    there is one, else obj_NNNNNN as BOP ground truth names it."""
    names = F.read_bop_obj_ids(path) or {}
    return [Estimate((r.scene_id, r.im_id), names.get(r.obj_id, f"obj_{r.obj_id:06d}"), r.T_cam_obj, r.score,
                     None, None, None if r.time < 0 else r.time) for r in F.read_bop_results_csv(path)]


def read_ycbv_estimates(path: str | Path) -> list[Estimate]:
    """A directory of SSSS_NNN_name.txt (or one such file); all-zero lines become missing estimates.
    A single file not named that way is one tracking sequence: key (None, line index)."""
    path = Path(path)
    files = sorted(path.glob("*.txt")) if path.is_dir() else [path]
    out = []
    for f in files:
        m = _YCBV_FILE.match(f.name)
        seq, obj = (m.group(1), m.group(2)) if m else (None, f.stem)
        out.extend(Estimate((seq, i), obj, T) for i, T in enumerate(F.read_ycbv_pose_txt(f)))
    if not out:
        raise ValueError(f"{path}: no pose lines")
    return out


def load_estimates(path: str | Path) -> list[Estimate]:
    """Detect the format: .jsonl pose log, BOP .csv, or YCB-Video .txt (file or directory)."""
    p = Path(path)
    if p.is_dir():
        return read_ycbv_estimates(p)
    if not p.is_file():
        raise ValueError(f"{p}: no such pose file")
    if p.suffix in (".jsonl", ".json", ".ndjson"):
        return read_pose_jsonl(p)
    if p.suffix == ".csv":
        return read_bop_estimates(p)
    if p.suffix == ".txt":
        return read_ycbv_estimates(p)
    head = p.read_text()[:200].lstrip()
    if head.startswith("{"):
        return read_pose_jsonl(p)
    if head.startswith("scene_id"):
        return read_bop_estimates(p)
    return read_ycbv_estimates(p)


MATCH_GATE = 1.0  # multi-instance matching: an estimate pairs with an instance only below this error


def match_error(gt: GroundTruth, g: GtInstance, e: Estimate) -> float:
    """The error multi-instance matching ranks by: MSSD over the object's diameter (symmetry-aware, as BOP's
    matching), or without a model the translation error over 10 cm; inf for a missing estimate."""
    if e.T_cam_obj is None:
        return float("inf")
    obj = gt.objects.get(g.obj)
    if obj is None:
        return M.translation_error(e.T_cam_obj[:3, 3], g.T_cam_obj[:3, 3]) / 0.1
    return M.mssd(e.T_cam_obj, g.T_cam_obj, obj.points, obj.symmetries) / max(obj.diameter, 1e-9)


def match_instances(gt: GroundTruth, insts: Sequence[GtInstance], ests: Sequence[Estimate]
                    ) -> tuple[list[Estimate | None], int]:
    """BOP's rule for several instances of one object in one image: the n highest-scored estimates (n = the
    number of instances) in order of score each take the unmatched instance with the smallest match_error,
    if it is below MATCH_GATE (one diameter: above every BOP threshold). Returns one estimate (or None) per
    instance and the number of estimates left without an instance."""
    given = [e for e in ests if e.T_cam_obj is not None]  # a missing estimate (LOST as missing) takes no slot
    out: list[Estimate | None] = [None] * len(insts)
    for e in sorted(given, key=lambda e: -e.score)[:len(insts)]:
        errs = [math.inf if out[i] is not None else match_error(gt, g, e) for i, g in enumerate(insts)]
        i = int(np.argmin(errs))
        if errs[i] < MATCH_GATE:
            out[i] = e
    return out, len(given) - sum(o is not None for o in out)


def _obj_id_aliases(est_names: Iterable[str], gt_names: Sequence[str]) -> dict[str, str]:
    """obj_NNNNNN (a BOP CSV's obj_id without its run's sidecar) -> the one ground-truth object whose name ends
    in that number (box_5 <- obj_000005), where there is exactly one."""
    out = {}
    for e in est_names:
        m = re.fullmatch(r"obj_(\d+)", e)
        if m is None:
            continue
        hits = [g for g in gt_names if (d := re.search(r"(\d+)$", g)) and int(d.group(1)) == int(m.group(1))]
        if len(hits) == 1:
            out[e] = hits[0]
    return out


def match(gt: GroundTruth, estimates: Sequence[Estimate], lost_as_missing: bool = False
          ) -> tuple[list[tuple[GtInstance, Estimate | None]], list[str]]:
    """Pair each ground-truth instance with its estimate (or None) and return notes on what was assumed.

    One instance of an object in a frame: its highest-scored estimate wins (BOP), the last line on ties
    (logs). Several instances of one object in a frame: match_instances (BOP's greedy matching).
    A log without sequence ids matches ground truth with one sequence; a log and ground truth with one
    object each are paired whatever their names; a BOP CSV's obj_NNNNNN without its sidecar takes the ground-truth
    object whose name ends in that number.
    """
    notes = []
    seqs = gt.sequences
    est_seqs = {e.key[0] for e in estimates}
    # One sequence on each side: pair them whatever their ids (a replayed scene's log has none).
    drop_seq = len(est_seqs) == 1 and len(seqs) == 1
    if drop_seq and None not in est_seqs and None not in seqs and est_seqs != set(seqs):
        notes.append(f"estimates of sequence {next(iter(est_seqs))} scored against ground truth of "
                     f"sequence {seqs[0]}")
    if est_seqs == {None} and len(seqs) > 1:
        raise ValueError(f"the pose log has no scene/sequence ids but the ground truth has {len(seqs)} "
                         "sequences; point --gt at one of them")
    est_objs = {e.obj for e in estimates}
    alias: dict[str, str] = {}
    if not est_objs & set(gt.object_names) and len(est_objs) == 1 and len(gt.object_names) == 1:
        alias = {next(iter(est_objs)): gt.object_names[0]}
        notes.append(f"estimates of {next(iter(est_objs))!r} scored against ground truth {gt.object_names[0]!r}")
    if not alias:
        alias = _obj_id_aliases(est_objs - set(gt.object_names), gt.object_names)
        if alias:
            notes.append("BOP obj_ids matched to ground-truth objects by the digits their names end in: " +
                         ", ".join(f"{a} -> {b!r}" for a, b in sorted(alias.items())))
    grouped: dict[tuple[Key, str], list[Estimate]] = {}
    for e in estimates:
        k = ((None if drop_seq else e.key[0], e.key[1]), alias.get(e.obj, e.obj))
        if lost_as_missing and e.state is not None and e.state.upper() != "TRACKING":
            e = Estimate(e.key, e.obj, None, e.score, e.stamp_ns, e.state, e.time_s)
        grouped.setdefault(k, []).append(e)
    instances: dict[tuple[Key, str], list[GtInstance]] = {}
    for g in gt.instances:
        instances.setdefault(((None if drop_seq else g.key[0], g.key[1]), g.obj), []).append(g)
    paired: dict[int, Estimate | None] = {}
    left_over = multi = 0
    for k, insts in instances.items():
        ests = grouped.get(k, [])
        if len(insts) == 1:
            best = None
            for e in ests:
                if best is None or e.score >= best.score or best.T_cam_obj is None:
                    best = e
            paired[id(insts[0])] = best
            continue
        multi += 1
        chosen, n_left = match_instances(gt, insts, ests)
        left_over += n_left
        paired.update((id(g), e) for g, e in zip(insts, chosen))
    pairs = [(g, paired[id(g)]) for g in gt.instances]
    unmatched = sum(1 for k in grouped if k not in instances)
    if unmatched:
        notes.append(f"{unmatched} estimates have no ground truth and were ignored")
    if left_over:
        notes.append(f"{left_over} estimates in {multi} frame-object groups with several instances matched "
                     "no instance (BOP multi-instance matching) and were ignored")
    missing = sum(1 for _, e in pairs if e is None or e.T_cam_obj is None)
    if missing:
        notes.append(f"{missing} of {len(pairs)} ground-truth instances have no estimate (counted as failures)")
    return pairs, notes
