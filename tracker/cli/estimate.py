"""`any6d estimate`: a registered model's pose in one query frame, and the relative pose anchor -> query."""
from __future__ import annotations

import argparse

from tracker.cli.options import add_mask_arguments
from tracker.cli.register import RECORDING, load_frame, pose_json, refiner, resolve_mask


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, help="a directory written by `any6d register`")
    p.add_argument("--query", required=True, help=RECORDING)
    add_mask_arguments(p, "for the recording's own mask of that frame")
    p.add_argument("--refiner", help="use this ONNX refiner (default: geometric and photometric alignment only)")
    p.add_argument("--overlay", help="write an overlay PNG (contour, axes, 3D box)")


def run(args) -> int:
    import json
    from tracker.model.object_model import ObjectModel
    from tracker.register.anchor import alignment_stage, estimate, relative_anchor_to_query
    from tracker.core.types import Observation
    model = ObjectModel.load(args.model)
    frame = load_frame(args.query)
    mask = resolve_mask(args, frame)
    obs = Observation.of(frame.rgb, frame.depth, frame.intrinsics.K, mask)
    T, conf = estimate(alignment_stage(model, refiner(args.refiner)), obs)
    out = {"object": model.name, "confidence": round(conf, 3), "T_cam_obj": pose_json(T)}
    if model.T_anchor is not None:
        out["T_anchor_to_query"] = pose_json(relative_anchor_to_query(model, T))
    if args.overlay:
        from tracker.sinks.overlay import write_overlay_png
        write_overlay_png(args.overlay, frame.rgb, model, T, frame.intrinsics.K, confidence=conf)
    print(json.dumps(out, indent=2))
    return 0
