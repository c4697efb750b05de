"""Several objects on one camera: one Tracker per object, one frame loop, shared stages.

Interface (what the pipeline and the bench call):

    mt = MultiTracker.build({"mug": model_a, "box": model_b}, refiner, TrackerConfig())
    # or MultiTracker({"mug": Tracker(...), "box": Tracker(...)}) from trackers built with one renderer
    mt.init("mug", T_cam_obj, stamp_ns)          # per object, e.g. from its registration
    poses = mt.step(frame)                       # {name: PoseEstimate}, one per object, in construction order
    mt.states                                    # {name: TrackState}
    mt.stats                                     # MultiStats: frames, bad_frames, per-object TrackerStats
    mt.close()                                   # stops every tracker's recovery worker (idempotent)

Each object keeps its own INIT / TRACKING / LOST state and recovery; their recovery workers share
`recovery_slots` searches at a time (default 1: on 2 cores, several LOST objects take turns instead of
oversubscribing them, and the frame loop keeps its core). One lost object never stalls the others: its
frame step only hands the frame to its worker (with `recovery: wait`, for offline evaluation, each LOST
object's search runs in the step, as it does for one object).

The objects' periodic twin checks (tracker/stage/twins.py) fall on different frames, so their background
work does not pile onto one frame's step.

Objects hide each other: before the objects step, every TRACKING object is rendered once at its predicted
pose on a coarse grid (tracker/stage/occlusion.py); each object steps with the pixels where another one is
rendered in front of it marked as known occluders (its polish is not pulled there, its score does not
expect to see them), and a LOST object searches with every other object's silhouette marked. Objects whose
renders do not overlap step exactly as they would alone. The frame's depth is cleaned (NaN -> 0) once per
frame, not per object. An object not initialised yet reports INIT with confidence 0 until `init`.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field, replace
from typing import Mapping

import numpy as np

from devices.frame import Frame
from tracker.stage.occlusion import occluder_masks, prepare_occluders
from tracker.stage.threads import LOOP_GATE
from tracker.track.tracker import Tracker, TrackerConfig, TrackerStats
from tracker.core.types import PoseEstimate, TrackState


@dataclass
class MultiStats:
    frames: int = 0
    bad_frames: int = 0          # frames with NaN or no valid depth, counted once for all objects
    occluded_steps: int = 0      # object steps that had known occluders
    occluders_ms: float = 0.0    # time spent rendering and ordering the occluders, all frames
    per_object: dict[str, TrackerStats] = field(default_factory=dict)


class MultiTracker:
    """Tracks several registered objects through one stream of Frames."""

    def __init__(self, trackers: Mapping[str, Tracker], occlusion: bool = True, recovery_slots: int = 1):
        if not trackers:
            raise ValueError("MultiTracker needs at least one object")
        self.trackers: dict[str, Tracker] = dict(trackers)
        self.occlusion = occlusion
        slots = threading.Semaphore(recovery_slots) if recovery_slots > 0 else None
        for k, tr in enumerate(self.trackers.values()):
            tr.recovery_slots = slots
            # the periodic twin checks on different frames: all on one frame, their background work (~10 ms
            # each) took the next frame's step 5-9 ms longer
            tr.twin_phase = k * tr.cfg.twin_every // len(self.trackers)
        self._renderer = next(iter(self.trackers.values())).stage.renderer
        if occlusion and len(self.trackers) > 1:
            prepare_occluders(self._renderer, [tr.model for tr in self.trackers.values()])
        self._stats = MultiStats()
        self._closed = False

    @classmethod
    def build(cls, models: Mapping[str, object], refiner, cfg: TrackerConfig = TrackerConfig(),
              renderer=None, fusion: Mapping[str, object] | None = None, **kw) -> "MultiTracker":
        """One Tracker per model, all sharing one renderer and one refiner session (kw: occlusion,
        recovery_slots)."""
        from tracker.stage.render import default_renderer
        renderer = renderer or (refiner.renderer if refiner is not None else default_renderer())
        fusion = fusion or {}
        return cls({name: Tracker(m, refiner, cfg, renderer=renderer, fusion=fusion.get(name))
                    for name, m in models.items()}, **kw)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.trackers)

    @property
    def states(self) -> dict[str, TrackState]:
        return {n: t.state for n, t in self.trackers.items()}

    @property
    def stats(self) -> MultiStats:
        self._stats.per_object = {n: t.stats for n, t in self.trackers.items()}
        return self._stats

    def init(self, name: str, T_cam_obj: np.ndarray, stamp_ns: int = 0) -> None:
        self.trackers[name].init(T_cam_obj, stamp_ns)

    def step(self, frame: Frame) -> dict[str, PoseEstimate]:
        """One estimate per object for this frame, in construction order (background threads give way to
        the whole step, occluders included)."""
        if any(tr.cfg.recovery != "worker" for tr in self.trackers.values()):   # a step that waits for a search
            return self._step(frame)
        with LOOP_GATE.step():
            return self._step(frame)

    def _step(self, frame: Frame) -> dict[str, PoseEstimate]:
        self._stats.frames += 1
        frame = self._clean(frame)
        masks = self._occluders(frame) if self.occlusion and len(self.trackers) > 1 else {}
        out = {}
        for name, tr in self.trackers.items():
            occ = masks.get(name)
            self._stats.occluded_steps += occ is not None
            out[name] = tr.step(frame, occluders=occ)
        return out

    def _occluders(self, frame: Frame) -> dict[str, np.ndarray | None]:
        t = time.perf_counter()
        live = [n for n, tr in self.trackers.items() if tr.T is not None]   # not INIT: tracking or searching
        if len(live) < 2:
            return {}
        trs = [self.trackers[n] for n in live]
        poses = [tr.predict(frame.stamp_ns) for tr in trs]
        masks = occluder_masks(self._renderer, [tr.model for tr in trs], poses, frame.intrinsics.K,
                               (frame.height, frame.width))
        self._stats.occluders_ms += (time.perf_counter() - t) * 1e3
        return dict(zip(live, masks))

    def _clean(self, frame: Frame) -> Frame:
        depth = frame.depth
        finite = np.isfinite(depth)
        bad = not finite.all()
        if bad:
            depth = np.where(finite, depth, 0).astype(np.float32)
            frame = replace(frame, depth=depth)
        if bad or not (depth > 0).any():
            self._stats.bad_frames += 1
        return frame

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for tr in self.trackers.values():
            tr.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
