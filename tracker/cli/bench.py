"""`any6d bench <what> [--json PATH]`: the benchmarks' flags; each runs as tracker/bench/<what>.py run(args)."""
from __future__ import annotations

import argparse
import importlib


def _metrics(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ycbv-keyframes", required=True, metavar="PATH",
                   help="folder with poses/<method>/SSSS_NNN_name.txt, points/ and ycbv_models_info.json")
    p.add_argument("--methods", nargs="*", default=None, help="only these method folders (default: all)")
    p.add_argument("--per-object", action="store_true", help="also report AUCs per object")
    p.add_argument("--workers", type=int, default=-1, help="KD-tree query threads (default -1: all cores)")


def _refiner(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default=None, help="ONNX refiner (default models/refiner.onnx)")
    p.add_argument("--cases", type=int, default=8, help="cases per object")
    p.add_argument("--objects", type=int, default=12, help="held-out YCB objects (plus 3 unseen procedural)")
    p.add_argument("--iters", type=int, default=3, help="refiner iterations in the stage")
    p.add_argument("--lmo", default=None, help="path of the real LM-O frame (../shared/data/real/lmo_scene2_frame3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sensor", choices=("real", "easy"), default="real",
                   help="sensor model of the scenes: the realistic one (default) or the easy simulator's")


def _register(p: argparse.ArgumentParser) -> None:
    p.add_argument("--objects", type=int, default=8, help="held-out YCB meshes (plus 2 unseen procedural)")
    p.add_argument("--cases", type=int, default=2, help="anchors per object")
    p.add_argument("--pairs", type=int, default=2, help="relative-pose pairs per object")
    p.add_argument("--dexycb", default=None, help="../shared/data/real/dexycb_mustard")
    p.add_argument("--twins", type=int, default=24, help="anchors in the twins case (0 skips it)")
    p.add_argument("--only", default=None,
                   help="comma list of cases to run: synthetic (with ablations and relative), twins, real")
    p.add_argument("--ycbv-frame", default=None, help="../shared/data/real/ycbv_frame2 (object 9, textured mesh)")
    p.add_argument("--ycbv-mesh", default=None, help="textured mesh of object 9 in cm (default: "
                   "FRAME/../../meshes/ycb_textured/010_potted_meat_can/textured.obj)")
    p.add_argument("--lmo", default=None, help="../shared/data/real/lmo_scene2_frame3 (cad: per object)")
    p.add_argument("--with-refiner", action="store_true", help="put the ONNX refiner in the stage (off by default)")
    p.add_argument("--seed", type=int, default=0)


def _render(p: argparse.ArgumentParser) -> None:
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--mesh", default="ycb:006_mustard_bottle", help="ycb:NAME or a mesh path")
    p.add_argument("--backend", default="auto", choices=["auto", "embree", "raster"])


def _replay(p: argparse.ArgumentParser) -> None:
    p.add_argument("--frames", type=int, default=60, help="distinct synthetic 640x480 frames (default 60)")
    p.add_argument("--seconds", type=float, default=3.0, help="minimum timed replay per case (default 3)")
    p.add_argument("--big-gb", type=float, default=1.0, help="size of the bag for the memory case (0 skips it)")
    p.add_argument("--tmp", default=None, help="directory for the generated data (default: the system temp dir)")


def _track(p: argparse.ArgumentParser) -> None:
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--objects", type=int, default=None, help="first N of the YCB objects (default: all)")
    p.add_argument("--soak", action="store_true", help="also run 10,000 looped frames through the pipeline")
    p.add_argument("--soak-frames", type=int, default=10_000)
    p.add_argument("--no-refiner", action="store_true", help="track without the ONNX refiner")
    p.add_argument("--sim", default="", metavar="EXTRA",
                   help="spec items appended to every sequence's synthetic spec, e.g. shadow=0 or difficulty=easy")
    p.add_argument("--no-pace", action="store_true", help="feed frames as fast as the tracker takes them instead "
                   "of at the recording's camera rate (the recovery worker then sees fewer frames)")
    p.add_argument("--no-gt-init", action="store_true", help="skip the GT-initialised case")
    p.add_argument("--model-free", type=int, default=3, metavar="N",
                   help="model-free (depth + fusion) against cad: on N turntable sequences (0: skip)")
    p.add_argument("--objects-per-frame", type=_objects_per_frame, default=1, metavar="N",
                   help="N (2-4) objects crossing each other on one camera, together and each alone, instead of "
                   "the single-object cases (tracker/bench/_multi.py)")


def _objects_per_frame(text: str) -> int:
    n = int(text) if text.isdigit() else 0
    if not 1 <= n <= 4:
        raise argparse.ArgumentTypeError(f"objects per frame must be 1 to 4, not {text!r}")
    return n


def _zenoh(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=60.0, help="duration of each rate case (default 60)")
    p.add_argument("--block-seconds", type=float, default=10.0,
                   help="duration of each slow/frozen/gone subscriber case (default 10)")
    p.add_argument("--objects", type=int, default=5)
    p.add_argument("--port", type=int, default=None, help="loopback port (default: a free one)")


# name -> (flags, one-line help)
BENCHES = {
    "metrics": (_metrics, "reproduce published YCB-Video ADD / ADD-S AUCs (validates tracker.eval.metrics)"),
    "refiner": (_refiner, "refiner accuracy and latency on held-out meshes"),
    "register": (_register, "anchor registration from damaged meshes, relative pose, twins, real frames"),
    "render": (_render, "renderer speed: crops and a full frame"),
    "replay": (_replay, "replay read-and-decode throughput per recording format"),
    "track": (_track, "tracking accuracy and recovery on YCBInEOAT-like synthetic sequences"),
    "zenoh": (_zenoh, "Zenoh pose stream: loss, latency, slow and vanished subscribers"),
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="what", required=True)
    for name, (flags, help_) in BENCHES.items():
        sp = sub.add_parser(name, help=help_)
        sp.add_argument("--json", dest="json_path", default=None, help="write the result JSON here")
        flags(sp)


def run(args) -> int:
    return int(importlib.import_module(f"tracker.bench.{args.what}").run(args) or 0)
