"""`any6d bench track --objects-per-frame N`: several objects on one camera, crossing each other.

On one multi-object synthetic recording (tracker/sim/multi.py, 640x480, one object fully hidden behind
another) the MultiTracker steps every object each frame; then each object is tracked alone on the same
frames (its own Tracker, frames read again) and, as an ablation, all together without the known occluders.
Every case starts each object from its GT pose on frame 0 (the single-object bench's accuracy_gt_init
case) and hands frames over at the camera rate with recovery on the worker; the offline cases (together
and alone) repeat it unpaced with `recovery: wait`, as the single-object bench's accuracy_offline_wait.
Figures: the whole step's latency for all objects, ms per object, per object ADD / ADD-S AUC next to the
same object alone, recovery frames of the hidden object after it reappears, whether the others stayed
TRACKING throughout, and the CPU per frame against N separate processes (each reads every frame).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from tracker.bench.common import latency

DEFAULT_OBJECTS = ("ycb:003_cracker_box", "ycb:004_sugar_box", "ycb:006_mustard_bottle", "ycb:005_tomato_soup_can")


def spec_for(n_objects: int, frames: int, extra: str = "") -> str:
    objs = "+".join(DEFAULT_OBJECTS[:n_objects])
    return f"objects={objs},frames={frames},hidden=28,seed=7" + (f",{extra.strip(',')}" if extra.strip(",") else "")


def run_case(rec: Path, make_tracker, names: list[str], pace: bool = True):
    """Step `make_tracker()` (a MultiTracker, or a Tracker for names == [one]) over the recording from the GT
    poses on frame 0; per frame: the whole step's latency and thread CPU, the time to read the frame, per
    object state, pose, step latency, GT and visible pixels."""
    from devices import open_source
    from tracker.track.multi import MultiTracker
    tr = make_tracker()
    multi = isinstance(tr, MultiTracker)
    rows = []
    try:
        with open_source(f"replay:{rec}") as src:
            it = iter(src)
            f0 = next(it)
            for nm in names:
                (tr.init(nm, f0.gt[nm], f0.stamp_ns) if multi else tr.init(f0.gt[nm], f0.stamp_ns))
            t_wall, s0 = time.perf_counter(), f0.stamp_ns
            while True:
                c_read = time.thread_time()
                f = next(it, None)
                if f is None:
                    break
                read_ms = (time.thread_time() - c_read) * 1e3   # CPU to read and decode the frame
                if pace:
                    due = t_wall + (f.stamp_ns - s0) * 1e-9
                    now = time.perf_counter()
                    if now < due:
                        time.sleep(due - now)
                c, t = time.thread_time(), time.perf_counter()
                est = tr.step(f) if multi else {names[0]: tr.step(f)}
                rows.append({"index": f.index, "latency_ms": (time.perf_counter() - t) * 1e3,
                             "cpu_ms": (time.thread_time() - c) * 1e3, "read_ms": read_ms, "K": f.intrinsics,
                             "objects": {nm: {"state": e.state.value, "T": e.T_cam_obj, "latency_ms": e.latency_ms,
                                              "gt": f.gt[nm], "visible_px": int(f.extras["masks"][nm].sum())}
                                         for nm, e in est.items()}})
    finally:
        tr.close()
    return rows, tr.stats


def score_object(rows, name: str, model, renderer, min_visible_px: int = 200, visible_again: float = 0.3,
                 windows=()) -> dict:
    """ADD / ADD-S AUC over the frames where the object is visible (LOST = miss); recovery frames after each
    full occlusion window (from the first frame >= visible_again of its silhouette shows to the first
    TRACKING frame within 0.1 d); frames not TRACKING."""
    from tracker.eval.metrics import add, adds, auc_vocap
    pts = model.sample_points(1000)
    add_e, adds_e, per = [], [], []
    for r in rows:
        o = r["objects"][name]
        e_add = add(o["T"], o["gt"], pts)
        per.append((r["index"], o["state"], e_add, o["visible_px"], r))
        if o["visible_px"] >= min_visible_px:
            add_e.append(e_add if o["state"] == "TRACKING" else np.inf)
            adds_e.append(adds(o["T"], o["gt"], pts) if o["state"] == "TRACKING" else np.inf)
    d = model.diameter
    rec = []
    for a, b in windows:
        back = None
        for idx, _, _, vis, r in per:
            if idx >= b and vis > 0:
                full = int(renderer.render(model.mesh, r["objects"][name]["gt"], r["K"], shade=False).mask[0].sum())
                if vis >= visible_again * full:
                    back = idx
                    break
        if back is None:
            continue
        ok = next((idx for idx, st, e, _, _ in per if idx >= back and st == "TRACKING" and e < 0.1 * d), None)
        rec.append({"hidden": [a, b], "visible_again": back,
                    "recovery_frames": (ok - back) if ok is not None else None})
    not_tracking = sum(1 for _, st, _, _, _ in per if st != "TRACKING")
    return {"add_auc": float(auc_vocap(add_e)), "adds_auc": float(auc_vocap(adds_e)), "frames_scored": len(add_e),
            "not_tracking_frames": not_tracking, "recoveries": rec}


def config(args) -> dict:
    return {"objects_per_frame": args.objects_per_frame, "frames": args.frames, "resolution": "640x480",
            "spec": spec_for(args.objects_per_frame, args.frames, args.sim),
            "init": "GT pose of every object on frame 0 (as the single-object accuracy_gt_init case)",
            "paced": "frames handed over at the camera rate (30 fps), never dropped" if not args.no_pace else "no",
            "cases": "together (MultiTracker, known occluders); alone (one Tracker per object, same frames); "
                     "together without occluders (ablation)",
            "scored_frames": "object visible >= 200 px; LOST frames count as misses",
            "recovery_frames": "from the first frame >= 30% of the silhouette is visible after the full "
                               "occlusion to the first TRACKING frame within 0.1 d"}


def _scored(rows, alone, rows_no, models, renderer, windows) -> dict:
    out = {}
    for nm, m in models.items():
        s = score_object(rows, nm, m, renderer, windows=windows[nm])
        a = score_object(alone[nm], nm, m, renderer, windows=windows[nm])
        s.update(alone_add_auc=a["add_auc"], alone_adds_auc=a["adds_auc"], alone_recoveries=a["recoveries"],
                 alone_not_tracking_frames=a["not_tracking_frames"])
        if rows_no is not None:
            o = score_object(rows_no, nm, m, renderer, windows=windows[nm])
            s.update(no_occluders_add_auc=o["add_auc"], no_occluders_adds_auc=o["adds_auc"])
        out[nm] = s
    return out


def recovery_sharing(rec: Path, models: dict, refiner, tcfg, renderer, frames: int = 90) -> dict:
    """All objects but the first start 0.3 m off their GT pose, so they are LOST and search at once for
    `frames` paced frames while the first one tracks: the frame loop's step latency, the tracked object's
    step latency and the wide searches run, with the workers taking turns (one slot) and without a limit."""
    from devices import open_source
    from tracker.track.multi import MultiTracker
    names = list(models)
    out = {}
    for label, slots in (("one_slot", 1), ("unlimited", 0)):
        mt = MultiTracker.build(models, refiner, tcfg, renderer=renderer, recovery_slots=slots)
        lat, first, cpu0 = [], [], time.process_time()
        try:
            with open_source(f"replay:{rec}") as src:
                it = iter(src)
                f0 = next(it)
                for k, nm in enumerate(names):
                    T = f0.gt[nm].copy()
                    T[:3, 3] += [0.3, 0.0, 0.0] if k else 0.0
                    mt.init(nm, T, f0.stamp_ns)
                t_wall = time.perf_counter()
                for f in it:
                    if f.index > frames:
                        break
                    due = t_wall + (f.stamp_ns - f0.stamp_ns) * 1e-9
                    if time.perf_counter() < due:
                        time.sleep(due - time.perf_counter())
                    t = time.perf_counter()
                    est = mt.step(f)
                    lat.append((time.perf_counter() - t) * 1e3)
                    first.append(est[names[0]].latency_ms)
        finally:
            mt.close()
        st = mt.stats
        out[label] = {"latency_ms": latency(lat), "tracked_object_step_ms": latency(first),
                      "wide_searches": int(sum(s.global_searches for s in st.per_object.values())),
                      "recoveries": int(sum(s.recoveries for s in st.per_object.values())),
                      "process_cpu_ms_per_frame": (time.process_time() - cpu0) * 1e3 / max(len(lat), 1),
                      "tracked_object_lost": st.per_object[names[0]].losses > 0}
    return out


def run(args, refiner, tcfg) -> dict:
    """The `--objects-per-frame` case: results dict for bench JSON."""
    from dataclasses import replace
    from tracker.sim.multi import load_models, resolve
    from tracker.stage.render import default_renderer
    from tracker.track.multi import MultiTracker
    from tracker.track.tracker import Tracker
    n = args.objects_per_frame
    rec = resolve(spec_for(n, args.frames, args.sim))
    meta = json.loads((rec / "meta.json").read_text())
    models = load_models(rec)
    names = list(models)
    n_frames = int(meta["frame_count"])
    pace = not args.no_pace
    renderer = refiner.renderer if refiner is not None else default_renderer()
    windows = {nm: [w for w in meta["objects"][nm]["full_occlusion"] if w[0] > 0 and w[1] < n_frames] for nm in names}
    hidden = [nm for nm in names if windows[nm]]
    others = [nm for nm in names if nm not in hidden]

    def cases(cfg, paced: bool, ablation: bool):
        def together(occlusion: bool):
            return lambda: MultiTracker.build(models, refiner, cfg, renderer=renderer, occlusion=occlusion)
        rows, stats = run_case(rec, together(True), names, paced)
        alone = {nm: run_case(rec, lambda nm=nm: Tracker(models[nm], refiner, cfg, renderer=renderer), [nm],
                              paced)[0] for nm in names}
        rows_no = run_case(rec, together(False), names, paced)[0] if ablation else None
        return rows, stats, alone, rows_no
    # as the single-object bench's paced cases, the recovery worker searches while the loop goes on; offline
    # (`recovery: wait`, unpaced) each LOST frame waits for its search
    rows, stats, alone, rows_no = cases(replace(tcfg, recovery="worker" if pace else "wait"), pace, True)
    per = _scored(rows, alone, rows_no, models, renderer, windows)
    off_rows, _, off_alone, _ = cases(replace(tcfg, recovery="wait"), False, False)
    offline = _scored(off_rows, off_alone, None, models, renderer, windows)
    for nm in names:
        per[nm].update(hidden_frames=sum(b - a for a, b in windows[nm]),
                       step_ms=latency([r["objects"][nm]["latency_ms"] for r in rows]),
                       alone_step_ms=latency([r["objects"][nm]["latency_ms"] for r in alone[nm]]),
                       offline={k: offline[nm][k] for k in ("add_auc", "adds_auc", "alone_add_auc", "alone_adds_auc",
                                                             "recoveries", "alone_recoveries", "not_tracking_frames")},
                       tracker_stats={k: v for k, v in vars(stats.per_object[nm]).items()
                                      if isinstance(v, (int, float))})
    sharing = recovery_sharing(rec, models, refiner, replace(tcfg, recovery="worker"), renderer) if pace else None
    read_ms = float(np.median([r["read_ms"] for r in rows]))
    lat = [r["latency_ms"] for r in rows]
    cpu = [r["cpu_ms"] for r in rows]
    alone_cpu = np.sum([[r["cpu_ms"] for r in alone[nm]] for nm in names], axis=0)
    alone_lat = np.sum([[r["latency_ms"] for r in alone[nm]] for nm in names], axis=0)
    speed = {"latency_ms": dict(latency(lat), max=float(max(lat))),
             "ms_per_object": float(np.median(lat)) / n,
             "step_cpu_ms": dict(latency(cpu), max=float(max(cpu))),
             "step_cpu_ms_per_object": float(np.median(cpu)) / n,
             "occluders_ms_per_frame": stats.occluders_ms / max(stats.frames, 1),
             "occluded_object_steps": stats.occluded_steps,
             "no_occluders_latency_ms": latency([r["latency_ms"] for r in rows_no]),
             "no_occluders_step_cpu_ms": latency([r["cpu_ms"] for r in rows_no]),
             # N separate processes: each steps its object alone and reads and decodes every frame itself
             "separate_processes": {"latency_ms_sum": latency(list(alone_lat)),
                                    "step_cpu_ms_sum": latency(list(alone_cpu)),
                                    "read_cpu_ms_per_frame_each": read_ms,
                                    "cpu_ms_per_frame": float(np.median(alone_cpu)) + n * read_ms},
             "shared_cpu_ms_per_frame": float(np.median(cpu)) + read_ms,
             "frames": len(rows)}
    return {"speed": speed, "per_object": per, "hidden_objects": hidden,
            "hidden_recovery_frames": [r["recovery_frames"] for nm in hidden for r in per[nm]["recoveries"]],
            "hidden_recovery_frames_offline": [r["recovery_frames"] for nm in hidden
                                               for r in per[nm]["offline"]["recoveries"]],
            "others_tracking_throughout": all(per[nm]["not_tracking_frames"] == 0 for nm in others),
            "others_tracking_throughout_offline": all(offline[nm]["not_tracking_frames"] == 0 for nm in others),
            "recovery_sharing": sharing,
            "recording": {"path": str(rec), "frames": n_frames, "objects": names,
                          "full_occlusion": {nm: meta["objects"][nm]["full_occlusion"] for nm in names}}}
