"""Several objects on one camera: one Tracker per object, one frame loop, shared stages.

Interface (what the pipeline and the bench call):

    mt = MultiTracker.build({"mug": model_a, "box": model_b}, refiner, TrackerConfig())
    # or MultiTracker({"mug": Tracker(...), "box": Tracker(...)}) from trackers built with one renderer
    mt.init("mug", T_cam_obj, stamp_ns)          # per object, e.g. from its registration
    poses = mt.step(frame)                       # {name: PoseEstimate}, one per object, in construction order
    mt.states                                    # {name: TrackState}
    mt.stats                                     # MultiStats: frames, bad_frames, per-object TrackerStats
    mt.close()                                   # stops every tracker's recovery worker (idempotent)

Each object keeps its own INIT / TRACKING / LOST state and recovery. The frame's depth is cleaned (NaN -> 0)
once per frame, not per object. An object that has no pose yet (not initialised) reports INIT with
confidence 0 until `init` is called.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Mapping

import numpy as np

from devices.frame import Frame
from tracker.track.tracker import Tracker, TrackerConfig, TrackerStats
from tracker.types import PoseEstimate, TrackState


@dataclass
class MultiStats:
    frames: int = 0
    bad_frames: int = 0          # frames with NaN or no valid depth, counted once for all objects
    per_object: dict[str, TrackerStats] = field(default_factory=dict)


class MultiTracker:
    """Tracks several registered objects through one stream of Frames."""

    def __init__(self, trackers: Mapping[str, Tracker]):
        if not trackers:
            raise ValueError("MultiTracker needs at least one object")
        self.trackers: dict[str, Tracker] = dict(trackers)
        self._stats = MultiStats()
        self._closed = False

    @classmethod
    def build(cls, models: Mapping[str, object], refiner, cfg: TrackerConfig = TrackerConfig(),
              renderer=None, fusion: Mapping[str, object] | None = None) -> "MultiTracker":
        """One Tracker per model, all sharing one renderer and one refiner session."""
        from tracker.stage.render import default_renderer
        renderer = renderer or (refiner.renderer if refiner is not None else default_renderer())
        fusion = fusion or {}
        return cls({name: Tracker(m, refiner, cfg, renderer=renderer, fusion=fusion.get(name))
                    for name, m in models.items()})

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
        """One estimate per object for this frame, in construction order."""
        self._stats.frames += 1
        frame = self._clean(frame)
        return {name: tr.step(frame) for name, tr in self.trackers.items()}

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
