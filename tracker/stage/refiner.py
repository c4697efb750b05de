"""The ONNX pose refiner at run time: render, crop, infer, update, for K iterations, batched over poses.

The model's contract (input/output names and shapes, crop scale, normalisation, update bounds) is read
from the machine-readable block of models/MODEL_CARD.md and checked against the ONNX graph at load.
Updates: R <- exp(rot) R and t <- t + trans * radius, both in the camera frame.
"""
from __future__ import annotations

import json
import os
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tracker.core.config import data_path
from tracker.stage.crop import crop_observed, crop_windows, make_input
from tracker.core.geometry import rotvec_to_mat
from tracker.stage.render import Renderer, default_renderer

MODELS_DIR = Path(os.environ.get("ANY6D_MODELS", data_path("models")))
DEFAULT_MODEL = MODELS_DIR / "refiner.onnx"


class RefinerError(RuntimeError):
    """The refiner model is missing, corrupt, or does not match its model card."""


@dataclass(frozen=True)
class Contract:
    S: int
    C: int
    inputs: tuple[str, str]
    outputs: tuple[str, str]
    crop_scale: float
    xyz_clip: float

    @classmethod
    def from_dict(cls, d: dict) -> "Contract":
        try:
            return cls(int(d["S"]), int(d["C"]), tuple(d["inputs"]), tuple(d["outputs"]), float(d["crop_scale"]),
                       float(d["xyz_clip"]))
        except (KeyError, TypeError, ValueError) as e:
            raise RefinerError(f"model contract is incomplete or malformed ({e})") from None

    def to_dict(self) -> dict:
        return {"S": self.S, "C": self.C, "inputs": list(self.inputs), "outputs": list(self.outputs),
                "crop_scale": self.crop_scale, "xyz_clip": self.xyz_clip}


_BLOCK = re.compile(r"```json\s+contract\s*\n(.*?)```", re.S)


def read_card_contract(card: Path) -> Contract:
    if not card.is_file():
        raise RefinerError(f"{card}: model card not found; it must sit beside the ONNX model")
    m = _BLOCK.search(card.read_text())
    if not m:
        raise RefinerError(f"{card}: no ```json contract``` block")
    try:
        return Contract.from_dict(json.loads(m.group(1)))
    except json.JSONDecodeError as e:
        raise RefinerError(f"{card}: contract block is not valid JSON ({e})") from None


def load_session(path: Path, threads: int | None):
    import onnxruntime as ort
    from tracker.stage import threads as th
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads or th.ORT_THREADS
    opts.inter_op_num_threads = 1
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if th.ORT_SPINNING else "0")
    opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as e:
        raise RefinerError(f"{path}: cannot load the ONNX model ({type(e).__name__}: {e})") from None


def check_session(sess, contract: Contract, where: str) -> None:
    ins = {i.name: i.shape for i in sess.get_inputs()}
    outs = {o.name: o.shape for o in sess.get_outputs()}
    if set(ins) != set(contract.inputs):
        raise RefinerError(f"{where}: model inputs {sorted(ins)} do not match the card's {list(contract.inputs)}")
    if set(outs) != set(contract.outputs):
        raise RefinerError(f"{where}: model outputs {sorted(outs)} do not match the card's {list(contract.outputs)}")
    for name, shape in ins.items():
        if len(shape) != 4 or list(shape[1:]) != [contract.C, contract.S, contract.S]:
            raise RefinerError(f"{where}: input {name} has shape {shape}, the card says N x {contract.C} x "
                               f"{contract.S} x {contract.S}")
    for name, shape in outs.items():
        if len(shape) != 2 or shape[1] != 3:
            raise RefinerError(f"{where}: output {name} has shape {shape}, expected N x 3")


class Refiner:
    """Loads the ONNX refiner, checks it against its card, and refines batches of poses."""

    def __init__(self, model_path: str | Path | None = None, threads: int | None = None,
                 renderer: Renderer | None = None, card_path: str | Path | None = None):
        path = Path(model_path) if model_path else DEFAULT_MODEL
        if not path.is_file():
            raise RefinerError(f"{path}: refiner model not found (train one with `any6d train refiner`)")
        card = Path(card_path) if card_path else path.with_name("MODEL_CARD.md")
        self.contract = read_card_contract(card)
        self.session = load_session(path, threads)
        check_session(self.session, self.contract, str(path))
        self.path = path
        self.renderer = renderer or default_renderer()
        self.S = self.contract.S
        self._local = threading.local()   # the frame loop and the recovery worker time themselves apart

    @property
    def timings(self) -> dict[str, float]:
        t = getattr(self._local, "timings", None)
        if t is None:
            t = self._local.timings = {"render": 0.0, "crop": 0.0, "infer": 0.0}
        return t

    def warm_up(self, batches=(1, 3)) -> None:
        """Run the session once per batch size so the first real frames do not pay for its allocations."""
        if getattr(self, "_warm", False):
            return
        for n in batches:
            x = np.zeros((n, self.contract.C, self.S, self.S), np.float32)
            self.infer(x, x)
        self._warm = True

    def infer(self, rendered: np.ndarray, observed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r_name, o_name = self.contract.inputs
        rot, trans = self.session.run(list(self.contract.outputs), {r_name: rendered, o_name: observed})
        return rot.astype(np.float64), trans.astype(np.float64)

    def build_inputs(self, model, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, T: np.ndarray):
        """(rendered, observed) N,C,S,S for poses T, plus the render output (for scoring)."""
        S, diam = self.S, 2.0 * box_radius(model)
        t0 = time.perf_counter()
        win = crop_windows(T, K, diam, self.contract.crop_scale)
        ren = self.renderer.render(model.mesh, T, K, window=win, size=(S, S),
                                   image_size=(rgb.shape[1], rgb.shape[0]))
        t1 = time.perf_counter()
        o_rgb, o_xyz, o_valid, _ = crop_observed(rgb, depth, K, win, S)
        t_h = T[:, :3, 3]
        rendered = make_input(ren.rgb, ren.xyz, ren.mask, t_h, diam / 2)
        observed = make_input(o_rgb, o_xyz, o_valid, t_h, diam / 2)
        t2 = time.perf_counter()
        self.timings["render"] += t1 - t0
        self.timings["crop"] += t2 - t1
        return rendered, observed, ren

    def refine(self, model, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, T_init: np.ndarray,
               iterations: int = 3) -> np.ndarray:
        """Refine poses N x 4 x 4 (or one 4 x 4) against one RGB-D frame; returns the same shape."""
        T = np.array(T_init, dtype=np.float64, copy=True)
        single = T.ndim == 2
        if single:
            T = T[None]
        for _ in range(iterations):
            rendered, observed, _ = self.build_inputs(model, rgb, depth, K, T)
            t0 = time.perf_counter()
            rot, trans = self.infer(rendered, observed)
            self.timings["infer"] += time.perf_counter() - t0
            T = apply_update(T, rot, trans, box_radius(model))
        return T[0] if single else T


def box_radius(model) -> float:
    """The refiner's length unit: half the diagonal of the mesh's axis-aligned box (as in training)."""
    return 0.5 * float(np.linalg.norm(model.extents))


def apply_update(T: np.ndarray, rot: np.ndarray, trans: np.ndarray, box_r: float) -> np.ndarray:
    """T moved by the refiner's output: rotation vectors, and translations in units of box_r (box_radius)."""
    out = T.copy()
    for i in range(len(T)):
        out[i, :3, :3] = rotvec_to_mat(rot[i]) @ T[i, :3, :3]
        out[i, :3, 3] = T[i, :3, 3] + trans[i] * box_r
    return out


def target_update(T_hyp: np.ndarray, T_gt: np.ndarray, box_r: float) -> tuple[np.ndarray, np.ndarray]:
    """The update that takes T_hyp to T_gt: (rotvec of R_gt R_hyp^T, (t_gt - t_hyp) / box_r)."""
    from scipy.spatial.transform import Rotation
    dR = T_gt[..., :3, :3] @ np.swapaxes(T_hyp[..., :3, :3], -1, -2)
    return Rotation.from_matrix(dR.reshape(-1, 3, 3)).as_rotvec().reshape(T_hyp.shape[:-2] + (3,)), \
        (T_gt[..., :3, 3] - T_hyp[..., :3, 3]) / box_r
