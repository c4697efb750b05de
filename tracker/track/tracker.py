"""Frame-to-frame tracking with loss detection and recovery: INIT -> TRACKING <-> LOST.

Each frame: predict with a constant SE(3) velocity per second of stamp time (a dropped frame does not
shrink the motion), polish with the sparse polish (tracker/stage/sparse.py: a few hundred view-sphere points,
depth + contour + photometric Gauss-Newton; nothing rendered) and score with the sparse absolute
confidence on the same points; only a sparse score near a decision threshold is re-checked with the
dense render-and-compare score. A frame that scores low is rerun as the full stage (K ONNX refiner
iterations, then the polish) and keeps the better pose; the first such retry of a run, when the frame is not
lost, runs on a worker thread and a later frame takes its pose. The symmetric-twin check runs on a worker
thread too. A frame below the hard threshold, or M frames below the soft one, or the object leaving the
image, means LOST.

A LOST tracker never searches on the frame loop: it hands the newest frame to a recovery worker thread
(tracker/track/recovery.py) and publishes LOST with the last believed pose at the camera's rate; on a frame
the worker has nothing for, it only tracks from the last pose (carried on) and the seed once (_look). A pose
the worker or the look finds is re-verified on the current frame (polish, dense score) and only then returns
the state to TRACKING. `polish="dense"` / `score="dense"` / `recovery="inline"` keep the previous paths for
ablation and offline use. A pose the tracker does not believe is never reported as TRACKING.
"""
from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from devices.frame import Frame
from tracker.stage.crop import crop_windows
from tracker.core.geometry import inv_T, make_T, random_rotation, rotvec_to_mat, mat_to_rotvec, viewpoint_rotations
from tracker.stage.occlusion import mark_occluders
from tracker.model.object_model import ObjectModel
from tracker.track.recovery import (Appearance, Job, RecoveryWorker, Result, align_translation, chroma_agreement,
                                    colour_evidence, depth_evidence, depth_screen, depth_snap, hypothesis_centres,
                                    in_image_share, observed_colours, rotations_at)
from tracker.stage.refiner import Refiner
from tracker.stage.render import Renderer
from tracker.stage.score import ScoreConfig, score_poses
from tracker.stage.sparse import SparseConfig, contour_agreement, view_sphere
from tracker.stage.stage import Stage, StageConfig, StageResult
from tracker.stage.threads import LOOP_GATE
from tracker.stage.twins import revolution_axis, twin_transforms, twins_of
from tracker.core.types import Observation, PoseEstimate, TrackState

log = logging.getLogger(__name__)

LOST_VELOCITY_MAX_AGE_NS = 500_000_000   # a confident frame's velocity older than this says nothing of the loss
# a fused model's expected turn after a loss comes from the rotation over the confident frames of this last stretch
# of time: one frame's velocity is two poses' noise over 33 ms (the mustard's 46 deg/s spin read as 76 and 113)
SPIN_WINDOW_NS = 500_000_000
# ...and where those span less than SPIN_MIN_NS (a track re-acquired a few frames before the loss, its first poses
# still settling), from the newest confident frame at least that much older, of the last SPIN_HISTORY_NS
SPIN_MIN_NS = 250_000_000
SPIN_HISTORY_NS = 2_000_000_000


@dataclass(frozen=True)
class TrackerConfig:
    refine_iters: int = 2
    use_refiner: bool = True
    # per frame the polish runs alone while it is believed; the refiner (wider basin, ~4 ms per
    # iteration) reruns the stage from the prediction when the polish scores below retry_conf, and
    # always refines the recovery hypotheses
    refiner_every_frame: bool = False
    retry_conf: float = 0.6
    retry_iters: int = 2           # refiner iterations of that retry off the loop (see loop_iters)
    # with the recovery worker on, the retry of a frame that is not lost and follows one without a retry runs
    # off the loop; for refine_hold frames after the refiner won, the full stage runs first
    background_retry: bool = True
    refine_hold: int = 3
    loop_iters: int = 1            # refiner iterations of a retry on the frame loop (hold frames too): one keeps
                                   # the step short, and measured as good as two offline; off the loop, retry_iters
    use_icp: bool = True
    use_colour: bool = True        # texture-flow correspondences inside the ICP polish
    icp_iterations: int = 8
    soft_conf: float = 0.25        # below for M frames -> LOST
    hard_conf: float = 0.15        # below once -> LOST
    lost_frames: int = 3           # M
    reacquire_conf: float = 0.75   # refined recovery hypotheses score higher: 0.7 let a wrong one in
    # ...and of the surface the depth confirms, at least this share has the model's colours (a striped plane
    # under a box face scored 0.93 with none; right poses >= 30% visible have 0.47 and more, the demo's dark blob
    # 0.43; 0.25 let in a box re-acquired on another box 1.5 d away at 0.28, depth and sparse score 0.9; 0: off)
    reacquire_chroma: float = 0.35
    # ...or, a partly hidden object (a hand still over it), its score with an occluder the depth shows in front
    # excused at least reacquire_occluded, and the plain score at least reacquire_occluded_min (its consistent
    # surface a fair share of the silhouette: a pose mostly "behind" the hand does not pass); 0: off
    reacquire_occluded: float = 0.9
    reacquire_occluded_min: float = 0.3
    # ...and either bar, of a pose whose surface lies partly past the image's edge, at least this share of it in the
    # image (0.2: about a third of its silhouette): the dense score judges the part in the image at full resolution,
    # and a sliver at the edge fits wrong rotations too (a mustard bottle with a share of 0.12 was re-acquired 0.11 d
    # off)
    reacquire_in_image: float = 0.2
    # A fused model's never-observed surface is one plain colour (tracker/track/fusion.py), so a pose that shows
    # it cannot earn the score's colour share (at most ~0.74 < reacquire_conf). Where less than reacquire_seen of
    # the depth-confirmed surface was observed, a geometric bar clears it instead: the score's depth ratio,
    # visibility, separation and normals, and the outline (the share of contour points whose depth edge lies
    # within reacquire_outline_px): a pose on a hand or beside the object does not trace its outline (right poses
    # on a never-seen side: >= 0.55; on a hand or off the object: <= 0.1). Colours judge the observed part only.
    reacquire_seen: float = 0.5
    reacquire_geo_depth: float = 0.9
    reacquire_geo_visible: float = 0.95
    reacquire_geo_separation: float = 0.85
    reacquire_geo_normal: float = 0.5
    reacquire_geo_outline: float = 0.45
    reacquire_outline_px: float = 4.0
    # a fused model's pose clears either bar only this close to the rotation the object's spin at the loss leads
    # to: its averaged colours, or none, tell a symmetric twin less surely than a print does
    reacquire_geo_turn_deg: float = 90.0
    # a fused model's pose cleared on its colours also needs this sparse score (what judges the next frames): the
    # symmetric twin of a mostly yellow bottle passed dense 0.77 and colours 0.30 with sparse 0.42 (right: 0.75)
    reacquire_sparse: float = 0.6
    # a known model's pose in full view needs reacquire_sparse too, and reacquire_sparse_faint where its colours are
    # below reacquire_chroma_sure: marginal on both bars is not a pose (a bottle turned 127 deg passed colours 0.37
    # and sparse 0.60; right poses in full view had colours 0.59-0.92 and sparse 0.78-1.0 over 50 re-acquisitions on
    # three seed sets)
    reacquire_chroma_sure: float = 0.5
    reacquire_sparse_faint: float = 0.8
    # ...and no symmetric twin of it (polished with the print) may score this much higher on the sparse score
    reacquire_twin_margin: float = 0.05
    reacquire_settle_frac: float = 0.02   # ...and a second polish moves it at most this x the diameter...
    reacquire_settle_deg: float = 3.0     # ...and turns it at most this much
    reacquire_settle_refiner: bool = True   # ...where the second pass is the refiner and the polish
    min_visible_in_image: float = 0.25
    min_depth_evidence: float = 0.2   # below this share of the predicted surface with depth to judge it: hold
    scant_depth_evidence: float = 0.1   # ...unless it has this much and the stage's pose from it reaches the above
    local_hypotheses: int = 10
    local_rot_deg: float = 40.0
    seed_conf: float = 0.35        # a search's best pose at least this plausible seeds the next searches...
    seed_rot_deg: float = 15.0     # ...which try it and small moves of it (they follow it onto newer frames)
    local_trans_frac: float = 0.5
    global_every: int = 2          # every this many recovery searches, one is wide (the others stay local)
    # ...and every one once the object has been lost this long: the last pose is stale by then, and a search
    # on a camera's pace costs 4-10 frames, local or wide
    wide_after_s: float = 0.5
    # for this long after a loss, each LOST frame the worker has nothing for is tracked by the loop from the last
    # pose carried on by the motion at the loss (and from the seed, at any time) (0: never); after that the
    # carried-on pose is too stale to be in the polish's reach
    look_s: float = 0.5
    look_refiner: bool = True   # the look's candidates through the refiner: twice the polish's time, its reach
    global_viewpoints: int = 8
    velocity_damping: float = 0.9
    twin_every: int = 30           # frames between checks of the pose's symmetric twins (0: never)
    twin_drop: float = 0.85        # ...and a check when the confidence falls below this x its running level
    twin_min_gap: int = 5          # frames between two checks at least
    twin_min_conf: float = 0.5     # a twin is switched to only when it scores at least this
    refiner_spin: bool = False     # the refiner may turn a body of revolution about its axis (StageConfig)
    seed: int = 0
    polish: str = "sparse"         # "sparse" (view-sphere points) | "dense" (rendered crops, ICP)
    score: str = "sparse"          # "sparse" (dense only near a threshold) | "dense"
    score_margin: float = 0.1      # a sparse score this close to a threshold is re-checked densely
    # "worker": search off the frame loop, which never waits; "wait": the same worker, but each LOST frame
    # waits for its search (offline evaluation of recordings); "inline": search on the loop's thread; "lag": the
    # worker's timing at a fixed cost, for repeatable figures: each search's result is handed over
    # recovery_lag_frames frames after its own, and the next search starts on that frame
    recovery: str = "worker"
    recovery_lag_frames: int = 5   # a wide search takes ~150 ms on the 2-core bench machine, 4-5 frames at 30 fps
    recovery_centres: int = 5      # object centres a wide search tries: the predicted ones, then found ones
    recovery_hypotheses: int = 32  # polished and scored per search (the best of the screened pool), before
    recovery_dense_centres: int = 1  # ...the refiner sees the best few; found centres with the dense rotations
    recovery_dense_views: int = 80   # viewpoints x recovery_dense_turns turns about the ray at those centres
    recovery_dense_turns: int = 6
    recovery_refine_top: int = 3
    # a found pose follows the newest frame handed over since its search at most this many times: a follow that
    # takes a frame's time (the loop steps several objects) would chase the camera for good; the loop's
    # re-verification takes the pose from there
    recovery_follow_max: int = 3
    # a pose tracked below retry_conf for doubt_frames frames in a row is doubted: the recovery search runs for it
    # (on the worker, as for a loss) while tracking goes on, and a pose it finds that clears the re-acquisition bar
    # on a later frame and outscores the tracked pose there by doubt_margin (dense) replaces it. A gripper that
    # dragged a can 0.25 d off left it scoring 0.4-0.5 for 20 frames while the true pose scored 0.97; nothing
    # below retry_conf and above soft_conf otherwise looks for another pose (0: off)
    doubt_frames: int = 8
    doubt_margin: float = 0.15
    # the search's colour regions look for the colours the camera gave the model on confidently tracked frames (every
    # appearance_every-th, the last appearance_frames of them) once appearance_min_points are in, rather than for its
    # rendered albedo: exposure, white balance and sRGB move hue and saturation enough that a tomato can's rendered
    # colours matched a box on the shelf behind it best, not the can's own third coming out from under a hand (0: off)
    appearance_every: int = 10
    appearance_frames: int = 24
    appearance_min_points: int = 300

    @property
    def thresholds(self) -> tuple[float, ...]:
        """The confidences a tracking frame's decision turns on (lost, low, refiner retry); a sparse score
        within score_margin of one is re-checked densely. Re-acquisition is always decided densely."""
        return (self.hard_conf, self.soft_conf, self.retry_conf)

    def stage(self) -> StageConfig:
        """The stage this tracker runs (refiner on/off, polish kind, colour) from its YAML keys."""
        return StageConfig(use_refiner=self.use_refiner, refine_iters=self.refine_iters, use_polish=self.use_icp,
                           polish=self.polish, use_colour=self.use_colour, icp_iterations=self.icp_iterations,
                           refiner_spin=self.refiner_spin)


@dataclass
class TrackerStats:
    frames: int = 0
    bad_frames: int = 0
    losses: int = 0
    recoveries: int = 0
    global_searches: int = 0
    refiner_retries: int = 0
    dense_scores: int = 0
    rejected_recoveries: int = 0
    stale_results: int = 0
    model_updates: int = 0
    twin_checks: int = 0
    twin_switches: int = 0
    background_retries: int = 0    # refiner retries run off the loop (of refiner_retries)...
    retry_corrections: int = 0     # ...whose better pose a later frame took
    doubt_searches: int = 0        # searches for a pose tracked at low confidence (TrackerConfig.doubt_frames)...
    doubt_corrections: int = 0     # ...whose pose replaced the tracked one
    looks: int = 0                 # LOST frames the loop tracked from the carried-on pose or the seed (_look)
    scant_frames: int = 0          # frames whose prediction had scant depth to judge it, tracked anyway (_scant)
    scant_tracked: int = 0         # ...whose pose reached enough depth and scored: not held
    state_changes: list = field(default_factory=list)


# a better pose a background check found for an earlier frame is dropped when the tracked pose has since
# turned or moved more than this
STALE_DEG = 15.0
STALE_FRAC = 0.2   # of the diameter


@dataclass(frozen=True)
class TwinJob:
    """One twin check: the frame, the pose to check, and the tracking run (generation) and stage it serves."""

    generation: int
    obs: Observation
    index: int
    T: np.ndarray
    stage: Stage
    turns: list
    exact: np.ndarray
    # polish every twin with the print (a re-acquired pose: a twin a turn about the axis off its print fits no worse)
    printed: bool = False


@dataclass(frozen=True)
class RetryJob:
    """One refiner retry off the frame loop: the frame, its prediction, the polish's pose and confidence."""

    generation: int
    obs: Observation
    index: int
    T: np.ndarray
    T_pred: np.ndarray
    conf: float
    stage: Stage


@dataclass(frozen=True)
class Retried:
    """A retry's outcome: T, the refined pose, when it scored higher than the polish's pose (else None)."""

    generation: int
    index: int
    job: RetryJob
    T: np.ndarray | None
    conf: float


@dataclass(frozen=True)
class TwinCheck:
    """What a twin check found: best > 0 is the index of a clearly better twin in P (P[0] is the pose)."""

    generation: int
    index: int
    job: TwinJob
    best: int
    P: np.ndarray
    scores: np.ndarray
    app: np.ndarray
    ms: float


def _velocity(T_from: np.ndarray, T_to: np.ndarray, dt: float) -> np.ndarray:
    """The camera-frame motion from one pose to the next per second: (rotation vector, translation)."""
    delta = T_to @ inv_T(T_from)
    return np.concatenate([mat_to_rotvec(delta[:3, :3]), delta[:3, 3]]) / dt


def _carried_on(T: np.ndarray, v: np.ndarray | None, dt: float, damping: float) -> np.ndarray | None:
    """T moved on by the motion v (_velocity's) over dt seconds, damped; None without a motion or across a gap
    that is no frame step (dt not in (0, 1) s)."""
    if v is None or not 0 < dt < 1.0:
        return None
    xi = v * dt * damping
    return make_T(rotvec_to_mat(xi[:3]), xi[3:]) @ T


def _turn_deg(R: np.ndarray) -> float:
    """The angle of rotation R, in degrees."""
    return float(np.degrees(np.linalg.norm(mat_to_rotvec(R))))


def symmetries(model: ObjectModel) -> tuple[tuple[list, np.ndarray], tuple | None]:
    """From one symmetry analysis of the shape (~0.1 s): the symmetric twins the tracker checks, at most 8 (a
    body of revolution has ~47; every k-th keeps the check cheap) with whether each is exact, and the axis of
    revolution (or None) the stage keeps the refiner from turning about."""
    turns, exact = twin_transforms(model.mesh)
    k = max(1, -(-len(turns) // 8))
    return (turns[::k], exact[::k]), revolution_axis(turns, exact)


class Tracker:
    """Tracks one registered object through a stream of Frames."""

    def __init__(self, model: ObjectModel, refiner: Refiner | None, cfg: TrackerConfig = TrackerConfig(),
                 renderer: Renderer | None = None, fusion=None, stage: Stage | None = None):
        """`stage` (optional) is a prepared Stage for this model (e.g. one sharing a renderer and refiner
        session with other objects' trackers); else one is built from cfg.stage()."""
        self.fusion = fusion   # a tracker.track.fusion.ModelFusion that grows the model, or None
        self.cfg = cfg
        self.state = TrackState.INIT
        for key, allowed in (("polish", ("sparse", "dense")), ("score", ("sparse", "dense")),
                             ("recovery", ("worker", "wait", "inline", "lag"))):
            if getattr(cfg, key) not in allowed:
                raise ValueError(f"tracker.{key} must be one of {allowed}, not {getattr(cfg, key)!r}")
        # the twins and the axis are made here, not on the frame loop (found there, the axis stalled a frame 140 ms)
        self._twin_turns, axis = symmetries(model)
        self.stage = stage or Stage(model, cfg.stage(), refiner, renderer, axis=axis)
        self.T: np.ndarray | None = None          # last believed pose
        self.T_prev: np.ndarray | None = None
        self.prev_stamp: int | None = None
        self.velocity: np.ndarray | None = None   # (rotation vector, translation) per second of stamp time
        self._low = 0
        self._hold = 0             # frames left that run the full stage first (_refine)
        self._retried = False      # the last frame's polish scored below retry_conf
        self._lost_for = 0
        self._lost_since: int | None = None
        self._generation = 0
        self._searches = 0
        self._seed: np.ndarray | None = None       # the best plausible pose recovery has found for this loss
        self._looked_seed: np.ndarray | None = None  # ...the one the loop's look last had (tracked from or not in reach)
        self._good_velocity = None                 # (velocity, stamp) of the last confidently tracked frame
        self._held = 0                             # frames held without depth since the last accepted pose
        self._doubt = 0                            # tracked frames in a row below retry_conf
        self._doubt_pending = False                # a doubt search is on the worker
        self._lag_due: tuple[int, int] | None = None   # recovery "lag": (generation, frame index) of the pending result
        self._lag_start = False                        # ...and whether the next search starts at this frame's end
        self._lost_velocity: np.ndarray | None = None   # ...as it was when the object was lost (for the search)
        self._confident: list = []                 # (stamp, pose) of the confident frames of the last SPIN_HISTORY_NS
        self._lost_spin = None                     # (rotation vector per second, its last rotation, its stamp) or None
        self.stats = TrackerStats()
        self._rng = np.random.default_rng(cfg.seed)
        self.stage.views   # built once per mesh (~1 s), here rather than on the first frame
        if not cfg.refiner_spin:
            self.stage.axis   # an injected stage finds its own, here
        self._twin_ref: float | None = None     # running level of the confidence, for the twin check
        self._twin_last = -cfg.twin_min_gap     # frame of the last twin check
        self.twin_phase = 0   # frames the twin_every schedule is shifted by (a MultiTracker spreads its objects')
        self._appearance = Appearance.from_rgb(self.views.rgb)
        self._seen_colours: deque[np.ndarray] = deque(maxlen=max(cfg.appearance_frames, 1))
        self._confident_frames = 0
        self._worker: RecoveryWorker | None = None
        self._twins: RecoveryWorker | None = None   # the twin check's own worker (started on the first check)
        self._retries: RecoveryWorker | None = None  # ...and the refiner retry's
        self.recovery_slots = None   # a threading.Semaphore several trackers' recovery workers share, or None
        self._closed = False
        self._search_views = viewpoint_rotations(cfg.global_viewpoints, 2)
        self._dense_views = viewpoint_rotations(cfg.recovery_dense_views, cfg.recovery_dense_turns) \
            if cfg.recovery_dense_views else []
        if self.stage.refiner is not None:
            self.stage.refiner.warm_up()   # the first inference allocates: keep it off the first retry frame

    @property
    def model(self) -> ObjectModel:
        return self.stage.model

    @property
    def views(self):
        return self.stage.views

    # ---------------------------------------------------------------- public
    def init(self, T_cam_obj: np.ndarray, stamp_ns: int = 0) -> None:
        """Start tracking from a known pose (e.g. the anchor registration)."""
        self.T = np.asarray(T_cam_obj, float).copy()
        self.T_prev = None
        self.velocity = None
        self.prev_stamp = stamp_ns
        self._confident = []
        self._new_generation()
        self._set_state(TrackState.TRACKING, "initialised")

    def close(self) -> None:
        """Stop the recovery worker (idempotent); the tracker can still step, recovering inline."""
        self._generation += 1
        self._closed = True
        if self._worker is not None:
            self._worker.close()
            self._worker = None
        for w in (self._twins, self._retries):
            if w is not None:
                w.close()
        self._twins = self._retries = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def wait_recovery(self, timeout: float = 30.0) -> bool:
        """Block until the recovery worker has finished its pending search (offline evaluation, tests)."""
        return self._worker.wait_idle(timeout) if self._worker is not None else True

    def wait_background(self, timeout: float = 30.0) -> bool:
        """Block until the twin check's and the refiner retry's workers are idle (tests, offline use)."""
        return all(w.wait_idle(timeout) for w in (self._twins, self._retries) if w is not None)

    def predict(self, stamp_ns: int) -> np.ndarray | None:
        """The pose the tracker expects at stamp_ns, or None unless TRACKING (other objects' occluders)."""
        return self._predict(stamp_ns) if self.state == TrackState.TRACKING and self.T is not None else None

    def step(self, frame: Frame, hint_mask: np.ndarray | None = None,
             occluders: np.ndarray | None = None) -> PoseEstimate:
        """occluders: bool HxW, pixels other tracked objects hide this one at (tracker/stage/occlusion.py).
        With the recovery worker on, its search and the twin check give way while the step runs."""
        if self.cfg.recovery != "worker":   # "wait" waits in the step for a search that must not give way
            return self._step(frame, hint_mask, occluders)
        with LOOP_GATE.step():
            return self._step(frame, hint_mask, occluders)

    def _step(self, frame: Frame, hint_mask, occluders) -> PoseEstimate:
        t0 = time.perf_counter()
        self.stats.frames += 1
        stages: dict[str, float] = {}
        obs = Observation.of(frame.rgb, frame.depth, frame.intrinsics.K)
        has_nan = obs.depth is not frame.depth   # cleaning copies only a depth that has NaN or inf
        empty = not (obs.depth > 0).any()
        if occluders is not None and not empty:
            obs = replace(obs, depth=mark_occluders(obs.depth, occluders))
        if has_nan or empty:  # counted here once; the pipeline reports the count
            self.stats.bad_frames += 1
        if self.T is None:
            return self._estimate(frame, None, 0.0, t0, stages)
        self._take_fused_model()
        if empty:
            log.debug("frame %d: no valid depth", frame.index)
            self._low_confidence(frame, "frame without valid depth")
            return self._estimate(frame, self.T, 0.0, t0, stages)
        if self.state == TrackState.TRACKING:
            T, conf = self._track(obs, frame, stages)
            if self.fusion is not None and self.state == TrackState.TRACKING:
                self.fusion.offer(obs, T, conf)
        else:
            T, conf = self._recover(obs, frame, stages, hint_mask)
            if self._lag_start:
                self._lag_search(obs, frame)
        return self._estimate(frame, T, conf, t0, stages)

    # ---------------------------------------------------------------- tracking
    def _predict(self, stamp_ns: int) -> np.ndarray:
        """Constant velocity over the stamp gap since the last accepted pose (two frames if one was dropped)."""
        v = self.velocity
        good, at = self._good_velocity or (None, None)
        if self._held and v is not None and at != self.prev_stamp:
            # across frames held without depth (a gripper over the object), a velocity measured on a low-confidence
            # frame is not carried on: it is the occluder's drag (0.05 d on the frame before a hold walked the pose
            # 0.23 d off over two held frames, and the polish kept it there); the last confident frame's is
            v = good if at is not None and 0 <= stamp_ns - at < LOST_VELOCITY_MAX_AGE_NS else None
        if self.prev_stamp is None:
            return self.T.copy()
        T = _carried_on(self.T, v, (stamp_ns - self.prev_stamp) * 1e-9, self.cfg.velocity_damping)
        return T if T is not None else self.T.copy()

    def _run(self, obs: Observation, T: np.ndarray, stages, net: bool = True, dense: bool = False,
             stage: Stage | None = None, iters: int | None = None,
             near: tuple[float, ...] | None = None) -> StageResult:
        """The stage (default this tracker's) on poses: the refiner when `net` (iters: default the config's),
        the polish, and the score (sparse, re-checked densely near a decision threshold, default all of them,
        unless `dense` or the config says dense)."""
        return (stage or self.stage).run(obs, T, refine_iters=iters if net else 0,
                              score="dense" if dense or self.cfg.score == "dense" else "sparse",
                              near=self.cfg.thresholds if near is None else near, margin=self.cfg.score_margin,
                              ms=stages)

    def _track(self, obs: Observation, frame, stages):
        self._take_background(frame)
        T_pred = self._predict(frame.stamp_ns)
        if self._in_image(T_pred, obs.K, obs.depth.shape) < self.cfg.min_visible_in_image:
            self._go_lost(frame, "object left the image")
            return T_pred, 0.0
        tau = self.stage.sparse_cfg.tau(self.model.diameter)
        evidence = depth_evidence(self.views, T_pred, obs.depth, obs.K, tau)
        scant = None
        if evidence < self.cfg.min_depth_evidence:
            scant = self._scant(obs, T_pred, evidence, tau, stages)
            if scant is None:
                # no depth that could judge the predicted pose (none, or only an occluder's): hold the prediction
                # (the velocity carries on) rather than call it wrong; M such frames in a row still mean LOST
                self._held += 1
                T_pred = self._predict(frame.stamp_ns)   # held: with the velocity a hold may carry on
                self._low_confidence(frame, f"no depth to judge the pose for {self.cfg.lost_frames} frames")
                return (T_pred if self.state == TrackState.TRACKING else self.T), 0.0
        T, conf = scant if scant is not None else self._refine(obs, frame, T_pred, stages)
        if conf < self.cfg.hard_conf:
            self._go_lost(frame, f"confidence {conf:.2f} below {self.cfg.hard_conf}")
            return T, conf
        if conf < self.cfg.soft_conf:
            self._low_confidence(frame, f"confidence {conf:.2f} below {self.cfg.soft_conf} for "
                                        f"{self.cfg.lost_frames} frames")
            if self.state == TrackState.LOST:
                return T, conf
        else:
            self._low = 0
        T, conf, found = self._doubted(obs, frame, T, conf, stages)
        if self.cfg.twin_every and not found:
            T, conf = self._check_twins(obs, frame, T, conf, stages)
        self._accept(T, frame.stamp_ns, reset=found)
        if conf >= self.cfg.retry_conf:
            self._good_velocity = (self.velocity, frame.stamp_ns)
            self._confident = [(s, P) for s, P in self._confident if 0 <= frame.stamp_ns - s <= SPIN_HISTORY_NS]
            self._confident.append((frame.stamp_ns, T.copy()))
            self._observe_colours(obs, T, tau)
        return T, conf

    def _observe_colours(self, obs: Observation, T: np.ndarray, tau: float) -> None:
        """On every appearance_every-th confident frame, the colours the camera shows at the model's confirmed
        surface; the search's appearance is made from them once there are enough. Not for a fused model: its
        colours are the camera's already (and the observed ones led a mustard bottle's search to its unseen side's
        wrong turn, re-acquired 0.16 d off)."""
        cfg = self.cfg
        self._confident_frames += 1
        if not cfg.appearance_every or self._confident_frames % cfg.appearance_every or self.views.observed is not None:
            return
        self._seen_colours.append(observed_colours(self.views, T, obs.rgb, obs.depth, obs.K, tau))
        px = np.concatenate(self._seen_colours)
        if len(px) >= cfg.appearance_min_points:
            self._appearance = Appearance.from_rgb(px)   # one assignment: the worker reads whichever is there

    def _scant(self, obs: Observation, T_pred: np.ndarray, evidence: float, tau: float,
               stages) -> tuple[np.ndarray, float] | None:
        """(pose, confidence) of a frame whose prediction has too little depth to judge it but some
        (scant_depth_evidence or more): the stage from the prediction, kept where the pose it reaches has
        min_depth_evidence and scores soft_conf; else None (the frame is held). An object a gripper carries off
        shows a quarter of its surface, and a prediction that lags its sudden start loses even that; held on the
        old velocity, it is lost within lost_frames."""
        cfg = self.cfg
        if evidence < cfg.scant_depth_evidence:
            return None
        self.stats.scant_frames += 1
        res = self._run(obs, T_pred, stages, iters=cfg.loop_iters, near=(cfg.soft_conf,))
        T, conf = res.poses[0], float(res.scores[0])
        if conf < cfg.soft_conf or depth_evidence(self.views, T, obs.depth, obs.K, tau) < cfg.min_depth_evidence:
            return None
        self.stats.scant_tracked += 1
        return T, conf

    def _refine(self, obs: Observation, frame, T_pred: np.ndarray, stages) -> tuple[np.ndarray, float]:
        """The frame's pose from the prediction: the polish alone, and the full stage (refiner, then the polish)
        when that scores below retry_conf, keeping the better. The retry of a frame that is not lost (above
        hard_conf) and follows one that needed none runs off the loop (`_retry`; a later frame takes its
        pose); the others run here. For refine_hold frames after the refiner won, the full stage runs
        first (the motion is beyond the polish's reach) and the polish alone only when it scores low."""
        cfg = self.cfg
        net = self.stage.refiner is not None
        first = cfg.refiner_every_frame or (net and self._hold > 0)
        res = self._run(obs, T_pred, stages, net=first, iters=None if cfg.refiner_every_frame else cfg.loop_iters)
        T, conf = res.poses[0], float(res.scores[0])
        self._hold = max(self._hold - 1, 0)
        streak, self._retried = self._retried, False
        if cfg.refiner_every_frame or not net or conf >= cfg.retry_conf:
            return T, conf
        self._retried = True
        self.stats.refiner_retries += 1
        if not first and not streak and conf >= cfg.hard_conf and cfg.background_retry and self._background():
            # this frame keeps the polish's pose (at worst one low frame); a later frame takes the refined one
            if self._retries is None:
                self._retries = RecoveryWorker(self._retry, name=f"any6d-retry-{self.model.name}")
            self._retries.submit(RetryJob(self._generation, obs, frame.index, T.copy(), T_pred, conf, self.stage))
            self.stats.background_retries += 1
            return T, conf
        # this frame's retry has run: its score decides only lost or low
        res = self._run(obs, T_pred, stages, net=not first, iters=cfg.loop_iters,
                        near=(cfg.hard_conf, cfg.soft_conf))
        T2, conf2 = res.poses[0], float(res.scores[0])
        if (conf2 > conf) != first:   # the refined pose won
            self._hold = cfg.refine_hold
        return (T2, conf2) if conf2 > conf else (T, conf)

    def _doubted(self, obs: Observation, frame, T: np.ndarray, conf: float, stages):
        """(T, conf, False), or (a pose a search found, its dense confidence, True) where this frame's pose has been
        doubted (TrackerConfig.doubt_frames) and the search's pose, verified on this frame, clears the re-acquisition
        bar and outscores T by doubt_margin. The search runs on the recovery worker (here with recovery "wait" or
        "inline"); its result is taken up on the frame it arrives."""
        cfg = self.cfg
        if not cfg.doubt_frames:
            return T, conf, False
        if conf >= cfg.retry_conf:
            self._doubt = 0
            if self._doubt_pending:   # believed again: the search would only take CPU from the loop
                self._worker.cancel()
                self._doubt_pending = False
            return T, conf, False
        self._doubt += 1
        res = None
        if self._doubt_pending:
            res = self._worker.poll(self._generation)
            self._doubt_pending = res is None and not self._worker.idle()
        elif self._doubt >= cfg.doubt_frames:
            self._doubt = 0   # the next one after as many low frames again
            self.stats.doubt_searches += 1
            job = Job(self._generation, obs, frame.stamp_ns, frame.index, T.copy(), None, 0.0, frame.index)
            if cfg.recovery == "inline" or self._closed:
                res = self._search(job, None)
            else:
                self._recovery_worker().submit(job)
                if cfg.recovery in ("wait", "lag"):
                    self._worker.wait_idle()
                    res = self._worker.poll(self._generation)
                else:
                    self._doubt_pending = True
        if res is None or not res.cleared:
            return T, conf, False
        t = time.perf_counter()
        # the bar's expected turn (a fused model's) is from the tracked pose, not from an earlier loss
        here = Job(self._generation, obs, frame.stamp_ns, frame.index, T.copy(), None, 0.0, frame.index)
        T2, conf2, ok, _, why = self._verified(obs, frame, res.T, stages, here)
        now = float(self.stage.score(obs, T[None], dense=True)[0]) if ok else float("nan")
        stages["doubt"] = (time.perf_counter() - t) * 1e3
        if not ok or conf2 < now + cfg.doubt_margin or self._reacquired_twin(obs, frame.index, T2, stages) is None:
            log.debug("frame %d: doubt search's pose from frame %d not taken (%.2f against %.2f%s)", frame.index,
                      res.index, conf2, now, why)
            return T, conf, False
        self.stats.doubt_corrections += 1
        log.info("frame %d: the pose tracked at %.2f replaced by the doubt search's from frame %d (%.2f%s), %.0f mm "
                 "and %.0f deg from it", frame.index, now, res.index, conf2, why,
                 np.linalg.norm(T2[:3, 3] - T[:3, 3]) * 1e3, _turn_deg(T2[:3, :3] @ T[:3, :3].T))
        self._confident = []
        self._twin_ref = None
        return T2, conf2, True

    def _recovery_worker(self) -> RecoveryWorker:
        """The recovery worker, started on first use (a loss or a doubt)."""
        if self._worker is None:
            self._worker = RecoveryWorker(self._search, name=f"any6d-recovery-{self.model.name}",
                                          slots=self.recovery_slots)
        return self._worker

    def _verified(self, obs: Observation, frame, T0: np.ndarray, stages,
                  job: Job | None = None) -> tuple[np.ndarray, float, bool, bool, str]:
        """T0, a pose a search found on an earlier frame, polished on this one and put to the re-acquisition bar:
        (pose, dense confidence, whether it clears and settles, whether its colours agree, a note for the log).
        A pose the polish still pulls (a partly visible object coming out from behind a hand) is not yet the
        object's: it is polished once more and passes only when that moves it little. One that moved is polished a
        third time and passes where that settles it and it clears the bar there (a pose found 0.06 d behind the
        object eight frames before converges over three polishes; it was refused at 0.98).
        job: the bar's (default: this loss's, `_job`)."""
        cfg = self.cfg
        job = job or self._job(obs, frame)

        def bar(T):   # (dense confidence, cleared, colours agree, note)
            if self.views.observed is not None:   # a fused model's bar renders the dense score's terms (_evidence)
                ev = self._evidence(obs, T)
                return (ev["confidence"], *self._clears(obs, T, ev["confidence"], job, ev))
            conf, occ = (float(x[0]) for x in self.stage.dense_pair(obs, T[None], stages))
            return (conf, *self._clears(obs, T, conf, job, None, occ))

        def settled(A, B):
            return (np.linalg.norm(B[:3, 3] - A[:3, 3]) / self.model.diameter <= cfg.reacquire_settle_frac
                    and _turn_deg(B[:3, :3] @ A[:3, :3].T) <= cfg.reacquire_settle_deg)
        T = self.stage.run(obs, T0, refine_iters=0, score=None, ms=stages).poses[0]
        conf, cleared, colours_ok, why = bar(T)
        if not cleared:
            return T, conf, False, colours_ok, why
        if cfg.reacquire_settle_refiner and self.stage.refiner is not None:
            # the refiner first: the polish settles in a wrong pose's own minimum as in a right one's, the refiner
            # pulls a pose 0.16 d off (a bottle re-acquired at 0.81, colours 0.66, sparse 0.82) towards the object
            T2 = self.stage.run(obs, T[None], refine_iters=cfg.loop_iters, score=None, ms=stages).poses[0]
        else:
            T2 = self.stage.polish(obs, T[None], kind="sparse", colour=True)[0]
        if settled(T, T2):
            return T2, conf, True, colours_ok, why
        T3 = self.stage.polish(obs, T2[None], kind="sparse", colour=True)[0]
        if not settled(T2, T3):
            return T3, conf, False, colours_ok, why + ", still moving under the polish"
        conf, cleared, colours_ok, why = bar(T3)
        return T3, conf, cleared, colours_ok, why + ", settled on a third polish"

    def _check_twins(self, obs: Observation, frame, T: np.ndarray, conf: float, stages):
        """Every twin_every frames, or when the confidence drops below twin_drop x its running level,
        score the pose's symmetric twins with the appearance term registration uses (tracker/stage/twins.py)
        and switch to one that is clearly better in both score and appearance; log the switch. With the
        recovery worker on, the check runs on a worker thread of its own (~10 ms, off the frame loop) and a
        switch it finds is applied to a later frame's prediction (`_take_background`); else here, on this frame."""
        cfg = self.cfg
        ref = conf if self._twin_ref is None else self._twin_ref
        self._twin_ref = 0.9 * ref + 0.1 * conf
        n = self.stats.frames + self.twin_phase
        if n - self._twin_last < cfg.twin_min_gap or not (n % cfg.twin_every == 0 or conf < cfg.twin_drop * ref):
            return T, conf
        self._twin_last = n
        if not self._twin_turns[0]:
            return T, conf
        job = TwinJob(self._generation, obs, frame.index, T.copy(), self.stage, *self._twin_turns)
        if self._background():
            if self._twins is None:
                self._twins = RecoveryWorker(self._twin_verdict, name=f"any6d-twins-{self.model.name}")
            self._twins.submit(job)
            return T, conf
        t = time.perf_counter()
        v = self._twin_verdict(job)
        stages["twins"] = stages.get("twins", 0.0) + (time.perf_counter() - t) * 1e3
        if v.best:
            self._switch_twin(v, frame.index)
            T, conf = v.P[v.best], float(v.scores[v.best])
        return T, conf

    def _twin_verdict(self, job: "TwinJob", stop=None, newer=None) -> "TwinCheck":
        """The twin check on one frame (on the twin worker, or on the loop): polish the twins that do not map
        the shape onto itself (sparse, quick), score all (sparse) and compare their appearance."""
        from tracker.stage.twins import TwinConfig, appearance, twins_of
        # half the registration's crop resolution: the check is per frame (8 twins: ~10 ms, not ~45)
        tw = TwinConfig(S=48, local_sigma=2.0, blur_sigma=1.0)
        t = time.perf_counter()
        stage = job.stage
        P = twins_of(job.T, job.turns)
        # the sparse polish and score (nothing rendered), not the dense ones
        moved = np.arange(1, len(P)) if job.printed else np.nonzero(~job.exact)[0] + 1
        if len(moved):
            P[moved] = stage.polish(job.obs, P[moved], kind="sparse", colour=job.printed, quick=True)
        sc = stage.score(job.obs, P, dense=False)
        # a hand over the print would decide for the twin whose texture happens to match the hand
        app = np.array([a.score for a in appearance(stage.model, job.obs.rgb, job.obs.K, P, stage.renderer, cfg=tw,
                                                    depth=job.obs.depth,
                                                    tau=stage.sparse_cfg.tau(stage.model.diameter))])
        self.stats.twin_checks += 1
        b = int(np.argmax(sc + tw.appearance_weight * np.clip(app, 0, 1)))
        # the twin must also be well supported itself: under a hand both poses score low, and a few pixels of
        # print decide nothing (a box held in a hand flipped at 0.34 -> 0.40, appearance -0.22 -> 0.03)
        clear = b != 0 and sc[b] >= max(sc[0] + 0.05, self.cfg.twin_min_conf) and app[b] >= app[0] + tw.decide_margin
        return TwinCheck(job.generation, job.index, job, b if clear else 0, P, sc, app,
                           (time.perf_counter() - t) * 1e3)

    def _background(self) -> bool:
        """Whether the refiner retry and the twin check run off the loop: with the recovery worker on."""
        return self.cfg.recovery == "worker" and not self._closed

    def _retry(self, job: RetryJob, stop=None, newer=None) -> Retried:
        """The refiner retry on its worker: the full stage from the frame's prediction, as on the loop."""
        res = self._run(job.obs, job.T_pred, {}, stage=job.stage, iters=self.cfg.retry_iters)
        conf = float(res.scores[0])
        return Retried(job.generation, job.index, job, res.poses[0] if conf > job.conf else None, conf)

    def _take_background(self, frame) -> None:
        """Before this frame's prediction, take what the background workers found for earlier frames: the
        refiner retry's better pose, then a clearly better twin; each carried along the motion since."""
        r = self._retries.poll(self._generation) if self._retries is not None else None
        if r is not None and r.T is not None and (T := self._carried(r.job, r.T, frame.index)) is not None:
            log.debug("frame %d: the refiner retry of frame %d scored %.2f > %.2f: taken", frame.index, r.index,
                      r.conf, r.job.conf)
            self.stats.retry_corrections += 1
            self._hold = self.cfg.refine_hold
            if np.array_equal(r.job.T, self.T):   # found for the last accepted frame: its velocity too
                self._correct_last(T)
            else:
                self.T = T
        v = self._twins.poll(self._generation) if self._twins is not None else None
        if v is not None and v.best and (T := self._carried(v.job, v.P[v.best], frame.index)) is not None:
            self._switch_twin(v, frame.index, T)

    def _carried(self, job, T: np.ndarray, index: int) -> np.ndarray | None:
        """T, found for the pose job.T of an earlier frame, moved along the camera-frame motion of the tracked
        pose since; None when the model changed or the pose has since turned or moved too far."""
        if job.stage is not self.stage:
            return None
        M = self.T @ inv_T(job.T)
        c = job.T[:3, :3] @ self.views.centre + job.T[:3, 3]
        moved = np.linalg.norm(M[:3, :3] @ c + M[:3, 3] - c)
        turned = _turn_deg(M[:3, :3])
        if turned > STALE_DEG or moved > STALE_FRAC * self.model.diameter:
            log.debug("frame %d: a pose found for frame %d dropped: the pose moved %.0f deg, %.0f mm since",
                      index, job.index, turned, moved * 1e3)
            return None
        return M @ T

    def _switch_twin(self, v: "TwinCheck", index: int, T: np.ndarray | None = None) -> None:
        """Turn the last pose to the twin (keeping the velocity: the previous pose turns with it); T: the
        twin a background check found, carried to the last pose."""
        b = v.best
        self.stats.twin_switches += 1
        log.info("frame %d: switched to a symmetric twin of the pose (score %.2f -> %.2f, appearance "
                 "%.2f -> %.2f%s)", index, v.scores[0], v.scores[b], v.app[0], v.app[b],
                 "" if T is None else f", checked on frame {v.index} in {v.ms:.0f} ms")
        self.T = self.T @ v.job.turns[b - 1] if T is None else T
        self._confident = []   # the poses before the switch were the twin's: no spin across it

    def _accept(self, T: np.ndarray, stamp_ns: int, reset: bool = False) -> None:
        dt = (stamp_ns - self.prev_stamp) * 1e-9 if self.prev_stamp is not None else 0.0
        if not reset and self.T is not None and 0 < dt < 1.0:
            self.velocity = _velocity(self.T, T, dt)
        else:
            self.velocity = None
        self.T_prev, self.T = self.T, T
        self.prev_stamp = stamp_ns
        self._held = 0
        self._dt = dt if self.velocity is not None else None

    def _correct_last(self, T: np.ndarray) -> None:
        """Replace the last accepted pose with a better one for the same frame, and its velocity with it."""
        if self.velocity is not None and self.T_prev is not None:
            self.velocity = _velocity(self.T_prev, T, self._dt)
        self.T = T

    # ---------------------------------------------------------------- loss and recovery
    def _low_confidence(self, frame: Frame, why: str) -> None:
        self._low += 1
        if self.state == TrackState.TRACKING and self._low >= self.cfg.lost_frames:
            self._go_lost(frame, why)

    def _go_lost(self, frame: Frame, why: str) -> None:
        if self.state != TrackState.LOST:
            self.stats.losses += 1
            self._lost_for = 0
            self._lost_since = frame.stamp_ns
            # the motion of the last confident frames: an occluder that drags the pose on the way to the loss
            # would hand the search a wrong spin and direction
            v, at = self._good_velocity or (None, None)
            self._lost_velocity = v if at is not None and 0 <= frame.stamp_ns - at < LOST_VELOCITY_MAX_AGE_NS \
                else None
            self._lost_spin = self._spin(frame.stamp_ns)
            self._new_generation()
            self._set_state(TrackState.LOST, f"frame {frame.index}: {why}")
        self.T_prev = None  # the velocity is stale once the object is lost
        self.velocity = None

    def _spin(self, stamp_ns: int):
        """(rotation vector per second, the last rotation, its stamp): the rotation from the oldest confident
        frame of the last SPIN_WINDOW_NS to the newest (or see SPIN_MIN_NS), when the newest is younger than
        LOST_VELOCITY_MAX_AGE_NS; else None."""
        c = self._confident
        if len(c) < 2 or not 0 <= stamp_ns - c[-1][0] < LOST_VELOCITY_MAX_AGE_NS:
            return None
        s1, T1 = c[-1]
        s0, T0 = next((s, P) for s, P in c if s1 - s <= SPIN_WINDOW_NS)
        if s1 - s0 < SPIN_MIN_NS:
            s0, T0 = next(((s, P) for s, P in reversed(c) if s1 - s >= SPIN_MIN_NS), (s0, T0))
        if s1 <= s0:
            return None
        w = mat_to_rotvec(T1[:3, :3] @ T0[:3, :3].T) / ((s1 - s0) * 1e-9)
        return w, T1[:3, :3].copy(), s1

    def _new_generation(self) -> None:
        """A new loss (or init): results of searches for an earlier one can never be applied."""
        self._generation += 1
        self._seed = None
        self._doubt, self._doubt_pending = 0, False
        if self._worker is not None:
            self._worker.cancel()

    def _job(self, obs: Observation, frame) -> Job:
        lost_s = (frame.stamp_ns - self._lost_since) * 1e-9 if self._lost_since is not None else 0.0
        expected = None
        if self._lost_spin is not None:   # the spin over the last confident stretch, carried on to this frame
            w, R, at = self._lost_spin
            expected = rotvec_to_mat(w * max(frame.stamp_ns - at, 0) * 1e-9) @ R
        return Job(self._generation, obs, frame.stamp_ns, frame.index, self.T.copy(),
                   self._lost_velocity, max(lost_s, 0.0), self._lost_for, seed=self._seed, expected=expected)

    def _recover(self, obs: Observation, frame, stages, hint_mask):
        self._lost_for += 1
        cfg = self.cfg
        if hint_mask is not None or cfg.recovery == "inline" or self._closed:
            t = time.perf_counter()
            res = self._search(self._job(obs, frame), None, hint_mask=hint_mask)
            stages["search"] = (time.perf_counter() - t) * 1e3
        else:
            self._recovery_worker()
            if cfg.recovery == "lag":
                res = self._lagged(obs, frame)
            else:
                if cfg.recovery == "wait":   # offline evaluation: search this very frame, then go on
                    self._worker.submit(self._job(obs, frame))
                    self._worker.wait_idle()
                res = self._worker.poll(self._generation)
                if cfg.recovery == "worker" and (res is None or not res.cleared):
                    # the worker always takes the newest frame; the loop never waits for it
                    self._worker.submit(self._job(obs, frame))
        if res is None and cfg.recovery in ("worker", "lag") and cfg.look_s > 0:
            T = self._look(obs, frame, stages)
            if T is not None:
                return self._take_found(obs, frame, T, "by the loop's look near its carried-on pose", stages)
        if res is None:
            return self.T, 0.0
        log.debug("frame %d: search on frame %d: %d hypotheses, best %.2f, %.0f ms", frame.index, res.index,
                  res.hypotheses, res.confidence, res.search_ms)
        if res.generation != self._generation:
            self.stats.stale_results += 1
            return self.T, 0.0
        # a plausible pose (e.g. the object half behind a gripper) seeds the next searches, which follow it
        # onto newer frames until it clears the re-acquisition bar or fails
        self._seed = res.T.copy() if res.confidence >= cfg.seed_conf else None
        if not res.cleared:
            return self.T, res.confidence
        return self._take_found(obs, frame, res.T, f"found on frame {res.index} in {res.search_ms:.0f} ms", stages)

    def _take_found(self, obs: Observation, frame, T_found: np.ndarray, how: str, stages):
        """(pose, confidence) of a LOST frame given a pose found for it or an earlier frame (a search's, or the
        loop's own look): re-verified on this frame and checked against its twins; TRACKING again where it passes.
        The object may have moved since the search's frame, and no velocity is known after a loss: the
        prediction is the found pose, polished here, and the dense score decides."""
        cfg = self.cfg
        t = time.perf_counter()
        T, conf, ok, colours_ok, why = self._verified(obs, frame, T_found, stages)
        stages["verify"] = (time.perf_counter() - t) * 1e3
        if not ok:
            self.stats.rejected_recoveries += 1
            self._seed = T.copy() if conf >= cfg.seed_conf and colours_ok else None
            log.info("frame %d: recovery pose (%s) rejected on re-verification (%.2f%s)", frame.index, how, conf, why)
            self._search_again(obs, frame)
            return self.T, conf
        # on this frame, after its polish (~10-20 ms): on the search's frame, before it, it refused the demo's
        # right pose at frame 113 (sparse 0.61 against a twin's 0.68) and re-acquired 8 frames later
        if self._reacquired_twin(obs, frame.index, T, stages) is None:
            self.stats.rejected_recoveries += 1
            self._seed = None
            self._search_again(obs, frame)
            return self.T, conf
        self.stats.recoveries += 1
        self._low = 0
        self._set_state(TrackState.TRACKING, f"frame {frame.index}: re-acquired (confidence {conf:.2f}{why}) "
                                             f"after {self._lost_for} frames, {how}")
        self._accept(T, frame.stamp_ns, reset=True)
        self.T_prev = None
        self._new_generation()
        return T, conf

    def _search_again(self, obs: Observation, frame) -> None:
        """A found pose was refused on this frame: the worker searches this frame next (with "lag", the next
        search starts on its schedule)."""
        if self._worker is not None and self.cfg.recovery != "lag":
            self._worker.submit(self._job(obs, frame))

    def _lagged(self, obs: Observation, frame) -> Result | None:
        """recovery "lag": the result of the pending search once recovery_lag_frames frames have passed since its
        frame (a found pose followed onto this frame), else None. The next search starts at the end of the frame
        that takes a result (_lag_start), with what the frame made of it (the seed), as the worker is handed the
        newest frame."""
        due = self._lag_due
        if due is not None and due[0] == self._generation:
            if frame.index < due[1]:
                return None
            self._lag_due = None
            self._lag_start = True
            res = self._worker.poll(self._generation)
            if res is not None and res.cleared:
                # the worker follows a found pose onto the newest frame handed over while it searched: here, this one
                T, conf = self._follow(obs, res.T)
                res = replace(res, T=T, confidence=conf, index=frame.index, stamp_ns=frame.stamp_ns)
            return res
        self._lag_start = True
        return None

    def _lag_search(self, obs: Observation, frame) -> None:
        """recovery "lag": the next search, run to its end on this frame; its result is due lag frames later."""
        self._lag_start = False
        if self.state != TrackState.LOST:
            return
        self._worker.submit(self._job(obs, frame))
        self._worker.wait_idle()
        self._lag_due = (self._generation, frame.index + max(self.cfg.recovery_lag_frames, 1))

    def _look(self, obs: Observation, frame, stages) -> np.ndarray | None:
        """A pose for this LOST frame tracked like any other from where the object would be had it kept the motion
        it had at the loss (and from the seed a search left): the loop otherwise only waits for the worker, whose
        search costs 4-10 frames on a camera's pace, while an object that came out from under a gripper is often
        still in the polish's reach of its carried-on pose. None unless one scores reacquire_conf; the
        re-verification (_take_found) decides. Skipped where no depth can judge the carried-on pose (the object
        still hidden) and after look_s lost."""
        cfg = self.cfg
        lost_s = (frame.stamp_ns - self._lost_since) * 1e-9 if self._lost_since is not None else np.inf
        # a seed once: tracked from again on every frame, a stale one cost the loop 30-50 ms a frame and starved
        # the worker of the cores (searches 3x their CPU time, found poses stale: the easy sugar box never re-acquired)
        cand = [self._seed] if self._seed is not None and self._seed is not self._looked_seed else []
        self._looked_seed = self._seed
        if lost_s <= cfg.look_s and self.prev_stamp is not None:
            # the last pose, and carried on: a velocity a few frames old, extrapolated as a turn about the camera,
            # often puts it farther off than where the object stopped (a box slowed under a board, 0.3 d against 0.1)
            cand.append(self.T)
            carried = _carried_on(self.T, self._lost_velocity, (frame.stamp_ns - self.prev_stamp) * 1e-9,
                                  cfg.velocity_damping)
            if carried is not None:
                cand.append(carried)
        tau = self.stage.sparse_cfg.tau(self.model.diameter)
        cand = [T for T in cand if self._in_image(T, obs.K, obs.depth.shape) >= cfg.min_visible_in_image
                and depth_evidence(self.views, T, obs.depth, obs.K, tau) >= cfg.min_depth_evidence]
        if not cand:
            return None
        self.stats.looks += 1
        t = time.perf_counter()
        res = self._run(obs, np.stack(cand), stages, net=cfg.look_refiner, iters=cfg.loop_iters,
                        near=(cfg.reacquire_conf,))
        stages["look"] = (time.perf_counter() - t) * 1e3
        k = int(np.argmax(res.scores))
        return res.poses[k] if float(res.scores[k]) >= cfg.reacquire_conf else None

    def _reacquired_twin(self, obs: Observation, index: int, T: np.ndarray, stages) -> np.ndarray | None:
        """T, a pose that cleared the re-acquisition bar, checked against its symmetric twins on this frame (each
        polished with the print): None (not yet: the search goes on) where a twin is clearly better or scores
        clearly higher on the sparse score, which judges the frames after it. A search over many rotations finds
        a can upside down as readily as upright: one cleared the dense bar at 0.92 while the sparse score gave it
        0.34 and its flips up to 0.64. A better twin is not taken in its place: it has not been through the bar
        (a can's twin taken so, score 0.35 -> 0.64, was 0.14 d off)."""
        if not self.cfg.twin_every:
            return T
        if not self._twin_turns[0]:
            return T
        t = time.perf_counter()
        v = self._twin_verdict(TwinJob(self._generation, obs, index, T.copy(), self.stage, *self._twin_turns,
                                       printed=True))
        stages["twins"] = stages.get("twins", 0.0) + (time.perf_counter() - t) * 1e3
        rival = int(np.argmax(v.scores[1:])) + 1
        if v.best or float(v.scores[rival]) > float(v.scores[0]) + self.cfg.reacquire_twin_margin:
            b = v.best or rival
            log.info("frame %d: recovery pose rejected: its symmetric twin scores %.2f (appearance %.2f), the pose "
                     "%.2f (%.2f)", index, v.scores[b], v.app[b], v.scores[0], v.app[0])
            return None
        return T

    def _search(self, job: Job, stop, hint_mask=None, newer=None) -> Result | None:
        """One recovery search on one frame (what the worker runs): hypotheses from where the object can
        be, a quick polish and the sparse score for all, the refiner and the polish for the best few, the
        dense score for the survivors; a plausible best (seed_conf) seeds the next search."""
        t0, c0 = time.perf_counter(), time.thread_time()
        cfg = self.cfg
        obs, stage = job.obs, self.stage
        d = self.model.diameter
        st: dict[str, float] = {}
        R = job.T_last[:3, :3]
        hyps = []
        if hint_mask is not None:
            hyps += self._mask_hypotheses(obs.depth, obs.K, hint_mask)
        if job.seed is not None:   # an earlier search's plausible pose, and small moves of it
            rng_s = np.random.default_rng(job.round + cfg.seed + 7)
            hyps.append(job.seed)
            for _ in range(cfg.local_hypotheses):
                dT = make_T(random_rotation(rng_s, np.radians(cfg.seed_rot_deg)), rng_s.normal(size=3) * d / 10)
                hyps.append(make_T(dT[:3, :3] @ job.seed[:3, :3], job.seed[:3, 3] + dT[:3, 3]))
        # every search: the last pose and small perturbations of it; every global_every-th (the first
        # included): the wide search over depth segments, colour regions and viewpoints
        self._searches += 1
        wide = cfg.global_every <= 1 or self._searches % cfg.global_every == 1 or job.lost_s >= cfg.wide_after_s
        if wide:
            self.stats.global_searches += 1
        centres = hypothesis_centres(job, d, self.model.hull_radius, self._appearance, wide=wide,
                                     max_centres=cfg.recovery_centres)
        st["centres"] = (time.perf_counter() - t0) * 1e3
        rng = np.random.default_rng(job.round + cfg.seed)
        for c in centres[:2]:
            for _ in range(max(cfg.local_hypotheses // 2 - 1, 0)):
                dT = make_T(random_rotation(rng, np.radians(cfg.local_rot_deg)),
                            rng.normal(size=3) * cfg.local_trans_frac * d / 4)
                hyps.append(make_T(dT[:3, :3] @ R, c + dT[:3, 3]))
        if job.velocity is not None and job.lost_s > 0:
            # the object kept turning while hidden: its last spin carried on for half and all of the time lost
            for k in (0.5, 1.0):
                Rk = rotvec_to_mat(job.velocity[:3] * job.lost_s * k) @ R
                hyps += [make_T(Rk, c) for c in centres[:2]]
        if job.lost_s > 0 and self.views.observed is not None:
            # ...or it was turned while hidden, about an axis across the view (a hand, a turntable), farther
            # than the local moves reach: the last rotation turned about the image's axes, at the last position.
            # A fused model only: the screen finds a textured side among the viewpoints by its print, while a
            # never-observed side has none, and a rotation the polish can reach from must be tried outright
            for axis in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)):
                for a in np.radians((-120, -90, -60, 60, 90, 120, 180)):
                    hyps.append(make_T(rotvec_to_mat(np.array(axis) * a) @ R, centres[0]))
        for c in centres:                       # turns of the last rotation at every centre first...
            hyps += rotations_at(c, R, [], turns=4)
        if wide:                                # ...then viewpoints, found centres (colour, depth) before
            n_pred = 1 + (job.velocity is not None)   # the last position and its velocity extrapolation
            for c in centres[n_pred:] + centres[:n_pred]:
                hyps += rotations_at(c, R, self._search_views, turns=0)
            # the found centres again with a dense rotation set, turned anew each search, so that searches
            # on successive frames cover different rotations (the object kept turning while hidden)
            Q = random_rotation(rng, np.pi)
            for c in centres[n_pred:n_pred + cfg.recovery_dense_centres]:
                hyps += [make_T(V @ Q, c) for V in self._dense_views]
        if stop is not None and stop.is_set():
            return None
        H = np.stack(hyps)
        H = H[self._in_image(H, obs.K, obs.depth.shape) >= cfg.min_visible_in_image]
        if len(H) == 0:
            return Result(job.generation, job.T_last, 0.0, job.stamp_ns, job.index, 0, 0.0, False)
        pool = len(H)
        H = self._screen(obs, H, cfg.recovery_hypotheses, stop)
        if H is None:
            return None
        st["screen"] = (time.perf_counter() - t0) * 1e3
        # triage: a quick sparse polish and the sparse score (hypotheses tens of degrees off all score
        # near zero unpolished)
        H = stage.polish(obs, H, kind="sparse", colour=True, quick=True, points=100)   # all at once (~15 ms)
        if stop is not None and stop.is_set():
            return None
        # the polished poses ranked by the vectorised depth-and-print check, the best few by the sparse score
        tau = self.stage.sparse_cfg.tau(self.model.diameter)
        H = H[np.argsort(-depth_screen(self.views, H, obs.depth, obs.K, tau, points=96, rgb=obs.rgb),
                         kind="stable")[:2 * cfg.recovery_refine_top]]
        sc = stage.score(obs, H, dense=False)
        st["triage"] = (time.perf_counter() - t0) * 1e3
        top = H[np.argsort(-sc)[:cfg.recovery_refine_top]]
        if float(sc.max()) < cfg.hard_conf * 0.5 or (stop is not None and stop.is_set()):
            return Result(job.generation, job.T_last, float(sc.max()), job.stamp_ns, job.index, pool,
                          (time.perf_counter() - t0) * 1e3, False)
        known = self.views.observed is None
        res = stage.run(obs, top, score=None, ms=st)
        top = res.poses
        st["refined"] = (time.perf_counter() - t0) * 1e3

        def judge(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """(dense scores, which clear the re-acquisition bar) of poses P."""
            if known:   # a fully known surface: the score alone clears (or, partly hidden, the occluded bar)
                sc, occ = stage.dense_pair(obs, P, st)
                ok = (sc >= cfg.reacquire_conf) | (self._clears_occluded(sc, occ) if cfg.reacquire_occluded else False)
                return sc, ok & np.array([self._in_view(obs, x) for x in P])
            # a fused model: the bar per pose (a never-seen side scores lower), on the dense terms rendered once
            evs = [self._evidence(obs, x) for x in P]
            sc = np.array([e["confidence"] for e in evs])
            return sc, np.array([self._clears(obs, x, float(c), job, e)[0] for x, c, e in zip(P, sc, evs)])
        sc, ok = judge(top)
        if not ok.any() and self._twin_turns[0] and not (stop is not None and stop.is_set()):
            # the refined poses may all lie on a symmetric twin of the object: the screen ranks a can's or a box's
            # turned poses by a faint print, and the polish keeps the shape's fit. The twins of every refined pose
            # (the best-scoring one may be a wrong turn while another is the truth's twin), polished with the print,
            # the best few by the sparse score are judged too (a can in full view ended 179 deg off at 0.29, its twin
            # the truth). Only one that clears is kept: an uncleared twin scoring above seed_conf would seed the next
            # searches towards itself (a bottle's 127-degree turn, so seeded, was re-acquired at colours 0.37)
            P = np.concatenate([twins_of(x, self._twin_turns[0])[1:] for x in top])
            # all twins at once on few points, as the triage: one at a time took 70 ms for a box's 6 and 170 ms for a
            # can's 21, more than half of every search that found nothing (both twins that cleared on the lag-5
            # sequences, seeds 100-300, still clear)
            P = stage.polish(obs, P, kind="sparse", colour=True, quick=True, points=100)
            P = P[np.argsort(-stage.score(obs, P, dense=False), kind="stable")[:cfg.recovery_refine_top]]
            sc2, ok2 = judge(P)
            if ok2.any():
                top, sc, ok = np.concatenate([top, P]), np.concatenate([sc, sc2]), np.concatenate([ok, ok2])
            st["twins"] = (time.perf_counter() - t0) * 1e3
        k = int(np.argmax(np.where(ok, sc + 1.0, sc)))
        cleared = bool(ok[k])
        T, conf = top[k], float(sc[k])
        st["found"] = (time.perf_counter() - t0) * 1e3
        if cleared and newer is not None:
            # catch up: the search took frames; follow the pose over the newest frame handed over since,
            # so the frame loop verifies a pose for (nearly) its own frame
            for _ in range(cfg.recovery_follow_max):
                nj = newer()
                if nj is None or nj.generation != job.generation:
                    break
                T, conf = self._follow(nj.obs, T)
                job = nj
                if conf < cfg.reacquire_conf:
                    break
        st["cpu"] = (time.thread_time() - c0) * 1e3   # this thread's CPU: the rest of found was waiting for a core
        log.debug("search: %s", {k: round(v, 1) for k, v in st.items()})
        return Result(job.generation, T, conf, job.stamp_ns, job.index, pool, (time.perf_counter() - t0) * 1e3,
                      cleared)

    def _follow(self, obs: Observation, T: np.ndarray) -> tuple[np.ndarray, float]:
        """A found pose followed onto a newer frame, with its sparse score: the object moved while the search
        ran (at 0.2 m/s, ~7 cm over 10 frames: beyond the polish's pull), so the pose aligned in translation
        to the new depth is polished beside the pose itself, and the better one kept."""
        d = self.model.diameter
        H = np.stack([T, align_translation(self.views, T[None], obs.depth, obs.K, 0.1 * d, step=0.15 * d,
                                           rounds=3)[0]])
        H = self.stage.polish(obs, H, kind="sparse", colour=True, iterations=8)
        sc = self.stage.score(obs, H, dense=False)
        k = int(np.argmax(sc))
        return H[k], float(sc[k])

    def _screen(self, obs: Observation, H: np.ndarray, keep: int, stop) -> np.ndarray | None:
        """The `keep` hypotheses of H that best meet the observed depth, in their order, each aligned in
        translation to it first (all vectorised, no rendering: ~10 ms for hundreds); None when stopped."""
        tau = 0.1 * self.model.diameter
        # each pose slid along its ray onto the observed surface; the best 2 x keep by a loose depth check moved
        # across it too (align_translation) and ranked again on more points with half the tolerance (as good
        # as the sparse score for this cut, at a tenth of its cost)
        H = depth_snap(self.views, H, obs.depth, obs.K, 6 * tau)
        if len(H) > 2 * keep:
            loose = depth_screen(self.views, H, obs.depth, obs.K, tau, rgb=obs.rgb)
            H = H[np.sort(np.argsort(-loose, kind="stable")[:2 * keep])]
        if stop is not None and stop.is_set():
            return None
        H = align_translation(self.views, H, obs.depth, obs.K, tau, step=tau)
        if len(H) <= keep:
            return H
        sc = depth_screen(self.views, H, obs.depth, obs.K, 0.5 * tau, points=96, rgb=obs.rgb)
        return H[np.sort(np.argsort(-sc, kind="stable")[:keep])]

    def _in_view(self, obs: Observation, T: np.ndarray) -> bool:
        """Whether enough of pose T's surface lies in the image to re-acquire it on (reacquire_in_image)."""
        return in_image_share(self.views, T, obs.K, obs.depth.shape) >= self.cfg.reacquire_in_image

    def _clears_occluded(self, conf: np.ndarray, occluded: np.ndarray) -> np.ndarray:
        """Which poses, scoring conf (dense) and occluded (dense, an occluder in front excused), clear the
        partly-hidden bar (reacquire_occluded, reacquire_occluded_min)."""
        cfg = self.cfg
        return (np.asarray(occluded) >= cfg.reacquire_occluded) & (np.asarray(conf) >= cfg.reacquire_occluded_min)

    def _clears(self, obs: Observation, T: np.ndarray, conf: float, job: Job,
                ev: dict | None = None, occluded: float | None = None) -> tuple[bool, bool, str]:
        """Whether pose T, whose dense score is conf, clears the re-acquisition bar on obs: (cleared, whether
        its colours agree, a note for the log). job: the search's (the last pose, the spin when lost, the time
        since); ev: T's _evidence when the caller has it (a fused model's). A fully known surface needs
        reacquire_conf and reacquire_chroma, as always (or, for reacquire_conf, the partly-hidden bar: occluded,
        the dense score with an occluder in front excused, when the caller has it), and either kind
        reacquire_in_image of its surface in the image. A fused model (with never-observed surface) needs, at no
        more than reacquire_geo_turn_deg from the turn the object was on when lost, that bar with colours judged
        on its observed surface only, or, where less than reacquire_seen of the surface the pose shows was
        observed, the geometric bar (TrackerConfig): the averaged colours of a fused model, or none, tell a
        symmetric twin from the pose less surely than a model's print, and the motion says which twin the
        object can have turned to."""
        cfg = self.cfg
        if not self._in_view(obs, T):
            return False, True, ", too little of it in the image"
        if self.views.observed is None:
            note = ""
            if conf < cfg.reacquire_conf:
                if not cfg.reacquire_occluded or conf < cfg.reacquire_occluded_min:
                    return False, True, ""
                occ = occluded if occluded is not None else \
                    float(self.stage.score(obs, T[None], dense=True, occluded=True)[0])
                if not self._clears_occluded(conf, occ):
                    return False, True, ""
                note = f", {occ:.2f} with the occluder in front excused"
            chroma = self._chroma(obs, T)
            if chroma < cfg.reacquire_chroma:
                return False, False, f"{note}, colours {chroma:.2f}"
            # in full view, the sparse score that judges the frames after it must agree: a box turned 180 deg and
            # 0.36 d off cleared the dense bar at 0.77 (its plain green faces on the true ones) with a sparse 0.57
            sparse = float(self.stage.score(obs, T[None], dense=False)[0]) if not note else 1.0
            need = cfg.reacquire_sparse if chroma >= cfg.reacquire_chroma_sure else cfg.reacquire_sparse_faint
            return sparse >= need, True, f"{note}, colours {chroma:.2f}, sparse {sparse:.2f}"
        ev = ev or self._evidence(obs, T)
        R_exp = job.T_last[:3, :3]
        if job.expected is not None:
            R_exp = job.expected
        elif job.velocity is not None:
            R_exp = rotvec_to_mat(job.velocity[:3] * job.lost_s) @ R_exp
        turn = _turn_deg(T[:3, :3] @ R_exp.T)
        unseen = ev["seen"] < cfg.reacquire_seen
        chroma = ev["chroma"] if self._appearance.usable else 1.0   # as _chroma: a grey model has none to check
        colours_ok = chroma >= cfg.reacquire_chroma or unseen
        geometric = (unseen and ev["depth_ratio"] >= cfg.reacquire_geo_depth
                     and ev["visibility"] >= cfg.reacquire_geo_visible
                     and ev["separation"] >= cfg.reacquire_geo_separation and ev["normal"] >= cfg.reacquire_geo_normal
                     and ev["outline"] >= cfg.reacquire_geo_outline)
        textured = conf >= cfg.reacquire_conf and chroma >= cfg.reacquire_chroma
        # ...and, cleared on its colours, the sparse score that judges the frames after it must agree
        sparse = float(self.stage.score(obs, T[None], dense=False)[0]) if textured and not geometric else 1.0
        textured = textured and sparse >= cfg.reacquire_sparse
        cleared = (textured or geometric) and turn <= cfg.reacquire_geo_turn_deg
        why = (f", observed {ev['seen']:.0%} (colours {chroma:.2f}), depth {ev['depth_ratio']:.2f}, visible "
               f"{ev['visibility']:.2f}, separation {ev['separation']:.2f}, normals {ev['normal']:.2f}, outline "
               f"{ev['outline']:.2f}, {turn:.0f} deg from the expected turn, sparse {sparse:.2f}")
        return cleared, colours_ok, why

    def _evidence(self, obs: Observation, T: np.ndarray) -> dict:
        """What the geometric bar judges pose T on: the dense score's terms, the colours of the observed surface
        (colour_evidence) and the outline against the depth edges (contour_agreement)."""
        sc = score_poses(self.model, obs.rgb, obs.depth, obs.K, T[None], ScoreConfig(), self.stage.renderer)[0]
        ce = colour_evidence(self.views, T, obs.rgb, obs.depth, obs.K, 0.05 * self.model.diameter)
        return {"confidence": sc.confidence, "depth_ratio": sc.depth_ratio, "visibility": sc.visibility,
                "normal": sc.normal, "separation": sc.separation, "seen": ce.seen, "chroma": ce.chroma,
                "outline": contour_agreement(self.views, T, obs.depth, obs.K, self.model.diameter,
                                             px=self.cfg.reacquire_outline_px)}

    def _chroma(self, obs: Observation, T: np.ndarray) -> float:
        """How much of the surface the depth confirms at T has the model's colours (1 for a grey model)."""
        if not self._appearance.usable:
            return 1.0
        return chroma_agreement(self.views, T, obs.rgb, obs.depth, obs.K, 0.05 * self.model.diameter)

    def _in_image(self, T: np.ndarray, K: np.ndarray, shape):
        """Fraction of the object's projected box that lies inside the image (of this shape): a float for one
        pose 4 x 4, an array for poses N x 4 x 4."""
        one = T.ndim == 2
        T = T.reshape(-1, 4, 4)
        x0, y0, w, h = crop_windows(T, K, self.model.diameter, 0.8).T
        ix = np.maximum(0.0, np.minimum(x0 + w, shape[1]) - np.maximum(x0, 0.0))
        iy = np.maximum(0.0, np.minimum(y0 + h, shape[0]) - np.maximum(y0, 0.0))
        frac = np.where(T[:, 2, 3] > 0, ix * iy / np.maximum(w * h, 1e-9), 0.0)
        return float(frac[0]) if one else frac

    def _mask_hypotheses(self, depth, K, mask) -> list[np.ndarray]:
        m = mask & (depth > 0)
        if m.sum() < 20:
            return []
        ys, xs = np.nonzero(m)
        z = np.median(depth[m])
        c = (np.linalg.inv(K) @ np.array([xs.mean(), ys.mean(), 1.0])) * (z + self.model.hull_radius * 0.5)
        return [make_T(R, c) for R in viewpoint_rotations(12, 2)] + [make_T(self.T[:3, :3], c)]

    def _take_fused_model(self) -> None:
        """Swap in a grown model between frames, while TRACKING (a recovery search reads the model);
        the pose stays valid: the object frame does not change."""
        if self.fusion is None or self.state != TrackState.TRACKING:
            return
        ready = self.fusion.poll()
        if ready is None:
            return
        model, (views, (twins, axis)) = ready
        self.stage = self.stage.with_model(model, views, axis)
        self._appearance = Appearance.from_rgb(self.views.rgb)
        self._twin_turns = twins
        self.stats.model_updates += 1

    @staticmethod
    def prepare_model(model: ObjectModel, renderer: Renderer):
        """What a tracker builds per mesh (the sparse view sphere, the twins and the axis of revolution), for the
        fusion worker to make ahead: (views, (twins, axis))."""
        return view_sphere(model, SparseConfig(), renderer), symmetries(model)

    # ---------------------------------------------------------------- bookkeeping
    def _set_state(self, state: TrackState, why: str) -> None:
        if state != self.state:
            log.info("%s: %s -> %s (%s)", self.model.name, self.state.value, state.value, why)
            self.stats.state_changes.append((self.state.value, state.value, why))
            self.state = state

    def _estimate(self, frame: Frame, T, conf, t0, stages) -> PoseEstimate:
        if self.state == TrackState.LOST and self.T is not None:
            T = self.T  # while lost, report the last believed pose rather than a rejected hypothesis
        T_out = np.asarray(T if T is not None else np.eye(4), dtype=np.float64)
        self.stats.dense_scores = self.stage.counts["dense"]
        return PoseEstimate(object_name=self.model.name, T_cam_obj=T_out, confidence=float(conf), state=self.state,
                            stamp_ns=frame.stamp_ns, frame_index=frame.index,
                            latency_ms=(time.perf_counter() - t0) * 1e3,
                            size_m=tuple(float(x) for x in self.model.extents), stages_ms=stages)
