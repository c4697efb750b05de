"""Flags that several commands share: Zenoh session flags, anchor-mask flags, positive numbers."""
from __future__ import annotations

import argparse

from tracker.wire.zenoh_config import DEFAULT_PORT, MODES, ZenohSettings


def add_zenoh_arguments(parser: argparse.ArgumentParser, short: bool | str = True) -> argparse.ArgumentParser:
    """Add the zenoh examples' flags: -m/--mode, -e/--connect, -l/--listen, -c/--config, plus
    --zenoh-port. `short` picks which one-letter forms to add (True: all of "melc", False: none, or
    e.g. "mel" for a command whose -c means something else); without "c" the long form is
    --zenoh-config."""
    letters = "melc" if short is True else (short or "")
    g = parser.add_argument_group("zenoh")

    def names(letter: str, long: str) -> list[str]:
        return [f"-{letter}", long] if letter in letters else [long]

    g.add_argument(*names("m", "--mode"), choices=MODES, default=None,
                   help="zenoh mode (default: peer; client for a zenohd router)")
    g.add_argument(*names("e", "--connect"), action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)")
    g.add_argument(*names("l", "--listen"), action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable)")
    g.add_argument(*names("c", "--config" if "c" in letters else "--zenoh-config"), dest="zenoh_config",
                   default=None, metavar="FILE", help="zenoh config file (.yaml/.json5), e.g. config/router.yaml")
    g.add_argument("--zenoh-port", type=int, default=DEFAULT_PORT, metavar="PORT",
                   help=f"loopback rendezvous port for the default peer setup (default {DEFAULT_PORT})")
    return parser


def zenoh_settings(args: argparse.Namespace) -> ZenohSettings:
    """The session settings the zenoh flags ask for."""
    return ZenohSettings(mode=getattr(args, "mode", None),
                         connect=tuple(getattr(args, "connect", None) or ()),
                         listen=tuple(getattr(args, "listen", None) or ()),
                         config_file=getattr(args, "zenoh_config", None),
                         port=int(getattr(args, "zenoh_port", DEFAULT_PORT) or DEFAULT_PORT))


def add_mask_arguments(p: argparse.ArgumentParser, recording_help: str) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--mask", help=f"mask PNG, or 'recording' {recording_help}")
    g.add_argument("--bbox", type=int_tuple(4), help="x0,y0,x1,y1 (pixels): the object is the surface inside this box")
    g.add_argument("--click", type=int_tuple(2), help="x,y (pixels): the object is the surface around this pixel")


def int_tuple(n: int):
    """An argparse type for N comma-separated integers."""
    def parse(text: str) -> tuple[int, ...]:
        try:
            vals = tuple(int(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: expected {n} comma-separated integers") from None
        if len(vals) != n:
            raise argparse.ArgumentTypeError(f"{text!r}: expected {n} comma-separated integers")
        return vals
    return parse


def _positive(kind: type, noun: str, need: str):
    def parse(text: str):
        try:
            x = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {noun}") from None
        if not x > 0 or x == float("inf"):
            raise argparse.ArgumentTypeError(f"must be {need}, got {text}")
        return x
    return parse


positive_int = _positive(int, "an integer", "positive")
positive_float = _positive(float, "a number", "a positive finite number")
