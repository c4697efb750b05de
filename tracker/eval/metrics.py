"""Pose-error metrics as side-effect-free functions over arrays (metres, radians; bop_toolkit style).

Per-instance errors: ADD, ADD-S, ADD(-S), rotation/translation error, MSSD, MSPD, VSD.
Aggregates: AUC over 0-10 cm (YCB-Video toolbox VOC-style, and FoundationPose's 1 mm trapezoid), recall at a
threshold (e.g. 0.1 x diameter) and the BOP19 average recalls (AR_VSD, AR_MSSD, AR_MSPD, AR).

A missing estimate is an error of +inf: it counts as a failure at every threshold.
Symmetries are lists of 4x4 transforms S in the object frame (identity included), so that T_gt @ S is an
equally correct ground truth.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

# BOP19 thresholds.
VSD_DELTA = 0.015  # m
VSD_TAUS = np.arange(0.05, 0.51, 0.05)  # x diameter
VSD_THETAS = np.arange(0.05, 0.51, 0.05)  # error thresholds
MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)  # x diameter
MSPD_THRESHOLDS = np.arange(5, 51, 5).astype(np.float64)  # px at 640 width, x r = w / 640


def _as_T(T) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"expected 4x4 transform(s), got shape {T.shape}")
    return T


def _tf(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ T[:3, :3].T + T[:3, 3]


def _missing(T) -> bool:
    return T is None or not np.all(np.isfinite(np.asarray(T, dtype=np.float64)))


# ------------------------------------------------------------------------------ per-instance errors
def add(T_est, T_gt, pts: np.ndarray) -> float:
    """Average distance of model points (Nx3, object frame) under the two poses."""
    if _missing(T_est):
        return float("inf")
    T_est, T_gt = _as_T(T_est), _as_T(T_gt)
    return float(np.linalg.norm(_tf(T_est, pts) - _tf(T_gt, pts), axis=1).mean())


def adds(T_est, T_gt, pts: np.ndarray, tree: cKDTree | None = None) -> float:
    """Average over ground-truth points of the distance to the nearest estimated point.

    Computed in the estimate's object frame, so one KD-tree over the model points (pass `tree` to reuse it)
    serves every pose of that object.
    """
    if _missing(T_est):
        return float("inf")
    T_est, T_gt = _as_T(T_est), _as_T(T_gt)
    tree = cKDTree(pts) if tree is None else tree
    # Ground-truth points expressed in the estimated object frame: inv(T_est) @ T_gt.
    R_e, t_e = T_est[:3, :3], T_est[:3, 3]
    q = (_tf(T_gt, pts) - t_e) @ R_e
    d, _ = tree.query(q, k=1)
    return float(d.mean())


def add_or_adds(T_est, T_gt, pts: np.ndarray, symmetric: bool, tree: cKDTree | None = None) -> float:
    """ADD(-S): ADD-S for symmetric objects, ADD otherwise."""
    return adds(T_est, T_gt, pts, tree) if symmetric else add(T_est, T_gt, pts)


def add_batch(T_est: np.ndarray, T_gt: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """ADD for N pose pairs (Nx4x4 each); rows of T_est holding NaN give inf."""
    T_est, T_gt = _as_T(T_est), _as_T(T_gt)
    out = np.full(len(T_est), np.inf)
    ok = np.all(np.isfinite(T_est.reshape(len(T_est), -1)), axis=1)
    if ok.any():
        # Difference transform applied once: (R_e - R_g) p + (t_e - t_g).
        dR = T_est[ok, :3, :3] - T_gt[ok, :3, :3]
        dt = T_est[ok, :3, 3] - T_gt[ok, :3, 3]
        diff = np.einsum("nij,pj->npi", dR, pts) + dt[:, None, :]
        out[ok] = np.linalg.norm(diff, axis=2).mean(axis=1)
    return out


def adds_batch(T_est: np.ndarray, T_gt: np.ndarray, pts: np.ndarray, workers: int = 1,
               chunk: int = 256) -> np.ndarray:
    """ADD-S for N pose pairs with one KD-tree and batched queries; rows of T_est holding NaN give inf."""
    T_est, T_gt = _as_T(T_est), _as_T(T_gt)
    tree = cKDTree(pts)
    out = np.full(len(T_est), np.inf)
    ok = np.flatnonzero(np.all(np.isfinite(T_est.reshape(len(T_est), -1)), axis=1))
    for s in range(0, len(ok), chunk):
        idx = ok[s:s + chunk]
        Te, Tg = T_est[idx], T_gt[idx]
        p_gt = np.einsum("nij,pj->npi", Tg[:, :3, :3], pts) + Tg[:, None, :3, 3]
        q = np.einsum("npi,nij->npj", p_gt - Te[:, None, :3, 3], Te[:, :3, :3])
        d, _ = tree.query(q.reshape(-1, 3), k=1, workers=workers)
        out[idx] = d.reshape(len(idx), -1).mean(axis=1)
    return out


def rotation_error(R_est, R_gt) -> float:
    """Geodesic angle between two rotations, radians."""
    R_est, R_gt = np.asarray(R_est, float)[:3, :3], np.asarray(R_gt, float)[:3, :3]
    c = (np.trace(R_est.T @ R_gt) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def translation_error(t_est, t_gt) -> float:
    """Euclidean distance between translations (metres)."""
    return float(np.linalg.norm(np.asarray(t_est, float).reshape(-1)[:3] - np.asarray(t_gt, float).reshape(-1)[:3]))


def pose_errors(T_est, T_gt) -> tuple[float, float]:
    """(rotation error rad, translation error m) between two 4x4 poses; (inf, inf) when T_est is missing."""
    if _missing(T_est):
        return float("inf"), float("inf")
    T_est, T_gt = _as_T(T_est), _as_T(T_gt)
    return rotation_error(T_est[:3, :3], T_gt[:3, :3]), translation_error(T_est[:3, 3], T_gt[:3, 3])


def _identity_syms(syms) -> list[np.ndarray]:
    return [np.eye(4)] if syms is None or len(syms) == 0 else [np.asarray(S, float) for S in syms]


def mssd(T_est, T_gt, pts: np.ndarray, syms: Sequence[np.ndarray] | None = None) -> float:
    """Maximum Symmetry-aware Surface Distance (metres): min over symmetries of the max point distance."""
    if _missing(T_est):
        return float("inf")
    T_est, T_gt = _as_T(T_est), _as_T(T_gt)
    p_est = _tf(T_est, pts)
    return float(min(np.linalg.norm(p_est - _tf(T_gt @ S, pts), axis=1).max() for S in _identity_syms(syms)))


def _project(p: np.ndarray, K: np.ndarray) -> np.ndarray:
    h = p @ K.T
    z = np.where(np.abs(h[:, 2:3]) < 1e-12, 1e-12, h[:, 2:3])
    return h[:, :2] / z


def mspd(T_est, T_gt, pts: np.ndarray, K: np.ndarray, syms: Sequence[np.ndarray] | None = None) -> float:
    """Maximum Symmetry-aware Projection Distance (pixels)."""
    if _missing(T_est):
        return float("inf")
    T_est, T_gt = _as_T(T_est), _as_T(T_gt)
    K = np.asarray(K, float)
    uv_est = _project(_tf(T_est, pts), K)
    return float(min(np.linalg.norm(uv_est - _project(_tf(T_gt @ S, pts), K), axis=1).max()
                     for S in _identity_syms(syms)))


def depth_to_dist(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth (z) image -> distance-from-camera-centre image, same units; 0 stays 0."""
    h, w = depth.shape
    K = np.asarray(K, float)
    u = (np.arange(w) - K[0, 2]) / K[0, 0]
    v = (np.arange(h) - K[1, 2]) / K[1, 1]
    return depth * np.sqrt(1.0 + u[None, :] ** 2 + v[:, None] ** 2)


def visibility_masks(dist_test: np.ndarray, dist_gt: np.ndarray, dist_est: np.ndarray,
                     delta: float = VSD_DELTA) -> tuple[np.ndarray, np.ndarray]:
    """BOP19 visibility: a model pixel is visible where it is not behind the scene by more than delta,
    or where the scene has no depth; the estimate's mask also keeps pixels visible in the ground truth."""
    def vis(d_model):
        return ((d_model - dist_test <= delta) | (dist_test == 0)) & (d_model > 0)
    v_gt = vis(dist_gt)
    v_est = vis(dist_est) | (v_gt & (dist_est > 0))
    return v_gt, v_est


def vsd(depth_est: np.ndarray, depth_gt: np.ndarray, depth_test: np.ndarray, K: np.ndarray, diameter: float,
        taus: Sequence[float] = VSD_TAUS, delta: float = VSD_DELTA, normalized_by_diameter: bool = True,
        cost: str = "step") -> np.ndarray:
    """Visible Surface Discrepancy, one error in [0, 1] per tau.

    depth_est / depth_gt: depth of the object alone rendered at the estimated / ground-truth pose; depth_test:
    the measured depth; all HxW metres with 0 = no surface. Renderer-agnostic: the caller renders.
    """
    taus = np.asarray(taus, dtype=np.float64)
    K = np.asarray(K, float)
    shapes = {np.shape(depth_est), np.shape(depth_gt), np.shape(depth_test)}
    if len(shapes) != 1:
        raise ValueError(f"VSD needs depth maps of one size, got {sorted(shapes)}")
    d_test = depth_to_dist(np.asarray(depth_test, np.float64), K)
    d_gt = depth_to_dist(np.asarray(depth_gt, np.float64), K)
    d_est = depth_to_dist(np.asarray(depth_est, np.float64), K)
    v_gt, v_est = visibility_masks(d_test, d_gt, d_est, delta)
    inter = v_gt & v_est
    union = int((v_gt | v_est).sum())
    if union == 0:
        return np.ones(len(taus))
    comp = union - int(inter.sum())
    diffs = np.abs(d_gt[inter] - d_est[inter])
    if normalized_by_diameter:
        diffs = diffs / diameter
    errs = []
    for tau in taus:
        if cost == "step":
            c = float(np.count_nonzero(diffs >= tau))
        elif cost == "tlinear":
            c = float(np.minimum(diffs / tau, 1.0).sum())
        else:
            raise ValueError(f"unknown VSD cost {cost!r}; use step or tlinear")
        errs.append((c + comp) / union)
    return np.asarray(errs)


# --------------------------------------------------------------------------------------- aggregates
def _errors(errors) -> np.ndarray:
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    return np.where(np.isnan(e), np.inf, e)


def auc_vocap(errors, max_threshold: float = 0.1) -> float:
    """Area under the accuracy-threshold curve on [0, max_threshold], percent: the YCB-Video toolbox's VOCap.

    Errors are sorted, those above max_threshold (or missing) dropped while still counting in the
    denominator; the area is a right-endpoint step sum over the sorted errors, closed at max_threshold.
    """
    e = _errors(errors)
    n = e.size
    if n == 0:
        return float("nan")
    e = np.sort(e)
    acc = np.arange(1, n + 1) / n
    keep = e <= max_threshold
    rec, prec = e[keep], acc[keep]
    if rec.size == 0:
        return 0.0
    mrec = np.concatenate([[0.0], rec, [max_threshold]])
    mpre = np.concatenate([[0.0], prec, [prec[-1]]])
    mpre = np.maximum.accumulate(mpre)
    i = np.flatnonzero(mrec[1:] != mrec[:-1]) + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_threshold * 100.0)


def auc_trapezoid(errors, max_threshold: float = 0.1, step: float = 0.001) -> float:
    """Area under the recall-threshold curve sampled every `step` on [0, max_threshold] (trapezoid rule),
    percent: the FoundationPose convention."""
    e = _errors(errors)
    if e.size == 0:
        return float("nan")
    x = np.linspace(0.0, max_threshold, int(round(max_threshold / step)) + 1)
    y = recall_curve(e, x, inclusive=True)
    return float(np.trapezoid(y, x) / max_threshold * 100.0)


def recall_curve(errors, thresholds, inclusive: bool = False) -> np.ndarray:
    """Fraction of errors below each threshold (<= when inclusive); inf/NaN never count."""
    e = np.sort(_errors(errors))
    th = np.asarray(thresholds, dtype=np.float64)
    if e.size == 0:
        return np.full(th.shape, np.nan)
    return np.searchsorted(e, th, side="right" if inclusive else "left") / e.size


def recall(errors, threshold) -> float:
    """Fraction of instances with error < threshold (threshold may be per instance)."""
    e = _errors(errors)
    if e.size == 0:
        return float("nan")
    return float(np.mean(e < np.asarray(threshold, dtype=np.float64)))


def recall_at_diameter(errors, diameters, fraction: float = 0.1) -> float:
    """The classic ADD(-S) 0.1d accuracy: fraction of instances with error < fraction x diameter."""
    return recall(errors, fraction * np.asarray(diameters, dtype=np.float64))


def ar_vsd(vsd_errors, thetas: Sequence[float] = VSD_THETAS) -> float:
    """AR_VSD from an N x len(taus) error array: mean over taus and thetas of the recall (error < theta)."""
    e = np.asarray(vsd_errors, dtype=np.float64)
    if e.size == 0:
        return float("nan")
    e = np.where(np.isnan(e), np.inf, e.reshape(len(e), -1))
    th = np.asarray(thetas, dtype=np.float64)
    return float(np.mean(e[:, :, None] < th[None, None, :]))


def ar_mssd(mssd_errors, diameters, thresholds: Sequence[float] = MSSD_THRESHOLDS) -> float:
    """AR_MSSD: mean recall over thresholds 0.05..0.5 x diameter (per-instance diameters allowed)."""
    e = _errors(mssd_errors)
    if e.size == 0:
        return float("nan")
    d = np.broadcast_to(np.asarray(diameters, dtype=np.float64), e.shape)
    th = np.asarray(thresholds, dtype=np.float64)
    return float(np.mean(e[:, None] < d[:, None] * th[None, :]))


def ar_mspd(mspd_errors, image_width, thresholds: Sequence[float] = MSPD_THRESHOLDS) -> float:
    """AR_MSPD: mean recall over thresholds 5..50 px scaled by r = image_width / 640."""
    e = _errors(mspd_errors)
    if e.size == 0:
        return float("nan")
    r = np.broadcast_to(np.asarray(image_width, dtype=np.float64) / 640.0, e.shape)
    th = np.asarray(thresholds, dtype=np.float64)
    return float(np.mean(e[:, None] < r[:, None] * th[None, :]))


def ar_bop(ar_vsd_: float | None, ar_mssd_: float, ar_mspd_: float) -> float:
    """AR = mean(AR_VSD, AR_MSSD, AR_MSPD); with VSD unavailable (None/NaN), the mean of the other two."""
    parts = [x for x in (ar_vsd_, ar_mssd_, ar_mspd_) if x is not None and np.isfinite(x)]
    return float(np.mean(parts)) if parts else float("nan")
