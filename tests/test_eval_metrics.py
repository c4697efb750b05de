"""Metric unit tests on hand-computed cases."""
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tracker.eval import metrics as M

CUBE = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.05, 0.05) for z in (-0.05, 0.05)])


def T_of(R=np.eye(3), t=(0, 0, 0)):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def Rz(deg):
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


GT = T_of(Rz(30), (0.1, -0.05, 0.8))


def test_identity_is_zero_everywhere():
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    assert M.add(GT, GT, CUBE) == pytest.approx(0.0, abs=1e-12)
    assert M.adds(GT, GT, CUBE) == pytest.approx(0.0, abs=1e-12)
    assert M.mssd(GT, GT, CUBE) == pytest.approx(0.0, abs=1e-12)
    assert M.mspd(GT, GT, CUBE, K) == pytest.approx(0.0, abs=1e-9)
    assert M.pose_errors(GT, GT) == pytest.approx((0.0, 0.0), abs=1e-7)


def test_known_translation_offset():
    est = GT.copy()
    est[:3, 3] += [0.003, 0.004, 0.0]  # 5 mm
    assert M.add(est, GT, CUBE) == pytest.approx(0.005)
    assert M.mssd(est, GT, CUBE) == pytest.approx(0.005)
    # Cube corners are 10 cm apart, so each ground-truth corner's nearest estimated corner is its own.
    assert M.adds(est, GT, CUBE) == pytest.approx(0.005)
    assert M.translation_error(est[:3, 3], GT[:3, 3]) == pytest.approx(0.005)
    # MSPD on a fronto-parallel shift: dx = f * 3 mm / z per point, with z from 0.75 to 0.85.
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    z_min = 0.8 - 0.05
    assert M.mspd(est, GT, CUBE, K) == pytest.approx(600 * 0.005 / z_min, rel=1e-9)


def test_known_rotation_offset():
    est = GT.copy()
    est[:3, :3] = GT[:3, :3] @ Rz(90)  # rotate the object 90 deg about its z axis
    # Each corner (x, y, z) goes to (-y, x, z): displacement sqrt(2) * |(x, y)| = sqrt(2) * 0.0707 = 0.1 m.
    assert M.add(est, GT, CUBE) == pytest.approx(0.1)
    assert M.adds(est, GT, CUBE) == pytest.approx(0.0, abs=1e-12)  # the cube maps onto itself
    assert math.degrees(M.rotation_error(est[:3, :3], GT[:3, :3])) == pytest.approx(90.0)


def test_symmetric_object_add_s_and_mssd():
    est = GT.copy()
    est[:3, :3] = GT[:3, :3] @ Rz(90)
    syms = [T_of(Rz(a)) for a in (0, 90, 180, 270)]
    assert M.add_or_adds(est, GT, CUBE, symmetric=True) == pytest.approx(0.0, abs=1e-12)
    assert M.add_or_adds(est, GT, CUBE, symmetric=False) == pytest.approx(0.1)
    assert M.mssd(est, GT, CUBE, syms) == pytest.approx(0.0, abs=1e-12)
    assert M.mssd(est, GT, CUBE) == pytest.approx(0.1)


def test_missing_estimate_is_infinite():
    assert M.add(None, GT, CUBE) == math.inf
    assert M.adds(np.full((4, 4), np.nan), GT, CUBE) == math.inf
    assert M.pose_errors(None, GT) == (math.inf, math.inf)


def test_batches_match_singles():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.05, 0.05, (300, 3))
    Tg = np.stack([T_of(Rotation.random(random_state=i).as_matrix(), (0, 0, 1)) for i in range(6)])
    Te = Tg.copy()
    Te[:, :3, 3] += rng.normal(0, 0.01, (6, 3))
    Te[2] = np.nan
    a, s = M.add_batch(Te, Tg, pts), M.adds_batch(Te, Tg, pts, chunk=2)
    for i in range(6):
        assert a[i] == pytest.approx(M.add(Te[i], Tg[i], pts))
        assert s[i] == pytest.approx(M.adds(Te[i], Tg[i], pts))
    assert np.isinf(a[2]) and np.isinf(s[2])


def test_auc_conventions_on_simple_distributions():
    # All errors zero: full area in both conventions.
    assert M.auc_vocap(np.zeros(10)) == pytest.approx(100.0)
    assert M.auc_trapezoid(np.zeros(10)) == pytest.approx(100.0)
    # All failures.
    assert M.auc_vocap([np.inf, np.inf]) == 0.0
    assert M.auc_trapezoid([np.inf, 0.2]) == 0.0
    # Errors uniform on [0, 10 cm]: the recall curve is the diagonal, area 50 %.
    e = np.linspace(0, 0.1, 10001)[1:]
    assert M.auc_vocap(e) == pytest.approx(50.0, abs=0.02)
    assert M.auc_trapezoid(e) == pytest.approx(50.0, abs=0.06)
    # Half at 2 cm, half missing. Trapezoid: recall 0.5 from 2 cm on, with the 1 mm ramp from 1 to 2 cm:
    # (0.1 - 0.02) * 0.5 + 0.001 * 0.25 over 0.1.
    e = [0.02] * 5 + [np.inf] * 5
    assert M.auc_trapezoid(e) == pytest.approx((0.08 * 0.5 + 0.001 * 0.25) / 0.1 * 100)
    # VOCap credits [0, 2 cm] with the recall of the first of the tied errors (0.1, as the toolbox's
    # find(mrec(2:end) ~= mrec(1:end-1)) + 1 does), then 0.5 up to 10 cm.
    assert M.auc_vocap(e) == pytest.approx((0.02 * 0.1 + 0.08 * 0.5) / 0.1 * 100)
    # Two errors, 2 and 6 cm: VOCap = 0.02*0.5 + 0.04*1 + 0.04*1 over 0.1.
    assert M.auc_vocap([0.02, 0.06]) == pytest.approx((0.02 * 0.5 + 0.08) / 0.1 * 100)
    # Errors above the range count in the denominator only.
    assert M.auc_vocap([0.0, 0.5]) == pytest.approx(50.0)


def test_recalls():
    e = [0.001, 0.004, 0.02, np.inf]
    assert M.recall(e, 0.005) == 0.5
    assert M.recall_at_diameter(e, diameters=[0.1, 0.1, 0.1, 0.1]) == 0.5  # 1 cm
    assert M.recall_at_diameter(e, diameters=[0.1, 0.1, 0.3, 0.1]) == 0.75  # per-instance 3 cm
    np.testing.assert_allclose(M.recall_curve(e, [0.0, 0.001, 0.03]), [0, 0, 0.75])
    np.testing.assert_allclose(M.recall_curve(e, [0.0, 0.001, 0.03], inclusive=True), [0, 0.25, 0.75])


def test_ar_mssd_mspd_thresholds():
    # MSSD 0.12 d: correct for thresholds 0.15 .. 0.5 d, 8 of 10.
    assert M.ar_mssd([0.012], 0.1) == pytest.approx(0.8)
    # MSPD 12 px at width 640: correct from 15 px on, 8 of 10; at width 1280 thresholds double: from 20 px (~30/2)
    assert M.ar_mspd([12.0], 640) == pytest.approx(0.8)
    assert M.ar_mspd([12.0], 1280) == pytest.approx(0.9)
    assert M.ar_mssd([np.inf], 0.1) == 0.0
    assert M.ar_bop(0.5, 0.7, 0.9) == pytest.approx(0.7)
    assert M.ar_bop(None, 0.7, 0.9) == pytest.approx(0.8)


def _plane_depth(z, h=40, w=40, box=(10, 30, 10, 30)):
    d = np.zeros((h, w))
    y0, y1, x0, x1 = box
    d[y0:y1, x0:x1] = z
    return d


K_SMALL = np.array([[100.0, 0, 20], [0, 100, 20], [0, 0, 1]])


def test_vsd_identity_and_shift():
    gt = _plane_depth(1.0)
    test = gt.copy()
    assert M.vsd(gt, gt, test, K_SMALL, diameter=0.1) == pytest.approx(np.zeros(10))
    # Estimate 1 cm behind on the same pixels: distance error 1 cm = 0.1 d per pixel (slightly more off-axis).
    est = _plane_depth(1.01)
    err = M.vsd(est, gt, test, K_SMALL, diameter=0.1)
    assert err[0] == pytest.approx(1.0)  # tau 0.05 d: every pixel wrong
    assert err[1] == pytest.approx(1.0)  # tau 0.10 d: distances a bit above 0.1 d still wrong
    np.testing.assert_allclose(err[2:], 0.0)  # tau >= 0.15 d: all right
    # Estimate on the wrong pixels (no overlap): every visible pixel is in the union only.
    est = _plane_depth(1.0, box=(0, 10, 0, 10))
    np.testing.assert_allclose(M.vsd(est, gt, test, K_SMALL, diameter=0.1), 1.0)


def test_vsd_occlusion_visibility():
    gt = _plane_depth(1.0)
    test = gt.copy()
    test[10:30, 10:20] = 0.5  # an occluder hides the left half of the object
    est = gt.copy()
    est[10:30, 10:20] = 1.5  # the estimate is wrong only where nothing of it can be seen
    np.testing.assert_allclose(M.vsd(est, gt, test, K_SMALL, diameter=0.1), 0.0)
    # No measured depth counts as visible (BOP19): now the hidden half is visible and wrong.
    test[10:30, 10:20] = 0.0
    np.testing.assert_allclose(M.vsd(est, gt, test, K_SMALL, diameter=0.1), 0.5)


def test_ar_vsd():
    errs = np.array([[0.0] * 10, [1.0] * 10])
    assert M.ar_vsd(errs) == pytest.approx(0.5)
    assert M.ar_vsd(np.full((1, 10), 0.2)) == pytest.approx(0.6)  # theta 0.25 .. 0.5
