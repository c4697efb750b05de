"""Opening a source from its spec string: the one place that knows every source kind.

Kept apart from devices/base.py (the protocol every source implements) so that the sources import the
protocol and this module imports the sources, never the other way round."""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Mapping

from devices.base import Source, SourceError


def open_source(spec: str, *, realtime: bool = False,
                resolvers: Mapping[str, Callable[[str], str | Path]] | None = None, **options) -> Source:
    """Open a source from a spec: "oak", "oak:CONFIG.yaml", "replay:PATH", "rosbag:PATH" or "<scheme>:ARG".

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
    if scheme == "rosbag":
        if not arg:
            raise SourceError("rosbag needs a path: rosbag:PATH[?rgb=TOPIC&depth=TOPIC&info=TOPIC]")
        from devices.rosbag import open_rosbag
        return open_rosbag(arg, realtime=realtime, **options)
    if resolvers and scheme in resolvers:
        from devices.replay import open_replay
        return open_replay(str(resolvers[scheme](arg)), realtime=realtime, **options)
    if Path(spec).exists():
        from devices.rosbag import is_bag
        if is_bag(Path(spec)):
            from devices.rosbag import open_rosbag
            return open_rosbag(spec, realtime=realtime, **options)
        from devices.replay import open_replay
        return open_replay(spec, realtime=realtime, **options)
    known = ["oak", "replay", "rosbag"] + sorted(resolvers or ())
    raise SourceError(f"unknown source spec {spec!r}: expected one of {', '.join(k + ':…' for k in known)}")
