"""Rigid-transform and camera geometry: pure functions over float64 arrays (metres, radians).

Relative pose convention (Any6D): T_A->Q = T_Q_obj @ inv(T_A_obj), mapping anchor-camera points of the
object to query-camera points.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from devices.rotation import mat_to_quat_xyzw as _quat_xyzw


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of one (4x4) or many (Nx4x4) rigid transforms."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def relative_pose(T_anchor_obj: np.ndarray, T_query_obj: np.ndarray) -> np.ndarray:
    """T_A->Q = T_Q_obj @ inv(T_A_obj)."""
    return T_query_obj @ inv_T(T_anchor_obj)


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ T[:3, :3].T + T[:3, 3]


# one rotation (the tracking step's velocity and prediction) in closed form: scipy's general path costs
# ~50 us a call, several times per frame
def rotvec_to_mat(rv: np.ndarray) -> np.ndarray:
    rv = np.asarray(rv, dtype=np.float64)
    if rv.shape != (3,):
        return Rotation.from_rotvec(rv).as_matrix()
    th = float(np.sqrt(rv @ rv))
    if th < 1e-8:
        return np.eye(3) + _hat(rv)
    k = _hat(rv / th)
    return np.eye(3) + np.sin(th) * k + (1.0 - np.cos(th)) * (k @ k)


def mat_to_rotvec(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        return Rotation.from_matrix(R).as_rotvec()
    th = float(np.arccos(np.clip((R[0, 0] + R[1, 1] + R[2, 2] - 1.0) / 2.0, -1.0, 1.0)))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-6:
        return 0.5 * w
    if th > np.pi - 1e-3:    # near a half turn the skew part vanishes: the general path takes the axis
        return Rotation.from_matrix(R).as_rotvec()
    return th / (2.0 * np.sin(th)) * w


def _hat(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def mat_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) with w >= 0 (devices/rotation.py, the one conversion)."""
    return np.asarray(_quat_xyzw(R))


def quat_xyzw_to_mat(q: np.ndarray) -> np.ndarray:
    return Rotation.from_quat(np.asarray(q, dtype=np.float64)).as_matrix()


def rotation_error_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    c = (np.trace(R1.T @ R2) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def project(pts_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Nx3 camera points -> Nx2 pixel coordinates."""
    z = np.where(np.abs(pts_cam[:, 2]) < 1e-9, 1e-9, pts_cam[:, 2])
    u = K[0, 0] * pts_cam[:, 0] / z + K[0, 2]
    v = K[1, 1] * pts_cam[:, 1] / z + K[1, 2]
    return np.stack([u, v], axis=1)


def backproject(depth: np.ndarray, K: np.ndarray, x0: int = 0, y0: int = 0) -> np.ndarray:
    """HxW depth (metres) -> HxWx3 camera-frame points; (x0, y0) is the crop's offset in the image."""
    h, w = depth.shape
    u = np.arange(w, dtype=np.float32) + x0
    v = np.arange(h, dtype=np.float32) + y0
    uu, vv = np.meshgrid(u, v)
    z = depth.astype(np.float32)
    x = (uu - K[0, 2]) / K[0, 0] * z
    y = (vv - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1)


def random_rotation(rng: np.random.Generator, max_angle_rad: float | None = None) -> np.ndarray:
    """Uniform random rotation, or a random axis with an angle uniform in [0, max_angle]."""
    if max_angle_rad is None:
        return Rotation.random(random_state=rng).as_matrix()
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return rotvec_to_mat(axis * rng.uniform(0, max_angle_rad))


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, -1.0, 0.0])) -> np.ndarray:
    """Rotation R_cam_world whose camera z axis points from eye to target (OpenCV frame)."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up) if abs(np.dot(z, up)) < 0.99 * np.linalg.norm(up) else np.cross(z, [1.0, 0, 0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=0)


def viewpoint_rotations(n: int, inplane: int) -> list[np.ndarray]:
    """Rotations R_cam_obj covering the sphere: n Fibonacci viewpoints x `inplane` turns."""
    out = []
    k = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * k / n)
    theta = np.pi * (1 + 5 ** 0.5) * k
    dirs = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)
    for d in dirs:
        R_co = look_at(d, np.zeros(3))   # camera at d looking at the origin: rows are camera axes in obj frame
        for a in np.linspace(0, 2 * np.pi, inplane, endpoint=False):
            out.append(rotvec_to_mat([0, 0, a]) @ R_co)
    return out


def fit_plane(pts: np.ndarray, rng: np.random.Generator, iters: int = 200, tol: float = 0.008):
    """RANSAC plane (n, d) with n.p + d = 0, or None when there are too few points. All `iters` samples are
    drawn at once and scored on 400 of the points, the best 8 on all (a wide recovery search fits one per
    frame: 13 ms in a Python loop)."""
    if len(pts) < 50:
        return None
    a, b, c = (pts[i] for i in rng.integers(0, len(pts), size=(3, iters)))
    n = np.cross(b - a, c - a)
    nn = np.linalg.norm(n, axis=1)
    keep = nn > 1e-9          # a repeated or collinear sample spans no plane
    if not keep.any():
        return None
    n = n[keep] / nn[keep, None]
    d = -np.einsum("ij,ij->i", n, a[keep])
    # preemptive scoring: every sample on a subset, the best few on all points
    sub = pts[rng.integers(0, len(pts), size=min(len(pts), 400))]
    pre = (np.abs(sub @ n.T + d) < tol).sum(0)
    best = np.sort(np.argsort(-pre, kind="stable")[:8])
    n, d = n[best], d[best]
    counts = (np.abs(pts @ n.T + d) < tol).sum(0)
    k = int(np.argmax(counts))   # the first best sample, as a loop keeping strict improvements would
    if counts[k] < 0.2 * len(pts):
        return None
    return n[k], float(d[k])
