"""File parsing for the public pose-dataset layouts: BOP, YCBInEOAT, YCB-Video results, native gt.jsonl.

Pure readers (and a few writers) with no tracker imports, shared by devices/replay.py and tracker/eval/.
Millimetres stop here: every pose returned is a 4x4 float64 T_cam_obj in metres, every length in metres.
Bad content raises ValueError naming the file.
"""
from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from devices.rotation import mat_to_quat_wxyz

MM = 1e-3  # metres per millimetre


def _fail(path: Path | str, msg: str) -> ValueError:
    return ValueError(f"{path}: {msg}")


def _load_json(path: str | Path) -> Any:
    path = Path(path)
    if not path.is_file():
        raise _fail(path, "file not found")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise _fail(path, f"not valid JSON ({e})") from None


def _floats(path: Path | str, values: Any, n: int, what: str) -> np.ndarray:
    try:
        a = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise _fail(path, f"{what} is not a list of numbers") from None
    if a.size != n:
        raise _fail(path, f"{what} has {a.size} values, expected {n}")
    if not np.all(np.isfinite(a)):
        raise _fail(path, f"{what} contains NaN or inf")
    return a


def _int_key(path: Path | str, key: str, what: str = "image id") -> int:
    try:
        return int(key)
    except (TypeError, ValueError):
        raise _fail(path, f"{what} {key!r} is not an integer") from None


def _check_rotation(path: Path | str, R: np.ndarray, where: str, tol: float = 1e-2) -> None:
    if np.max(np.abs(R.T @ R - np.eye(3))) > tol or np.linalg.det(R) < 0:
        raise _fail(path, f"{where}: the rotation is not a proper orthonormal matrix")


def pose_from_bop(path: Path | str, R_rowmajor: Any, t_mm: Any, where: str = "pose") -> np.ndarray:
    """cam_R_m2c (9, row-major) + cam_t_m2c (3, mm) -> 4x4 T_cam_obj in metres."""
    R = _floats(path, R_rowmajor, 9, f"{where} cam_R_m2c").reshape(3, 3)
    t = _floats(path, t_mm, 3, f"{where} cam_t_m2c")
    _check_rotation(path, R, where)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t * MM
    return T


def pose_to_bop(T: np.ndarray) -> tuple[list[float], list[float]]:
    """4x4 T_cam_obj (metres) -> (cam_R_m2c row-major list, cam_t_m2c list in mm)."""
    T = np.asarray(T, dtype=np.float64)
    return T[:3, :3].reshape(-1).tolist(), (T[:3, 3] / MM).tolist()


# ---------------------------------------------------------------------------------------------- BOP
def _per_image(path: str | Path, what: str, parse) -> dict[int, Any]:
    """A BOP per-image JSON file ({"<im_id>": entry}) as {im_id: parse(path, key, entry)}, sorted by id."""
    path = Path(path)
    doc = _load_json(path)
    if not isinstance(doc, dict):
        raise _fail(path, f"expected an object mapping image ids to {what}")
    out = {_int_key(path, key): parse(path, key, entry) for key, entry in doc.items()}
    return dict(sorted(out.items()))


def _gt_annotations(path: Path, key: str, anns: Any) -> list[tuple[int, np.ndarray]]:
    if not isinstance(anns, list):
        raise _fail(path, f"image {key}: expected a list of annotations")
    rows = []
    for j, a in enumerate(anns):
        where = f"image {key} annotation {j}"
        if not isinstance(a, dict) or not {"cam_R_m2c", "cam_t_m2c", "obj_id"} <= a.keys():
            raise _fail(path, f"{where}: needs cam_R_m2c, cam_t_m2c and obj_id")
        rows.append((_int_key(path, a["obj_id"], f"{where} obj_id"),
                     pose_from_bop(path, a["cam_R_m2c"], a["cam_t_m2c"], where)))
    return rows


def read_bop_scene_gt(path: str | Path) -> dict[int, list[tuple[int, np.ndarray]]]:
    """scene_gt.json -> {im_id: [(obj_id, T_cam_obj in metres), ...]} in file order."""
    return _per_image(path, "lists of annotations", _gt_annotations)


def write_bop_scene_gt(path: str | Path, gt: dict[int, Iterable[tuple[int, np.ndarray]]]) -> None:
    doc = {}
    for im_id, anns in sorted(gt.items()):
        rows = []
        for obj_id, T in anns:
            R, t = pose_to_bop(T)
            rows.append({"cam_R_m2c": R, "cam_t_m2c": t, "obj_id": int(obj_id)})
        doc[str(int(im_id))] = rows
    _write_json(path, doc)


def _scene_camera(path: Path, key: str, cam: Any) -> tuple[np.ndarray, float]:
    if not isinstance(cam, dict) or "cam_K" not in cam:
        raise _fail(path, f"image {key}: needs cam_K")
    K = _floats(path, cam["cam_K"], 9, f"image {key} cam_K").reshape(3, 3)
    _check_K(path, K, f"image {key}")
    scale = float(_floats(path, cam.get("depth_scale", 1.0), 1, f"image {key} depth_scale")[0])
    if scale <= 0:
        raise _fail(path, f"image {key}: depth_scale must be positive, got {scale}")
    return K, scale


def read_bop_scene_camera(path: str | Path) -> dict[int, tuple[np.ndarray, float]]:
    """scene_camera.json -> {im_id: (K 3x3, depth_scale)}; depth in mm = stored value * depth_scale."""
    return _per_image(path, "camera entries", _scene_camera)


def write_bop_scene_camera(path: str | Path, cams: dict[int, tuple[np.ndarray, float]]) -> None:
    _write_json(path, {str(int(i)): {"cam_K": np.asarray(K, float).reshape(-1).tolist(), "depth_scale": float(s)}
                       for i, (K, s) in sorted(cams.items())})


@dataclass(frozen=True)
class BopCamera:
    """A dataset-level camera.json: intrinsics, image size (None when absent) and depth_scale (mm/unit)."""

    K: np.ndarray
    width: int | None
    height: int | None
    depth_scale: float


def read_bop_camera(path: str | Path) -> BopCamera:
    """camera.json in either form: dataset level (fx, fy, cx, cy, width, height) or one cam_K entry."""
    path = Path(path)
    d = _load_json(path)
    if not isinstance(d, dict):
        raise _fail(path, "expected a JSON object")
    if "cam_K" in d:
        K = _floats(path, d["cam_K"], 9, "cam_K").reshape(3, 3)
    elif {"fx", "fy", "cx", "cy"} <= d.keys():
        fx, fy, cx, cy = _floats(path, [d["fx"], d["fy"], d["cx"], d["cy"]], 4, "fx, fy, cx, cy")
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    else:
        raise _fail(path, "needs cam_K or fx, fy, cx, cy")
    _check_K(path, K, "camera")
    scale = float(_floats(path, d.get("depth_scale", 1.0), 1, "depth_scale")[0])
    w, h = d.get("width"), d.get("height")
    return BopCamera(K, None if w is None else int(w), None if h is None else int(h), scale)


def _check_K(path: Path | str, K: np.ndarray, where: str) -> None:
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-6:
        raise _fail(path, f"{where}: cam_K is not a pinhole matrix (fx, fy > 0, K[2,2] = 1)")


def _gt_info_rows(path: Path, key: str, rows: Any) -> list[dict[str, Any]]:
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise _fail(path, f"image {key}: expected a list of objects")
    return rows


def read_bop_scene_gt_info(path: str | Path) -> dict[int, list[dict[str, Any]]]:
    """scene_gt_info.json -> {im_id: [{bbox_obj, bbox_visib, px_count_*, visib_fract}, ...]} (raw)."""
    return _per_image(path, "lists", _gt_info_rows)


@dataclass(frozen=True)
class ModelInfo:
    """One models_info.json entry in metres.

    symmetries_discrete: 4x4 transforms (translation in metres); symmetries_continuous: (unit axis, offset m).
    """

    obj_id: int
    diameter: float
    min_xyz: np.ndarray | None
    size_xyz: np.ndarray | None
    symmetries_discrete: tuple[np.ndarray, ...] = ()
    symmetries_continuous: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def symmetric(self) -> bool:
        return bool(self.symmetries_discrete or self.symmetries_continuous)


def read_bop_models_info(path: str | Path) -> dict[int, ModelInfo]:
    """models_info.json (mm) -> {obj_id: ModelInfo (metres)}."""
    path = Path(path)
    doc = _load_json(path)
    if not isinstance(doc, dict):
        raise _fail(path, "expected an object mapping object ids to model info")
    out = {}
    for key, d in doc.items():
        oid = _int_key(path, key, "object id")
        where = f"object {key}"
        if not isinstance(d, dict) or "diameter" not in d:
            raise _fail(path, f"{where}: needs a diameter")
        diameter = float(_floats(path, d["diameter"], 1, f"{where} diameter")[0]) * MM
        if diameter <= 0:
            raise _fail(path, f"{where}: diameter must be positive")
        mins = sizes = None
        if {"min_x", "min_y", "min_z"} <= d.keys():
            mins = _floats(path, [d["min_x"], d["min_y"], d["min_z"]], 3, f"{where} min_*") * MM
        if {"size_x", "size_y", "size_z"} <= d.keys():
            sizes = _floats(path, [d["size_x"], d["size_y"], d["size_z"]], 3, f"{where} size_*") * MM
        disc = []
        for j, s in enumerate(d.get("symmetries_discrete", []) or []):
            S = _floats(path, s, 16, f"{where} symmetries_discrete[{j}]").reshape(4, 4).copy()
            _check_rotation(path, S[:3, :3], f"{where} symmetries_discrete[{j}]")
            S[:3, 3] *= MM
            S[3] = [0, 0, 0, 1]
            disc.append(S)
        cont = []
        for j, s in enumerate(d.get("symmetries_continuous", []) or []):
            if not isinstance(s, dict) or "axis" not in s:
                raise _fail(path, f"{where} symmetries_continuous[{j}]: needs an axis")
            axis = _floats(path, s["axis"], 3, f"{where} symmetries_continuous[{j}] axis")
            n = np.linalg.norm(axis)
            if n < 1e-9:
                raise _fail(path, f"{where} symmetries_continuous[{j}]: zero axis")
            offset = _floats(path, s.get("offset", [0, 0, 0]), 3, f"{where} symmetries_continuous[{j}] offset")
            cont.append((axis / n, offset * MM))
        known = {"diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z", "symmetries_discrete",
                 "symmetries_continuous"}
        out[oid] = ModelInfo(oid, diameter, mins, sizes, tuple(disc), tuple(cont),
                             {k: v for k, v in d.items() if k not in known})
    return dict(sorted(out.items()))


def write_bop_models_info(path: str | Path, infos: dict[int, ModelInfo]) -> None:
    doc = {}
    for oid, m in sorted(infos.items()):
        d: dict[str, Any] = {"diameter": m.diameter / MM}
        if m.min_xyz is not None:
            d.update(zip(("min_x", "min_y", "min_z"), (np.asarray(m.min_xyz) / MM).tolist()))
        if m.size_xyz is not None:
            d.update(zip(("size_x", "size_y", "size_z"), (np.asarray(m.size_xyz) / MM).tolist()))
        if m.symmetries_discrete:
            rows = []
            for S in m.symmetries_discrete:
                S = np.array(S, dtype=np.float64)
                S[:3, 3] /= MM
                rows.append(S.reshape(-1).tolist())
            d["symmetries_discrete"] = rows
        if m.symmetries_continuous:
            d["symmetries_continuous"] = [{"axis": np.asarray(a).tolist(), "offset": (np.asarray(o) / MM).tolist()}
                                          for a, o in m.symmetries_continuous]
        doc[str(int(oid))] = d
    _write_json(path, doc)


@dataclass(frozen=True)
class BopEstimate:
    scene_id: int
    im_id: int
    obj_id: int
    score: float
    T_cam_obj: np.ndarray  # metres
    time: float  # seconds per image, -1 when unknown


_BOP_CSV_HEADER = ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]


def read_bop_results_csv(path: str | Path) -> list[BopEstimate]:
    """BOP19 results CSV (scene_id,im_id,obj_id,score,R,t,time; R row-major, t in mm, space separated)."""
    path = Path(path)
    if not path.is_file():
        raise _fail(path, "file not found")
    out = []
    with path.open(newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or [h.strip() for h in header] != _BOP_CSV_HEADER:
            raise _fail(path, f"the header must be {','.join(_BOP_CSV_HEADER)}, got {header}")
        for lineno, row in enumerate(reader, start=2):
            if not row or not "".join(row).strip():
                continue
            where = f"line {lineno}"
            if len(row) != 7:
                raise _fail(path, f"{where}: expected 7 fields, got {len(row)}")
            try:
                scene_id, im_id, obj_id = int(row[0]), int(row[1]), int(row[2])
                score, time = float(row[3]), float(row[6])
                R = [float(x) for x in row[4].split()]
                t = [float(x) for x in row[5].split()]
            except ValueError:
                raise _fail(path, f"{where}: unparsable number") from None
            out.append(BopEstimate(scene_id, im_id, obj_id, score, pose_from_bop(path, R, t, where), time))
    return out


def write_bop_results_csv(path: str | Path, rows: Iterable[BopEstimate]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(_BOP_CSV_HEADER)
        for r in rows:
            R, t = pose_to_bop(r.T_cam_obj)
            w.writerow([r.scene_id, r.im_id, r.obj_id, repr(float(r.score)), " ".join(f"{x:.9g}" for x in R),
                        " ".join(f"{x:.6f}" for x in t), repr(float(r.time))])


BOP_OBJ_IDS_SCHEMA = "any6d.bop_obj_ids/1"


def bop_obj_ids_path(csv_path: str | Path) -> Path:
    """Where a run writes, next to its BOP results CSV, which object each obj_id is (poses.csv ->
    poses.obj_ids.json: {"schema": BOP_OBJ_IDS_SCHEMA, "obj_ids": {name: obj_id}}); BOP has no such file."""
    p = Path(csv_path)
    return p.with_name(f"{p.stem}.obj_ids.json")


def write_bop_obj_ids(csv_path: str | Path, obj_ids: dict[str, int]) -> Path:
    """The obj_id sidecar of a BOP results CSV, replaced whole (never half written)."""
    path = bop_obj_ids_path(csv_path)
    _write_json(path, {"schema": BOP_OBJ_IDS_SCHEMA, "obj_ids": {str(n): int(i) for n, i in obj_ids.items()}})
    return path


def read_bop_obj_ids(csv_path: str | Path) -> dict[int, str] | None:
    """obj_id -> object name from the sidecar of a BOP results CSV; None when there is none."""
    path = bop_obj_ids_path(csv_path)
    if not path.is_file():
        return None
    doc = _load_json(path)
    ids = doc.get("obj_ids") if isinstance(doc, dict) else None
    if not isinstance(ids, dict) or not all(isinstance(i, int) for i in ids.values()):
        raise _fail(path, 'expected {"obj_ids": {name: integer obj_id}}')
    out = {i: n for n, i in ids.items()}
    if len(out) != len(ids):
        raise _fail(path, "two objects share one obj_id")
    return out


# ---------------------------------------------------------------------------------------- YCBInEOAT
def _read_matrix_txt(path: str | Path, shape: tuple[int, int], what: str) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise _fail(path, "file not found")
    try:
        a = np.array([float(x) for x in path.read_text().split()], dtype=np.float64)
    except ValueError:
        raise _fail(path, f"{what}: unparsable number") from None
    n = shape[0] * shape[1]
    if a.size != n:
        raise _fail(path, f"{what}: expected {n} numbers, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise _fail(path, f"{what}: contains NaN or inf")
    return a.reshape(shape)


def read_ycbineoat_cam_K(path: str | Path) -> np.ndarray:
    """cam_K.txt: a whitespace-separated 3x3 intrinsic matrix."""
    K = _read_matrix_txt(path, (3, 3), "cam_K")
    _check_K(path, K, "cam_K")
    return K


def read_ycbineoat_pose(path: str | Path) -> np.ndarray:
    """annotated_poses/NNNN.txt: a 4x4 T_cam_obj in metres (whitespace separated)."""
    T = _read_matrix_txt(path, (4, 4), "pose")
    _check_rotation(path, T[:3, :3], "pose")
    if np.max(np.abs(T[3] - [0, 0, 0, 1])) > 1e-6:
        raise _fail(path, "pose: the last row must be 0 0 0 1")
    T[3] = [0, 0, 0, 1]
    return T


def write_matrix_txt(path: str | Path, M: np.ndarray) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(" ".join(f"{x:.10g}" for x in row) for row in np.asarray(M, float)) + "\n")


def read_ycbineoat_poses(directory: str | Path) -> dict[str, np.ndarray]:
    """annotated_poses/ -> {frame stem: T_cam_obj}, sorted by name."""
    d = Path(directory)
    if not d.is_dir():
        raise _fail(d, "directory not found")
    return {p.stem: read_ycbineoat_pose(p) for p in sorted(d.glob("*.txt"))}


# ------------------------------------------------------------------------------- YCB-Video results
def read_ycbv_pose_txt(path: str | Path) -> list[np.ndarray | None]:
    """A YCB-Video per-sequence file: one line `qw qx qy qz tx ty tz` (metres) per keyframe.

    An all-zero line means no estimate and gives None.
    """
    path = Path(path)
    if not path.is_file():
        raise _fail(path, "file not found")
    out: list[np.ndarray | None] = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            v = np.array([float(x) for x in line.split()], dtype=np.float64)
        except ValueError:
            raise _fail(path, f"line {lineno}: unparsable number") from None
        if v.size != 7 or not np.all(np.isfinite(v)):
            raise _fail(path, f"line {lineno}: expected 7 finite numbers (qw qx qy qz tx ty tz)")
        if not np.any(v):
            out.append(None)
            continue
        n = np.linalg.norm(v[:4])
        if n < 1e-6:
            raise _fail(path, f"line {lineno}: zero quaternion with a non-zero translation")
        out.append(_quat_wxyz_pose(v[:4] / n, v[4:]))
    return out


def _quat_wxyz_pose(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                 [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                 [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = t
    return T


def write_ycbv_pose_txt(path: str | Path, poses: Iterable[np.ndarray | None]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = []
    for T in poses:
        if T is None:
            lines.append(" ".join(["0.000000"] * 7))
            continue
        q = mat_to_quat_wxyz(np.asarray(T, float)[:3, :3])
        lines.append(" ".join(f"{x:.6f}" for x in [*q, *np.asarray(T, float)[:3, 3]]))
    path.write_text("\n".join(lines) + "\n")


def read_xyz(path: str | Path) -> np.ndarray:
    """An Nx3 whitespace-separated point file (the YCB-Video toolbox's points.xyz, metres)."""
    path = Path(path)
    if not path.is_file():
        raise _fail(path, "file not found")
    try:
        a = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise _fail(path, f"unparsable point file ({e})") from None
    if a.shape[1] < 3 or a.shape[0] == 0:
        raise _fail(path, f"expected N rows of x y z, got shape {a.shape}")
    return a[:, :3].copy()


# ------------------------------------------------------------------------------- native gt.jsonl
def read_gt_jsonl(path: str | Path) -> list[tuple[int, int, dict[str, np.ndarray]]]:
    """gt.jsonl lines {"index", "stamp_ns", "objects": {name: 4x4}} -> [(index, stamp_ns, {name: T})]."""
    path = Path(path)
    if not path.is_file():
        raise _fail(path, "file not found")
    out = []
    lines = path.read_text().splitlines()
    last = max((i for i, s in enumerate(lines) if s.strip()), default=-1)
    for lineno, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
        except json.JSONDecodeError:
            # A recording interrupted mid-write leaves a partial last line: keep what came before it.
            if lineno - 1 == last:
                break
            raise _fail(path, f"line {lineno}: not valid JSON") from None
        if not isinstance(d, dict) or "index" not in d or not isinstance(d.get("objects"), dict):
            raise _fail(path, f"line {lineno}: needs index and objects")
        objs = {str(k): _T44(path, v, f"line {lineno} object {k}") for k, v in d["objects"].items()}
        out.append((int(d["index"]), int(d.get("stamp_ns", 0)), objs))
    return out


def _T44(path: Path | str, v: Any, where: str) -> np.ndarray:
    T = _floats(path, v, 16, where).reshape(4, 4)
    _check_rotation(path, T[:3, :3], where)
    return T


def _write_json(path: str | Path, doc: Any) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(path)
