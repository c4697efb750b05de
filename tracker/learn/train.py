"""The refiner network, its training loop on cached shards, and ONNX export.

Early fusion: rendered and observed crops (6 channels each), their difference and a few channels
derived from them in the graph are stacked and encoded by a small residual CNN; a flattened 4x4
feature map keeps the spatial layout the translation needs. The heads start at zero (no update), work
in typical-update units and are softly bounded with tanh: rotation in radians, translation in radii.
"""
from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

log = logging.getLogger(__name__)

INPUTS = ("rendered", "observed")
OUTPUTS = ("rotation", "translation")


@dataclass(frozen=True)
class NetConfig:
    S: int = 64
    C: int = 6
    width: int = 32
    rot_max: float = 0.7     # rad
    trans_max: float = 0.7   # radii
    diff: bool = True        # also feed observed - rendered, so misalignment is visible to the first layer
    geo: bool = True         # derived channels: masks, masked XYZ residual, pixel coordinates
    rot_unit: float = 0.1    # rad: typical update size; heads and loss work in these units
    trans_unit: float = 0.05  # radii


def in_channels(cfg: NetConfig) -> int:
    """Channels the encoder sees: both crops, their difference, and 8 derived ones (see _geo)."""
    return (3 if cfg.diff else 2) * cfg.C + (8 if cfg.geo else 0)


class _Res(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.c1 = nn.Conv2d(c, c, 3, padding=1, bias=False)
        self.b1 = nn.BatchNorm2d(c)
        self.c2 = nn.Conv2d(c, c, 3, padding=1, bias=False)
        self.b2 = nn.BatchNorm2d(c)

    def forward(self, x):
        y = F.relu(self.b1(self.c1(x)))
        return F.relu(x + self.b2(self.c2(y)))


def _down(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU())


class RefinerNet(nn.Module):
    def __init__(self, cfg: NetConfig = NetConfig()):
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        chans = [w, 2 * w, 4 * w, 8 * w]
        cin = in_channels(cfg)
        layers: list[nn.Module] = [_down(cin, chans[0]), _Res(chans[0])]
        for a, b in zip(chans, chans[1:]):
            layers += [_down(a, b), _Res(b)]
        self.encoder = nn.Sequential(*layers)
        side = cfg.S // 16
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(chans[-1] * side * side, 256), nn.ReLU())
        self.rot = nn.Linear(256, 3)
        self.trans = nn.Linear(256, 3)
        for head in (self.rot, self.trans):  # start from "no update": large initial outputs kill the ReLUs
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)

    def forward(self, rendered, observed):
        x = [rendered, observed, observed - rendered] if self.cfg.diff else [rendered, observed]
        if self.cfg.geo:
            x += self._geo(rendered, observed)
        x = torch.cat(x, dim=1)
        h = self.fc(self.encoder(x))
        c = self.cfg
        rot, trans = self.rot(h) * c.rot_unit, self.trans(h) * c.trans_unit
        # softly bounded: unchanged for small updates, never beyond the max
        return torch.tanh(rot / c.rot_max) * c.rot_max, torch.tanh(trans / c.trans_max) * c.trans_max

    def _geo(self, rendered, observed):
        # where both crops have a point, their XYZ difference is the residual a point-to-plane step
        # linearises; pixel coordinates let the convolutions tell where in the crop a residual sits
        xr, xo = rendered[:, 3:6], observed[:, 3:6]
        mr = (xr.abs().sum(1, keepdim=True) > 0).to(xr.dtype)
        mo = (xo.abs().sum(1, keepdim=True) > 0).to(xo.dtype)
        both = mr * mo
        S = rendered.shape[-1]
        g = (torch.arange(S, dtype=xr.dtype, device=xr.device) + 0.5) / S * 2 - 1
        u = g.view(1, 1, 1, S).expand(rendered.shape[0], 1, S, S)
        v = g.view(1, 1, S, 1).expand(rendered.shape[0], 1, S, S)
        return [mr, mo, both, (xo - xr) * both, u, v]


def macs(net: RefinerNet) -> int:
    """Multiply-accumulates of one forward pass at batch 1 (convolutions and linear layers)."""
    total = 0
    hooks = []

    def conv_hook(m, i, o):
        nonlocal total
        total += o.numel() * (m.in_channels // m.groups) * m.kernel_size[0] * m.kernel_size[1]

    def lin_hook(m, i, o):
        nonlocal total
        total += m.in_features * m.out_features

    for m in net.modules():
        if isinstance(m, nn.Conv2d):
            hooks.append(m.register_forward_hook(conv_hook))
        elif isinstance(m, nn.Linear):
            hooks.append(m.register_forward_hook(lin_hook))
    S, C = net.cfg.S, net.cfg.C
    was = net.training
    net.eval()
    with torch.no_grad():
        net(torch.zeros(1, C, S, S), torch.zeros(1, C, S, S))
    net.train(was)
    for h in hooks:
        h.remove()
    return total


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 8
    batch: int = 128
    lr: float = 2e-3
    weight_decay: float = 1e-4
    max_minutes: float = 60.0
    threads: int = 0
    device: str = "auto"       # auto: CUDA when torch sees a GPU, else the CPU
    rot_weight: float = 1.0
    trans_weight: float = 1.0
    val_fraction: float = 0.03
    seed: int = 0
    loss_beta: float = 1.0    # smooth-L1 quadratic zone, in units of NetConfig.rot_unit / trans_unit
    freeze_bn: bool = False   # keep batch-norm statistics fixed (fine-tuning a model imported from ONNX)
    resident_shards: int = 0  # > 0: stream the shards, this many in memory per epoch (ShardStream); 0: all


class ShardData:
    """All shards loaded into memory as float16; batches are cast to float32 on the fly."""

    def __init__(self, paths: list[Path]):
        if not paths:
            raise ValueError("no training shards")
        sizes = []
        for p in paths:  # the pair count only: reading "rot" does not load the image arrays
            with np.load(p) as z:
                sizes.append(len(z["rot"]))
        with np.load(paths[0]) as z:
            shape = z["rendered"].shape[1:]
        n = sum(sizes)
        # filled shard by shard: concatenating would hold every pair twice at peak
        self.rendered = np.empty((n,) + shape, np.float16)
        self.observed = np.empty((n,) + shape, np.float16)
        self.rot = np.empty((n, 3), np.float32)
        self.trans = np.empty((n, 3), np.float32)
        k = 0
        for p, m in zip(paths, sizes):
            with np.load(p) as z:
                for name in ("rendered", "observed", "rot", "trans"):
                    getattr(self, name)[k:k + m] = z[name]
            k += m

    def __len__(self) -> int:
        return len(self.rot)

    def batch(self, idx: np.ndarray):
        f = lambda a: torch.from_numpy(a[np.sort(idx)].astype(np.float32))
        return f(self.rendered), f(self.observed), f(self.rot), f(self.trans)


class ShardStream:
    """More distinct pairs than fit in memory: the first shard is held out for validation, and each epoch
    trains on the next window of `resident` shards (epoch e: window e, wrapping round), so that every
    epoch sees pairs the last one did not. The window depends on the epoch alone, so a resumed run reads
    what the uninterrupted one would have."""

    def __init__(self, paths: list[Path], resident: int):
        if len(paths) < 2:
            raise ValueError("a shard stream needs at least two shards (one is held out for validation)")
        self.paths, self.resident = list(paths), max(1, min(resident, len(paths) - 1))
        self.val = ShardData(self.paths[:1])
        self.train_paths = self.paths[1:]
        with np.load(self.train_paths[0]) as z:
            self.shard_size = len(z["rot"])
        self.window_size = self.shard_size * self.resident
        self._cached: tuple[int, ShardData] | None = None

    def __len__(self) -> int:
        return self.shard_size * len(self.paths)

    def window(self, epoch: int) -> ShardData:
        k = len(self.train_paths)
        w = epoch % max(1, -(-k // self.resident))
        if self._cached is None or self._cached[0] != w:
            self._cached = None  # free the last window before reading the next
            sel = [self.train_paths[(w * self.resident + j) % k] for j in range(self.resident)]
            self._cached = (w, ShardData(sel))
        return self._cached[1]


def loss_fn(pred_r, pred_t, rot, trans, cfg: TrainConfig, net_cfg: NetConfig = NetConfig()):
    # in unit-scaled coordinates, so rotation and translation weigh alike whatever their magnitudes
    lr = F.smooth_l1_loss(pred_r / net_cfg.rot_unit, rot / net_cfg.rot_unit, beta=cfg.loss_beta)
    lt = F.smooth_l1_loss(pred_t / net_cfg.trans_unit, trans / net_cfg.trans_unit, beta=cfg.loss_beta)
    return cfg.rot_weight * lr + cfg.trans_weight * lt, lr, lt


def train(net: RefinerNet, data: ShardData, cfg: TrainConfig, log_path: Path | None = None,
          on_epoch=None, checkpoint: Path | None = None, resume: bool = False) -> dict:
    """Train in place; returns the learning curve and timing. Stops at epochs or max_minutes.

    on_epoch(net, curve) runs after every epoch (the CLI exports the ONNX model there). With `checkpoint`,
    the torch state (weights, optimiser, data order, step, curve, time spent) is saved after every epoch;
    resume=True continues from it, as the uninterrupted run would have (bit-exact on the CPU)."""
    torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    dev = pick_device(cfg.device)
    net.to(dev)
    rng = np.random.default_rng(cfg.seed)
    n = len(data)
    streamed = isinstance(data, ShardStream)
    if streamed:  # validation: the stream's own held-out shard; training: a new window of shards each epoch
        val_data, val_idx = data.val, np.arange(len(data.val))
        tr_idx = np.arange(data.window_size)
    else:
        perm = rng.permutation(n)
        n_val = max(1, int(n * cfg.val_fraction)) if n > 20 else 1
        val_idx, tr_idx = perm[:n_val], perm[n_val:]
        val_data = data
    steps_per_epoch = max(1, len(tr_idx) // cfg.batch)
    total_steps = steps_per_epoch * cfg.epochs
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    curve, t0, step, first = [], time.time(), 0, 0
    if resume:
        if checkpoint is None or not Path(checkpoint).is_file():
            raise FileNotFoundError(f"no training checkpoint to resume from at {checkpoint}")
        state = torch.load(checkpoint, map_location=dev, weights_only=False)
        if state["samples"] != n or state["train"] != _cfg_dict(cfg, resume_safe=True):
            raise ValueError(f"checkpoint {checkpoint} was made with other data or settings; start afresh")
        net.load_state_dict(state["net"])
        opt.load_state_dict(state["opt"])
        rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        curve, step, first = state["curve"], state["step"], state["epoch"]
        t0 -= state["minutes"] * 60
        log.info("resumed from %s after epoch %d (step %d, %.1f min)", checkpoint, first, step, state["minutes"])
    stop = first >= cfg.epochs or (time.time() - t0) / 60 > cfg.max_minutes
    for epoch in range(first, cfg.epochs):
        if stop:
            break
        net.train()
        if cfg.freeze_bn:
            for m in net.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.eval()
        epoch_data = data.window(epoch) if streamed else data
        order = rng.permutation(np.arange(len(epoch_data)) if streamed else tr_idx)
        run_l, run_n = 0.0, 0
        for b in range(steps_per_epoch):
            idx = order[b * cfg.batch:(b + 1) * cfg.batch]
            if len(idx) == 0:
                break
            r, o, rot, tr = (x.to(dev, non_blocking=True) for x in epoch_data.batch(idx))
            # progress is whichever budget runs out first, so a time-limited run still anneals fully
            # (the clock only counts once it leads by 1%, so that a run bounded by epochs is reproducible)
            sp, tp = step / max(total_steps, 1), (time.time() - t0) / 60 / cfg.max_minutes
            progress = tp if tp > sp + 0.01 else sp
            for g in opt.param_groups:
                g["lr"] = _lr(cfg.lr, progress)
            pr, pt = net(r, o)
            loss, _, _ = loss_fn(pr, pt, rot, tr, cfg, net.cfg)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            run_l += float(loss.detach()) * len(rot)
            run_n += len(rot)
            if (time.time() - t0) / 60 > cfg.max_minutes:
                stop = True
                break
        val = evaluate(net, val_data, val_idx)
        row = {"epoch": epoch + 1, "step": step, "minutes": (time.time() - t0) / 60,
               "train_loss": run_l / max(run_n, 1), **val}
        curve.append(row)
        log.info("epoch %d step %d: train %.4f val rot %.2f deg trans %.3f r (%.1f min)", epoch + 1, step,
                 row["train_loss"], val["val_rot_deg_median"], val["val_trans_r_median"], row["minutes"])
        if log_path:
            log_path.write_text(json.dumps(curve, indent=1))
        if checkpoint is not None:
            save_checkpoint(checkpoint, net, opt, rng, epoch + 1, step, curve, row["minutes"], n, cfg)
        if on_epoch is not None:
            on_epoch(net, curve)
            net.train()
    return {"curve": curve, "steps": step, "minutes": (time.time() - t0) / 60, "samples": n, "device": str(dev),
            "train_samples": int(data.shard_size * len(data.train_paths) if streamed else len(tr_idx))}


def _cfg_dict(cfg: TrainConfig, resume_safe: bool = False) -> dict:
    from dataclasses import asdict
    d = asdict(cfg)
    if resume_safe:  # a resumed run may get more time, threads or another device
        for k in ("max_minutes", "threads", "device"):
            d.pop(k)
    return d


def save_checkpoint(path: Path, net, opt, rng, epoch: int, step: int, curve: list, minutes: float, samples: int,
                    cfg: TrainConfig) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "rng": rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(), "epoch": epoch, "step": step, "curve": curve, "minutes": minutes,
                "samples": samples, "train": _cfg_dict(cfg, resume_safe=True), "net_cfg": net.cfg.__dict__}, tmp)
    os.replace(tmp, path)  # an interrupted save never leaves a broken checkpoint behind


def load_onnx_weights(net: RefinerNet, path: Path) -> RefinerNet:
    """Start from an exported model: its convolutions (batch norm folded into them at export) and linear
    layers, in graph order. Each batch norm becomes the identity plus the folded bias, so the torch net
    computes what the ONNX graph does in eval mode; fine-tune it with freeze_bn."""
    import onnx
    from onnx import numpy_helper
    m = onnx.load(str(path))
    init = {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}
    for nd in m.graph.node:  # tensors the exporter emitted as Constant nodes, or deduplicated through Identity
        if nd.op_type == "Constant":
            val = next((a.t for a in nd.attribute if a.name == "value"), None)
            if val is not None:
                init[nd.output[0]] = numpy_helper.to_array(val)
        elif nd.op_type == "Identity" and nd.input[0] in init:
            init[nd.output[0]] = init[nd.input[0]]
    convs = [nd for nd in m.graph.node if nd.op_type == "Conv"]
    gemms = [nd for nd in m.graph.node if nd.op_type in ("Gemm", "MatMul")]
    tconv = [mod for mod in net.modules() if isinstance(mod, nn.Conv2d)]
    bns = [mod for mod in net.modules() if isinstance(mod, nn.BatchNorm2d)]
    lins = [mod for mod in net.modules() if isinstance(mod, nn.Linear)]
    if len(convs) != len(tconv) or len(bns) != len(tconv) or len(gemms) != len(lins):
        raise ValueError(f"{path}: graph does not match this network ({len(convs)} convolutions, {len(gemms)} "
                         f"linear layers; the net has {len(tconv)}, {len(lins)})")
    with torch.no_grad():
        for nd, conv, bn in zip(convs, tconv, bns):
            w = init[nd.input[1]]
            if tuple(w.shape) != tuple(conv.weight.shape):
                raise ValueError(f"{path}: convolution {nd.name} has shape {w.shape}, net {tuple(conv.weight.shape)}")
            conv.weight.copy_(torch.from_numpy(np.array(w)))
            b = init[nd.input[2]] if len(nd.input) > 2 else np.zeros(w.shape[0], np.float32)
            bn.weight.fill_(1.0)
            bn.bias.copy_(torch.from_numpy(np.array(b)))
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0 - bn.eps)
        for nd, lin in zip(gemms, lins):
            w = init[nd.input[1]]
            trans_b = next((a.i for a in nd.attribute if a.name == "transB"), 0) if nd.op_type == "Gemm" else 0
            w = w if trans_b else w.T
            if tuple(w.shape) != tuple(lin.weight.shape):
                raise ValueError(f"{path}: linear layer {nd.name} has shape {w.shape}, net {tuple(lin.weight.shape)}")
            lin.weight.copy_(torch.from_numpy(np.array(w)))
            lin.bias.copy_(torch.from_numpy(np.array(init[nd.input[2]])))
    return net


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _lr(peak: float, progress: float, warmup: float = 0.03) -> float:
    if progress < warmup:
        return peak * (0.1 + 0.9 * progress / warmup)
    return peak * 0.5 * (1 + math.cos(math.pi * min(1.0, (progress - warmup) / (1 - warmup)))) + 1e-6


def evaluate(net: RefinerNet, data: ShardData, idx: np.ndarray) -> dict:
    """Median residual after one network step on held-back pairs, versus the initial error."""
    net.eval()
    errs_r, errs_t, init_r = [], [], []
    dev = next(net.parameters()).device
    with torch.no_grad():
        for b in range(0, len(idx), 256):
            r, o, rot, tr = (x.to(dev) for x in data.batch(idx[b:b + 256]))
            pr, pt = net(r, o)
            errs_r.append(torch.linalg.norm(pr - rot, dim=1).cpu().numpy())
            errs_t.append(torch.linalg.norm(pt - tr, dim=1).cpu().numpy())
            init_r.append(torch.linalg.norm(rot, dim=1).cpu().numpy())
    net.train()
    er, et = np.concatenate(errs_r), np.concatenate(errs_t)
    return {"val_rot_deg_median": float(np.degrees(np.median(er))), "val_trans_r_median": float(np.median(et)),
            "val_init_rot_deg_median": float(np.degrees(np.median(np.concatenate(init_r))))}


def export_onnx(net: RefinerNet, path: Path, opset: int = 18) -> Path:
    """Single-file ONNX with a dynamic batch dimension."""
    import copy
    net = copy.deepcopy(net).cpu().eval()  # a trained-on-GPU net exports the same CPU graph
    S, C = net.cfg.S, net.cfg.C
    dummy = (torch.zeros(1, C, S, S), torch.zeros(1, C, S, S))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.onnx")
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(net, dummy, str(tmp), dynamo=False, opset_version=opset, input_names=list(INPUTS),
                          output_names=list(OUTPUTS), dynamic_axes={k: {0: "N"} for k in INPUTS + OUTPUTS},
                          do_constant_folding=True)
    import onnx
    m = onnx.load(str(tmp))
    onnx.checker.check_model(m)
    onnx.save_model(m, str(path), save_as_external_data=False)
    tmp.unlink(missing_ok=True)
    return path
