"""Result types shared by the tracker and its sinks."""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np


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
        from tracker.geometry import mat_to_quat_xyzw
        return mat_to_quat_xyzw(self.T_cam_obj[:3, :3])
