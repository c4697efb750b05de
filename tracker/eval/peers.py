"""Feature-matching relative-pose baseline (the paper's SIFT row): keypoints on anchor and query RGB inside the
object masks, matches lifted to 3D with depth, RANSAC over rigid 3-point fits, Umeyama on the inliers.

Convention: T_A->Q = T_Q_obj @ inv(T_A_obj) maps the object's anchor-camera points to query-camera points, so
T_Q_obj = T_A->Q @ T_A_obj.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from devices.frame import Frame


@dataclass(frozen=True)
class FeatureMatchResult:
    T_rel: np.ndarray | None  # T_A->Q, None when no pose was found
    T_query_obj: np.ndarray | None  # T_A->Q @ T_A_obj when the anchor pose was given
    n_keypoints: tuple[int, int]
    n_matches: int  # descriptor matches with valid depth on both sides
    n_inliers: int
    inlier_rmse_m: float
    reason: str = ""  # why T_rel is None

    @property
    def ok(self) -> bool:
        return self.T_rel is not None


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares (s,) R, t with dst ~ s R src + t (Umeyama 1991); Nx3 each, N >= 3."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0  # a reflection would fit better; take the best rotation instead
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (a ** 2).sum() * len(src)) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def ransac_rigid(src: np.ndarray, dst: np.ndarray, threshold_m: float = 0.01, iterations: int = 1000,
                 rng: np.random.Generator | None = None, min_spread_m: float = 1e-3
                 ) -> tuple[np.ndarray | None, np.ndarray]:
    """Robust rigid fit dst ~ R src + t: random 3-point hypotheses, most inliers wins, Umeyama refit on them.

    Returns (4x4 or None, inlier mask).
    """
    n = len(src)
    inl = np.zeros(n, bool)
    if n < 3:
        return None, inl
    rng = np.random.default_rng(0) if rng is None else rng
    best, best_count = None, 0
    for _ in range(iterations):
        idx = rng.choice(n, 3, replace=False)
        p = src[idx]
        # Skip near-collinear samples: their rotation about the line is undetermined.
        if np.linalg.norm(np.cross(p[1] - p[0], p[2] - p[0])) < min_spread_m ** 2:
            continue
        R, t, _ = umeyama(p, dst[idx])
        res = np.linalg.norm(src @ R.T + t - dst, axis=1)
        m = res < threshold_m
        c = int(m.sum())
        if c > best_count:
            best, best_count, inl = (R, t), c, m
            if c == n:
                break
    if best is None or best_count < 3:
        return None, np.zeros(n, bool)
    # Two refits: inliers of the refined pose can differ from those of the 3-point sample.
    for _ in range(2):
        R, t, _ = umeyama(src[inl], dst[inl])
        m = np.linalg.norm(src @ R.T + t - dst, axis=1) < threshold_m
        if m.sum() < 3:
            break
        inl = m
    R, t, _ = umeyama(src[inl], dst[inl])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T, inl


def _detector(kind: str, n_features: int):
    if kind == "sift":
        return cv2.SIFT_create(nfeatures=n_features), cv2.NORM_L2
    if kind == "orb":
        return cv2.ORB_create(nfeatures=n_features), cv2.NORM_HAMMING
    raise ValueError(f"unknown detector {kind!r}; use sift or orb")


def detect(rgb: np.ndarray, mask: np.ndarray | None, kind: str = "sift", n_features: int = 2000):
    """Keypoints (Nx2 float pixel coordinates) and descriptors inside `mask` (bool HxW or None)."""
    det, _ = _detector(kind, n_features)
    gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    m = None if mask is None else (np.asarray(mask, bool).astype(np.uint8) * 255)
    kps, desc = det.detectAndCompute(gray, m)
    if desc is None or not kps:
        return np.zeros((0, 2)), None
    return np.array([k.pt for k in kps], dtype=np.float64), desc


def match_descriptors(d1, d2, norm: int, ratio: float = 0.8) -> np.ndarray:
    """Lowe-ratio matches that are also mutual nearest neighbours; Mx2 indices (into d1, d2)."""
    if d1 is None or d2 is None or len(d1) < 2 or len(d2) < 2:
        return np.zeros((0, 2), int)
    bf = cv2.BFMatcher(norm)
    fwd = bf.knnMatch(d1, d2, k=2)
    back = {m.queryIdx: m.trainIdx for m in bf.match(d2, d1)}
    out = [(m.queryIdx, m.trainIdx) for m, n2 in (p for p in fwd if len(p) == 2)
           if m.distance < ratio * n2.distance and back.get(m.trainIdx) == m.queryIdx]
    return np.array(out, dtype=int).reshape(-1, 2)


def lift(uv: np.ndarray, depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates -> camera points with the depth at the nearest pixel; (Nx3, valid mask)."""
    h, w = depth.shape
    u = np.clip(np.round(uv[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(uv[:, 1]).astype(int), 0, h - 1)
    z = depth[v, u].astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1), valid


class FeatureMatchPeer:
    """Relative pose anchor -> query from 2D feature matches lifted with depth."""

    def __init__(self, detector: str = "sift", n_features: int = 2000, ratio: float = 0.8,
                 ransac_threshold_m: float = 0.01, ransac_iterations: int = 1000, min_inliers: int = 8,
                 seed: int = 0):
        _detector(detector, n_features)  # fail early on a bad name
        self.detector, self.n_features, self.ratio = detector, n_features, ratio
        self.threshold, self.iterations, self.min_inliers, self.seed = (ransac_threshold_m, ransac_iterations,
                                                                        min_inliers, seed)
        self._anchor_ref: tuple | None = None  # (rgb, mask) whose features are cached, held by reference
        self._anchor_feats = None

    def _anchor(self, rgb, mask):
        ref = self._anchor_ref
        if ref is None or ref[0] is not rgb or ref[1] is not mask:
            self._anchor_feats = detect(rgb, mask, self.detector, self.n_features)
            self._anchor_ref = (rgb, mask)
        return self._anchor_feats

    def relative_pose(self, rgb_a: np.ndarray, depth_a: np.ndarray, K_a: np.ndarray, mask_a: np.ndarray | None,
                      rgb_q: np.ndarray, depth_q: np.ndarray, K_q: np.ndarray, mask_q: np.ndarray | None = None,
                      T_anchor_obj: np.ndarray | None = None) -> FeatureMatchResult:
        """T_A->Q from arrays (RGB uint8, depth metres, 3x3 K, bool masks). Anchor features are cached."""
        uv_a, d_a = self._anchor(rgb_a, mask_a)
        uv_q, d_q = detect(rgb_q, mask_q, self.detector, self.n_features)
        nk = (len(uv_a), len(uv_q))
        _, norm = _detector(self.detector, 1)
        m = match_descriptors(d_a, d_q, norm, self.ratio)
        if len(m) < 3:
            return FeatureMatchResult(None, None, nk, len(m), 0, float("nan"), f"only {len(m)} feature matches")
        P_a, ok_a = lift(uv_a[m[:, 0]], depth_a, np.asarray(K_a, float))
        P_q, ok_q = lift(uv_q[m[:, 1]], depth_q, np.asarray(K_q, float))
        ok = ok_a & ok_q
        P_a, P_q = P_a[ok], P_q[ok]
        T, inl = ransac_rigid(P_a, P_q, self.threshold, self.iterations, np.random.default_rng(self.seed))
        n_in = int(inl.sum())
        if T is None or n_in < self.min_inliers:
            return FeatureMatchResult(None, None, nk, len(P_a), n_in, float("nan"),
                                      f"{n_in} RANSAC inliers of {len(P_a)} lifted matches (< {self.min_inliers})")
        rmse = float(np.sqrt(np.mean(np.sum((P_a[inl] @ T[:3, :3].T + T[:3, 3] - P_q[inl]) ** 2, axis=1))))
        TQ = None if T_anchor_obj is None else T @ np.asarray(T_anchor_obj, float)
        return FeatureMatchResult(T, TQ, nk, len(P_a), n_in, rmse)

    def estimate(self, anchor: Frame, query: Frame, anchor_mask: np.ndarray | None = None,
                 query_mask: np.ndarray | None = None, T_anchor_obj: np.ndarray | None = None) -> FeatureMatchResult:
        """Frame version: the anchor mask defaults to anchor.mask, the query mask to query.mask (or none)."""
        ma = anchor.mask if anchor_mask is None else anchor_mask
        mq = query.mask if query_mask is None else query_mask
        return self.relative_pose(anchor.rgb, anchor.depth, anchor.intrinsics.K, ma, query.rgb, query.depth,
                                  query.intrinsics.K, mq, T_anchor_obj)
