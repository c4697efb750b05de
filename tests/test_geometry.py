"""The closed-form rotation conversions agree with scipy's general ones, small angles and half turns included."""
import numpy as np
from scipy.spatial.transform import Rotation

from tracker.core.geometry import mat_to_rotvec, rotvec_to_mat


def test_closed_form_rotations_match_scipy():
    rng = np.random.default_rng(0)
    for angle in (0.0, 1e-9, 1e-5, 0.1, 1.0, 3.0, np.pi - 1e-4, np.pi - 1e-7):
        for _ in range(50):
            a = rng.normal(size=3)
            rv = a / np.linalg.norm(a) * angle
            R = rotvec_to_mat(rv)
            assert np.allclose(R, Rotation.from_rotvec(rv).as_matrix(), atol=1e-12)
            assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
            back = mat_to_rotvec(R)
            # a half turn has two rotation vectors, +/- the axis: compare the rotations they make
            assert np.allclose(rotvec_to_mat(back), R, atol=1e-9)
            if angle < np.pi - 1e-3:
                assert np.allclose(back, rv, atol=1e-9)
    many = rng.normal(size=(4, 3))
    assert np.allclose(rotvec_to_mat(many), Rotation.from_rotvec(many).as_matrix())
    assert rotvec_to_mat(many).shape == (4, 3, 3)
