"""`any6d oak`: open the OAK and print first-run numbers (docs/OAK.md; devices/oak.py measure)."""
from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="OAK config YAML (default: embedded defaults)")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--overlay", help="write colour blended with depth of the last frame to this PNG")


def run(args) -> int:
    import json
    from devices.oak import OakSource, measure
    with OakSource.from_spec(args.config) as source:
        report = measure(source, args.seconds, args.overlay)
    print(json.dumps(report, indent=2, default=str))
    return 0
