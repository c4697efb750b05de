"""Re-acquisition off the frame loop: where the object can be, and a worker thread that searches there.

While a tracker is LOST its frame loop only hands the newest frame to a `RecoveryWorker` and keeps
publishing LOST; the worker searches that frame and posts its best pose, tagged with the generation
of the loss it belongs to, so a result can never land on a later loss, another object or model.

Hypotheses come from where the object can be (`hypothesis_centres`):
- the last believed position, and where the last velocity would have carried it;
- object-sized depth segments (support plane removed, split at depth jumps), nearest those first;
- image regions whose colour histogram matches the model's rendered appearance (back-projection).
At each centre: the last rotation, turns of it about the viewing ray, and a set of viewpoints; the
tracker adds a dense rotation set at the found centres and ranks the pool with `depth_screen` (vectorised,
no rendering) before anything is polished.
"""
from __future__ import annotations

import logging
import os
import threading
from dataclasses import dataclass

import cv2
import numpy as np

from tracker.core.geometry import make_T, rotvec_to_mat
from tracker.core.types import Observation
from tracker.stage.occlusion import known_occluded
from tracker.stage.score import UNTEXTURED_COLOUR
from tracker.stage.sparse import GREY

log = logging.getLogger(__name__)

SCREEN_DEPTH_SHARE = 0.3   # of the screen's plausibility a textured model earns on depth alone; its print the rest
# grey levels of albedo spread (std) over a pose's consistent points below which its print says nothing: a
# plain-coloured face correlates with image noise (~4-5 levels) at random, and the true pose of a box half under
# a gripper, its plain end in view, scored 0.0 there against wrong poses' 0.7
SCREEN_FLAT_ALBEDO = 10.0
# ...and the image's grey-level spread there against the albedo's, below which the print is not there at all:
# correlation ignores the gain, so a pose that lays a printed face on a plain table correlates with its noise. At
# true poses the ratio is 0.48-0.82 (exposure, shading, blur; the track bench's five sequences, every 7th frame), at
# the wrong poses that outranked a true one 0.1-0.25
SCREEN_CONTRAST = 0.35
# a found centre's distance to the predictions counts this much for a colour region (against 1 for a depth segment)
# when the centres are ranked
COLOUR_NEARER = 0.5
WORKER_NICE = 2   # a little behind the frame loop; more starves the search on a busy machine


@dataclass(frozen=True)
class Job:
    """One search: a frame, what the tracker last believed, and the loss it serves."""

    generation: int
    obs: Observation
    stamp_ns: int
    index: int
    T_last: np.ndarray
    velocity: np.ndarray | None   # 6-vector per second (rotation vector, translation) or None
    lost_s: float
    round: int
    seed: np.ndarray | None = None   # the best plausible pose an earlier search of this loss found, or None
    # the rotation the object's spin over its last confident frames leads to at this frame (tracker._spin), or None
    expected: np.ndarray | None = None


@dataclass(frozen=True)
class Result:
    generation: int
    T: np.ndarray
    confidence: float
    stamp_ns: int
    index: int
    hypotheses: int
    search_ms: float
    cleared: bool = False   # T cleared the re-acquisition bar on its frame (the loop re-verifies it on its own)


class RecoveryWorker:
    """A thread that runs `search(job, stop_event, newer=take) -> Result | None` on the newest submitted
    job (stop_event: set when the search should give up, on cancel or close); `take()` hands the search
    the job submitted since (or None), so a search that found the object can follow it to the newest
    frame before it reports.

    `submit` never blocks (a pending job is replaced by the newer one); `poll(generation)` returns the
    latest result of that generation once. `close()` stops the thread and joins it. Workers given one
    `slots` semaphore take turns: several LOST objects do not oversubscribe the cores."""

    def __init__(self, search, name: str = "any6d-recovery", slots: threading.Semaphore | None = None):
        self._search = search
        self._slots = slots   # shared by the workers of several objects: at most that many search at once
        self._cv = threading.Condition()
        self._job: Job | None = None
        self._result: Result | None = None
        self._stop = threading.Event()
        self._abort = threading.Event()   # set by cancel() and close(): the running search gives up
        self._busy = False
        self.searches = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(self, job: Job) -> None:
        with self._cv:
            self._job = job
            self._cv.notify()

    def poll(self, generation: int) -> Result | None:
        with self._cv:
            r = self._result
            if r is not None and r.generation == generation:
                self._result = None
                return r
            if r is not None and r.generation != generation:
                self._result = None   # stale: a previous loss, never applied
            return None

    def _take(self) -> Job | None:
        with self._cv:
            job, self._job = self._job, None
            return job

    def cancel(self) -> None:
        """Drop the pending job and any result, and stop the running search (the tracker is tracking again,
        or was re-initialised: a search left running would take CPU from the frame loop)."""
        with self._cv:
            self._job = None
            self._result = None
            self._abort.set()

    def idle(self) -> bool:
        with self._cv:
            return self._job is None and not self._busy

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Block until no job is pending or running (offline evaluation and tests)."""
        with self._cv:
            return self._cv.wait_for(lambda: self._job is None and not self._busy, timeout)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def close(self, timeout: float = 10.0) -> None:
        self._stop.set()
        with self._cv:
            self._job = None
            self._abort.set()
            self._cv.notify_all()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.error("recovery worker did not stop within %.0f s", timeout)

    def _keeps(self, res: Result) -> bool:
        """Whether res replaces the result not yet polled: a quick search that ends right after a wide one
        must not hide the wide one's better pose before the frame loop has seen it."""
        r = self._result
        return r is None or r.generation != res.generation or res.confidence >= r.confidence

    def _loop(self) -> None:
        try:  # Linux: nice is per thread; under contention the frame loop goes first
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), WORKER_NICE)
        except (AttributeError, OSError):
            pass
        while not self._stop.is_set():
            with self._cv:
                self._cv.wait_for(lambda: self._job is not None or self._stop.is_set())
                if self._stop.is_set():
                    break
                job, self._job = self._job, None
                self._busy = True
                self._abort.clear()
            try:
                if self._slots is None:
                    res = self._search(job, self._abort, newer=self._take)
                else:
                    with self._slots:
                        res = None if self._abort.is_set() else self._search(job, self._abort, newer=self._take)
            except Exception:  # a failed search must not kill recovery for the rest of the stream
                self.errors += 1
                log.exception("recovery search failed on frame %d", job.index)
                res = None
            with self._cv:
                self._busy = False
                self.searches += 1
                if res is not None and not self._abort.is_set() and self._keeps(res):
                    self._result = res
                self._cv.notify_all()


# ------------------------------------------------------------------------------------- hypotheses

@dataclass(frozen=True)
class Appearance:
    """The model's rendered colour, as a hue-saturation histogram for back-projection."""

    hist: np.ndarray      # 30 x 32 float32, normalised to 0..255
    usable: bool          # a grey or dark model has no colour to look for

    @classmethod
    def from_rgb(cls, rgb_pts: np.ndarray) -> "Appearance":
        px = np.clip(rgb_pts.reshape(-1, 1, 3), 0, 255).astype(np.uint8)
        hsv = cv2.cvtColor(px, cv2.COLOR_RGB2HSV)
        hist = cv2.calcHist([hsv], [0, 1], None, [30, 32], [0, 180, 0, 256])
        sat = float(np.median(hsv[:, 0, 1]))
        cv2.normalize(hist, hist, 0, 255, cv2.NORM_MINMAX)
        return cls(hist.astype(np.float32), sat > 40)


def observed_colours(vs, T: np.ndarray, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, tau: float,
                     points: int = 96) -> np.ndarray:
    """n x 3 uint8: the image's colours at the closest view's surface points at pose T that meet the observed
    depth within tau, so not an occluder's in front nor the background's behind: what the camera makes of the
    model's colours (its exposure, white balance and noise), which the rendered albedo is not."""
    p, _ = _view_points(vs, T[None], points)
    z, d, inside, u, v = _observed_at(p, depth, K)
    met = (inside & (d > 0) & (np.abs(d - z) < tau))[0]
    return rgb[v[0][met], u[0][met]]


def colour_regions(rgb: np.ndarray, depth: np.ndarray, app: Appearance, obj_px: float, keep: int = 2,
                   step: int = 4) -> list[tuple[float, float, float, float]]:
    """(u, v, strength, z) of image regions, object-sized, whose colours the model's histogram explains; z is
    the median depth of the pixels there that have the model's colours (not of a hand in front of it)."""
    if not app.usable:
        return []
    small = rgb[::step, ::step]
    hsv = cv2.cvtColor(np.ascontiguousarray(small), cv2.COLOR_RGB2HSV)
    # ratio histogram (Swain & Ballard): model colours that are rare in this image count most
    img_hist = cv2.calcHist([hsv], [0, 1], None, [30, 32], [0, 180, 0, 256])
    model = app.hist * (img_hist.sum() / max(float(app.hist.sum()), 1e-9))
    ratio = (np.minimum(model / np.maximum(img_hist, 1e-9), 1.0) * 255).astype(np.float32)
    bp = cv2.calcBackProject([hsv], [0, 1], ratio, [0, 180, 0, 256], 1).astype(np.float32)
    d = depth[::step, ::step]
    bp[(d <= 0) | known_occluded(d)] = 0   # no depth, or another tracked object there
    k = max(3, int(obj_px / step * 0.6)) | 1
    blur = cv2.boxFilter(bp, -1, (k, k))
    out = []
    for _ in range(keep):
        _, mx, _, (x, y) = cv2.minMaxLoc(blur)
        if mx < 60:      # less than ~1/4 of the window looks like the model
            break
        r = k // 2
        rows, cols = slice(max(y - r, 0), y + r + 1), slice(max(x - r, 0), x + r + 1)   # the box filter's window
        win_bp = bp[rows, cols]
        z = d[rows, cols][win_bp >= 0.5 * win_bp.max()]   # mx > 0: some pixel there has depth and the colours
        out.append((x * step + step / 2, y * step + step / 2, mx / 255.0, float(np.median(z))))
        cv2.rectangle(blur, (x - k, y - k), (x + k, y + k), 0, -1)
    return out


def depth_segments(depth: np.ndarray, K: np.ndarray, diameter: float, seed: int, step: int = 2):
    """(u, v, z) of object-sized depth segments, on a subsampled image (support plane removed)."""
    from tracker.register.masks import MaskError, surface_without_plane
    d = np.ascontiguousarray(depth[::step, ::step])
    d[known_occluded(d)] = 0   # another tracked object: neither a segment nor support plane
    Ks = K.copy()
    Ks[:2] /= step
    h, w = d.shape
    try:
        allowed = surface_without_plane(d, Ks, np.ones((h, w), bool), seed=seed)
    except MaskError:
        return []
    n, lab, stats, cent = cv2.connectedComponentsWithStats(allowed.astype(np.uint8), connectivity=4)
    out = []
    for k in range(1, n):
        area = stats[k, cv2.CC_STAT_AREA]
        if area < 12:
            continue
        x0, y0, bw, bh = stats[k, :4]
        sub = d[y0:y0 + bh, x0:x0 + bw][lab[y0:y0 + bh, x0:x0 + bw] == k]
        z = float(np.median(sub))
        expect = np.pi * (0.5 * diameter * Ks[0, 0] / z) ** 2
        if not (0.08 * expect <= area <= 2.0 * expect):
            continue
        out.append((cent[k][0] * step + (step - 1) / 2, cent[k][1] * step + (step - 1) / 2, z))
    return out


def centre_velocity(velocity: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The linear velocity (m/s) of the point c (camera frame) under a pose velocity (rotation vector, translation)
    per second that moves a pose T to exp(velocity dt) T."""
    return np.cross(velocity[:3], c) + velocity[3:]


def _ray_point(K: np.ndarray, u: float, v: float, z: float) -> np.ndarray:
    return (np.linalg.inv(K) @ np.array([u, v, 1.0])) * z


def hypothesis_centres(job: Job, diameter: float, hull_radius: float, app: Appearance | None,
                       max_centres: int = 5, wide: bool = True) -> list[np.ndarray]:
    """Object centres (camera frame) worth trying, most plausible first: the last position and where
    the velocity carries it, then colour regions, then depth segments ranked by distance to those."""
    K, rgb, depth = job.obs.K, job.obs.rgb, job.obs.depth
    c_last = job.T_last[:3, 3]
    preds = [c_last]
    if job.velocity is not None:
        # the velocity moves a pose by (rotation about the camera's origin, translation): the centre's own
        # velocity is w x c + v (the translation alone is off by the spin's w x c, metres per second at 0.6 m)
        dt = min(job.lost_s, 1.0)
        preds.append(c_last + centre_velocity(job.velocity, c_last) * dt)
    if not wide:
        return preds

    def dist(c):
        return min(np.linalg.norm(c - p) for p in preds)
    # colour regions and depth segments nearest the prediction first, a colour region (it says "looks like the
    # model") as if half as far: a yellow distractor 3.9 d from a bottle's last place came before the bottle's own
    # segment 0.5 d from it, and took the dense rotations for the 36 frames the bottle came out from under a hand
    coloured, segments = [], []
    if app is not None:
        z_ref = max(float(c_last[2]), 0.1)
        obj_px = diameter * K[0, 0] / z_ref
        for u, v, _, z in colour_regions(rgb, depth, app, obj_px):
            coloured.append(_ray_point(K, u, v, z + hull_radius * 0.5))
    for u, v, z in depth_segments(depth, K, diameter, seed=job.round, step=4):
        segments.append(_ray_point(K, u, v, z + hull_radius * 0.5))
    ranked = [(dist(c) * COLOUR_NEARER, c) for c in coloured] + [(dist(c), c) for c in segments]
    found = [c for _, c in sorted(ranked, key=lambda kc: kc[0])]
    # a found centre beside a prediction is kept too: it is where the object is measured to be, and only found
    # centres get the dense rotation set (an object fully in view 0.16 d from its last place, turned while hidden,
    # had its depth segment dropped as a duplicate of the last place, and no rotation near its own was tried)
    out: list[np.ndarray] = []
    for c in found:
        if all(np.linalg.norm(c - o) > 0.3 * diameter for o in out):
            out.append(c)
    return (preds + out)[:max_centres]


def rotations_at(c: np.ndarray, R_last: np.ndarray, views: list[np.ndarray], turns: int = 4) -> list[np.ndarray]:
    """Poses at centre c: the last rotation, its turns about the viewing ray, and the viewpoint set."""
    ray = c / max(np.linalg.norm(c), 1e-9)
    out = [make_T(rotvec_to_mat(ray * a) @ R_last, c) for a in np.linspace(0, 2 * np.pi, turns, endpoint=False)] \
        if turns else []
    out += [make_T(R, c) for R in views]
    return out


def _view_points(vs, H: np.ndarray, points: int, colour: bool = False):
    """Per pose of H (N x 4 x 4): `points` of the closest view's surface points in the camera frame (N x m x 3)
    and the box centres (N x 3); with `colour` also the points' albedo grey level (N x m) and whether their
    colour was observed (N x m, or None for a fully known surface: ViewSphere.observed)."""
    R, t = H[:, :3, :3], H[:, :3, 3]
    c = np.einsum("nij,j->ni", R, vs.centre) + t
    to_cam = -np.einsum("nji,nj->ni", R, c)                          # camera direction in the object frame
    view = np.argmax(to_cam @ vs.dirs.T, axis=1)
    step = max(1, vs.pts.shape[1] // points)
    p = vs.pts[view, ::step] @ R.transpose(0, 2, 1) + t[:, None]
    if not colour:
        return p, c
    return p, c, vs.albedo[view, ::step], None if vs.observed is None else vs.observed[view, ::step]


def _observed_at(p: np.ndarray, depth: np.ndarray, K: np.ndarray):
    """(model depth z, observed depth d at the points' pixels, inside the image, the pixels' (u, v) clipped to
    the image) for camera points N x m x 3."""
    z = p[..., 2]
    zs = np.maximum(z, 1e-6)
    u = np.rint(K[0, 0] * p[..., 0] / zs + K[0, 2]).astype(np.int64)
    v = np.rint(K[1, 1] * p[..., 1] / zs + K[1, 2]).astype(np.int64)
    h, w = depth.shape
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (z > 0)
    u, v = np.clip(u, 0, w - 1), np.clip(v, 0, h - 1)
    return z, depth[v, u], inside, u, v


def depth_screen(vs, H: np.ndarray, depth: np.ndarray, K: np.ndarray, tau: float, points: int = 48,
                 rgb: np.ndarray | None = None) -> np.ndarray:
    """A cheap plausibility per pose of H (N x 4 x 4), vectorised over all of them: on `points` of the
    closest view's surface points, the share that meets the observed depth within tau (against those
    the sensor sees behind the surface), times how much of the silhouette that covers. Loose by design
    (tau wide enough for a centre a fraction of the diameter off): it only ranks hypotheses for the polish.
    With `rgb` (and a textured model) also times how the observed grey level on the consistent points
    correlates with the model's albedo there: the depth of a box fits four turns of it alike, its print not. That
    correlation counts for less where the image shows less contrast than the albedo (SCREEN_CONTRAST) and is neutral
    where the albedo there is plain (SCREEN_FLAT_ALBEDO); an occluder in front excuses up to half the points."""
    p, c, albedo, known = _view_points(vs, H, points, colour=True)
    z, d, inside, u, v = _observed_at(p, depth, K)
    seen = inside & (d > 0)
    ok = seen & (np.abs(d - z) < tau)
    con = ok.sum(1)
    contra = (seen & (d - z >= tau)).sum(1)
    # the consistent share of the silhouette, an occluder in front excused for up to half of it: a box half under a
    # gripper is as plausible as one in full view, and slid out onto the table beside it, less
    front = (seen & (z - d >= tau)).sum(1)
    n_in = inside.sum(1)
    s = con / (con + contra + 1.0) * np.minimum(1.0, con / (0.5 * np.maximum(np.maximum(n_in - front, 0.5 * n_in), 1)))
    if rgb is None or not vs.textured:
        return s
    g = rgb[v, u].astype(np.float64) @ GREY
    ok_c = ok if known is None else ok & known   # a fused model's never-observed surface has no print to compare
    n = np.maximum(ok_c.sum(1), 1)
    a = np.where(ok_c, g - (g * ok_c).sum(1, keepdims=True) / n[:, None], 0.0)
    b = np.where(ok_c, albedo - (albedo * ok_c).sum(1, keepdims=True) / n[:, None], 0.0)
    ncc = np.clip((a * b).sum(1) / np.maximum(np.sqrt((a * a).sum(1) * (b * b).sum(1)), 1e-9), 0.0, 1.0)
    ncc = ncc * (ok_c.sum(1) >= 8)
    s_alb, s_img = np.sqrt((b * b).sum(1) / n), np.sqrt((a * a).sum(1) / n)
    ncc = ncc * np.clip(s_img / np.maximum(s_alb, 1e-9) / SCREEN_CONTRAST, 0.0, 1.0)
    flat = np.clip(s_alb / SCREEN_FLAT_ALBEDO, 0.0, 1.0)   # 1: print enough to judge
    ncc = flat * ncc + (1 - flat) * UNTEXTURED_COLOUR
    if known is not None:   # ...and counts as the score counts a plain model's colour: neither for nor against
        share = ok_c.sum(1) / np.maximum(con, 1)
        ncc = share * ncc + (1 - share) * UNTEXTURED_COLOUR
    return s * (SCREEN_DEPTH_SHARE + (1 - SCREEN_DEPTH_SHARE) * ncc)


def depth_evidence(vs, T: np.ndarray, depth: np.ndarray, K: np.ndarray, tau: float, points: int = 96) -> float:
    """The share of the closest view's surface points at pose T, of those inside the image, whose observed
    depth can confirm or contradict the pose: at the surface (within tau) or behind it. Depth in front is an
    occluder, no depth says nothing: near 0 (a stereo shadow cast by a near occluder blanks the object's
    depth while its image stays in view, a hand covers it) a low score is no evidence against the pose."""
    z, d, inside, _, _ = _observed_at(_view_points(vs, T[None], points)[0], depth, K)
    n = int(inside.sum())
    return float((inside & (d > 0) & (d > z - tau)).sum() / n) if n else 0.0


def in_image_share(vs, T: np.ndarray, K: np.ndarray, shape: tuple[int, int], points: int = 96) -> float:
    """The share of the closest view's surface points at pose T that project inside an image of this shape."""
    return float(_observed_at(_view_points(vs, T[None], points)[0], np.zeros(shape[:2], np.float32), K)[2].mean())


def depth_snap(vs, H: np.ndarray, depth: np.ndarray, K: np.ndarray, gate: float, points: int = 48,
               rounds: int = 2) -> np.ndarray:
    """H (N x 4 x 4) with each pose slid along its viewing ray until its closest view's surface points meet
    the observed depth (the median offset of the points within `gate` of it), vectorised. A centre guessed
    from a front surface is off along the ray by how far the object reaches towards the camera, which
    depends on its rotation (a bottle seen end-on: half its length); the polish only pulls ~0.1 d."""
    H = H.copy()
    for _ in range(rounds):
        p, c = _view_points(vs, H, points)
        z, d, inside, _, _ = _observed_at(p, depth, K)
        r = np.where(inside & (d > 0) & (np.abs(d - z) < gate), d - z, np.nan)
        enough = np.sum(np.isfinite(r), axis=1) >= max(5, points // 8)
        shift = np.zeros(len(H))
        if enough.any():
            shift[enough] = _row_nanmedian(r[enough])
        ray = c / np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-9)
        H[:, :3, 3] += ray * (shift / np.maximum(ray[:, 2], 1e-3))[:, None]
    return H


def _row_nanmedian(r: np.ndarray) -> np.ndarray:
    """np.nanmedian(r, axis=1) for rows with a finite entry, by one sort (numpy's goes through masked arrays
    for short rows: 7 ms of a recovery search)."""
    s = np.sort(r, axis=1)               # NaN sorts last
    k = np.isfinite(r).sum(1)
    i = np.arange(len(r))
    return 0.5 * (s[i, (k - 1) // 2] + s[i, k // 2])


def align_translation(vs, H: np.ndarray, depth: np.ndarray, K: np.ndarray, tau: float, step: float,
                      rounds: int = 2) -> np.ndarray:
    """H (N x 4 x 4) with each pose moved across its viewing ray to the best of a 3 x 3 grid of offsets
    `step` apart (halving each round), by `depth_screen`, and slid along the ray by `depth_snap`: a centre
    from a colour region or a depth segment is a few centimetres off, more than the polish pulls."""
    H = depth_snap(vs, H, depth, K, 6 * tau)
    g = np.array([(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)], float)
    for _ in range(rounds):
        c = H[:, :3, 3]
        ray = c / np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-9)
        e1 = np.cross(ray, [0.0, 1.0, 0.0])
        e1 /= np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-9)
        e2 = np.cross(ray, e1)
        off = step * (g[None, :, :1] * e1[:, None] + g[None, :, 1:] * e2[:, None])     # N x 9 x 3
        C = np.repeat(H[:, None], len(g), axis=1)
        C[..., :3, 3] += off
        C = depth_snap(vs, C.reshape(-1, 4, 4), depth, K, 3 * tau, rounds=1)
        s = depth_screen(vs, C, depth, K, tau).reshape(len(H), len(g))
        H = C.reshape(len(H), len(g), 4, 4)[np.arange(len(H)), np.argmax(s, axis=1)]
        step *= 0.5
    return H


@dataclass(frozen=True)
class ColourEvidence:
    """What the colours say of a pose: of the closest view's points that meet the observed depth (met),
    the share whose colour the model observed (seen: 1 without a fused model's flag), and of those seen
    points the share with the model's chromaticity (chroma; 0 with fewer than 10 seen points)."""

    met: int
    seen: float
    seen_points: int
    chroma: float


def colour_evidence(vs, T: np.ndarray, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, tau: float,
                    tol: float = 0.05) -> ColourEvidence:
    """Of the closest view's surface points at pose T that meet the observed depth within tau (an
    occluder in front does not count), the share whose observed chromaticity (r, g over r + g + b, of the
    3 x 3 pixels around the point: blind to shading, exposure and vignetting) lies within tol of the
    model's albedo there, on the points whose colour the model observed only (a fused model's prior-only surface is one plain colour, which says
    nothing either way). The score's grey-level correlation can be fooled by a striped plane that takes a
    box face; hue is not as easily."""
    c = T[:3, :3] @ vs.centre + T[:3, 3]
    v = -(T[:3, :3].T @ c)
    view = int(np.argmax(vs.dirs @ (v / max(np.linalg.norm(v), 1e-12))))
    p = vs.pts[view] @ T[:3, :3].T + T[:3, 3]
    z = np.maximum(p[:, 2], 1e-6)
    u = np.rint(K[0, 0] * p[:, 0] / z + K[0, 2]).astype(np.int64)
    w = np.rint(K[1, 1] * p[:, 1] / z + K[1, 2]).astype(np.int64)
    h, wd = depth.shape
    inside = (u >= 0) & (u < wd) & (w >= 0) & (w < h) & (p[:, 2] > 0)
    u, w = np.clip(u, 0, wd - 1), np.clip(w, 0, h - 1)
    met = inside & (depth[w, u] > 0) & (np.abs(depth[w, u] - p[:, 2]) < tau)
    n_met = int(met.sum())
    seen = met if vs.observed is None else met & vs.observed[view]
    n_seen = int(seen.sum())
    share = n_seen / n_met if n_met else 0.0
    if n_seen < 10:
        return ColourEvidence(n_met, share, n_seen, 0.0)
    obs = _box_mean(rgb, u[seen], w[seen])
    ref = vs.rgb[view][seen].astype(np.float64)

    def chroma(x):
        return x[:, :2] / np.maximum(x.sum(1, keepdims=True), 1.0)
    return ColourEvidence(n_met, share, n_seen, float(np.mean(np.linalg.norm(chroma(obs) - chroma(ref), axis=1) < tol)))


def _box_mean(rgb: np.ndarray, u: np.ndarray, w: np.ndarray, r: int = 1) -> np.ndarray:
    """N x 3: the image's colour averaged over the (2r + 1)^2 pixels around each (u, w). One pixel's shot
    and read noise moves the chromaticity of a dark colour by more than the check's tolerance (the demo's
    blob at its true pose: 0.29 of its points within it, 0.43 with this mean); the mean has a third of the
    noise, and other colours stay as far apart."""
    h, wd = rgb.shape[:2]
    acc = np.zeros((len(u), 3))
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            acc += rgb[np.clip(w + dy, 0, h - 1), np.clip(u + dx, 0, wd - 1)]
    return acc / (2 * r + 1) ** 2


def chroma_agreement(vs, T: np.ndarray, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, tau: float,
                     tol: float = 0.05) -> float:
    """colour_evidence's chroma: the share of the depth-confirmed, observed surface with the model's colours."""
    return colour_evidence(vs, T, rgb, depth, K, tau, tol).chroma
