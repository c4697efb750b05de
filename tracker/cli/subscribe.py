"""`any6d subscribe`: flags -> WatchOptions + Zenoh settings -> tracker.wire.subscribe.watch."""
from __future__ import annotations

import argparse

from tracker.cli.options import add_zenoh_arguments, zenoh_settings


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--key", default="any6d/*", metavar="PREFIX",
                   help="tracker prefix to watch, wildcards allowed (default: any6d/*, every tracker)")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", dest="as_json", action="store_true", help="one JSON object per line")
    out.add_argument("--table", dest="as_json", action="store_false", help="live table (default)")
    p.add_argument("--count", type=int, default=None, help="stop after this many poses")
    p.add_argument("--seconds", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--interval", type=float, default=0.5, help="table refresh period, seconds")
    p.add_argument("--object", dest="objects", action="append", default=None, help="only this object (repeatable)")
    add_zenoh_arguments(p)


def run(args) -> int:
    from tracker.wire.subscribe import WatchOptions, watch
    opts = WatchOptions(key=args.key, as_json=bool(args.as_json), count=args.count, seconds=args.seconds,
                        interval=args.interval, objects=tuple(args.objects) if args.objects else None)
    return watch(zenoh_settings(args), opts)
