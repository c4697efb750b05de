"""Pose sinks: consumers of PoseEstimates (Zenoh, pose files, overlay video). They never reach into
the tracker; the pipeline hands them estimates and a status snapshot."""
from __future__ import annotations

from typing import Any, Mapping, Protocol, runtime_checkable

from tracker.core.types import PoseEstimate


@runtime_checkable
class Sink(Protocol):
    def write(self, est: PoseEstimate, frame=None) -> None:
        """Consume one estimate; `frame` (a devices.Frame) is given to sinks that draw on images."""

    def update_status(self, status: Mapping[str, Any]) -> None:
        """Latest pipeline status (state, fps, drops, latency, device, model, uptime)."""

    def close(self) -> None:
        """Flush and release; idempotent."""
