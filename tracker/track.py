"""Frame-to-frame tracking with loss detection and recovery: INIT -> TRACKING <-> LOST.

Each frame: predict with constant SE(3) velocity, polish with point-to-plane ICP (plus a photometric
term) and score with the absolute render-and-compare confidence; a frame that scores low is rerun as
the full stage (K ONNX refiner iterations, then the polish) and keeps the better pose. A frame below the
hard threshold, or M frames below the soft one, or the object leaving the image, means LOST; a LOST
tracker searches locally around the last good pose, and periodically globally over the image (or
from a mask the caller supplies), and only returns to TRACKING when a pose scores above the
re-acquisition threshold. A pose the tracker does not believe is never reported as TRACKING.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from devices.frame import Frame
from tracker.crop import crop_windows
from tracker.geometry import inv_T, make_T, random_rotation, rotvec_to_mat, mat_to_rotvec
from tracker.icp import IcpConfig, icp
from tracker.object_model import ObjectModel
from tracker.refiner import Refiner
from tracker.render import Renderer, default_renderer
from tracker.score import ScoreConfig, score_poses
from tracker.types import PoseEstimate, TrackState

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrackerConfig:
    refine_iters: int = 2
    use_refiner: bool = True
    # per frame the polish runs alone while it is believed; the refiner (wider basin, ~4 ms per
    # iteration) reruns the stage from the prediction when the polish scores below retry_conf, and
    # always refines the recovery hypotheses
    refiner_every_frame: bool = False
    retry_conf: float = 0.6
    use_icp: bool = True
    use_colour: bool = True        # texture-flow correspondences inside the ICP polish
    icp_iterations: int = 8
    soft_conf: float = 0.25        # below for M frames -> LOST
    hard_conf: float = 0.15        # below once -> LOST
    lost_frames: int = 3           # M
    reacquire_conf: float = 0.75   # refined recovery hypotheses score higher: 0.7 let a wrong one in
    local_search_conf: float = 0.35  # below re-acquisition but above this: a colour-aware rotation search
    min_visible_in_image: float = 0.25
    local_hypotheses: int = 10
    local_rot_deg: float = 40.0
    local_trans_frac: float = 0.5
    global_every: int = 3          # frames between global searches while LOST
    global_keep: int = 3
    global_viewpoints: int = 8
    velocity_damping: float = 0.9
    twin_every: int = 15           # frames between checks of the pose's symmetric twins (0: never)
    twin_drop: float = 0.85        # ...and a check when the confidence falls below this x its running level
    twin_min_gap: int = 5          # frames between two checks at least
    seed: int = 0


@dataclass
class TrackerStats:
    frames: int = 0
    bad_frames: int = 0
    losses: int = 0
    recoveries: int = 0
    global_searches: int = 0
    refiner_retries: int = 0
    state_changes: list = field(default_factory=list)


class Tracker:
    """Tracks one registered object through a stream of Frames."""

    def __init__(self, model: ObjectModel, refiner: Refiner | None, cfg: TrackerConfig = TrackerConfig(),
                 renderer: Renderer | None = None):
        self.model = model
        self.refiner = refiner if cfg.use_refiner else None
        self.renderer = renderer or (refiner.renderer if refiner is not None else default_renderer())
        self.cfg = cfg
        self.state = TrackState.INIT
        self.T: np.ndarray | None = None          # last believed pose
        self.T_prev: np.ndarray | None = None
        self.last_good_stamp: int | None = None
        self.prev_stamp: int | None = None
        self._low = 0
        self._lost_for = 0
        self.stats = TrackerStats()
        self._rng = np.random.default_rng(cfg.seed)
        self._icp_cfg = IcpConfig(iterations=cfg.icp_iterations)
        self._quick_icp = IcpConfig(iterations=5, max_points=300, S=48)

    # ---------------------------------------------------------------- public
    def init(self, T_cam_obj: np.ndarray, stamp_ns: int = 0) -> None:
        """Start tracking from a known pose (e.g. the anchor registration)."""
        self.T = np.asarray(T_cam_obj, float).copy()
        self.T_prev = None
        self.prev_stamp = stamp_ns
        self._set_state(TrackState.TRACKING, "initialised")

    def step(self, frame: Frame, hint_mask: np.ndarray | None = None) -> PoseEstimate:
        t0 = time.perf_counter()
        self.stats.frames += 1
        stages: dict[str, float] = {}
        depth = frame.depth
        has_nan = not np.isfinite(depth).all()
        if has_nan:
            depth = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
        empty = not (depth > 0).any()
        if has_nan or empty:  # counted here once; the pipeline reports the count
            self.stats.bad_frames += 1
        if self.T is None:
            return self._estimate(frame, None, 0.0, t0, stages)
        if empty:
            log.debug("frame %d: no valid depth", frame.index)
            self._low_confidence(frame, "frame without valid depth")
            return self._estimate(frame, self.T, 0.0, t0, stages)
        K = frame.intrinsics.K
        if self.state == TrackState.TRACKING:
            T, conf = self._track(frame.rgb, depth, K, frame, stages)
        else:
            T, conf = self._recover(frame.rgb, depth, K, frame, stages, hint_mask)
        return self._estimate(frame, T, conf, t0, stages)

    # ---------------------------------------------------------------- tracking
    def _predict(self, stamp_ns: int) -> np.ndarray:
        if self.T_prev is None or self.prev_stamp is None:
            return self.T.copy()
        delta = self.T @ inv_T(self.T_prev)
        xi = np.concatenate([mat_to_rotvec(delta[:3, :3]), delta[:3, 3]]) * self.cfg.velocity_damping
        return make_T(rotvec_to_mat(xi[:3]), xi[3:]) @ self.T

    def _refine(self, rgb, depth, K, T, stages, net: bool = True) -> np.ndarray:
        if net and self.refiner is not None and self.cfg.refine_iters > 0:
            t = time.perf_counter()
            before = dict(self.refiner.timings)
            T = self.refiner.refine(self.model, rgb, depth, K, T, iterations=self.cfg.refine_iters)
            for k, v in self.refiner.timings.items():
                stages[f"refiner_{k}"] = stages.get(f"refiner_{k}", 0.0) + (v - before[k]) * 1e3
            stages["refine"] = stages.get("refine", 0.0) + (time.perf_counter() - t) * 1e3
        if self.cfg.use_icp:
            t = time.perf_counter()
            T = icp(self.model, depth, K, T, self._icp_cfg, self.renderer, rgb=rgb if self.cfg.use_colour else None).T
            stages["icp"] = stages.get("icp", 0.0) + (time.perf_counter() - t) * 1e3
        return T

    def _score(self, rgb, depth, K, T: np.ndarray, stages) -> np.ndarray:
        t = time.perf_counter()
        s = np.array([x.confidence for x in score_poses(self.model, rgb, depth, K, T, ScoreConfig(), self.renderer)])
        stages["score"] = stages.get("score", 0.0) + (time.perf_counter() - t) * 1e3
        return s

    def _in_image(self, T: np.ndarray, frame: Frame) -> float:
        """Fraction of the object's projected box that lies inside the image."""
        K = frame.intrinsics.K
        win = crop_windows(T[None], K, self.model.diameter, 0.8)[0]
        x0, y0, w, h = win
        ix = max(0.0, min(x0 + w, frame.width) - max(x0, 0.0))
        iy = max(0.0, min(y0 + h, frame.height) - max(y0, 0.0))
        return float(ix * iy / max(w * h, 1e-9)) if T[2, 3] > 0 else 0.0

    def _track(self, rgb, depth, K, frame, stages):
        T_pred = self._predict(frame.stamp_ns)
        if self._in_image(T_pred, frame) < self.cfg.min_visible_in_image:
            self._go_lost(frame, "object left the image")
            return T_pred, 0.0
        T = self._refine(rgb, depth, K, T_pred, stages, net=self.cfg.refiner_every_frame)
        conf = float(self._score(rgb, depth, K, T[None], stages)[0])
        if self.refiner is not None and not self.cfg.refiner_every_frame and conf < self.cfg.retry_conf:
            self.stats.refiner_retries += 1
            T2 = self._refine(rgb, depth, K, T_pred, stages)
            conf2 = float(self._score(rgb, depth, K, T2[None], stages)[0])
            if conf2 > conf:
                T, conf = T2, conf2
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
        if self.cfg.twin_every:
            T, conf = self._check_twins(rgb, depth, K, frame, T, conf, stages)
        self._accept(T, frame.stamp_ns)
        return T, conf

    def _check_twins(self, rgb, depth, K, frame, T: np.ndarray, conf: float, stages):
        """Every twin_every frames, or when the confidence drops below twin_drop x its running level,
        score the pose's symmetric twins with the appearance term registration uses (tracker/twins.py)
        and switch to one that is clearly better in both score and appearance; log the switch."""
        from tracker.twins import TwinConfig, appearance, twin_transforms, twins_of
        cfg, tw = self.cfg, TwinConfig()
        ref = getattr(self, "_twin_ref", conf)
        self._twin_ref = 0.9 * ref + 0.1 * conf
        last = getattr(self, "_twin_last", -cfg.twin_min_gap)
        n = self.stats.frames
        if n - last < cfg.twin_min_gap or not (n % cfg.twin_every == 0 or conf < cfg.twin_drop * ref):
            return T, conf
        self._twin_last = n
        if getattr(self, "_twin_turns", None) is None:
            turns, exact = twin_transforms(self.model.mesh)
            k = max(1, -(-len(turns) // 16))   # a body of revolution has ~47: every k-th keeps a frame cheap
            self._twin_turns = (turns[::k], exact[::k])
        turns, exact = self._twin_turns
        if not turns:
            return T, conf
        t = time.perf_counter()
        P = twins_of(T, turns)
        for i in np.nonzero(~exact)[0] + 1:
            P[i] = icp(self.model, depth, K, P[i], self._quick_icp, self.renderer).T
        sc = self._score(rgb, depth, K, P, stages)
        app = np.array([a.score for a in appearance(self.model, rgb, K, P, self.renderer)])
        self.twin_checks = getattr(self, "twin_checks", 0) + 1
        b = int(np.argmax(sc + tw.appearance_weight * np.clip(app, 0, 1)))
        if b != 0 and sc[b] >= sc[0] + 0.05 and app[b] >= app[0] + tw.decide_margin:
            self.twin_switches = getattr(self, "twin_switches", 0) + 1
            log.info("frame %d: switched to a symmetric twin of the pose (score %.2f -> %.2f, appearance "
                     "%.2f -> %.2f)", frame.index, sc[0], sc[b], app[0], app[b])
            self.T = self.T @ turns[b - 1]   # keep the velocity: the previous pose turns with it
            T, conf = P[b], float(sc[b])
        stages["twins"] = stages.get("twins", 0.0) + (time.perf_counter() - t) * 1e3
        return T, conf

    def _accept(self, T: np.ndarray, stamp_ns: int) -> None:
        self.T_prev, self.T = self.T, T
        self.prev_stamp = stamp_ns
        self.last_good_stamp = stamp_ns

    # ---------------------------------------------------------------- loss and recovery
    def _low_confidence(self, frame: Frame, why: str) -> None:
        self._low += 1
        if self.state == TrackState.TRACKING and self._low >= self.cfg.lost_frames:
            self._go_lost(frame, why)

    def _go_lost(self, frame: Frame, why: str) -> None:
        if self.state != TrackState.LOST:
            self.stats.losses += 1
            self._lost_for = 0
            self._set_state(TrackState.LOST, f"frame {frame.index}: {why}")
        self.T_prev = None  # the velocity is stale once the object is lost

    def _recover(self, rgb, depth, K, frame, stages, hint_mask):
        self._lost_for += 1
        cfg = self.cfg
        d = self.model.diameter
        hyps = [self.T]
        for _ in range(cfg.local_hypotheses - 1):
            dT = make_T(random_rotation(self._rng, np.radians(cfg.local_rot_deg)),
                        self._rng.normal(size=3) * cfg.local_trans_frac * d / 2)
            hyps.append(make_T(dT[:3, :3] @ self.T[:3, :3], self.T[:3, 3] + dT[:3, 3]))
        if hint_mask is not None:
            hyps += self._mask_hypotheses(depth, K, hint_mask)
        elif self._lost_for % cfg.global_every == 1 or cfg.global_every == 1:
            self.stats.global_searches += 1
            t = time.perf_counter()
            hyps += self._global_hypotheses(rgb, depth, K, stages)
            stages["global"] = (time.perf_counter() - t) * 1e3
        H = np.stack(hyps)
        H = H[np.array([self._in_image(h, frame) >= cfg.min_visible_in_image for h in H])] if len(H) else H
        if len(H) == 0:
            return self.T, 0.0
        if self.refiner is not None:
            t = time.perf_counter()
            H = self.refiner.refine(self.model, rgb, depth, K, H, iterations=cfg.refine_iters)
            stages["refine"] = stages.get("refine", 0.0) + (time.perf_counter() - t) * 1e3
        if cfg.use_icp:
            # a quick polish first: hypotheses tens of degrees off all score near zero unpolished
            t = time.perf_counter()
            H = np.stack([icp(self.model, depth, K, h, self._quick_icp, self.renderer,
                              rgb=rgb if cfg.use_colour else None).T for h in H])
            stages["icp"] = stages.get("icp", 0.0) + (time.perf_counter() - t) * 1e3
        sc = self._score(rgb, depth, K, H, stages)
        k = int(np.argmax(sc))
        T = H[k]
        if sc[k] < cfg.hard_conf:
            return self.T, float(sc[k])
        T = self._refine(rgb, depth, K, T, stages) if cfg.use_icp else T
        conf = float(self._score(rgb, depth, K, T[None], stages)[0])
        if cfg.reacquire_conf > conf >= cfg.local_search_conf and cfg.use_icp:
            # plausible but not convincing (e.g. a can turned about its axis): let colour decide
            from tracker.anchor import Aligner
            t = time.perf_counter()
            T, conf = Aligner(self.refiner, self.renderer).local_search(self.model, rgb, depth, K, T, conf,
                                                                        n=8, seed=self._lost_for)
            stages["local_search"] = (time.perf_counter() - t) * 1e3
        if conf >= cfg.reacquire_conf:
            self.stats.recoveries += 1
            self._low = 0
            self._set_state(TrackState.TRACKING, f"frame {frame.index}: re-acquired (confidence {conf:.2f}) "
                                                 f"after {self._lost_for} frames")
            self.T_prev = None
            self._accept(T, frame.stamp_ns)
            self.T_prev = None
        return T, conf

    def _global_hypotheses(self, rgb, depth, K, stages) -> list[np.ndarray]:
        """Object-sized surfaces anywhere in the depth image (support plane removed, split at depth
        jumps), nearest to the last position first; at each, the registration's viewpoint set (the
        object may have turned arbitrarily while lost) and turns of the last good rotation."""
        import cv2
        from tracker.anchor import viewpoint_rotations
        from tracker.masks import MaskError, _surface_without_plane
        h, w = depth.shape
        try:
            allowed = _surface_without_plane(depth, K, np.ones((h, w), bool), seed=self._lost_for)
        except MaskError:
            return []
        c0 = self.T[:3, 3]
        z0 = max(float(c0[2]), 0.1)
        u0 = K[0, 0] * c0[0] / z0 + K[0, 2]
        v0 = K[1, 1] * c0[1] / z0 + K[1, 2]
        n, lab, stats, cent = cv2.connectedComponentsWithStats(allowed.astype(np.uint8), connectivity=4)
        cands = []
        for k in range(1, n):
            ys, xs = np.nonzero(lab == k) if stats[k, cv2.CC_STAT_AREA] >= 30 else ((), ())
            if len(xs) < 30:
                continue
            z = float(np.median(depth[ys, xs]))
            expect = np.pi * (0.5 * self.model.diameter * K[0, 0] / z) ** 2
            area = stats[k, cv2.CC_STAT_AREA]
            if not (0.08 * expect <= area <= 2.0 * expect):
                continue
            cu, cv_ = cent[k]
            c = (np.linalg.inv(K) @ np.array([cu, cv_, 1.0])) * (z + self.model.radius * 0.5)
            cands.append((np.hypot(cu - u0, cv_ - v0), c))
        cands.sort(key=lambda t: t[0])
        R = self.T[:3, :3]
        views = viewpoint_rotations(self.cfg.global_viewpoints, 2)
        out = []
        for _, c in cands[: self.cfg.global_keep]:
            ray = c / np.linalg.norm(c)
            out += [make_T(rotvec_to_mat(ray * a) @ R, c) for a in (0.0, np.pi / 2, np.pi, 3 * np.pi / 2)]
            out += [make_T(Rv, c) for Rv in views]
        return out

    def _mask_hypotheses(self, depth, K, mask) -> list[np.ndarray]:
        from tracker.anchor import viewpoint_rotations
        m = mask & (depth > 0)
        if m.sum() < 20:
            return []
        ys, xs = np.nonzero(m)
        z = np.median(depth[m])
        c = (np.linalg.inv(K) @ np.array([xs.mean(), ys.mean(), 1.0])) * (z + self.model.radius * 0.5)
        return [make_T(R, c) for R in viewpoint_rotations(12, 2)] + [make_T(self.T[:3, :3], c)]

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
        return PoseEstimate(object_name=self.model.name, T_cam_obj=T_out, confidence=float(conf), state=self.state,
                            stamp_ns=frame.stamp_ns, frame_index=frame.index,
                            latency_ms=(time.perf_counter() - t0) * 1e3,
                            size_m=tuple(float(x) for x in self.model.extents), stages_ms=stages)
