"""`any6d eval --run POSES --gt DATASET`: flags -> tracker.eval.report (evaluate, write the report)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

AUC = ("trapezoid", "vocap")   # tracker.eval.report.AUC_FUNCS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, metavar="POSES",
                   help="pose log (.jsonl), BOP results (.csv) or YCB-Video txt (file or folder)")
    p.add_argument("--gt", required=True, metavar="DATASET",
                   help="native recording (gt.jsonl), BOP dataset/scene, YCBInEOAT sequence or YCB-Video keyframes")
    p.add_argument("--models", default=None, help="object meshes when the ground truth has none (file or folder)")
    p.add_argument("--out", default=None, help="output folder (default out/eval/<run name>)")
    p.add_argument("--symmetric", nargs="*", default=None, metavar="OBJECT",
                   help="objects scored with ADD-S in ADD(-S) (default: from the dataset's symmetries)")
    p.add_argument("--auc", choices=AUC, default="vocap",
                   help="AUC convention: YCB-Video toolbox VOCap (default) or FoundationPose 1 mm trapezoid")
    p.add_argument("--lost-as-missing", action="store_true", help="poses whose state is not TRACKING count as failures")
    p.add_argument("--vsd", choices=("auto", "off"), default="auto",
                   help="VSD with tracker.stage.render (auto) or skip it")
    p.add_argument("--vsd-stride", type=int, default=1, help="VSD on every Nth instance (rendering is the slow part)")
    p.add_argument("--min-visib", type=float, default=None,
                   help="skip instances less visible than this (default 0.1 for BOP ground truth, as BOP19)")
    p.add_argument("--title", default=None, help="title of the report")


def run(args) -> int:
    from tracker.eval import datasets as D
    from tracker.eval.report import evaluate, markdown_table, project_depth_renderer, safe_name, write_report
    try:
        gt = D.load_ground_truth(args.gt, args.models)
        est = D.load_estimates(args.run)
        render_depth, why = project_depth_renderer() if args.vsd == "auto" else (None, "")
        res = evaluate(gt, est, render_depth, args.symmetric, args.auc, args.lost_as_missing, args.vsd_stride,
                       args.min_visib)
    except ValueError as e:   # unreadable or mismatched inputs: the user's files
        print(f"any6d eval: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    if why:
        res.notes.insert(0, f"VSD skipped: {why}")
    out = Path(args.out) if args.out else Path("out") / "eval" / safe_name(Path(args.run).stem)
    title = args.title or f"Evaluation of {Path(args.run).name}"
    write_report(res, out, title, str(args.run), str(args.gt))
    print(markdown_table(res))
    for n in res.notes:
        print(f"note: {n}")
    print(f"report: {out / 'report.md'}")
    return 0
