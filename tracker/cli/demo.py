"""`any6d demo` (`make demo`): the whole pipeline on the embedded default (tracker/demo.py)."""
from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="YAML config (default: the shipped config/default.yaml)")
    p.add_argument("--out", default="out")
    p.add_argument("--spec", default="demo", help="synthetic SPEC of the demo recording")
    p.add_argument("--no-zenoh", action="store_true")


def run(args) -> int:
    from tracker.core.config import DEFAULT_CONFIG
    from tracker.demo import demo
    return demo(args.config or DEFAULT_CONFIG, args.out, spec=args.spec, zenoh=not args.no_zenoh)
