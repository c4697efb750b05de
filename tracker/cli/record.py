"""`any6d record`: any source -> a native recording or a ROS 2 bag (the loop is devices/recorder.py)."""
from __future__ import annotations

import argparse
from pathlib import Path

from tracker.cli.options import positive_float, positive_int


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--source", required=True,
                        help='"oak", "oak:CONFIG.yaml", "replay:PATH" (native, BOP scene or YCBInEOAT), '
                             '"rosbag:PATH" or a path')
    parser.add_argument("--out", required=True, type=Path, help="new recording (or bag) directory")
    parser.add_argument("--format", choices=["native", "bag"], default="native",
                        help="native recording (PNG files) or a ROS 2 bag (default: native)")
    parser.add_argument("--bag-storage", choices=["mcap", "sqlite3"], default="mcap", help="bag storage (default mcap)")
    parser.add_argument("--bag-compressed", action="store_true",
                        help="bag images as CompressedImage: jpeg colour, compressedDepth png depth")
    limit = parser.add_mutually_exclusive_group()
    limit.add_argument("--frames", type=positive_int, help="stop after N frames")
    limit.add_argument("--seconds", type=positive_float, help="stop after S seconds")
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty --out directory")
    parser.add_argument("--realtime", action="store_true", help="pace a replay source at its recorded rate")


def run(args: argparse.Namespace) -> int:
    import logging
    from devices.base import SourceError
    from devices.bag_recorder import recorder_for
    from devices.recorder import frames_on_disk, record
    from devices.sources import open_source
    log = logging.getLogger("devices.recorder")
    try:
        source = open_source(args.source, realtime=args.realtime)
    except KeyboardInterrupt:
        log.error("interrupted while opening %s; nothing recorded", args.source)
        return 130
    fresh = args.overwrite or not (args.out.is_dir() and any(args.out.iterdir()))  # else the recorder refuses
    try:
        with source:
            result = record(source, args.out, max_frames=args.frames, max_seconds=args.seconds,
                            overwrite=args.overwrite,
                            recorder=recorder_for(args.format, args.bag_storage, args.bag_compressed))
    except SourceError as e:
        written = frames_on_disk(args.out) if fresh else 0
        if not written:
            raise
        log.error("%s; the recording in %s is readable up to frame %d", e, args.out, written - 1)
        return 1
    except KeyboardInterrupt:
        log.error("aborted; %s is readable up to its last complete frame (%d frames)", args.out,
                  frames_on_disk(args.out))
        return 130
    dropped = getattr(source, "dropped", 0)
    log.info("recorded %d frames in %.1f s (%.1f fps) to %s; stopped by %s; %d frames dropped by the source",
             result.frames, result.seconds, result.frames / max(result.seconds, 1e-9), args.out,
             result.stopped_by, dropped)
    if getattr(source, "bad_frames", 0):
        log.warning("%d unreadable source frames were skipped (first: %s)", source.bad_frames,
                    ", ".join(source.bad_frame_paths))
    return 0
