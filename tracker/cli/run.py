"""`any6d run`: flags -> PipelineConfig -> Pipeline; prints the run summary as JSON."""
from __future__ import annotations

import argparse
from pathlib import Path

from tracker.cli.options import add_zenoh_arguments, int_tuple

SOURCES = "oak | oak:CONFIG | replay:PATH | rosbag:PATH[?rgb=&depth=&info=] | synthetic:SPEC"


class _ObjectFlag(argparse.Action):
    """`--object NAME` opens an object's group; the per-object flags after it belong to that object, so
    `--object a --shape ... --mask ... --object b --model ...` gives several objects in one command."""

    EXCLUSIVE = ("mask", "bbox", "click")

    def __call__(self, parser, ns, value, option=None):
        groups = ns.object_groups = list(getattr(ns, "object_groups", None) or [])
        if self.dest == "object":
            groups.append({"name": value})
        elif not groups:
            ns.object_loose = [*(getattr(ns, "object_loose", None) or []), option]
        group = groups[-1] if groups else vars(ns)
        if self.dest in self.EXCLUSIVE:
            other = next((k for k in self.EXCLUSIVE if k != self.dest and group.get(k) is not None), None)
            if other:
                parser.error(f"argument {option}: not allowed with argument --{other}")
        if groups and self.dest != "object":
            if self.dest in group:
                parser.error(f"argument {option}: given twice for object {group['name']!r}")
            group[self.dest] = value
        setattr(ns, self.dest, value)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="YAML config; command-line flags override it (default: the shipped "
                   "config/default.yaml; a --config file that does not exist is an error)")
    p.add_argument("--source", help=SOURCES)
    p.add_argument("--object", action=_ObjectFlag, help="object name used in poses and topics (default: the "
                   "shape's file name, or the recording's name for --shape depth); repeat it, each followed by its "
                   "own --model/--shape/--mask/--label/--bbox/--click/--obj-id, for several objects")
    p.add_argument("--model", action=_ObjectFlag, help="a registered model directory (skips registration)")
    p.add_argument("--shape", action=_ObjectFlag, help="mesh:PATH | cad:PATH | depth (register on the first frame)")
    p.add_argument("--mask", action=_ObjectFlag, help="anchor mask PNG, or 'recording' to use the source's mask")
    p.add_argument("--label", action=_ObjectFlag, type=int, help="with --mask: the object's id in a multi-label PNG")
    p.add_argument("--bbox", action=_ObjectFlag, type=int_tuple(4), help="anchor box x0,y0,x1,y1 (pixels)")
    p.add_argument("--click", action=_ObjectFlag, type=int_tuple(2), help="anchor pixel x,y on the object")
    p.add_argument("--obj-id", action=_ObjectFlag, type=int, help="the object's obj_id in the BOP results CSV")
    p.add_argument("--realtime", action="store_true", default=None,
                   help="pace replay by its stamps, dropping stale frames")
    p.add_argument("--max-frames", "--frames", dest="max_frames", type=int, help="stop after this many frames")
    p.add_argument("--out", help="directory for the pose log, overlay video and model (overrides the sinks' paths)")
    p.add_argument("--no-zenoh", action="store_true")
    p.add_argument("--no-video", action="store_true")
    p.add_argument("--bop-csv", help="also write BOP results CSV here")
    p.add_argument("--tum", help="also write a TUM trajectory here")
    p.add_argument("--no-progress", action="store_true")
    add_zenoh_arguments(p, short="mel")  # -c is not taken: --config is the pipeline's YAML


def recording_name(source: str) -> str | None:
    """The name a recording gives its object when the shape has none: the one object its meta.json names,
    else its folder or file name."""
    import json
    kind, _, arg = source.partition(":")
    if kind == "synthetic":
        from tracker.sim.synthetic import resolve
        path = resolve(arg)   # generated once and cached; the run replays the same folder
    elif kind in ("replay", "rosbag") and arg:
        text = arg.split("?", 1)[0]
        head, sep, tail = text.rpartition(":")
        while sep and (tail.isdigit() or not tail):   # replay:PATH[:start[:end]]
            text = head
            head, sep, tail = text.rpartition(":")
        path = Path(text)
    else:
        return None
    meta = path / "meta.json"
    if meta.is_file():
        objects = json.loads(meta.read_text()).get("objects") or {}
        if len(objects) == 1:
            return next(iter(objects))
    return (path.stem if path.is_file() else path.name) or None


def objects_from_args(args) -> tuple:
    """The objects of repeated `--object NAME ...` groups (two or more); () for a one-object command."""
    from tracker.core.config import ConfigError
    from tracker.pipeline import ObjectSpec, object_list
    groups = getattr(args, "object_groups", None) or []
    if len(groups) < 2:
        return ()
    if getattr(args, "object_loose", None):
        raise ConfigError(f"{', '.join(args.object_loose)} before the first --object: with several objects, "
                          "give each object's flags after its --object NAME")
    return object_list([ObjectSpec(**g) for g in groups], "the command line")


def config_from_args(args):
    """The PipelineConfig the flags and the --config file ask for."""
    from dataclasses import replace
    from tracker.core.config import DEFAULT_CONFIG, ConfigError
    from tracker.pipeline import load_config
    objects = objects_from_args(args)
    ov = {"source": args.source, "realtime": args.realtime, "max_frames": args.max_frames}
    if not objects:
        ov.update(object=args.object, model=args.model, shape=args.shape, mask=args.mask, label=args.label,
                  obj_id=args.obj_id, bbox=args.bbox, click=args.click)
    cfg = load_config(args.config or DEFAULT_CONFIG, ov)
    if objects:
        cfg = replace(cfg, objects=objects)
    elif cfg.objects and getattr(args, "object_groups", None):
        raise ConfigError("the config lists objects: give every object as its own --object NAME group, or none")
    elif args.bbox or args.click:
        cfg = replace(cfg, mask=None)
    if cfg.object is None and not cfg.model and (cfg.shape or "").partition(":")[0] == "depth":
        cfg = replace(cfg, object=recording_name(cfg.source))
    sinks = cfg.sinks
    if args.out:
        o = Path(args.out)
        sinks = replace(sinks, pose_log=str(o / "poses.jsonl"),
                        video=None if sinks.video is None else str(o / "overlay.mp4"))
        cfg = replace(cfg, save_model=str(o / "model"))
    if args.no_zenoh:
        sinks = replace(sinks, zenoh=False)
    if args.mode or args.connect or args.listen or args.zenoh_config or args.zenoh_port != 7447:
        sinks = replace(sinks, zenoh_mode=args.mode or sinks.zenoh_mode,
                        zenoh_connect=tuple(args.connect) or sinks.zenoh_connect,
                        zenoh_listen=tuple(args.listen) or sinks.zenoh_listen,
                        zenoh_config=args.zenoh_config or sinks.zenoh_config, zenoh_port=args.zenoh_port)
    if args.no_video:
        sinks = replace(sinks, video=None)
    if args.bop_csv:
        sinks = replace(sinks, bop_csv=args.bop_csv)
    if args.tum:
        sinks = replace(sinks, tum=args.tum)
    return replace(cfg, sinks=sinks, progress=not args.no_progress)


def run(args) -> int:
    import json
    import logging
    from tracker.core.config import ConfigError
    from tracker.pipeline import Pipeline, object_specs, summary
    cfg = config_from_args(args)
    if not cfg.objects and not cfg.model and not cfg.shape:
        raise ConfigError("give --model DIR, or --shape (with --mask/--bbox/--click) to register")
    from tracker.model.shape import parse_shape
    for spec in object_specs(cfg):
        if spec.shape and not spec.model:
            parse_shape(spec.shape)   # a bad spec is the user's, not a registration failure to retry on every frame
    st = Pipeline(cfg).run()
    print(json.dumps(summary(st), indent=2))
    if st.ended_early:
        logging.getLogger("tracker.pipeline").error("the stream ended early (%s)", st.ended_early)
        return 1
    return 0 if st.frames > 0 else 1
