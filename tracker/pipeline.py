"""The main job: Source -> (register once) -> Tracker -> sinks. `any6d run` and the demo use it.

Several objects (`objects:` in the config, or repeated `--object NAME ...` groups) share the source, the
frame loop, the renderer and the refiner session: each is registered on the same anchor frame (or loaded),
then a MultiTracker steps them all on every frame and every sink gets one estimate per object.

The loop never falls behind the camera: live and real-time sources hand over only the newest frame
and count the ones they dropped. Every sink is flushed on exit, including Ctrl-C and SIGTERM. Bad
frames (no depth, NaN depth, changed intrinsics) and a truncated recording are counted and logged;
the stream goes on.
"""
from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from devices import SourceError
from devices.stop import StopOnSignal
from tracker.core import config
from tracker.register.anchor import RegisterConfig, RegistrationError, UnitError, register
from tracker.track.fusion import FusionConfig, ModelFusion
from tracker.model.object_model import ObjectModel
from tracker.track.multi import MultiTracker
from tracker.track.tracker import Tracker, TrackerConfig
from tracker.core.types import Observation, PoseEstimate, TrackState

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SinkConfig:
    pose_log: str | None = "out/poses.jsonl"
    bop_csv: str | None = None
    tum: str | None = None
    video: str | None = "out/overlay.mp4"
    video_every: int = 1
    zenoh: bool = True
    zenoh_mode: str | None = None    # None: peer on loopback, or what zenoh_config says
    zenoh_connect: tuple[str, ...] = ()
    zenoh_listen: tuple[str, ...] = ()
    zenoh_config: str | None = None
    zenoh_port: int = 7447
    ros2: bool = False
    tracker_id: str | None = None


@dataclass(frozen=True)
class ObjectSpec:
    """One object of a run and where its model comes from: a registered model directory, or a shape and an
    anchor mask (a PNG, one label of a multi-label PNG, a box or a click) on the anchor frame."""

    name: str | None = None
    model: str | None = None
    shape: str | None = None
    mask: str | None = None           # PATH | "recording"
    label: int | None = None          # the object's id in a multi-label mask PNG (as BOP's visible masks)
    bbox: tuple[int, int, int, int] | None = None
    click: tuple[int, int] | None = None
    obj_id: int | None = None         # its obj_id in the BOP results CSV


@dataclass(frozen=True)
class PipelineConfig:
    source: str = "synthetic:demo"
    realtime: bool = False
    loop: bool = False                # replay only: start again at the end (soak runs)
    object: str | None = None
    model: str | None = None          # a registered model directory
    shape: str | None = None          # mesh:PATH | cad:PATH | depth (register on the first frame)
    mask: str | None = None           # PATH | "recording" (the source's anchor mask)
    bbox: tuple[int, int, int, int] | None = None
    click: tuple[int, int] | None = None
    label: int | None = None          # with mask: PATH, the object's id in a multi-label PNG
    obj_id: int | None = None         # BOP obj_id in the results CSV
    objects: tuple[ObjectSpec, ...] = ()  # several objects; the one-object keys above are then not used
    refiner_model: str | None = None
    threads: int = 0
    max_frames: int | None = None
    register_retries: int = 30
    save_model: str | None = "out/model"
    progress: bool = True
    tracker: TrackerConfig = TrackerConfig()
    register: RegisterConfig = RegisterConfig()
    fusion: FusionConfig = FusionConfig()   # grows model-free (depth, mesh:) models while tracking
    sinks: SinkConfig = SinkConfig()


def load_config(path: str | Path | None, overrides: dict[str, Any] | None = None) -> PipelineConfig:
    """The run's config from a YAML file (None: the defaults); unknown keys are a ConfigError."""
    cfg = config.load(PipelineConfig, path, overrides)
    return replace(cfg, objects=object_list(cfg.objects, str(path) if path is not None else "config"))


def object_list(raw, where: str = "config") -> tuple[ObjectSpec, ...]:
    """The `objects:` list of a config: [{name, model | shape, mask [label] | bbox | click, obj_id}, ...]."""
    if not raw:
        return ()
    if not isinstance(raw, (list, tuple)) or not all(isinstance(d, (dict, ObjectSpec)) for d in raw):
        raise config.ConfigError(f"{where}: objects must be a list of mappings (name, shape or model, mask ...)")
    specs = tuple(d if isinstance(d, ObjectSpec) else config.from_mapping(ObjectSpec, d, where, f"objects[{i}].")
                  for i, d in enumerate(raw))
    names = [s.name for s in specs]
    for i, o in enumerate(specs):
        if not o.name:
            raise config.ConfigError(f"{where}: objects[{i}]: needs a name")
        if not o.model and not o.shape:
            raise config.ConfigError(f"{where}: object {o.name!r}: give a model (a registered model directory) "
                                     "or a shape")
        if sum(v is not None for v in (o.mask, o.bbox, o.click)) > 1:
            raise config.ConfigError(f"{where}: object {o.name!r}: give one of mask, bbox and click")
        if o.label is not None and o.mask in (None, "recording"):
            raise config.ConfigError(f"{where}: object {o.name!r}: label {o.label} needs mask: a multi-label PNG")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise config.ConfigError(f"{where}: objects: names must be unique, {repeated} repeated")
    return specs


def object_specs(cfg: PipelineConfig) -> list[ObjectSpec]:
    """The run's objects: the `objects:` list, or the one object of the top-level keys."""
    if cfg.objects:
        return list(cfg.objects)
    return [ObjectSpec(cfg.object, cfg.model, cfg.shape, cfg.mask, cfg.label, cfg.bbox, cfg.click, cfg.obj_id)]


@dataclass
class RunStats:
    frames: int = 0
    dropped: int = 0
    bad_frames: int = 0               # unreadable input frames the source skipped (missing, cut short, corrupt)
    bad_frame_paths: list = field(default_factory=list)  # the first few of them
    tracker_stats: Any = None         # the run's TrackerStats, which counts the bad-depth frames
    ended_early: str | None = None    # why the stream stopped before its end (source error, truncated recording)
    unpaired: dict = field(default_factory=dict)  # bag replays: colour / depth messages left without a partner
    intrinsics_changes: int = 0
    register_failures: int = 0
    source_errors: int = 0
    states: dict = field(default_factory=lambda: {s.value: 0 for s in TrackState})
    latencies_ms: list = field(default_factory=list)
    stages_ms: dict = field(default_factory=dict)
    add_m: list = field(default_factory=list)
    adds_m: list = field(default_factory=list)
    started: float = field(default_factory=time.monotonic)
    interrupted: bool = False
    register_s: float | None = None   # the first-frame registration, on the loop
    dropped_at_register: int = 0      # source drops counted when tracking began
    per_object: dict = field(default_factory=dict)  # several objects: name -> {states, latency_ms, add_m, adds_m}

    @property
    def bad_depth_frames(self) -> int:
        """Readable frames whose depth was all zero or NaN (the tracker's count)."""
        return self.tracker_stats.bad_frames if self.tracker_stats is not None else 0

    def fps(self) -> float:
        return self.frames / max(time.monotonic() - self.started, 1e-9)

    def published_fraction(self) -> float:
        """Poses published (LOST included) over frames that arrived after registration."""
        arrived = self.frames + self.dropped - self.dropped_at_register
        return self.frames / arrived if arrived else 1.0


def make_sinks(cfg: SinkConfig, out_objects: list[str], bop_obj_ids: dict[str, int] | None = None):
    from tracker.sinks.posefile import PoseLogSink, assign_obj_ids
    sinks = []
    if cfg.pose_log:
        Path(cfg.pose_log).parent.mkdir(parents=True, exist_ok=True)
        # every object its own obj_id (the sidecar next to the CSV says which is which; tracker/eval reads it)
        ids = assign_obj_ids(out_objects, bop_obj_ids) if out_objects else bop_obj_ids
        sinks.append(PoseLogSink(cfg.pose_log, bop_path=cfg.bop_csv, tum_path=cfg.tum, bop_obj_ids=ids))
    if cfg.video:
        from tracker.sinks.overlay import OverlayVideoSink
        Path(cfg.video).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(OverlayVideoSink(cfg.video, every=cfg.video_every))
    if cfg.zenoh:
        from tracker.sinks.zenoh import Ros2Config, ZenohSink, ZenohSinkConfig
        from tracker.wire.zenoh_config import ZenohSettings
        settings = ZenohSettings(mode=cfg.zenoh_mode, connect=tuple(cfg.zenoh_connect), listen=tuple(cfg.zenoh_listen),
                                 config_file=cfg.zenoh_config, port=cfg.zenoh_port)
        zc = ZenohSinkConfig(objects=tuple(out_objects), ros2=Ros2Config() if cfg.ros2 else None,
                             **({"tracker_id": cfg.tracker_id} if cfg.tracker_id else {}))
        sinks.append(ZenohSink(zc, settings=settings))
    return sinks


def anchor_mask(cfg: PipelineConfig | ObjectSpec, frame) -> np.ndarray | None:
    from tracker.register.masks import load_label_mask, load_mask, mask_from_bbox, mask_from_click
    K = frame.intrinsics.K
    if cfg.mask == "recording":
        own = (frame.extras or {}).get("masks") or {}  # a multi-object recording: one mask per object
        name = getattr(cfg, "name", None) or getattr(cfg, "object", None)
        return own[name] if name in own else frame.mask
    if cfg.mask and cfg.label is not None:
        return load_label_mask(cfg.mask, frame.depth.shape, cfg.label)
    if cfg.mask:
        return load_mask(cfg.mask, frame.depth.shape)
    if cfg.bbox:
        return mask_from_bbox(frame.depth, K, cfg.bbox)
    if cfg.click:
        return mask_from_click(frame.depth, K, cfg.click)
    return frame.mask


class Pipeline:
    """Wires a source, the registration, the tracker and the sinks together for one object or several."""

    def __init__(self, cfg: PipelineConfig, source=None, sinks=None, refiner=None):
        self.cfg = cfg
        self.specs = object_specs(cfg)
        self.stats = RunStats()
        self._source = source
        self._sinks = sinks
        self._refiner = refiner
        self.models: list[ObjectModel | None] = [None] * len(self.specs)  # registered or loaded, one per spec
        self._anchors: list[tuple[np.ndarray, int] | None] = [None] * len(self.specs)
        self.tracker: Tracker | MultiTracker | None = None  # a Tracker for one object, a MultiTracker for several
        self._gt_points: dict[str, np.ndarray] = {}
        self._model_in_gt: dict[str, np.ndarray] = {}

    @property
    def model(self) -> ObjectModel | None:
        """The object's model in a one-object run."""
        return self.models[0] if len(self.specs) == 1 else None

    def _open(self):
        from tracker.sim.synthetic import open_source
        if self._source is not None:
            return self._source
        opts = {"loop": True} if self.cfg.loop else {}
        return open_source(self.cfg.source, realtime=self.cfg.realtime, **opts)

    def _refiner_or_none(self):
        if not self.cfg.tracker.use_refiner:
            return None
        if self._refiner is None:
            from tracker.stage.refiner import Refiner
            self._refiner = Refiner(self.cfg.refiner_model, threads=self.cfg.threads or None)
        return self._refiner

    def _save_path(self, i: int) -> str | None:
        """Where object i's model is saved: save_model itself, or save_model/<name> with several objects."""
        if not self.cfg.save_model or len(self.specs) == 1:
            return self.cfg.save_model
        return str(Path(self.cfg.save_model) / self.specs[i].name)

    def _start(self, frame) -> bool:
        """Register on this frame every object that has no model yet; once all have one, start tracking."""
        for i, model in enumerate(self.models):
            if model is None:
                self._register(i, frame)
            elif self._anchors[i] is None:
                if model.T_anchor is None:
                    raise RegistrationError(f"the model of {model.name} has no anchor pose to start from")
                self._anchors[i] = (model.T_anchor, frame.stamp_ns)
        if any(m is None for m in self.models):
            return False
        trackers = [self._make_tracker(m) for m in self.models]
        for tr, (T, stamp_ns) in zip(trackers, self._anchors):
            tr.init(T, stamp_ns)
        self.tracker = trackers[0] if len(trackers) == 1 else MultiTracker({m.name: t for m, t in
                                                                             zip(self.models, trackers)})
        self.stats.tracker_stats = self.tracker.stats
        return True

    def _register(self, i: int, frame) -> bool:
        from tracker.model.shape import parse_shape
        cfg, spec = self.cfg, self.specs[i]
        try:
            mask = anchor_mask(spec, frame)
            if mask is None:
                raise RegistrationError("no anchor mask: pass --mask, --bbox or --click (or a model)")
            reg = register(Observation.of(frame.rgb, frame.depth, frame.intrinsics.K, mask), parse_shape(spec.shape),
                           self._refiner_or_none(), cfg.register, name=spec.name, stamp_ns=frame.stamp_ns)
        except UnitError:
            raise  # the user's mesh is in the wrong unit: no later frame will fix that
        except (RegistrationError, ValueError) as e:
            self.stats.register_failures += 1
            log.warning("frame %d: registration%s failed (%s); trying the next frame", frame.index,
                        f" of {spec.name}" if len(self.specs) > 1 else "", e)
            return False
        self.models[i] = reg.model
        self._anchors[i] = (reg.T_cam_obj, frame.stamp_ns)
        self.stats.register_s = (self.stats.register_s or 0.0) + reg.timings_s.get("total", 0)
        log.info("registered %s on frame %d in %.2f s (confidence %.2f, extents %s mm)", reg.model.name, frame.index,
                 reg.timings_s.get("total", 0), reg.confidence, np.round(reg.model.extents * 1000, 1).tolist())
        if self._save_path(i):
            reg.model.save(self._save_path(i))
        return True

    def _make_tracker(self, model: ObjectModel) -> Tracker:
        """A tracker for `model`; model-free shapes (depth, mesh:) also get online fusion. Trackers made with
        one refiner share its renderer and ONNX session."""
        refiner = self._refiner_or_none()
        fusion = None
        if self.cfg.fusion.enabled and model.provenance.get("shape_source") in ("depth", "mesh"):
            fusion = ModelFusion(model, self.cfg.fusion, prepare=Tracker.prepare_model)
        tcfg = self.cfg.tracker
        if tcfg.recovery == "worker" and not self._paced():
            # an unpaced replay hands over the next frame as soon as the last is done: a search on the worker
            # would see a 45-frame occlusion pass in 20 ms, so each LOST frame waits for its search instead
            tcfg = replace(tcfg, recovery="wait")
        return Tracker(model, refiner, tcfg, fusion=fusion)

    def _trackers(self) -> list[Tracker]:
        if self.tracker is None:
            return []
        return list(self.tracker.trackers.values()) if isinstance(self.tracker, MultiTracker) else [self.tracker]

    def _step(self, frame) -> list[PoseEstimate]:
        out = self.tracker.step(frame)
        return list(out.values()) if isinstance(out, dict) else [out]

    def _paced(self) -> bool:
        """Frames arrive on a clock (a live camera, or a replay with --realtime)."""
        return self.cfg.realtime or self.cfg.source.split(":", 1)[0] == "oak" or self._source is not None

    def _finish_fusion(self) -> None:
        """Fold in what is queued, save the grown models, and stop the fusion threads."""
        for i, tracker in enumerate(self._trackers()):
            fusion = tracker.fusion
            if fusion is None:
                continue
            try:
                model = fusion.flush()
                if self._save_path(i) and model.version > 0:
                    model.save(self._save_path(i))
                    log.info("saved the fused model v%d (%s)", model.version, fusion.stats)
            finally:
                fusion.close()

    def run(self) -> RunStats:
        from tracker.stage.threads import pin_threads
        pin_threads()
        for i, spec in enumerate(self.specs):
            if spec.model:
                model = ObjectModel.load(spec.model)
                self.models[i] = replace(model, name=spec.name) if spec.name else model
        with StopOnSignal("stopping after this frame") as stop:
            try:
                return self._run(stop)
            finally:
                if self.tracker is not None:
                    self.tracker.close()   # the recovery workers stop with the loop

    def _run(self, stop: StopOnSignal) -> RunStats:
        cfg = self.cfg
        st = self.stats
        sinks = self._sinks
        source = None
        last_status = 0.0
        intr = None
        mark_drops = False
        try:
            source = self._open()
            if sinks is None:
                names = [m.name if m is not None else s.name for m, s in zip(self.models, self.specs)]
                obj_ids = {n: s.obj_id for n, s in zip(names, self.specs) if n and s.obj_id is not None}
                sinks = make_sinks(cfg.sinks, [n for n in names if n], obj_ids or None)
            total = getattr(source, "length", None)
            it = iter(source)
            while not stop.event.is_set():
                try:
                    frame = next(it)
                except StopIteration:
                    if getattr(source, "truncated", False):
                        st.ended_early = "the recording is truncated"
                    break
                except SourceError as e:
                    st.source_errors += 1
                    st.ended_early = f"source error: {e}"
                    log.error("source error, ending the stream: %s", e)
                    break
                if intr is not None and frame.intrinsics != intr:
                    st.intrinsics_changes += 1
                    log.warning("frame %d: intrinsics changed (%s -> %s)", frame.index, intr, frame.intrinsics)
                intr = frame.intrinsics
                if self.tracker is None:
                    if not self._start(frame):
                        if st.register_failures >= cfg.register_retries:
                            log.error("registration failed on %d frames; giving up", st.register_failures)
                            break
                        continue
                    for s in sinks:
                        if hasattr(s, "set_model"):
                            for m in self.models:
                                s.set_model(m)
                    mark_drops = True
                elif mark_drops:
                    # frames that went stale while the first frame was being registered arrived before
                    # tracking began: the source counts them on the first frame after registration
                    st.dropped_at_register = getattr(source, "dropped", 0)
                    mark_drops = False
                t0 = time.perf_counter()
                bad_before = st.bad_depth_frames
                ests = self._step(frame)
                if st.bad_depth_frames != bad_before:
                    if st.bad_depth_frames in (1, 10, 100) or st.bad_depth_frames % 1000 == 0:
                        log.warning("frame %d: depth is all zero or has NaN (%d such frames so far)",
                                    frame.index, st.bad_depth_frames)
                t_track = time.perf_counter()
                for est in ests:
                    for s in sinks:
                        s.write(est, frame)
                io_ms = (time.perf_counter() - t_track) * 1e3
                lat = (time.perf_counter() - t0) * 1e3
                est_stages: dict[str, float] = {}
                for est in ests:  # several objects: each stage's time summed over them
                    for k, v in est.stages_ms.items():
                        est_stages[k] = est_stages.get(k, 0.0) + v
                est_stages["io"] = io_ms
                self._account(ests, frame, lat, est_stages)
                self._source_counts(source)
                now = time.monotonic()
                if now - last_status > 1.0:
                    status = self.status()
                    for s in sinks:
                        s.update_status(status)
                    last_status = now
                if cfg.progress:
                    self._progress(total, ests)
                if cfg.max_frames and st.frames >= cfg.max_frames:
                    break
            st.interrupted = stop.event.is_set()
        finally:
            if source is not None:
                self._source_counts(source)
            if cfg.progress:
                sys.stderr.write("\n")
            self._finish_fusion()
            for s in sinks or []:
                try:
                    s.update_status(self.status(final=True))
                    s.close()
                except Exception as e:  # one failing sink must not keep the others from flushing
                    log.error("closing sink %s failed: %s", type(s).__name__, e)
            if source is not None and self._source is None:
                source.close()
        return st

    def _source_counts(self, source) -> None:
        st = self.stats
        st.dropped = getattr(source, "dropped", 0)
        st.bad_frames = getattr(source, "bad_frames", 0)
        st.bad_frame_paths = list(getattr(source, "bad_frame_paths", ()))
        st.unpaired = {k: getattr(source, k) for k in ("unpaired_rgb", "unpaired_depth") if hasattr(source, k)}

    def _account(self, ests: list[PoseEstimate], frame, lat_ms: float, stages: dict) -> None:
        st = self.stats
        st.frames += 1
        st.latencies_ms.append(lat_ms)
        for k, v in stages.items():
            st.stages_ms.setdefault(k, []).append(v)
        gts = frame.gt or {}
        several = len(self.models) > 1
        for model, est in zip(self.models, ests):
            st.states[est.state.value] = st.states.get(est.state.value, 0) + 1
            mine = st.per_object.setdefault(model.name, {"states": {}, "latency_ms": [], "add_m": [], "adds_m": []}) \
                if several else {"states": {}, "latency_ms": [], "add_m": st.add_m, "adds_m": st.adds_m}
            mine["states"][est.state.value] = mine["states"].get(est.state.value, 0) + 1
            mine["latency_ms"].append(est.latency_ms)
            gt = gts.get(model.name)
            if gt is None and len(gts) == 1 and not several:  # a single-object recording names its object its own way
                gt = next(iter(gts.values()))
            if gt is None:
                continue
            if model.name not in self._gt_points:
                self._gt_points[model.name] = model.sample_points(1000)
                # a mesh: or depth model has its own frame: tie it to the GT object's frame once, at the
                # first scored frame (the anchor), so later errors measure the tracking
                self._model_in_gt[model.name] = np.linalg.inv(gt) @ est.T_cam_obj
            from tracker.eval.metrics import add, adds
            gt_model = gt @ self._model_in_gt[model.name]
            mine["add_m"].append(add(est.T_cam_obj, gt_model, self._gt_points[model.name]))
            mine["adds_m"].append(adds(est.T_cam_obj, gt_model, self._gt_points[model.name]))

    def status(self, final: bool = False) -> dict:
        st = self.stats
        lat = st.latencies_ms[-100:]
        names = [m.name if m is not None else s.name for m, s in zip(self.models, self.specs)]
        if self.tracker is None:
            state = "INIT"
        elif isinstance(self.tracker, MultiTracker):  # the run's state is its worst object's: LOST, INIT, TRACKING
            states = {s.value for s in self.tracker.states.values()}
            state = next((s for s in ("LOST", "INIT") if s in states), "TRACKING")
        else:
            state = self.tracker.state.value
        return {"state": state, "fps": st.fps(), "frames": st.frames,
                "drops": st.dropped, "bad_frames": st.bad_frames, "bad_frame_paths": st.bad_frame_paths,
                "bad_depth_frames": st.bad_depth_frames, "ended_early": st.ended_early,
                "latency_ms": float(np.median(lat)) if lat else None,
                "device": self.cfg.source,
                "model": ",".join(map(str, names)) if len(names) > 1 else self.model.name if self.model else None,
                "uptime_s": time.monotonic() - st.started, "final": final}

    def _progress(self, total, ests: list[PoseEstimate]) -> None:
        st = self.stats
        if not sys.stderr.isatty():  # logs and CI: one line per 10% (or per 100 frames when live)
            step = max(1, (total or 1000) // 10)
            if st.frames % step:
                return
        lat = np.median(st.latencies_ms[-30:])
        if total:
            n = 30
            done = int(n * min(st.frames / total, 1))
            bar = "#" * done + "-" * (n - done)
            line = f"\r[{bar}] {st.frames}/{total} "
        else:
            line = "\r"
        if len(ests) == 1:
            est = ests[0]
            what = f"conf {est.confidence:.2f}  {est.state.value:<8}"
        else:
            what = f"{sum(e.state == TrackState.TRACKING for e in ests)}/{len(ests)} TRACKING"
        line += f"{st.fps():5.1f} fps  {lat:5.1f} ms  {what}  drops {st.dropped}"
        sys.stderr.write(line if sys.stderr.isatty() else line.lstrip("\r") + "\n")
        sys.stderr.flush()


def summary(st: RunStats) -> dict:
    from tracker.eval.metrics import auc_vocap as auc_ycbv
    lat = np.asarray(st.latencies_ms) if st.latencies_ms else np.zeros(1)
    out = {"frames": st.frames, "fps": round(st.fps(), 2), "latency_ms_p50": round(float(np.percentile(lat, 50)), 2),
           "latency_ms_p99": round(float(np.percentile(lat, 99)), 2), "states": st.states, "dropped": st.dropped,
           "bad_frames": st.bad_frames, "bad_frame_paths": st.bad_frame_paths, "bad_depth_frames": st.bad_depth_frames,
           "ended_early": st.ended_early, "register_failures": st.register_failures,
           "register_s": None if st.register_s is None else round(st.register_s, 2),
           "published_fraction_after_registration": round(st.published_fraction(), 4),
           "stages_ms_p50": {k: round(float(np.median(v)), 2) for k, v in st.stages_ms.items()}}
    if st.unpaired:
        out["unpaired"] = st.unpaired
    if st.add_m:
        out["add_auc"] = round(float(auc_ycbv(np.asarray(st.add_m))), 2)
        out["adds_auc"] = round(float(auc_ycbv(np.asarray(st.adds_m))), 2)
        out["add_mm_median"] = round(float(np.median(st.add_m)) * 1000, 2)
    if st.per_object:
        out["per_object"] = {}
        for name, o in st.per_object.items():
            out["per_object"][name] = {"states": o["states"],  # latency: the object's own step
                                       "latency_ms_p50": round(float(np.median(o["latency_ms"])), 2)}
            if o["add_m"]:
                out["per_object"][name].update(
                    add_auc=round(float(auc_ycbv(np.asarray(o["add_m"]))), 2),
                    adds_auc=round(float(auc_ycbv(np.asarray(o["adds_m"]))), 2),
                    add_mm_median=round(float(np.median(o["add_m"])) * 1000, 2))
    return out
