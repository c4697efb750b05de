"""One-time anchor registration (Any6D object alignment) and single-frame pose estimation.

register(): anchor RGB-D + mask + shape source -> metric ObjectModel and the anchor pose.
  1. anchor cloud: masked depth, statistical outlier removal;
  2. coarse: oriented boxes of the cloud and of the mesh; the 24 proper axis permutations/signs,
     each with an isotropic scale from the two axes the camera sees in full, ranked by box IoU; the
     object centre from the oriented box, pushed back along the view ray by the hidden depth;
  3. fine: hypotheses (top coarse rotations x in-plane turns) refined by the ONNX refiner, picked by
     the absolute render-and-compare score times silhouette IoU with the anchor mask;
  4. size (mesh:): a coordinate search over per-axis log size in [0.6, 1.4] x the coarse scale, each
     candidate ICP-polished and judged by the soft silhouette IoU, the depth error and the texture
     agreement (anchor.size_fit), with a weak prior towards the mesh's own proportions;
  5. final refine (refiner + point-to-plane polish);
  6. twins: the pose's symmetric twins (tracker/stage/twins.py) are polished and scored; appearance decides,
     or the result says `ambiguous` and lists the twins;
  7. a `cad:` mesh is checked against the observed size (UnitError names the likely unit), its pose is
     given in the CAD file's frame, and a result below the confidence floor is refused.
estimate(): a registered model in a new frame (with a mask): hypotheses from viewpoints around the
  object centre, refined and scored the same way; also the relative pose anchor -> query.
"""
from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
import trimesh

from tracker.stage.crop import crop_image, crop_windows
from tracker.core.geometry import backproject, make_T, relative_pose, rotvec_to_mat, viewpoint_rotations
from tracker.model.object_model import MeshError, ObjectModel
from tracker.stage.refiner import Refiner
from tracker.stage.render import Renderer
from tracker.stage.stage import Stage, StageConfig
from tracker.model.shape import Shape, ShapeSource, remove_outliers
from tracker.stage.twins import (TwinConfig, appearance, appearance_crop, choose, principal_frame, twin_transforms,
                                 twins_of)
from tracker.core.types import Observation

log = logging.getLogger(__name__)


class RegistrationError(ValueError):
    """Registration cannot proceed: bad mask, no depth on the object, degenerate mesh."""


class LowConfidenceError(RegistrationError):
    """Registration ran but its best pose scores below the confidence floor: it is not believed."""

    def __init__(self, msg: str, registration=None):
        super().__init__(msg)
        self.registration = registration


class UnitError(RegistrationError):
    """A metric (cad:) mesh whose size disagrees with the observed object: most likely a wrong unit."""


@dataclass(frozen=True)
class RegisterConfig:
    min_valid_px: int = 100
    coarse_keep: int = 4
    inplane_deg: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)
    refine_iters: int = 3
    top_polish: int = 3
    viewpoints: int = 12
    viewpoint_inplane: int = 4
    triage: int = 16
    size_samples: int = 12         # unused since the coordinate search (kept so old configs load)
    size_steps: tuple[float, ...] = (0.1, 0.03)   # log-size steps of the coordinate search
    size_axes: str = "mesh"        # stretch along the mesh's own axes ("mesh", measured better) or its principal ones
    size_range: tuple[float, float] = (0.6, 1.4)
    size_rounds: int = 2
    use_axis_alignment: bool = True
    use_size_refinement: bool = True
    use_refiner: bool = False      # measured: on, anchor ADD-S success fell 100% -> 45% (MODEL_CARD.md)
    use_icp: bool = True
    use_twins: bool = True         # always score the pose's symmetric twins, decided by appearance
    min_confidence: float = 0.08   # below this the registration is refused (LowConfidenceError)
    unit_ratio: tuple[float, float] = (0.45, 6.0)  # plausible cad: diameter / observed extent
    seed: int = 0


@dataclass(frozen=True)
class Registration:
    model: ObjectModel
    T_cam_obj: np.ndarray
    confidence: float
    scale: np.ndarray
    timings_s: dict = field(default_factory=dict)
    ambiguous: bool = False                # the shape has twins the texture cannot tell apart
    twin_poses: np.ndarray | None = None   # when ambiguous: T_cam_obj of the equally good twins (first = T_cam_obj)
    twin_scores: np.ndarray | None = None  # their confidences


# ------------------------------------------------------------------------------------ helpers

def check_anchor(obs: Observation, min_valid: int) -> None:
    depth, mask = obs.depth, obs.mask
    if mask is None:
        raise RegistrationError("registration needs a mask (or a box or click to make one)")
    if mask.shape != depth.shape:
        raise RegistrationError(f"mask is {mask.shape[1]}x{mask.shape[0]} but the frame is "
                                f"{depth.shape[1]}x{depth.shape[0]}")
    if not mask.any():
        raise RegistrationError("the mask is empty")
    valid = int((mask & (depth > 0)).sum())
    if valid == 0:
        raise RegistrationError("the anchor has no depth on the object (every masked depth pixel is 0 or NaN)")
    if valid < min_valid:
        raise RegistrationError(f"only {valid} valid depth pixels inside the mask; need at least {min_valid}")


def anchor_cloud(obs: Observation) -> np.ndarray:
    """The observed points inside the mask (eroded unless that leaves too few), outliers removed."""
    depth, mask = obs.depth, obs.mask
    m = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    m &= depth > 0
    if m.sum() < 30:
        m = mask & (depth > 0)
    pts = backproject(depth, obs.K)[m].astype(np.float64)
    if len(pts) > 20000:
        pts = pts[np.random.default_rng(0).choice(len(pts), 20000, replace=False)]
    return pts[remove_outliers(pts)]


def proper_rotations() -> list[np.ndarray]:
    """The 24 signed permutation matrices with determinant +1."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            P = np.zeros((3, 3))
            for i, j in enumerate(perm):
                P[i, j] = signs[i]
            if np.linalg.det(P) > 0:
                out.append(P)
    return out


def oriented_box(pts: np.ndarray):
    """(R_world_box, centre, extents) of the points' minimum-volume oriented box."""
    to_origin, ext = trimesh.bounds.oriented_bounds(pts)
    T = np.linalg.inv(to_origin)
    return T[:3, :3], T[:3, 3], np.asarray(ext, float)


def box_iou(ea: np.ndarray, eb: np.ndarray, offset: np.ndarray) -> float:
    lo = np.maximum(-ea / 2, offset - eb / 2)
    hi = np.minimum(ea / 2, offset + eb / 2)
    inter = float(np.prod(np.clip(hi - lo, 0, None)))
    return inter / (np.prod(ea) + np.prod(eb) - inter + 1e-12)


def coarse_alignment(cloud: np.ndarray, mesh: trimesh.Trimesh, metric: bool, use_axis_alignment: bool = True):
    """Ranked (iou, R_cam_obj, t, scale) candidates from oriented boxes and box IoU over 24 rotations."""
    Ra, ca, ea = oriented_box(cloud)
    to_m, em = trimesh.bounds.oriented_bounds(mesh)
    R_box_mesh = to_m[:3, :3]
    c_mesh = -R_box_mesh.T @ to_m[:3, 3]   # mesh-frame centre of its box
    em = np.asarray(em, float)
    ray = ca / np.linalg.norm(ca)
    view_axis = int(np.argmax(np.abs(Ra.T @ ray)))  # anchor box axis the camera looks along
    seen = [i for i in range(3) if i != view_axis]
    cands = []
    rots = proper_rotations() if use_axis_alignment else [np.eye(3)]
    for P in rots:
        e_perm = np.abs(P) @ em                     # mesh box extents in anchor-box axes
        if metric:
            s = 1.0
        else:
            s = float(np.exp(np.mean(np.log(ea[seen] / e_perm[seen]))))
        eb = s * e_perm
        # the camera sees the front face: align front faces, let the hidden depth extend away
        ea_full = ea.copy()
        ea_full[view_axis] = max(ea[view_axis], eb[view_axis])
        off = np.zeros(3)
        sign = np.sign((Ra.T @ ray)[view_axis])
        shift_a = (ea_full[view_axis] - ea[view_axis]) / 2
        off[view_axis] = 0.0
        iou = box_iou(ea_full, eb, off)
        centre_a = ca + Ra[:, view_axis] * sign * shift_a
        R = Ra @ P @ R_box_mesh
        t = centre_a - s * (R @ c_mesh)
        cands.append((iou, R, t, s))
    cands.sort(key=lambda c: -c[0])
    return cands


POINT_WEIGHT = 0.1   # point-to-point terms at the edges hold a face that a noisy depth would let slide along itself


def alignment_stage(model: ObjectModel, refiner: Refiner | None = None, renderer: Renderer | None = None,
                    use_refiner: bool = True, use_icp: bool = True) -> Stage:
    """The stage registration and estimate run: the dense polish (inside the mask, with point-to-point
    terms) and the dense score times the silhouette IoU with the mask (the Observation's)."""
    cfg = StageConfig(use_refiner=use_refiner, use_polish=use_icp, polish="dense", use_colour=False,
                      point_weight=POINT_WEIGHT)
    return Stage(model, cfg, refiner, renderer)


def polished(stage: Stage, obs: Observation, T: np.ndarray, quick: bool = False, colour: bool = False) -> np.ndarray:
    """The stage's polish alone (when on); colour: with the texture terms."""
    return stage.run(obs, T, refine_iters=0, quick=quick, colour=colour, score=None).poses


def best(stage: Stage, obs: Observation, T: np.ndarray, iters: int, top: int, triage: int = 16,
         search_steps_deg=(20.0, 8.0, 3.0), photometric: bool = False):
    """Triage by score, refine and polish the survivors, return (best pose, its score, their scores).
    photometric: the polishes see the texture too (a noisy sensor's depth alone lets a box face slide)."""
    if len(T) > triage:
        # a quick ICP first: raw hypotheses a few degrees off all score alike
        r = stage.run(obs, T, refine_iters=0, quick=True)
        T = r.poses[np.argsort(-r.scores)[:triage]]
    r = stage.run(obs, T, refine_iters=iters, colour=photometric)
    r = stage.run(obs, r.poses[np.argsort(-r.scores)[:top]], refine_iters=1, colour=photometric)
    k = int(np.argmax(r.scores))
    T_best, s_best = local_search(stage, obs, r.poses[k], float(r.scores[k]), search_steps_deg)
    return T_best, s_best, r.scores


def local_search(stage: Stage, obs: Observation, T: np.ndarray, s: float, steps_deg=(20.0, 8.0, 3.0), n: int = 12,
                 seed: int = 0):
    """Coarse-to-fine random rotations about the object centre, ICP-polished and kept when the
    score (which sees colour, so resolves turns about a symmetry axis) improves."""
    rng = np.random.default_rng(seed)
    for step in steps_deg:
        axes = rng.normal(size=(n, 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        H = np.stack([make_T(rotvec_to_mat(a * np.radians(step)) @ T[:3, :3], T[:3, 3]) for a in axes])
        r = stage.run(obs, H, refine_iters=0, colour=False)
        k = int(np.argmax(r.scores))
        if r.scores[k] > s:
            T, s = r.poses[k], float(r.scores[k])
    return T, s


def _inplane(R: np.ndarray, t: np.ndarray, angles_deg) -> list[np.ndarray]:
    ray = t / np.linalg.norm(t)
    return [make_T(rotvec_to_mat(ray * np.radians(a)) @ R, t) for a in angles_deg]


# ------------------------------------------------------------------------------------ register

def check_units(shape: Shape, cloud: np.ndarray, ratio: tuple[float, float]) -> None:
    """A metric mesh must be about as big as the object the mask shows; else name the likely unit."""
    Ra, ca, _ = oriented_box(cloud)
    local = (cloud - ca) @ Ra   # robust extents along the box axes: mask edges bleed into the background
    ea = np.percentile(local, 98, axis=0) - np.percentile(local, 2, axis=0)
    seen = float(np.max(ea))
    diam = float(np.linalg.norm(shape.mesh.extents))
    lo, hi = ratio
    if seen <= 0 or lo <= diam / seen <= hi:
        return
    per_unit = diam / shape.unit_scale   # the mesh's size in its file's own numbers
    fits = [(abs(np.log(per_unit * f / seen / 1.3)), u) for u, f in (("mm", 1e-3), ("cm", 1e-2), ("m", 1.0))
            if lo <= per_unit * f / seen <= hi]
    where = shape.path or shape.name
    msg = (f"{where}: read as {shape.units} the mesh is {diam * 100:.3g} cm across, but the object in the mask "
           f"spans {seen * 100:.3g} cm")
    if fits:
        u = min(fits)[1]
        raise UnitError(f"{msg}; the mesh is most likely in {u}: give cad:{where}@{u} (or --units {u})")
    raise UnitError(f"{msg}; no unit (mm, cm, m) makes it fit: check the mesh and the mask")


def size_fit(model: ObjectModel, obs: Observation, T: np.ndarray, renderer: Renderer,
             S: int = 128, tau: float = 0.01) -> tuple[float, float, float, np.ndarray]:
    """(silhouette IoU, depth error, appearance, pose) of a model at a pose moved along its view ray
    to meet the observed depth. The IoU is soft: both masks are area-resampled from twice the crop
    resolution, so it moves with the sub-pixel contour. The depth error is the mean truncated
    |observed - rendered| / tau over the rendered pixels inside the mask."""
    rgb, depth, K, mask = obs.rgb, obs.depth, obs.K, obs.mask
    win = crop_windows(T[None], K, model.diameter, 1.3)
    ren = renderer.render(model.mesh, T[None], K, window=win, size=(2 * S, 2 * S),
                          image_size=(mask.shape[1], mask.shape[0]), shade=False)
    r_soft = cv2.resize(ren.mask[0].astype(np.float32), (S, S), interpolation=cv2.INTER_AREA)
    o_soft = crop_image(mask.astype(np.float32), win[0], S, cv2.INTER_AREA if win[0][2] > S else cv2.INTER_LINEAR)
    iou = float(np.minimum(r_soft, o_soft).sum() / max(np.maximum(r_soft, o_soft).sum(), 1e-6))
    r_dep = ren.depth[0][::2, ::2] * ren.mask[0][::2, ::2]
    o_dep = crop_image(depth, win[0], S)
    both = (r_dep > 0) & (o_dep > 0) & (o_soft > 0.5)
    if both.sum() > 20:
        dz = float(np.median(o_dep[both] - r_dep[both]))
        derr = float(np.mean(np.minimum(np.abs(o_dep[both] - r_dep[both] - dz), tau)) / tau)
        ray = T[:3, 3] / T[2, 3]
        T = T.copy()
        T[:3, 3] += ray * dz
    else:
        derr = 1.0
    r_rgb = cv2.resize(ren.rgb[0], (S, S), interpolation=cv2.INTER_AREA)
    o_rgb = crop_image(rgb, win[0], S, cv2.INTER_AREA if win[0][2] > S else cv2.INTER_LINEAR)
    app = appearance_crop(r_rgb, r_soft > 0.5, o_rgb, o_soft > 0.5)
    return iou, derr, app.texture * max(app.score, 0.0), T


def scaled_along(model: ObjectModel, scale, R: np.ndarray) -> ObjectModel:
    """The model stretched by scale[i] along the axis R[:, i] (object frame), frame unchanged."""
    A = R @ np.diag(np.broadcast_to(np.asarray(scale, float), (3,))) @ R.T
    m = model.mesh.copy()
    m.vertices = np.asarray(model.mesh.vertices) @ A.T
    out = replace(model, mesh=m)
    out.__dict__["hull_points"] = model.hull_points @ A.T
    return out


def size_search(stage: Stage, base: ObjectModel, s0: float, T: np.ndarray, obs: Observation,
                cfg: RegisterConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis size factors (of s0, along cfg.size_axes) and the pose: a coordinate search in log size
    maximising silhouette IoU - depth error + texture agreement, with a weak prior towards the mesh's
    own proportions (one view cannot see the hidden depth); each candidate slides along the view ray to
    the observed depth, and the winner is ICP-polished."""
    lo, hi = cfg.size_range

    R = principal_frame(base.mesh)[0] if cfg.size_axes == "principal" else np.eye(3)

    def evaluate(f):
        m = scaled_along(base, s0 * f, R)
        Tf = polished(stage.with_model(m), obs, T[None], quick=True)[0]
        iou, derr, app, Tf = size_fit(m, obs, Tf, stage.renderer)
        lf = np.log(f)
        prior = float(np.sum((lf - lf.mean()) ** 2)) / 0.15 ** 2
        return iou - 0.5 * derr + 0.3 * app - 0.02 * prior, Tf

    f = np.ones(3)
    best, T = evaluate(f)
    dirs = [np.ones(3)] + [np.eye(3)[i] for i in range(3)]
    for step in cfg.size_steps:
        improved, passes = True, 0
        while improved and passes < 2:
            improved, passes = False, passes + 1
            for d in dirs:
                for sgn in (1.0, -1.0):
                    g = np.clip(f * np.exp(sgn * step * d), lo, hi)
                    if np.allclose(g, f):
                        continue
                    v, Tg = evaluate(g)
                    if v > best + 1e-4:
                        best, f, T, improved = v, g, Tg, True
                        break
    return f, T


def resolve_twins(stage: Stage, obs: Observation, T: np.ndarray, turns, tw_cfg: TwinConfig = TwinConfig()):
    """Score the pose and its symmetric twins by the full score, decide by appearance: (poses, scores,
    verdict), poses[0] = T."""
    P = twins_of(T, turns)
    # every twin is polished with the texture: an exact twin fits the depth as T does, but T's slip along a
    # face (which a noisy depth allows) is the twin's too, and only the right texture pins it
    P[1:] = polished(stage, obs, P[1:], colour=True)
    sc = stage.score(obs, P)
    app = appearance(stage.model, obs.rgb, obs.K, P, stage.renderer, obs.mask, tw_cfg)
    return P, sc, choose(sc, app, P, tw_cfg)


def appearance_search(stage: Stage, obs: Observation, T, tw_cfg: TwinConfig = TwinConfig(),
                      steps_deg=(6.0, 2.5), n: int = 8, seed: int = 1):
    """Local rotations about the object centre, kept when score + weight x appearance improves: the
    score's colour term saturates, so a turn about a symmetry axis needs the finer appearance term."""
    rng = np.random.default_rng(seed)

    def objective(P):
        sc = stage.score(obs, P)
        a = np.array([x.score for x in appearance(stage.model, obs.rgb, obs.K, P, stage.renderer, obs.mask, tw_cfg)])
        return sc, sc + tw_cfg.appearance_weight * np.clip(a, 0, 1)

    sc, ob = objective(T[None])
    s, o = float(sc[0]), float(ob[0])
    c = stage.model.mesh.bounds.mean(axis=0)
    for step in steps_deg:
        axes = rng.normal(size=(n, 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        H = []
        for a in axes:
            R = rotvec_to_mat(a * np.radians(step))
            p = T[:3, :3] @ c + T[:3, 3]           # turn about the box centre, which stays put
            Rn = R @ T[:3, :3]
            H.append(make_T(Rn, p - Rn @ c))
        H = polished(stage, obs, np.stack(H), quick=True, colour=True)
        sc, ob = objective(H)
        k = int(np.argmax(ob))
        if ob[k] > o:
            T, s, o = H[k], float(sc[k]), float(ob[k])
    return T, s


def register(obs: Observation, shape_source: ShapeSource, refiner: Refiner | None,
             cfg: RegisterConfig = RegisterConfig(), name: str | None = None, stamp_ns: int = 0) -> Registration:
    """Register the shape to the anchor observation (its mask: the object's). Raises RegistrationError
    (UnitError for a cad: mesh in the wrong unit, LowConfidenceError below cfg.min_confidence) rather
    than return a pose it does not believe."""
    t_start = time.perf_counter()
    times = {}
    check_anchor(obs, cfg.min_valid_px)
    cloud = anchor_cloud(obs)
    if len(cloud) < 30:
        raise RegistrationError("the anchor cloud has fewer than 30 points after outlier removal")
    try:
        shape: Shape = shape_source.build(obs.rgb, obs.depth, obs.K, obs.mask)
    except MeshError as e:
        raise RegistrationError(str(e)) from None
    if shape.kind == "cad":
        check_units(shape, cloud, cfg.unit_ratio)
    times["shape"] = time.perf_counter() - t_start
    obj_name = name or shape.name
    prov = {"shape_source": shape.kind, "anchor_stamp_ns": int(stamp_ns)}
    if shape.kind == "depth":
        r = alignment_stage(ObjectModel(obj_name, shape.mesh, provenance=prov), refiner, None, cfg.use_refiner,
                            cfg.use_icp).run(obs, shape.T_cam_obj[None], refine_iters=0)
        T, conf = r.poses[0], float(r.scores[0])
        times["total"] = time.perf_counter() - t_start
        reg = Registration(ObjectModel(obj_name, shape.mesh, provenance=prov, T_anchor=T), T, conf, np.ones(3), times)
        _check_floor(reg, cfg)
        return reg

    t0 = time.perf_counter()
    cands = coarse_alignment(cloud, shape.mesh, shape.metric, cfg.use_axis_alignment)
    times["coarse"] = time.perf_counter() - t0
    s0 = cands[0][3]
    base = ObjectModel(obj_name, shape.mesh, provenance=prov)
    model = base.scaled(s0)
    stage = alignment_stage(model, refiner, None, cfg.use_refiner, cfg.use_icp)
    hyps = []
    for iou, R, t, s in cands[: cfg.coarse_keep]:
        hyps += _inplane(R, t, cfg.inplane_deg if cfg.use_axis_alignment else (0.0,))
    if cfg.viewpoints and cfg.use_axis_alignment:
        # boxes close to cubes leave the axis assignment ambiguous: add viewpoints around the centre
        t_c = cands[0][2]
        hyps += [make_T(R, t_c) for R in viewpoint_rotations(cfg.viewpoints, cfg.viewpoint_inplane)]
    t0 = time.perf_counter()
    # with the twin stage on, its appearance search does the fine steps. The fine stage's polishes fit the
    # depth alone: with the texture in them, real LM-O objects 5 and 6 ended turned 170-180 deg (3 of 7 right
    # against 5 of 7 without); the twin stage's polishes keep the texture, where it decides between twins.
    T, conf, _ = best(stage, obs, np.stack(hyps), cfg.refine_iters, cfg.top_polish, cfg.triage,
                      (20.0, 8.0) if cfg.use_twins else (20.0, 8.0, 3.0))
    times["fine"] = time.perf_counter() - t0
    scale = np.full(3, s0)
    if not shape.metric and cfg.use_size_refinement:
        t0 = time.perf_counter()
        f, T = size_search(stage, base, s0, T, obs, cfg)
        R_size = principal_frame(base.mesh)[0] if cfg.size_axes == "principal" else np.eye(3)
        scale = s0 * f
        model = scaled_along(base, scale, R_size)
        stage = stage.with_model(model)
        prov["scale_axes"] = np.round(R_size, 6).tolist()
        times["size"] = time.perf_counter() - t0
    r = stage.run(obs, T[None], refine_iters=2, colour=False)
    T, conf = r.poses[0], float(r.scores[0])
    ambiguous, twin_poses, twin_scores = False, None, None
    if cfg.use_twins:
        t0 = time.perf_counter()
        tw_cfg = TwinConfig()
        turns, _ = twin_transforms(model.mesh, tw_cfg)
        P, sc, verdict = resolve_twins(stage, obs, T, turns, tw_cfg)
        if verdict.best != 0:
            log.info("registration: twin %d scores %.3f against %.3f (appearance %.2f vs %.2f): turned to it",
                     verdict.best, sc[verdict.best], sc[0], verdict.appearance[verdict.best], verdict.appearance[0])
        T, conf = appearance_search(stage, obs, P[verdict.best], tw_cfg)
        ambiguous = verdict.ambiguous
        if ambiguous:
            idx = verdict.candidates
            twin_poses = np.concatenate([T[None], P[idx[1:]]])
            twin_scores = np.concatenate([[conf], sc[idx[1:]]])
        times["twins"] = time.perf_counter() - t0
    prov["scale"] = np.asarray(scale).tolist()
    prov["ambiguous"] = bool(ambiguous)
    mesh = model.mesh
    if shape.offset is not None:
        # back to the frame of the user's file: the internal mesh is the file's, moved by -offset
        off = make_T(np.eye(3), -np.asarray(shape.offset, float))
        T = T @ off
        twin_poses = None if twin_poses is None else twin_poses @ off
        mesh = mesh.copy()
        mesh.apply_translation(shape.offset)
        prov["frame"] = "cad file"
    if twin_poses is not None:
        prov["twin_poses"] = np.round(twin_poses, 6).tolist()
    times["total"] = time.perf_counter() - t_start
    model = ObjectModel(obj_name, mesh, provenance=prov, T_anchor=T)
    reg = Registration(model, T, conf, np.asarray(scale), times, ambiguous, twin_poses, twin_scores)
    _check_floor(reg, cfg)
    return reg


def _check_floor(reg: Registration, cfg: RegisterConfig) -> None:
    if reg.confidence < cfg.min_confidence:
        raise LowConfidenceError(
            f"registration confidence {reg.confidence:.3f} is below the floor {cfg.min_confidence:.2f}: the best "
            "pose is not believed (check the mask, the shape and its units)", reg)


# ------------------------------------------------------------------------------------ estimate

@dataclass(frozen=True)
class EstimateConfig:
    viewpoints: int = 24
    inplane: int = 4
    refine_iters: int = 3
    top_polish: int = 4


def estimate(stage: Stage, obs: Observation, cfg: EstimateConfig = EstimateConfig()):
    """(T_cam_obj, confidence) of the stage's (registered) model in an observation with the object's mask
    (the stage from `alignment_stage`)."""
    check_anchor(obs, 30)
    cloud = anchor_cloud(obs)
    if len(cloud) < 10:
        raise RegistrationError("the query has too little depth inside the mask")
    c = np.median(cloud, axis=0)
    ray = c / np.linalg.norm(c)
    t = c + ray * stage.model.hull_radius * 0.5  # the centre sits behind the visible surface
    hyps = np.stack([make_T(R, t) for R in viewpoint_rotations(cfg.viewpoints, cfg.inplane)])
    T, conf, _ = best(stage, obs, hyps, cfg.refine_iters, cfg.top_polish)
    return T, conf


def relative_anchor_to_query(model: ObjectModel, T_query: np.ndarray) -> np.ndarray:
    if model.T_anchor is None:
        raise RegistrationError("the model has no anchor pose (was it registered?)")
    return relative_pose(model.T_anchor, T_query)
