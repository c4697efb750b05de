"""The `any6d` command: dispatches subcommands to the modules that own them."""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

os.environ.setdefault("DEPTHAI_TELEMETRY", "0")

# name -> (module exposing add_arguments(parser) and run(args) -> int, one-line help)
COMMANDS = {
    "run": ("tracker.pipeline", "track an object from a source and publish its poses"),
    "register": ("tracker.register.cli", "register an object from one anchor frame and a mask"),
    "estimate": ("tracker.register.estimate_cli", "estimate a registered object's pose in one query frame"),
    "record": ("devices.record_cli", "record any source to the native recording format"),
    "subscribe": ("tracker.wire.subscribe", "print live poses, status and liveliness from Zenoh"),
    "bench": ("tracker.bench", "run a benchmark and write JSON"),
    "eval": ("tracker.eval.cli", "score a pose log against ground truth"),
    "train": ("tracker.learn.cli", "train and export the ONNX refiner"),
    "demo": ("tracker.demo", "run the embedded default demo end to end"),
    "synth": ("tracker.sim.synthetic", "generate a synthetic recording"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="any6d", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_)
        p.set_defaults(_module=module)
        try:
            importlib.import_module(module).add_arguments(p)
        except ModuleNotFoundError as e:
            if e.name and not e.name.startswith(("tracker", "devices")):
                raise
            p.set_defaults(_missing=str(e))
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    if getattr(args, "_missing", None):
        print(f"any6d {args.command}: not available in this build ({args._missing})", file=sys.stderr)
        return 2
    return int(importlib.import_module(args._module).run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
