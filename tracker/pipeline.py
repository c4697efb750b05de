"""The main job: Source -> (register once) -> Tracker -> sinks. `any6d run` and the demo use it.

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
from tracker.core import config
from devices.stop import StopOnSignal
from tracker.register.anchor import RegisterConfig, RegistrationError, UnitError, register
from tracker.track.fusion import FusionConfig, ModelFusion
from tracker.model.object_model import ObjectModel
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
    return config.load(PipelineConfig, path, overrides)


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


def make_sinks(cfg: SinkConfig, out_objects: list[str]):
    from tracker.sinks.posefile import PoseLogSink
    sinks = []
    if cfg.pose_log:
        Path(cfg.pose_log).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(PoseLogSink(cfg.pose_log, bop_path=cfg.bop_csv, tum_path=cfg.tum))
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


def anchor_mask(cfg: PipelineConfig, frame) -> np.ndarray | None:
    from tracker.register.masks import load_mask, mask_from_bbox, mask_from_click
    K = frame.intrinsics.K
    if cfg.mask == "recording":
        return frame.mask
    if cfg.mask:
        return load_mask(cfg.mask, frame.depth.shape)
    if cfg.bbox:
        return mask_from_bbox(frame.depth, K, cfg.bbox)
    if cfg.click:
        return mask_from_click(frame.depth, K, cfg.click)
    return frame.mask


class Pipeline:
    """Wires a source, the registration, the tracker and the sinks together for one object."""

    def __init__(self, cfg: PipelineConfig, source=None, sinks=None, refiner=None):
        self.cfg = cfg
        self.stats = RunStats()
        self._source = source
        self._sinks = sinks
        self._refiner = refiner
        self.model: ObjectModel | None = None
        self.tracker: Tracker | None = None
        self._gt_points = None
        self._model_in_gt = np.eye(4)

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

    def _register(self, frame) -> bool:
        from tracker.model.shape import parse_shape
        cfg = self.cfg
        try:
            mask = anchor_mask(cfg, frame)
            if mask is None:
                raise RegistrationError("no anchor mask: pass --mask, --bbox or --click (or a model)")
            reg = register(Observation.of(frame.rgb, frame.depth, frame.intrinsics.K, mask), parse_shape(cfg.shape),
                           self._refiner_or_none(), cfg.register, name=cfg.object, stamp_ns=frame.stamp_ns)
        except UnitError:
            raise  # the user's mesh is in the wrong unit: no later frame will fix that
        except (RegistrationError, ValueError) as e:
            self.stats.register_failures += 1
            log.warning("frame %d: registration failed (%s); trying the next frame", frame.index, e)
            return False
        self.model = reg.model
        self.stats.register_s = reg.timings_s.get("total", 0)
        log.info("registered %s on frame %d in %.2f s (confidence %.2f, extents %s mm)", reg.model.name, frame.index,
                 reg.timings_s.get("total", 0), reg.confidence, np.round(reg.model.extents * 1000, 1).tolist())
        if cfg.save_model:
            reg.model.save(cfg.save_model)
        self.tracker = self._make_tracker()
        self.tracker.init(reg.T_cam_obj, frame.stamp_ns)
        return True

    def _make_tracker(self) -> Tracker:
        """A tracker for self.model; model-free shapes (depth, mesh:) also get online fusion."""
        refiner = self._refiner_or_none()
        fusion = None
        if self.cfg.fusion.enabled and self.model.provenance.get("shape_source") in ("depth", "mesh"):
            fusion = ModelFusion(self.model, self.cfg.fusion, prepare=Tracker.prepare_model)
        tcfg = self.cfg.tracker
        if tcfg.recovery == "worker" and not self._paced():
            # an unpaced replay hands over the next frame as soon as the last is done: a search on the worker
            # would see a 45-frame occlusion pass in 20 ms, so each LOST frame waits for its search instead
            tcfg = replace(tcfg, recovery="wait")
        tracker = Tracker(self.model, refiner, tcfg, fusion=fusion)
        self.stats.tracker_stats = tracker.stats
        return tracker

    def _paced(self) -> bool:
        """Frames arrive on a clock (a live camera, or a replay with --realtime)."""
        return self.cfg.realtime or self.cfg.source.split(":", 1)[0] == "oak" or self._source is not None

    def _finish_fusion(self) -> None:
        """Fold in what is queued, save the grown model, and stop the fusion thread."""
        fusion = self.tracker.fusion if self.tracker is not None else None
        if fusion is None:
            return
        try:
            model = fusion.flush()
            if self.cfg.save_model and model.version > 0:
                model.save(self.cfg.save_model)
                log.info("saved the fused model v%d (%s)", model.version, fusion.stats)
        finally:
            fusion.close()

    def run(self) -> RunStats:
        cfg = self.cfg
        from tracker.stage.threads import pin_threads
        pin_threads()
        if cfg.model:
            self.model = ObjectModel.load(cfg.model)
            if cfg.object:
                self.model = replace(self.model, name=cfg.object)
        with StopOnSignal("stopping after this frame") as stop:
            try:
                return self._run(stop)
            finally:
                if self.tracker is not None:
                    self.tracker.close()   # the recovery worker stops with the loop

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
                sinks = make_sinks(cfg.sinks, [self.model.name] if self.model else ([cfg.object] if cfg.object else []))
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
                    if self.model is not None:
                        self.tracker = self._make_tracker()
                        if self.model.T_anchor is None:
                            raise RegistrationError("the model has no anchor pose to start from")
                        self.tracker.init(self.model.T_anchor, frame.stamp_ns)
                    elif not self._register(frame):
                        if st.register_failures >= cfg.register_retries:
                            log.error("registration failed on %d frames; giving up", st.register_failures)
                            break
                        continue
                    for s in sinks:
                        if hasattr(s, "set_model"):
                            s.set_model(self.model)
                    mark_drops = True
                elif mark_drops:
                    # frames that went stale while the first frame was being registered arrived before
                    # tracking began: the source counts them on the first frame after registration
                    st.dropped_at_register = getattr(source, "dropped", 0)
                    mark_drops = False
                t0 = time.perf_counter()
                bad_before = st.bad_depth_frames
                est = self.tracker.step(frame)
                if st.bad_depth_frames != bad_before:
                    if st.bad_depth_frames in (1, 10, 100) or st.bad_depth_frames % 1000 == 0:
                        log.warning("frame %d: depth is all zero or has NaN (%d such frames so far)",
                                    frame.index, st.bad_depth_frames)
                t_track = time.perf_counter()
                for s in sinks:
                    s.write(est, frame)
                io_ms = (time.perf_counter() - t_track) * 1e3
                lat = (time.perf_counter() - t0) * 1e3
                est_stages = dict(est.stages_ms)
                est_stages["io"] = io_ms
                self._account(est, frame, lat, est_stages)
                self._source_counts(source)
                now = time.monotonic()
                if now - last_status > 1.0:
                    status = self.status()
                    for s in sinks:
                        s.update_status(status)
                    last_status = now
                if cfg.progress:
                    self._progress(total, est)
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

    def _account(self, est: PoseEstimate, frame, lat_ms: float, stages: dict) -> None:
        st = self.stats
        st.frames += 1
        st.states[est.state.value] = st.states.get(est.state.value, 0) + 1
        st.latencies_ms.append(lat_ms)
        for k, v in stages.items():
            st.stages_ms.setdefault(k, []).append(v)
        gts = frame.gt or {}
        gt = gts.get(self.model.name) if self.model else None
        if gt is None and len(gts) == 1:  # a single-object recording names its object its own way
            gt = next(iter(gts.values()))
        if gt is not None:
            if self._gt_points is None:
                self._gt_points = self.model.sample_points(1000)
                # a mesh: or depth model has its own frame: tie it to the GT object's frame once, at the
                # first scored frame (the anchor), so later errors measure the tracking
                self._model_in_gt = np.linalg.inv(gt) @ est.T_cam_obj
            from tracker.eval.metrics import add, adds
            gt_model = gt @ self._model_in_gt
            st.add_m.append(add(est.T_cam_obj, gt_model, self._gt_points))
            st.adds_m.append(adds(est.T_cam_obj, gt_model, self._gt_points))

    def status(self, final: bool = False) -> dict:
        st = self.stats
        lat = st.latencies_ms[-100:]
        return {"state": self.tracker.state.value if self.tracker else "INIT", "fps": st.fps(), "frames": st.frames,
                "drops": st.dropped, "bad_frames": st.bad_frames, "bad_frame_paths": st.bad_frame_paths,
                "bad_depth_frames": st.bad_depth_frames, "ended_early": st.ended_early,
                "latency_ms": float(np.median(lat)) if lat else None,
                "device": self.cfg.source, "model": self.model.name if self.model else None,
                "uptime_s": time.monotonic() - st.started, "final": final}

    def _progress(self, total, est: PoseEstimate) -> None:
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
        line += f"{st.fps():5.1f} fps  {lat:5.1f} ms  conf {est.confidence:.2f}  {est.state.value:<8}  drops {st.dropped}"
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
    return out
