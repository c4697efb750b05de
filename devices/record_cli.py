"""`any6d record`: copy any source (a live OAK, a BOP scene, a recording, a bag) into a native recording,
or with `--format bag` into a ROS 2 bag (MCAP by default; topics in devices/bag_recorder.py).

The first SIGINT or SIGTERM stops after the frame in hand, leaving a complete recording; a second
SIGINT aborts at once (the recording still reads up to its last complete frame).
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

from devices.bag_recorder import recorder_for
from devices.base import SourceError
from devices.recorder import frames_on_disk, record
from devices.sources import open_source

log = logging.getLogger(__name__)


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if n <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {n}")
    return n


def _positive_float(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not x > 0 or x == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text}")
    return x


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
    limit.add_argument("--frames", type=_positive_int, help="stop after N frames")
    limit.add_argument("--seconds", type=_positive_float, help="stop after S seconds")
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty --out directory")
    parser.add_argument("--realtime", action="store_true", help="pace a replay source at its recorded rate")


def run(args: argparse.Namespace) -> int:
    try:
        source = open_source(args.source, realtime=args.realtime)
    except SourceError as e:
        log.error("cannot open %s: %s", args.source, e)
        return 1
    except KeyboardInterrupt:
        log.error("interrupted while opening %s; nothing recorded", args.source)
        return 130
    try:
        with source:
            result = record(source, args.out, max_frames=args.frames, max_seconds=args.seconds,
                            overwrite=args.overwrite,
                            recorder=recorder_for(args.format, args.bag_storage, args.bag_compressed))
    except SourceError as e:
        written = frames_on_disk(args.out)
        if written:
            log.error("%s; the recording in %s is readable up to frame %d", e, args.out, written - 1)
        else:
            log.error("%s", e)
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

