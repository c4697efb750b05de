"""Shared bench plumbing: machine description, latency summaries and the JSON envelope."""
from __future__ import annotations

import json
import os
import platform
import sys
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable

import numpy as np

_PACKAGES = ("numpy", "scipy", "opencv-python-headless", "onnxruntime", "embreex", "trimesh", "eclipse-zenoh",
             "depthai", "torch")


def machine() -> dict[str, Any]:
    pk = {}
    for name in _PACKAGES:
        try:
            pk[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return {"cpus": os.cpu_count(), "arch": platform.machine(), "python": sys.version.split()[0], "packages": pk}


def latency(samples_ms: Iterable[float]) -> dict[str, float]:
    a = np.asarray(list(samples_ms), dtype=np.float64)
    if a.size == 0:
        return {"p50": float("nan"), "p90": float("nan"), "p99": float("nan"), "n": 0}
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "n": int(a.size)}


def emit(what: str, config: dict, results: dict, json_path: str | None) -> dict:
    """Print the bench document and write it to json_path when given."""
    doc = {"what": what, "machine": machine(), "config": config, "results": results}
    text = json.dumps(doc, indent=2, default=_default)
    print(text)
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(text + "\n")
    return doc


def _default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))
