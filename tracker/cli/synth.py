"""`any6d synth SPEC --out DIR`: write a synthetic recording (tracker/sim/synthetic.py)."""
from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", help="synthetic SPEC, e.g. object=ycb:006_mustard_bottle,frames=300,profile=mixed")
    p.add_argument("--out", required=True, help="recording directory to write")


def run(args) -> int:
    from tracker.sim.synthetic import SimSpec, generate
    print(generate(SimSpec.parse(args.spec), args.out))
    return 0
