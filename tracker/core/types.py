"""Types shared by the stage, registration, the tracker and its sinks: one Observation in, poses out."""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np


def clean_depth(depth: np.ndarray) -> np.ndarray:
    """Depth with every non-finite value (NaN, inf) set to 0 = invalid, as float32 metres; the one place
    that cleans it (the array itself when there is nothing to clean)."""
    depth = np.asarray(depth)
    if np.isfinite(depth).all():
        return depth
    return np.where(np.isfinite(depth), depth, 0).astype(np.float32)


@dataclass(frozen=True)
class Observation:
    """One RGB-D view of the scene: rgb H x W x 3 uint8, depth H x W float32 metres (cleaned: 0 = invalid),
    K 3 x 3, and optionally the object's mask H x W bool. `Observation.of` cleans the depth once."""

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    mask: np.ndarray | None = None

    @classmethod
    def of(cls, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None) -> "Observation":
        return cls(rgb, clean_depth(depth), K, mask)


class TrackState(str, Enum):
    INIT = "INIT"
    TRACKING = "TRACKING"
    LOST = "LOST"


@dataclass(frozen=True)
class PoseEstimate:
    """One tracked pose. `T_cam_obj` is a 4x4 float64 object->camera transform (OpenCV optical frame)."""

    object_name: str
    T_cam_obj: np.ndarray
    confidence: float
    state: TrackState
    stamp_ns: int
    frame_index: int
    latency_ms: float = 0.0
    size_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    frame_id: str = "camera_color_optical_frame"
    stages_ms: dict = field(default_factory=dict)

    @property
    def position(self) -> np.ndarray:
        return self.T_cam_obj[:3, 3].copy()

    @property
    def quaternion_xyzw(self) -> np.ndarray:
        from tracker.core.geometry import mat_to_quat_xyzw
        return mat_to_quat_xyzw(self.T_cam_obj[:3, :3])
