"""`any6d bench <what>`: each benchmark is a module tracker/bench/<what>.py with add_arguments/run."""
from __future__ import annotations

import argparse
import importlib
import pkgutil


def _names() -> list[str]:
    import tracker.bench as pkg
    return sorted(m.name for m in pkgutil.iter_modules(pkg.__path__) if not m.name.startswith("_")
                  and m.name not in ("common",))


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="what", required=True)
    for name in _names():
        mod = importlib.import_module(f"tracker.bench.{name}")
        sp = sub.add_parser(name, help=(mod.__doc__ or "").strip().splitlines()[0] if mod.__doc__ else None)
        sp.add_argument("--json", dest="json_path", default=None, help="write the result JSON here")
        mod.add_arguments(sp)
        sp.set_defaults(_bench=name)


def run(args) -> int:
    return int(importlib.import_module(f"tracker.bench.{args._bench}").run(args) or 0)
