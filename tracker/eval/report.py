"""Score a pose log against ground truth (`any6d eval --run POSES --gt DATASET`).

Writes report.md (a table per object and the mean: ADD-S, ADD, AR, MSSD, MSPD, VSD), per_instance.csv,
summary.json and PNG plots (recall vs threshold; per-frame error over time for tracking runs) into --out.
VSD needs depth renders: `evaluate` takes a `render_depth(model, T_cam_obj, K, width, height) -> HxW metres`
callable; the CLI uses tracker.stage.render when it is importable and otherwise skips VSD with a note.
"""
from __future__ import annotations

import csv
import json
import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from scipy.spatial import cKDTree

from tracker.eval import datasets as D
from tracker.eval import metrics as M

log = logging.getLogger(__name__)

RenderDepth = Callable[[Any, np.ndarray, np.ndarray, int, int], np.ndarray]
AUC_FUNCS = {"vocap": M.auc_vocap, "trapezoid": M.auc_trapezoid}


# ---------------------------------------------------------------------------------------- engine
@dataclass
class InstanceResult:
    key: tuple
    obj: str
    stamp_ns: int | None
    missing: bool
    add: float
    adds: float
    add_s: float  # ADD(-S)
    re_deg: float
    te_m: float
    mssd: float
    mspd: float  # NaN when the intrinsics are unknown
    vsd: np.ndarray | None  # per tau; None when not computed
    confidence: float | None
    state: str | None
    diameter: float
    width: int | None


@dataclass
class EvalResult:
    instances: list[InstanceResult]
    objects: dict[str, dict[str, float]]
    mean: dict[str, float]
    notes: list[str] = field(default_factory=list)
    auc: str = "vocap"
    vsd_available: bool = False
    tracking: bool = True


def project_depth_renderer() -> tuple[RenderDepth | None, str]:
    """The project's renderer as a render_depth callable, or (None, why not)."""
    try:
        from tracker.stage import render as R
        r = R.default_renderer()
    except Exception as e:  # an unbuilt or broken renderer must not stop the evaluation
        return None, f"tracker.stage.render unavailable ({type(e).__name__}: {e})"

    def render_depth(model, T, K, w, h):
        out = r.render(model, np.asarray(T, np.float64), np.asarray(K, np.float64), image_size=(int(w), int(h)),
                       shade=False)
        d = np.asarray(out.depth)
        return d[0] if d.ndim == 3 else d

    return render_depth, ""


def evaluate(gt: D.GroundTruth, estimates: Sequence[D.Estimate], render_depth: RenderDepth | None = None,
             symmetric: Sequence[str] | None = None, auc: str = "vocap", lost_as_missing: bool = False,
             vsd_stride: int = 1, min_visib: float | None = None) -> EvalResult:
    """Score estimates against ground truth: per-instance errors, per-object and mean summaries."""
    pairs, notes = D.match(gt, estimates, lost_as_missing=lost_as_missing)
    if min_visib is None and gt.kind == "bop":
        min_visib = 0.1
    if min_visib:
        before = len(pairs)
        pairs = [(g, e) for g, e in pairs if g.visib_fract is None or g.visib_fract >= min_visib]
        if len(pairs) < before:
            notes.append(f"{before - len(pairs)} instances less than {min_visib:.0%} visible were skipped")
    lacking = sorted({g.obj for g, _ in pairs} - set(gt.objects))
    if lacking:
        raise ValueError(f"no model for {', '.join(lacking)}: pass --models (a mesh or a folder of meshes)")
    sym_set = set(symmetric) if symmetric is not None else {n for n, o in gt.objects.items() if o.symmetric}
    trees = {n: cKDTree(o.points) for n, o in gt.objects.items()}
    models: dict[str, Any] = {}
    no_vsd: dict[str, int] = {}
    depth_cache: dict[Path, np.ndarray] = {}
    results = []
    for i, (g, e) in enumerate(pairs):
        obj = gt.objects[g.obj]
        T = None if e is None else e.T_cam_obj
        a = M.add(T, g.T_cam_obj, obj.points)
        s = M.adds(T, g.T_cam_obj, obj.points, trees[g.obj])
        re_, te = M.pose_errors(T, g.T_cam_obj)
        mssd = M.mssd(T, g.T_cam_obj, obj.points, obj.symmetries)
        mspd = M.mspd(T, g.T_cam_obj, obj.points, g.K, obj.symmetries) if g.K is not None else float("nan")
        vsd = None
        if render_depth is not None and i % max(1, vsd_stride) == 0:
            why = _vsd_blocker(g, obj)
            if why:
                no_vsd[why] = no_vsd.get(why, 0) + 1
            elif T is None:
                vsd = np.ones(len(M.VSD_TAUS))
            else:
                if g.obj not in models:
                    models[g.obj] = obj.model()
                if g.depth_path not in depth_cache:
                    depth_cache.clear()  # one frame's instances are consecutive
                    depth_cache[g.depth_path] = D.read_depth_m(g.depth_path, g.depth_scale_m)
                d_test = depth_cache[g.depth_path]
                h, w = d_test.shape
                d_est = render_depth(models[g.obj], T, g.K, w, h)
                d_gt = render_depth(models[g.obj], g.T_cam_obj, g.K, w, h)
                vsd = M.vsd(d_est, d_gt, d_test, g.K, obj.diameter)
        results.append(InstanceResult(g.key, g.obj, g.stamp_ns if e is None or e.stamp_ns is None else e.stamp_ns,
                                      T is None, a, s, s if g.obj in sym_set else a, math.degrees(re_), te, mssd,
                                      mspd, vsd, None if e is None else e.score, None if e is None else e.state,
                                      obj.diameter, g.width))
    if render_depth is None:
        notes.append("VSD skipped: no depth renderer (AR is the mean of MSSD and MSPD)")
    for why, n in no_vsd.items():
        notes.append(f"VSD skipped on {n} instances: {why}")
    vsd_ok = any(r.vsd is not None for r in results)
    if render_depth is not None and not vsd_ok:
        notes.append("VSD computed on no instance (AR is the mean of MSSD and MSPD)")
    objects = {name: summarize([r for r in results if r.obj == name], auc)
               for name in sorted({r.obj for r in results})}
    small = [n for n, o in objects.items() if o["n"] < 100]
    if auc == "vocap" and small:
        # VOCap credits each interval with the recall at its right end: up to +100/n points.
        notes.append(f"VOCap AUC over fewer than 100 instances ({', '.join(small[:5])}"
                     f"{', ...' if len(small) > 5 else ''}) reads high by up to 100/n points; "
                     "--auc trapezoid does not")
    mean = {k: _nanmean([o[k] for o in objects.values()])
            for k in (next(iter(objects.values())) if objects else {}) if k not in ("n", "missing")}
    mean["n"] = sum(o["n"] for o in objects.values())
    mean["missing"] = sum(o["missing"] for o in objects.values())
    return EvalResult(results, objects, mean, notes, auc, vsd_ok, gt.tracking)


def _nanmean(v) -> float:
    v = np.asarray(v, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def _vsd_blocker(g: D.GtInstance, obj: D.ObjectInfo) -> str:
    if obj.mesh is None:
        return "the object has points but no mesh to render"
    if g.K is None:
        return "unknown intrinsics"
    if g.depth_path is None:
        return "no measured depth image"
    return ""


def summarize(rs: Sequence[InstanceResult], auc: str = "vocap") -> dict[str, float]:
    """The table's figures for a set of instances: AUCs and ARs in percent, errors in mm / degrees."""
    f = AUC_FUNCS[auc]
    arr = lambda name: np.array([getattr(r, name) for r in rs], dtype=np.float64)  # noqa: E731
    add, adds, add_s, mssd, mspd = arr("add"), arr("adds"), arr("add_s"), arr("mssd"), arr("mspd")
    diam = arr("diameter")
    has_k = ~np.isnan(mspd)
    widths = np.array([r.width or 640 for r in rs], dtype=np.float64)
    ar_mssd = M.ar_mssd(mssd, diam) * 100
    ar_mspd = M.ar_mspd(mspd[has_k], widths[has_k]) * 100 if has_k.any() else float("nan")
    v = [r.vsd for r in rs if r.vsd is not None]
    ar_vsd = M.ar_vsd(np.stack(v)) * 100 if v else float("nan")
    ok = ~np.array([r.missing for r in rs])
    re_, te = arr("re_deg"), arr("te_m")
    return {"n": len(rs), "missing": int((~ok).sum()), "adds_auc": f(adds), "add_auc": f(add),
            "add_or_adds_auc": f(add_s), "add_or_adds_01d": M.recall_at_diameter(add_s, diam) * 100,
            "ar": M.ar_bop(ar_vsd, ar_mssd, ar_mspd), "ar_mssd": ar_mssd, "ar_mspd": ar_mspd, "ar_vsd": ar_vsd,
            "re_deg_median": float(np.median(re_[ok])) if ok.any() else float("nan"),
            "te_mm_median": float(np.median(te[ok]) * 1000) if ok.any() else float("nan")}


# ---------------------------------------------------------------------------------------- report
_COLUMNS = [("ADD-S", "adds_auc"), ("ADD", "add_auc"), ("AR", "ar"), ("MSSD", "ar_mssd"), ("MSPD", "ar_mspd"),
            ("VSD", "ar_vsd"), ("ADD(-S) 0.1d", "add_or_adds_01d"), ("rot. med. [deg]", "re_deg_median"),
            ("trans. med. [mm]", "te_mm_median"), ("N", "n"), ("missing", "missing")]


def markdown_table(res: EvalResult) -> str:
    def cell(v, key):
        if key in ("n", "missing"):
            return str(int(v))
        return "–" if v is None or not np.isfinite(v) else f"{v:.1f}"
    lines = ["| Object | " + " | ".join(c for c, _ in _COLUMNS) + " |",
             "| --- | " + " | ".join("---:" for _ in _COLUMNS) + " |"]
    for name, o in res.objects.items():
        lines.append(f"| {name} | " + " | ".join(cell(o[k], k) for _, k in _COLUMNS) + " |")
    if res.objects:
        lines.append("| **Mean** | " + " | ".join(f"**{cell(res.mean[k], k)}**" for _, k in _COLUMNS) + " |")
    return "\n".join(lines)


def write_report(res: EvalResult, out: Path, title: str, run: str, gt: str) -> list[Path]:
    """report.md, per_instance.csv, summary.json and the plots; returns the files written."""
    out.mkdir(parents=True, exist_ok=True)
    files = []
    conv = {"vocap": "YCB-Video toolbox VOCap", "trapezoid": "FoundationPose 1 mm trapezoid"}[res.auc]
    md = [f"# {title}", "", f"- poses: `{run}`", f"- ground truth: `{gt}`", "",
          f"ADD-S / ADD: AUC (%) over 0–10 cm ({conv}). AR: BOP19 average recall (%), the mean of VSD "
          "(δ 15 mm, τ 0.05–0.5 d), MSSD (0.05–0.5 d) and MSPD (5–50 px × w/640). ADD(-S) 0.1d: recall (%) at "
          "0.1 × diameter. Missing estimates count as failures. Mean: over objects.", "", markdown_table(res), ""]
    if res.notes:
        md += ["Notes:", ""] + [f"- {n}" for n in res.notes] + [""]
    plots = plot_recall(res, out)
    if res.tracking:
        plots += plot_errors_over_time(res, out)
    md += [f"![{p.stem}]({p.name})" for p in plots]
    (out / "report.md").write_text("\n".join(md) + "\n")
    files.append(out / "report.md")
    with (out / "per_instance.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["sequence", "frame", "object", "missing", "add_mm", "adds_mm", "add_or_adds_mm", "re_deg",
                    "te_mm", "mssd_mm", "mspd_px", "vsd_mean", "confidence", "state"])
        for r in res.instances:
            w.writerow([r.key[0] if r.key[0] is not None else "", r.key[1], r.obj, int(r.missing),
                        *(f"{x * 1000:.3f}" for x in (r.add, r.adds, r.add_s)), f"{r.re_deg:.3f}",
                        f"{r.te_m * 1000:.3f}", f"{r.mssd * 1000:.3f}", f"{r.mspd:.3f}",
                        "" if r.vsd is None else f"{float(np.mean(r.vsd)):.4f}",
                        "" if r.confidence is None else f"{r.confidence:.4f}", r.state or ""])
    files.append(out / "per_instance.csv")
    summary = {"auc": res.auc, "objects": res.objects, "mean": res.mean, "notes": res.notes}
    (out / "summary.json").write_text(json.dumps(_finite(summary), indent=2, allow_nan=False) + "\n")
    files.append(out / "summary.json")
    return files + plots


def _finite(o):
    """JSON-safe copy: numpy scalars to Python, NaN/inf to null."""
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(o) else None
    return o


# ----------------------------------------------------------------------------------------- plots
_PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
            (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]  # RGB


class Plot:
    """A minimal line chart drawn with OpenCV: axes, ticks, labels, legend."""

    def __init__(self, xlim, ylim, title="", xlabel="", ylabel="", size=(900, 560), margins=(70, 20, 40, 50)):
        import cv2
        self.cv2 = cv2
        self.w, self.h = size
        self.ml, self.mr, self.mt, self.mb = margins
        self.img = np.full((self.h, self.w, 3), 255, np.uint8)
        self.xlim, self.ylim = (float(xlim[0]), float(xlim[1])), (float(ylim[0]), float(ylim[1]))
        if self.xlim[1] <= self.xlim[0]:
            self.xlim = (self.xlim[0], self.xlim[0] + 1.0)
        if self.ylim[1] <= self.ylim[0]:
            self.ylim = (self.ylim[0], self.ylim[0] + 1.0)
        self.legend: list[tuple[str, tuple[int, int, int]]] = []
        self._axes(title, xlabel, ylabel)

    def px(self, x, y):
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        u = self.ml + (x - self.xlim[0]) / (self.xlim[1] - self.xlim[0]) * (self.w - self.ml - self.mr)
        v = self.h - self.mb - (y - self.ylim[0]) / (self.ylim[1] - self.ylim[0]) * (self.h - self.mt - self.mb)
        return u, v

    def _text(self, s, org, scale=0.45, colour=(0, 0, 0), thick=1):
        self.cv2.putText(self.img, s, (int(org[0]), int(org[1])), self.cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick,
                         self.cv2.LINE_AA)

    def _axes(self, title, xlabel, ylabel):
        cv2 = self.cv2
        x0, y0 = self.ml, self.h - self.mb
        x1, y1 = self.w - self.mr, self.mt
        for t in _ticks(*self.xlim):
            u, _ = self.px(t, self.ylim[0])
            cv2.line(self.img, (int(u), y0), (int(u), y1), (235, 235, 235), 1)
            self._text(_fmt(t), (u - 12, y0 + 18))
        for t in _ticks(*self.ylim):
            _, v = self.px(self.xlim[0], t)
            cv2.line(self.img, (x0, int(v)), (x1, int(v)), (235, 235, 235), 1)
            self._text(_fmt(t), (x0 - 8 - 9 * len(_fmt(t)), v + 5))
        cv2.rectangle(self.img, (x0, y1), (x1, y0), (0, 0, 0), 1)
        tw = cv2.getTextSize(title, cv2.FONT_HERSHEY_SIMPLEX, 0.6, 1)[0][0]
        self._text(title, ((x0 + x1 - tw) / 2, y1 - 14), 0.6)
        self._text(xlabel, ((x0 + x1) / 2 - 4 * len(xlabel), self.h - 12))
        self._text(ylabel, (6, y1 - 10), 0.45, (60, 60, 60))

    def line(self, x, y, label=None, colour=(31, 119, 180), thick=2, steps=False):
        x, y = np.asarray(x, float), np.asarray(y, float)
        y = np.clip(y, self.ylim[0], self.ylim[1])
        if steps and len(x) > 1:
            x = np.repeat(x, 2)[1:]
            y = np.repeat(y, 2)[:-1]
        bgr = colour[::-1]
        # Break the polyline at NaNs (gaps).
        ok = np.isfinite(x) & np.isfinite(y)
        for seg in np.split(np.arange(len(x)), np.flatnonzero(np.diff(ok.astype(int)) != 0) + 1):
            seg = seg[ok[seg]]
            if len(seg) == 0:
                continue
            u, v = self.px(x[seg], y[seg])
            pts = np.stack([u, v], 1).round().astype(np.int32)
            if len(pts) == 1:
                self.cv2.circle(self.img, tuple(pts[0]), 2, bgr, -1)
            else:
                self.cv2.polylines(self.img, [pts], False, bgr, thick, self.cv2.LINE_AA)
        if label:
            self.legend.append((label, colour))

    def ticks_at(self, xs, colour=(214, 39, 40), label=None, height=8):
        _, v = self.px(0, self.ylim[0])
        for x in xs:
            u, _ = self.px(x, 0)
            self.cv2.line(self.img, (int(u), int(v) - height), (int(u), int(v)), colour[::-1], 1)
        if label and len(xs):
            self.legend.append((label, colour))

    def save(self, path: Path, legend_at: str = "tr") -> Path:
        """Write the PNG with the legend in a boxed corner ("tr" top right or "br" bottom right)."""
        if not self.cv2.imwrite(str(path), self.finish(legend_at)):
            raise OSError(f"{path}: could not write the plot")
        return path

    def finish(self, legend_at: str = "tr") -> np.ndarray:
        """Draw the legend (once) and return the image."""
        cv2 = self.cv2
        items = self.legend[:30]
        if items:
            font, sc = cv2.FONT_HERSHEY_SIMPLEX, 0.42
            tw = max(cv2.getTextSize(lbl, font, sc, 1)[0][0] for lbl, _ in items)
            bw, bh = tw + 44, 17 * len(items) + 8
            x1 = self.w - self.mr - 6
            y0 = self.mt + 6 if legend_at == "tr" else self.h - self.mb - 6 - bh
            x0 = x1 - bw
            roi = self.img[y0:y0 + bh, x0:x1]
            roi[:] = (0.15 * roi + 0.85 * 255).astype(np.uint8)
            cv2.rectangle(self.img, (x0, y0), (x1, y0 + bh), (160, 160, 160), 1)
            y = y0 + 17
            for label, colour in items:
                cv2.line(self.img, (x0 + 8, y - 4), (x0 + 30, y - 4), colour[::-1], 3)
                self._text(label, (x0 + 36, y), sc)
                y += 17
        self.legend = []
        return self.img


def _ticks(lo: float, hi: float, n: int = 6) -> np.ndarray:
    span = hi - lo
    raw = span / n
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=raw)
    return np.arange(math.ceil(lo / step) * step, hi + 1e-9 * span, step)


def _fmt(t: float) -> str:
    return f"{t:.0f}" if abs(t - round(t)) < 1e-9 else f"{t:.2f}".rstrip("0")


def safe_name(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", str(s))


def plot_recall(res: EvalResult, out: Path, max_mm: float = 100.0) -> list[Path]:
    """recall_adds.png, recall_add.png: fraction of instances under each threshold, per object and all."""
    x = np.linspace(0.0, max_mm, 201)
    files = []
    for metric, label in (("adds", "ADD-S"), ("add", "ADD")):
        p = Plot((0, max_mm), (0, 1), f"{label} recall vs threshold", "threshold [mm]", "recall")
        names = list(res.objects)
        for k, name in enumerate(names):
            e = np.array([getattr(r, metric) for r in res.instances if r.obj == name]) * 1000
            p.line(x, M.recall_curve(e, x, inclusive=True), f"{name} ({AUC_FUNCS[res.auc](e / 1000):.1f})",
                   _PALETTE[k % len(_PALETTE)], 2 if len(names) < 8 else 1)
        if len(names) > 1:
            e = np.array([getattr(r, metric) for r in res.instances]) * 1000
            p.line(x, M.recall_curve(e, x, inclusive=True), f"all ({AUC_FUNCS[res.auc](e / 1000):.1f})",
                   (0, 0, 0), 3)
        files.append(p.save(out / f"recall_{metric}.png", "br"))
    return files


def plot_errors_over_time(res: EvalResult, out: Path) -> list[Path]:
    """errors_<sequence>_<object>.png: ADD-S and ADD (mm) per frame, missing frames ticked in red, and the
    confidence below when the run reports one."""
    files = []
    groups: dict[tuple, list[InstanceResult]] = {}
    for r in res.instances:
        groups.setdefault((r.key[0], r.obj), []).append(r)
    for (seq, obj), rs in sorted(groups.items(), key=lambda kv: (str(kv[0][0]), kv[0][1])):
        rs = sorted(rs, key=lambda r: r.key[1])
        fr = np.array([r.key[1] for r in rs], dtype=np.float64)
        adds = np.array([r.adds for r in rs]) * 1000
        add = np.array([r.add for r in rs]) * 1000
        fin = add[np.isfinite(add)]
        top = max(20.0, float(np.percentile(fin, 98)) * 1.1) if fin.size else 20.0
        top = min(top, 200.0)
        name = obj if seq is None else f"{seq} {obj}"
        conf = np.array([np.nan if r.confidence is None else r.confidence for r in rs], dtype=np.float64)
        has_conf = bool(np.isfinite(conf).any())
        p = Plot((fr.min(), fr.max() if len(fr) > 1 else fr.min() + 1), (0, top), f"{name}: error per frame",
                 "" if has_conf else "frame", "error [mm]", size=(1000, 420))
        p.line(fr, np.where(np.isfinite(adds), adds, np.nan), "ADD-S", _PALETTE[0])
        p.line(fr, np.where(np.isfinite(add), add, np.nan), "ADD", _PALETTE[1], 1)
        p.ticks_at(fr[[r.missing for r in rs]], label="no estimate")
        if has_conf:
            q = Plot(p.xlim, (0, 1), "", "frame", "confidence", size=(1000, 210), margins=(70, 20, 20, 50))
            q.line(fr, conf, "confidence", _PALETTE[2], 1)
            lost = [r.key[1] for r in rs if r.state and r.state.upper() == "LOST"]
            q.ticks_at(lost, (214, 39, 40), "LOST" if lost else None, 12)
            p.img = np.vstack([p.finish(), q.finish("br")])
        files.append(p.save(out / f"errors_{safe_name(seq) + '_' if seq is not None else ''}{safe_name(obj)}.png"))
    return files
