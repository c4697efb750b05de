"""`any6d train refiner`: flags -> tracker.learn.run.train_refiner (needs the train extra: torch, onnx)."""
from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("what", choices=["refiner"])
    p.add_argument("--config", default="config/train_refiner.yaml")
    p.add_argument("--samples", type=int, help="override data.samples")
    p.add_argument("--minutes", type=float, help="override train.max_minutes")
    p.add_argument("--out", help="override out.model (the card goes beside it)")
    p.add_argument("--resume", action="store_true", help="continue the run from its torch checkpoint (out.checkpoint)")
    p.add_argument("--init", help="start from this model (.onnx, or a torch checkpoint .pt) instead of from scratch; "
                   "overrides init in the config")


def run(args) -> int:
    from tracker.learn.run import train_refiner
    return train_refiner(args.config, samples=args.samples, minutes=args.minutes, out=args.out, resume=args.resume,
                         init=args.init)
