"""`any6d register`: one anchor frame + mask + shape source -> a saved, reloadable ObjectModel."""
from __future__ import annotations

import argparse

from tracker.cli.options import add_mask_arguments

RECORDING = "RECORDING[:index] (native, BOP scene or frame, YCBInEOAT)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--anchor", required=True, help=RECORDING)
    add_mask_arguments(p, "for the recording's own mask of that frame")
    p.add_argument("--label", type=int, help="with --mask: the object's id in a multi-label PNG (0 = background)")
    p.add_argument("--shape", required=True, help="mesh:PATH | cad:PATH[@m|cm|mm] | depth")
    p.add_argument("--units", choices=("m", "cm", "mm", "auto"), help="units of a cad: mesh (default: auto, "
                   "from its size; a size that disagrees with the observed object is an error naming the unit)")
    p.add_argument("--out", required=True, help="model directory to write")
    p.add_argument("--name", help="object name (default: from the shape)")
    p.add_argument("--refiner", help="use this ONNX refiner in the fine alignment (default: geometric and "
                   "photometric alignment only, see models/MODEL_CARD.md)")
    p.add_argument("--min-confidence", type=float, default=None,
                   help="refuse (exit 2, nothing written) below this confidence (default: the registration's floor)")
    p.add_argument("--overlay", help="also write an overlay PNG of the anchor pose")


def load_frame(spec: str):
    """A frame from RECORDING[:index]."""
    from devices import SourceError
    from tracker.sim.synthetic import open_source
    path, _, idx = spec.rpartition(":") if spec.rsplit(":", 1)[-1].isdigit() else (spec, "", "0")
    index = int(idx or 0)
    with open_source(f"replay:{path}:{index}:{index + 1}") as src:
        for frame in src:
            return frame
    raise SourceError(f"{spec}: no frame {index}")


def resolve_mask(args, frame):
    """The anchor mask the --mask/--bbox/--click flags ask for, on `frame`."""
    from tracker.register.masks import MaskError, load_label_mask, load_mask, mask_from_bbox, mask_from_click
    if args.bbox:
        return mask_from_bbox(frame.depth, frame.intrinsics.K, args.bbox)
    if args.click:
        return mask_from_click(frame.depth, frame.intrinsics.K, args.click)
    if args.mask and args.mask != "recording":
        if getattr(args, "label", None) is not None:
            return load_label_mask(args.mask, frame.depth.shape, args.label)
        return load_mask(args.mask, frame.depth.shape)
    own = frame.extras.get("masks") or {}  # a multi-object recording: each object's own mask
    if args.name in own:
        return own[args.name]
    if frame.mask is None:
        raise MaskError("no mask: give --mask PNG, --bbox or --click (the recording has no mask for this frame)")
    return frame.mask


def refiner(path: str | None):
    if not path:
        return None
    from tracker.stage.refiner import Refiner
    return Refiner(path)


def pose_json(T) -> dict:
    import numpy as np
    from tracker.core.geometry import mat_to_quat_xyzw
    return {"T": np.round(T, 6).tolist(), "position_m": np.round(T[:3, 3], 6).tolist(),
            "orientation_xyzw": np.round(mat_to_quat_xyzw(T[:3, :3]), 6).tolist()}


def run(args) -> int:
    import json
    from dataclasses import replace
    import numpy as np
    from tracker.model.shape import parse_shape
    from tracker.register.anchor import RegisterConfig, register
    from tracker.core.types import Observation
    frame = load_frame(args.anchor)
    mask = resolve_mask(args, frame)
    ref = refiner(args.refiner)
    cfg = RegisterConfig(use_refiner=ref is not None)
    if args.min_confidence is not None:
        cfg = replace(cfg, min_confidence=args.min_confidence)
    obs = Observation.of(frame.rgb, frame.depth, frame.intrinsics.K, mask)
    reg = register(obs, parse_shape(args.shape, args.units), ref, cfg, name=args.name, stamp_ns=frame.stamp_ns)
    reg.model.save(args.out)
    if args.overlay:
        from tracker.sinks.overlay import write_overlay_png
        write_overlay_png(args.overlay, frame.rgb, reg.model, reg.T_cam_obj, frame.intrinsics.K, confidence=reg.confidence)
    print(json.dumps({"model": args.out, "name": reg.model.name, "extents_m": np.round(reg.model.extents, 5).tolist(),
                      "confidence": round(reg.confidence, 3), "T_cam_obj_anchor": pose_json(reg.T_cam_obj),
                      "ambiguous": reg.ambiguous,
                      "twin_poses": None if reg.twin_poses is None else [pose_json(T) for T in reg.twin_poses],
                      "seconds": {k: round(v, 3) for k, v in reg.timings_s.items()}}, indent=2))
    return 0
