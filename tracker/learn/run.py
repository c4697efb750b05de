"""Train the refiner (`any6d train refiner --config ...`): shards -> training -> ONNX -> model card."""
from __future__ import annotations

import json
import logging
import os
import platform
import time
from dataclasses import asdict
from pathlib import Path

from tracker.core.config import ConfigError, from_mapping, read_yaml

log = logging.getLogger(__name__)


def _fail(message: str) -> int:
    """A user's mistake: one line on stderr, exit status 2."""
    import sys
    print(message, file=sys.stderr)
    return 2


def train_refiner(config: str | Path, *, samples: int | None = None, minutes: float | None = None,
                  out: str | None = None, resume: bool = False, init: str | None = None) -> int:
    """Build the shards, train, export the ONNX model and write its card, as the YAML `config` says;
    the keyword arguments override single keys (data.samples, train.max_minutes, out.model, init)."""
    try:
        import torch  # noqa: F401
    except ImportError:
        raise SystemExit(_fail("training needs the train extra: pip install 'any6d[train]' (torch, onnx)"))
    from tracker.learn.card import write_card
    from tracker.learn.pairs import PairsConfig, build_shards
    from tracker.learn.train import (NetConfig, RefinerNet, ShardData, ShardStream, TrainConfig, export_onnx, macs,
                                     train)

    cfg = read_yaml(config)
    unknown = sorted(set(cfg) - {"data", "synth", "net", "train", "init", "out"})
    if unknown:
        raise ConfigError(f"{config}: unknown key '{unknown[0]}' (known: data, synth, net, train, init, out)")
    data_cfg = cfg.get("data", {})
    synth = from_mapping(PairsConfig, cfg.get("synth"), str(config), "synth.")
    net_cfg = from_mapping(NetConfig, cfg.get("net"), str(config), "net.")
    tr = dict(cfg.get("train", {}))
    if minutes is not None:
        tr["max_minutes"] = minutes
    tcfg = from_mapping(TrainConfig, tr, str(config), "train.")
    samples = samples or int(data_cfg.get("samples", 48000))
    out = Path(out or cfg.get("out", {}).get("model", "models/refiner.onnx"))
    if net_cfg.S != synth.S:
        raise SystemExit(_fail("train config: net.S and synth.S differ"))
    init = init or cfg.get("init")
    ckpt = Path(cfg.get("out", {}).get("checkpoint", ".cache/refiner_train.ckpt.pt"))
    if init and not Path(init).is_file():
        raise SystemExit(_fail(f"train: no model to start from at {init}"))
    if resume and not ckpt.is_file():
        raise SystemExit(_fail(f"train: --resume, but there is no checkpoint at {ckpt}"))
    t0 = time.time()
    paths = build_shards(data_cfg.get("dir", ".cache/refiner_data"), samples, int(data_cfg.get("shard_size", 1000)),
                         int(data_cfg.get("seed", 0)), synth, int(data_cfg.get("workers", 0)) or None)
    synth_min = (time.time() - t0) / 60
    data = ShardStream(paths, tcfg.resident_shards) if tcfg.resident_shards else ShardData(paths)
    net = RefinerNet(net_cfg)
    if init and not resume:  # a resumed run has the weights in its checkpoint
        init = Path(init)
        if init.suffix == ".onnx":
            from tracker.learn.train import load_onnx_weights
            load_onnx_weights(net, init)
        else:
            import torch as _t
            net.load_state_dict(_t.load(init, map_location="cpu", weights_only=False)["net"])
        log.info("starting from %s", init)
    out.parent.mkdir(parents=True, exist_ok=True)
    curve_path = out.with_suffix(".curve.json")
    import torch

    from tracker.learn.train import pick_device
    device = pick_device(tcfg.device)
    gpu = torch.cuda.get_device_name(device) if device.type == "cuda" else None

    def describe(curve, minutes, steps):
        return {"net": asdict(net_cfg), "synth": asdict(synth), "train": asdict(tcfg), "samples": len(data),
                "init": str(init) if init else None, "config": str(config),
                "time_bound": minutes is not None,
                "synth_minutes": synth_min, "train_minutes": minutes, "steps": steps, "curve": curve,
                "gmac": macs(net) / 1e9, "params": int(sum(p.numel() for p in net.parameters())),
                "machine": {"cpus": os.cpu_count(), "arch": platform.machine(), "torch": torch.__version__,
                            "device": device.type, "gpu": gpu}}

    def checkpoint(net_, curve):  # every epoch is a usable model, so an interrupted run still ships one
        export_onnx(net_, out)
        write_card(out.with_name("MODEL_CARD.md"), describe(curve, curve[-1]["minutes"], curve[-1]["step"]))

    try:
        result = train(net, data, tcfg, curve_path, on_epoch=checkpoint, checkpoint=ckpt, resume=resume)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(_fail(f"train: {e}")) from None
    export_onnx(net, out)
    info = describe(result["curve"], result["minutes"], result["steps"])
    out.with_suffix(".train.json").write_text(json.dumps(info, indent=1))
    write_card(out.with_name("MODEL_CARD.md"), info)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB) and its card")
    return 0
