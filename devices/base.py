"""The Source protocol every frame producer follows, and open_source(spec) to pick one."""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable, Iterator, Mapping, Protocol, runtime_checkable

from devices.frame import Frame, Intrinsics

_log = logging.getLogger("devices")


class SourceError(RuntimeError):
    """A source cannot produce frames: unreadable input, a missing device, a broken recording."""


class BadFrameError(SourceError):
    """One recorded frame cannot be read (missing, cut short, corrupt); the stream can go on without it.

    `where` names the frame: a file path, or BAG:TOPIC@STAMP for a bag message.
    """

    def __init__(self, where: str, reason: str):
        super().__init__(f"{where}: {reason}")
        self.where = where


@runtime_checkable
class Source(Protocol):
    """A context manager and iterator of Frames. `close()` is idempotent."""

    @property
    def intrinsics(self) -> Intrinsics: ...

    def __iter__(self) -> Iterator[Frame]: ...

    def __enter__(self) -> "Source": ...

    def __exit__(self, *exc) -> None: ...

    def close(self) -> None: ...


class SourceBase:
    """Shared context-manager plumbing and counters for concrete sources."""

    name = "source"
    #: known frame count, or None for live streams
    length: int | None = None

    #: how many bad-frame paths are kept for the run summary and status
    KEEP_BAD_PATHS = 5

    def __init__(self) -> None:
        self._closed = False
        self.dropped = 0
        #: unreadable input frames skipped, and the first few of their paths
        self.bad_frames = 0
        self.bad_frame_paths: list[str] = []
        #: set by replays whose recording ends before it should (interrupted recording)
        self.truncated = False

    def skip_bad(self, err: BadFrameError) -> None:
        """Count and log one unreadable frame; the caller goes on with the next one."""
        self.bad_frames += 1
        if len(self.bad_frame_paths) < self.KEEP_BAD_PATHS:
            self.bad_frame_paths.append(err.where)
        if self.bad_frames <= 20 or self.bad_frames % 100 == 0:
            _log.warning("skipping an unreadable frame (%d so far): %s", self.bad_frames, err)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._closed = True

    def describe(self) -> dict:
        return {"kind": self.name}
