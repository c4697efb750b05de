"""Rotation matrix -> unit quaternion in plain floats: the one conversion that the recording formats,
the pose logs and the Zenoh messages all use (devices/ cannot import tracker/, so it lives here)."""
from __future__ import annotations

import math


def mat_to_quat_xyzw(R) -> list[float]:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation: the top-left 3x3 of `R` (nested lists or an
    array, 3x3 or 4x4). Plain floats because scipy's Rotation costs ~90 us a call, most of a 200 Hz
    frame's publish budget."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = R[0][:3], R[1][:3], R[2][:3]
    tr = m00 + m11 + m22
    # Shepperd: divide by the largest of 4w^2, 4x^2, 4y^2, 4z^2 for numerical stability.
    if tr >= m00 and tr >= m11 and tr >= m22:
        s = 2.0 * math.sqrt(max(1.0 + tr, 1e-300))
        q = [(m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s]
    elif m00 >= m11 and m00 >= m22:
        s = 2.0 * math.sqrt(max(1.0 + m00 - m11 - m22, 1e-300))
        q = [0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s]
    elif m11 >= m22:
        s = 2.0 * math.sqrt(max(1.0 + m11 - m00 - m22, 1e-300))
        q = [(m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 + m22 - m00 - m11, 1e-300))
        q = [(m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s]
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if q[3] < 0:
        n = -n
    return [q[0] / n, q[1] / n, q[2] / n, q[3] / n]


def mat_to_quat_wxyz(R) -> list[float]:
    """The same quaternion in (w, x, y, z) order, w >= 0 (the YCB-Video pose files)."""
    x, y, z, w = mat_to_quat_xyzw(R)
    return [w, x, y, z]
