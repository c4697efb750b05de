"""The feature-matching baseline on a synthetic textured plane with exact depth, and its geometric parts."""
import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from devices.frame import Frame, Intrinsics
from tracker.eval import metrics as M
from tracker.eval.peers import FeatureMatchPeer, ransac_rigid, umeyama

W, H = 320, 240
K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
HALF = 0.1  # the plane is 20 cm square


def _texture(n=512, seed=0):
    rng = np.random.default_rng(seed)
    small = rng.uniform(0, 255, (20, 20, 3)).astype(np.float32)
    tex = cv2.resize(small, (n, n), interpolation=cv2.INTER_CUBIC)
    return np.clip(tex, 0, 255).astype(np.uint8)


def _render_plane(T, tex):
    """Ray-cast the plane z = 0, |x|, |y| <= HALF of the object frame: RGB, depth (m), mask."""
    R, t = T[:3, :3], T[:3, 3]
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1)
    o = -R.T @ t
    dr = d @ R  # ray directions in the object frame (R^T d)
    s = -o[2] / np.where(np.abs(dr[..., 2]) < 1e-12, 1e-12, dr[..., 2])
    p = o + s[..., None] * dr
    mask = (s > 0) & (np.abs(p[..., 0]) <= HALF) & (np.abs(p[..., 1]) <= HALF)
    n = tex.shape[0]
    mx = ((p[..., 0] + HALF) / (2 * HALF) * (n - 1)).astype(np.float32)
    my = ((p[..., 1] + HALF) / (2 * HALF) * (n - 1)).astype(np.float32)
    rgb = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    rgb[~mask] = 40
    depth = np.where(mask, s, 0.0).astype(np.float32)  # ray z component is 1, so s is the depth
    return rgb, depth, mask


def _pose(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


@pytest.mark.parametrize("detector", ["sift", "orb"])
def test_recovers_known_relative_pose(detector):
    tex = _texture()
    T_A = _pose([np.pi + 0.15, 0.1, 0.0], [0.0, 0.0, 0.5])  # facing the camera, slightly tilted
    T_Q = _pose([0.0, 0.0, 0.3], [0.02, -0.01, 0.03]) @ T_A  # rotated ~17 deg about the view axis, moved
    rgb_a, d_a, m_a = _render_plane(T_A, tex)
    rgb_q, d_q, m_q = _render_plane(T_Q, tex)
    intr = Intrinsics.from_K(K, W, H)
    anchor = Frame(rgb_a, d_a, intr, 0, 0, mask=m_a)
    query = Frame(rgb_q, d_q, intr, 1, 1)
    res = FeatureMatchPeer(detector=detector, ransac_threshold_m=0.005).estimate(anchor, query, T_anchor_obj=T_A)
    assert res.ok, res.reason
    assert res.n_inliers >= 15
    T_rel_true = T_Q @ np.linalg.inv(T_A)
    r, t = M.pose_errors(res.T_rel, T_rel_true)
    assert np.degrees(r) < 1.5 and t < 0.005, (np.degrees(r), t)
    # The query pose follows from the anchor pose: T_Q_obj = T_A->Q @ T_A_obj.
    assert M.add(res.T_query_obj, T_Q, np.array([[x, y, 0] for x in (-HALF, HALF) for y in (-HALF, HALF)])) < 0.005


def test_fails_cleanly_without_texture():
    flat = np.full((H, W, 3), 128, np.uint8)
    depth = np.full((H, W), 0.5, np.float32)
    res = FeatureMatchPeer().relative_pose(flat, depth, K, None, flat, depth, K)
    assert not res.ok and res.T_rel is None and res.reason


def test_umeyama_recovers_similarity_and_rigid():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(50, 3))
    R = Rotation.random(random_state=3).as_matrix()
    t = np.array([0.3, -0.2, 1.0])
    R2, t2, s2 = umeyama(src, 2.5 * src @ R.T + t, with_scale=True)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t2, t, atol=1e-9)
    assert s2 == pytest.approx(2.5)
    R3, t3, s3 = umeyama(src, src @ R.T + t)
    np.testing.assert_allclose(R3, R, atol=1e-9)
    assert s3 == 1.0


def test_ransac_rejects_outliers():
    rng = np.random.default_rng(2)
    src = rng.uniform(-0.1, 0.1, (80, 3))
    T = _pose([0.2, -0.1, 0.4], [0.05, 0.0, 0.02])
    dst = src @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.0005, src.shape)
    bad = rng.choice(80, 30, replace=False)
    dst[bad] += rng.uniform(-0.2, 0.2, (30, 3))
    T_est, inl = ransac_rigid(src, dst, threshold_m=0.004, iterations=300, rng=rng)
    assert T_est is not None
    assert inl[np.setdiff1d(np.arange(80), bad)].mean() > 0.95 and inl[bad].mean() < 0.1
    r, t = M.pose_errors(T_est, T)
    assert np.degrees(r) < 0.5 and t < 0.002
