"""The `any6d` command: every argparse parser lives in this package, one module per command.

Each command module defines add_arguments(parser) with argparse alone and run(args) -> int, which imports the
library only when the command runs, so `any6d --help` stays fast. The library raises its own exception types;
main() turns the user's mistakes among them into one line on stderr and exit status 2.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

os.environ.setdefault("DEPTHAI_TELEMETRY", "0")

# name -> (module under tracker.cli with add_arguments(parser) and run(args) -> int, one-line help)
COMMANDS = {
    "run": ("run", "track an object from a source and publish its poses"),
    "register": ("register", "register an object from one anchor frame and a mask"),
    "estimate": ("estimate", "estimate a registered object's pose in one query frame"),
    "record": ("record", "record any source to the native recording format"),
    "subscribe": ("subscribe", "print live poses, status and liveliness from Zenoh"),
    "bench": ("bench", "run a benchmark and write JSON"),
    "eval": ("eval", "score a pose log against ground truth"),
    "train": ("train", "train and export the ONNX refiner"),
    "demo": ("demo", "run the embedded default demo end to end"),
    "synth": ("synth", "generate a synthetic recording"),
    "oak": ("oak", "open the OAK camera and print first-run numbers (docs/OAK.md)"),
}

# The library's exception types for a user's mistake (a missing or bad file, key, spec or recording), by module:
# main() checks only modules already imported, so a command pays for no import it did not make.
USER_ERRORS = {
    "tracker.core.config": ("ConfigError", "SpecError"),
    "devices.base": ("SourceError",),
    "devices.frame": ("FrameError",),
    "tracker.model.object_model": ("MeshError",),
    "tracker.register.masks": ("MaskError",),
    "tracker.register.anchor": ("RegistrationError",),
    "tracker.stage.refiner": ("RefinerError",),
    "tracker.wire.zenoh_config": ("ZenohConfigError", "ZenohSessionError"),
    "tracker.sinks.posefile": ("PoseLogError",),
    "tracker.sinks.zenoh": ("SchemaError",),
}


def _command_module(name: str):
    return importlib.import_module(f"tracker.cli.{COMMANDS[name][0]}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="any6d", description="Streaming 6D object-pose tracker.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (_, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_)
        _command_module(name).add_arguments(p)
    return parser


def user_error(exc: BaseException) -> bool:
    """True when `exc` is a user's mistake rather than a defect."""
    if isinstance(exc, (FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError,
                        PermissionError)):
        return True
    for module, names in USER_ERRORS.items():
        mod = sys.modules.get(module)
        if mod is not None and isinstance(exc, tuple(getattr(mod, n) for n in names)):
            return True
    return False


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename is not None:
        text = f"{exc.filename}: {exc.strerror or exc}"
    else:
        text = f"{type(exc).__name__}: {exc}"
    return " ".join(text.split())


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        return int(_command_module(args.command).run(args) or 0)
    except ModuleNotFoundError as e:
        if e.name is None or e.name.startswith(("tracker", "devices")):
            raise
        print(f"any6d {args.command}: not available in this build ({e})", file=sys.stderr)
        return 2
    except Exception as e:
        if not user_error(e):
            raise
        print(f"any6d {args.command}: {_one_line(e)}", file=sys.stderr)
        return 2
