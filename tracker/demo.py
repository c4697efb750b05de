"""The demo behind `make demo` / `any6d demo`: the whole pipeline on the embedded default, no camera, no downloads.

It generates a synthetic recording (first run only; cached), makes an "image-to-3D"-like shape from the
object's mesh (unknown scale, random frame, noisy vertices), registers it on the first frame, tracks the
rest, publishes over Zenoh on loopback, writes the pose log and overlay video to out/, and prints a
summary with ADD / ADD-S against the ground truth.
"""
from __future__ import annotations

import json
import logging
from dataclasses import replace
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def damaged_shape(mesh_path: Path, out: Path, seed: int = 0) -> Path:
    """The object mesh as an image-to-3D model would give it: arbitrary scale and frame, noisy surface."""
    import trimesh
    from tracker.core.geometry import random_rotation
    rng = np.random.default_rng(seed)
    m = trimesh.load(str(mesh_path), force="mesh", process=False)
    R = random_rotation(rng)
    v = np.asarray(m.vertices) @ R.T
    v = v * rng.uniform(3.0, 9.0) + rng.normal(size=3)
    v += rng.normal(scale=0.002 * np.ptp(v, axis=0).max(), size=v.shape)
    m.vertices = v
    out.parent.mkdir(parents=True, exist_ok=True)
    m.export(str(out))
    return out


def demo(config: str | Path, out: str | Path = "out", spec: str = "demo", zenoh: bool = True) -> int:
    """Run the demo with the pipeline `config`; outputs go under `out`. 0 when poses came out."""
    from tracker.pipeline import Pipeline, load_config, summary
    from tracker.sim.synthetic import resolve
    out = Path(out)
    cfg = load_config(config)   # first: a bad config must leave nothing written under out
    rec = resolve(spec)
    meta = json.loads((rec / "meta.json").read_text())
    obj = next(iter(meta["objects"]))
    shape = damaged_shape(rec / "object.glb", out / "demo_shape_image_to_3d.glb")
    sinks = replace(cfg.sinks, pose_log=str(out / "poses.jsonl"), video=str(out / "overlay.mp4"),
                    zenoh=cfg.sinks.zenoh and zenoh)
    cfg = replace(cfg, source=f"replay:{rec}", shape=f"mesh:{shape}", mask="recording", object=obj,
                  save_model=str(out / "model"), sinks=sinks)
    print(f"demo: recording {rec} ({meta['frame_count']} frames), shape {shape}, outputs in {out}/")
    st = Pipeline(cfg).run()
    s = summary(st)
    (out / "summary.json").write_text(json.dumps(s, indent=2))
    print(json.dumps(s, indent=2))
    return 0 if st.frames > 0 else 1
