"""Overlay drawing on a small synthetic case with the real renderer, and the overlay-video sink's files."""
import time

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from devices.frame import Frame, Intrinsics
from tracker.model.object_model import ObjectModel
from tracker.stage.render import Renderer
from tracker.sinks import Sink
from tracker.sinks.overlay import (CONTOUR_COLOUR, OverlayVideoSink, draw_overlay, object_window,
                                   write_overlay_png)
from tracker.core.types import PoseEstimate, TrackState

INTR = Intrinsics(300.0, 300.0, 79.5, 59.5, 160, 120)


class SpyRenderer:
    """The real renderer, recording the windows it is asked for."""

    def __init__(self, delay_s=0.0):
        self.inner = Renderer(threads=1)
        self.windows = []
        self.delay_s = delay_s

    def render(self, mesh, T, intrinsics, window=None, size=None, **kw):
        self.windows.append(window)
        time.sleep(self.delay_s)
        return self.inner.render(mesh, T, intrinsics, window=window, size=size, **kw)

    def close(self):
        self.inner.close()


@pytest.fixture(scope="module")
def box():
    return ObjectModel(name="box", mesh=trimesh.creation.box(extents=(0.08, 0.06, 0.04)))


def _pose(angle_deg=25.0, z=0.5):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [angle_deg, -angle_deg, 10], degrees=True).as_matrix()
    T[:3, 3] = [0.01, -0.005, z]
    return T


def _bg():
    return np.full((INTR.height, INTR.width, 3), 90, np.uint8)


def _count(img, rgb):
    return int(np.all(img == np.array(rgb, np.uint8), axis=-1).sum())


def _pure(img, channel):
    others = [c for c in range(3) if c != channel]
    return int(((img[..., channel] > 200) & np.all(img[..., others] < 60, axis=-1)).sum())


def test_draw_overlay_contour_axes_box_and_text(box):
    T = _pose()
    spy = SpyRenderer()
    img = draw_overlay(_bg(), box, T, INTR.K, state=TrackState.TRACKING, fps=29.7, confidence=0.91, renderer=spy)
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    # rendered in a window around the object only
    (win,) = spy.windows
    assert win is not None and win[2] * win[3] < 0.5 * INTR.width * INTR.height
    assert win == object_window(box, T, INTR.K, INTR.width, INTR.height)

    sil = Renderer(threads=1).render(box.mesh, T, INTR).mask[0].astype(np.uint8)
    edge = cv2.morphologyEx(sil, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
    near_edge = cv2.dilate(edge, np.ones((7, 7), np.uint8)).astype(bool)
    contour = np.all(img == CONTOUR_COLOUR, axis=-1)
    assert contour.sum() > 40
    assert contour[near_edge].sum() >= 0.95 * contour.sum()  # the contour sits on the silhouette's edge
    assert edge.astype(bool)[contour].any()

    for c in range(3):  # x red, y green, z blue
        assert _pure(img, c) > 5, f"axis colour {c} missing"
    cyan = (img[..., 0] < 80) & (img[..., 1] > 200) & (img[..., 2] > 200)  # box edges are 1 px, antialiased
    assert cyan.sum() > 10
    assert (img[:12, :60].min(axis=-1) > 180).sum() > 10  # light status text in the top-left band


def test_large_object_contour_from_a_reduced_render(box):
    T = _pose(15, z=0.16)  # fills most of the image: its mask is rendered below full resolution
    spy = SpyRenderer()
    img = draw_overlay(_bg(), box, T, INTR.K, renderer=spy)
    sil = Renderer(threads=1).render(box.mesh, T, INTR).mask[0].astype(np.uint8)
    near_edge = cv2.dilate(cv2.morphologyEx(sil, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)),
                           np.ones((7, 7), np.uint8)).astype(bool)
    contour = np.all(img == CONTOUR_COLOUR, axis=-1)
    assert contour.sum() > 100 and contour[near_edge].sum() >= 0.9 * contour.sum()


def test_precomputed_mask_skips_rendering(box):
    T = _pose(40)
    sil = Renderer(threads=1).render(box.mesh, T, INTR).mask[0]

    class NoRender:
        def render(self, *a, **k):
            raise AssertionError("rendered although a mask was given")

    img = draw_overlay(_bg(), box, T, INTR, mask=sil, renderer=NoRender())
    assert _count(img, CONTOUR_COLOUR) > 40
    with pytest.raises(ValueError, match="mask"):
        draw_overlay(_bg(), box, T, INTR, mask=sil[:, :10])


def test_no_pose_draws_text_only(box):
    img = draw_overlay(_bg(), box, np.full((4, 4), np.nan), INTR.K, state="LOST", confidence=0.1)
    changed = np.any(img != 90, axis=-1)
    assert changed.any() and not changed[30:].any()
    img = draw_overlay(_bg(), box, _pose(z=-0.5), INTR.K)  # behind the camera: nothing, and no error
    assert not np.any(img != 90)


def test_write_overlay_png(tmp_path, box):
    p = write_overlay_png(tmp_path / "sub" / "est.png", _bg(), box, _pose(), INTR.K, state="TRACKING")
    back = cv2.imread(str(p))
    assert back.shape == (120, 160, 3)
    assert (back[..., 2] > 200).sum() > 5  # red axis, BGR on disk


def _frames(n, T0, t0=0):
    out = []
    for i in range(n):
        T = T0.copy()
        T[0, 3] += 0.003 * i
        f = Frame(_bg(), np.zeros((120, 160), np.float32), INTR, stamp_ns=(t0 + i) * 33_333_333, index=t0 + i)
        out.append((f, PoseEstimate("box", T, 0.9, TrackState.TRACKING, f.stamp_ns, f.index)))
    return out


def test_video_sink_mp4(tmp_path, box):
    sink = OverlayVideoSink(tmp_path / "out" / "overlay.mp4", fps=30, model=box)
    assert isinstance(sink, Sink)
    for f, e in _frames(6, _pose()):
        sink.write(e, f)
    sink.update_status({"fps": 30.0})
    sink.close()
    sink.close()  # idempotent
    sink.write(*_frames(1, _pose())[0][::-1])  # after close: ignored, no error
    assert (tmp_path / "out" / "overlay.mp4").stat().st_size > 1000
    cap = cv2.VideoCapture(str(tmp_path / "out" / "overlay.mp4"))
    n, first = 0, None
    while True:
        ok, fr = cap.read()
        if not ok:
            break
        first = fr if first is None else first
        n += 1
    cap.release()
    assert n == 6 and first.shape == (120, 160, 3)
    assert sink.stats()["written"] == 6 and sink.dropped == 0 and sink.errors == 0
    assert (first.astype(int) - 90).any()  # the overlay is in the video


def test_video_sink_png_fallback_every_and_objects_on_one_frame(tmp_path, box, caplog):
    other = ObjectModel(name="lid", mesh=trimesh.creation.box(extents=(0.03, 0.03, 0.03)))
    with OverlayVideoSink(tmp_path / "ov.mp4", every=2, models={"box": box, "lid": other}, codec="XXXX") as sink:
        for f, e in _frames(5, _pose()):
            sink.write(e, f)
            T = e.T_cam_obj.copy()
            T[1, 3] += 0.05
            sink.write(PoseEstimate("lid", T, 0.5, TrackState.LOST, e.stamp_ns, e.frame_index), f)
    pngs = sorted((tmp_path / "ov_frames").glob("*.png"))
    assert len(pngs) == 3 and not (tmp_path / "ov.mp4").exists()
    assert "PNG frames" in caplog.text
    img = cv2.cvtColor(cv2.imread(str(pngs[0])), cv2.COLOR_BGR2RGB)
    assert _count(img, CONTOUR_COLOUR) > 20 and _count(img, (255, 140, 0)) > 5  # both objects drawn


def test_video_sink_draws_each_object_in_its_own_colour(tmp_path, box):
    from tracker.sinks.overlay import OBJECT_COLOURS
    other = ObjectModel(name="lid", mesh=trimesh.creation.box(extents=(0.03, 0.03, 0.03)))
    with OverlayVideoSink(tmp_path / "ov.mp4", models={"box": box, "lid": other}, codec="XXXX") as sink:
        for f, e in _frames(1, _pose()):
            sink.write(e, f)
            T = e.T_cam_obj.copy()
            T[1, 3] += 0.05
            sink.write(PoseEstimate("lid", T, 0.9, TrackState.TRACKING, e.stamp_ns, e.frame_index), f)
    img = cv2.cvtColor(cv2.imread(str(tmp_path / "ov_frames" / "000000.png")), cv2.COLOR_BGR2RGB)
    ys = {}
    for name, colour in zip(("box", "lid"), OBJECT_COLOURS):
        hit = np.all(img == np.array(colour, np.uint8), axis=-1)
        hit[:20] = False  # leave out the text rows
        assert hit.sum() > 20, name
        ys[name] = np.nonzero(hit)[0].mean()
    assert ys["lid"] > ys["box"] + 5  # the lid, 5 cm lower, is drawn in the second colour


def test_video_sink_drops_when_the_encoder_is_behind_and_flushes_on_close(tmp_path, box):
    spy = SpyRenderer(delay_s=0.05)
    sink = OverlayVideoSink(tmp_path / "v.mp4", model=box, queue_size=1, renderer=spy)
    t = time.perf_counter()
    for f, e in _frames(12, _pose()):
        sink.write(e, f)
    assert time.perf_counter() - t < 0.35  # blocking would take >= 0.5 s: write() never waits on drawing or encoding
    sink.close()
    assert sink.dropped > 0 and sink.written + sink.dropped == 12 and sink.errors == 0
    assert len(spy.windows) == sink.written
