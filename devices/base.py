"""The Source protocol every frame producer follows, and open_source(spec) to pick one."""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterator, Mapping, Protocol, runtime_checkable

from devices.frame import Frame, Intrinsics


class SourceError(RuntimeError):
    """A source cannot produce frames: unreadable input, a missing device, a broken recording."""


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

    def __init__(self) -> None:
        self._closed = False
        self.dropped = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._closed = True

    def describe(self) -> dict:
        return {"kind": self.name}


def open_source(spec: str, *, realtime: bool = False,
                resolvers: Mapping[str, Callable[[str], str | Path]] | None = None, **options) -> Source:
    """Open a source from a spec: "oak", "oak:CONFIG.yaml", "replay:PATH" or "<scheme>:ARG".

    Other schemes (e.g. "synthetic") are looked up in `resolvers`, which turn the argument into a
    recording path to replay; the tracker injects the synthetic resolver so devices/ never imports it.
    """
    scheme, _, arg = spec.partition(":")
    if scheme == "oak":
        from devices.oak import OakSource  # imported lazily: depthai is only touched on request
        return OakSource.from_spec(arg or None, **options)
    if scheme == "replay":
        if not arg:
            raise SourceError("replay needs a path: replay:PATH[:start[:stop]]")
        from devices.replay import open_replay
        return open_replay(arg, realtime=realtime, **options)
    if resolvers and scheme in resolvers:
        from devices.replay import open_replay
        return open_replay(str(resolvers[scheme](arg)), realtime=realtime, **options)
    if Path(spec).exists():
        from devices.replay import open_replay
        return open_replay(spec, realtime=realtime, **options)
    known = ["oak", "replay"] + sorted(resolvers or ())
    raise SourceError(f"unknown source spec {spec!r}: expected one of {', '.join(k + ':…' for k in known)}")
