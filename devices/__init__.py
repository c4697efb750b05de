"""Frame sources: live cameras and recorded streams. Knows nothing of tracking."""
from devices.frame import Frame, Intrinsics, FrameError
from devices.base import BadFrameError, Source, SourceError
from devices.sources import open_source

__all__ = ["Frame", "Intrinsics", "FrameError", "Source", "SourceError", "BadFrameError", "open_source"]
