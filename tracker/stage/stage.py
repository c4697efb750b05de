"""One stage - refine (ONNX refiner) -> polish (sparse or dense) -> score - for every caller.

Registration, estimate, tracking and recovery all build a `Stage` for one object model (the renderer
and the refiner session are injected, so several objects share them) and call `Stage.run` on one
`Observation`. The refiner on/off, the polish kind and its quick (triage) settings live here once.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from tracker.stage.crop import crop_image, crop_windows
from tracker.stage.icp import IcpConfig, icp
from tracker.stage.refiner import Refiner
from tracker.stage.render import Renderer, default_renderer
from tracker.stage.score import ScoreConfig, score_poses
from tracker.stage.sparse import (SparseConfig, ViewSphere, sparse_polish, sparse_polish_many, sparse_score,
                                   view_sphere)
from tracker.stage.threads import LOOP_GATE
from tracker.stage.twins import revolution_axis, twin_transforms, without_spin
from tracker.core.types import Observation

_UNSET = object()   # Stage._axis not looked for yet

# a quick (triage) polish: many hypotheses a few degrees off each need only a few steps to rank alike
QUICK_ICP = IcpConfig(iterations=5, max_points=300, S=48)
QUICK_SPARSE_ITERATIONS = 3


@dataclass(frozen=True)
class StageConfig:
    use_refiner: bool = True       # the one switch: a Stage given a refiner session uses it only when on
    refine_iters: int = 2
    use_polish: bool = True
    polish: str = "sparse"         # "sparse" (view-sphere points) | "dense" (rendered crops, ICP)
    use_colour: bool = True        # texture terms inside the polish
    icp_iterations: int = IcpConfig.iterations
    point_weight: float = 0.0      # dense polish: point-to-point share (holds a face from sliding along itself)
    # whether the refiner may turn a body of revolution about its axis: the shape does not show that turn, and
    # the refiner's guess of it is noise that the score cannot catch (a can spun 40 deg after a re-acquisition);
    # off, that turn is left to the polish's print term
    refiner_spin: bool = True

    def __post_init__(self):
        if self.polish not in ("sparse", "dense"):
            raise ValueError(f"polish must be one of ('sparse', 'dense'), not {self.polish!r}")


@dataclass(frozen=True)
class StageResult:
    poses: np.ndarray                      # N x 4 x 4
    scores: np.ndarray | None              # N, or None when not scored
    ms: dict = field(default_factory=dict)  # per step: refine, refiner_*, icp, score, score_dense


SPARSE_FEW_POINTS = 40   # of the closest view's ~240 points in the image: the sparse score is re-checked densely


def mask_iou(model, T: np.ndarray, mask: np.ndarray, K: np.ndarray, renderer: Renderer, S: int = 64) -> np.ndarray:
    """Silhouette IoU of the model at each pose with the given mask, compared in each pose's crop."""
    win = crop_windows(T, K, model.diameter, 1.5)
    ren = renderer.render(model.mesh, T, K, window=win, size=(S, S), image_size=(mask.shape[1], mask.shape[0]))
    out = np.zeros(len(T))
    m8 = mask.astype(np.uint8)
    for i in range(len(win)):
        obs = crop_image(m8, win[i], S) > 0
        r = ren.mask[i]
        out[i] = (r & obs).sum() / max((r | obs).sum(), 1)
    return out


def _gated(fn):
    """fn, called after giving way to a frame loop's step when on a background thread (one pose per call)."""
    LOOP_GATE.give_way()
    return fn


def _add(ms: dict, key: str, t0: float) -> None:
    ms[key] = ms.get(key, 0.0) + (time.perf_counter() - t0) * 1e3


class Stage:
    """Refine, polish and score pose hypotheses of one object model against one Observation."""

    def __init__(self, model, cfg: StageConfig = StageConfig(), refiner: Refiner | None = None,
                 renderer: Renderer | None = None, views: ViewSphere | None = None,
                 sparse_cfg: SparseConfig = SparseConfig(), counts: dict | None = None, axis=_UNSET):
        """axis (optional): the model's axis of revolution or None, when made ahead (else found on first use)."""
        self.model = model
        self.cfg = cfg
        self.refiner = refiner if cfg.use_refiner else None
        self.renderer = renderer or (refiner.renderer if refiner is not None else default_renderer())
        self.sparse_cfg = sparse_cfg
        self._views = views
        self.counts = {"dense": 0} if counts is None else counts   # poses scored densely (shared by copies)
        self._axis = axis

    @property
    def views(self) -> ViewSphere:
        """The sparse view sphere, built on first use (~1 s per mesh)."""
        if self._views is None:
            self._views = view_sphere(self.model, self.sparse_cfg, self.renderer)
        return self._views

    @property
    def axis(self):
        """The model's axis of revolution (object frame: unit axis, a point on it), or None; found on first use."""
        if self._axis is _UNSET:
            self._axis = revolution_axis(*twin_transforms(self.model.mesh))
        return self._axis

    def with_model(self, model, views: ViewSphere | None = None, axis=_UNSET) -> "Stage":
        """The same stage (config, refiner, renderer) for another model, e.g. a rescaled or grown one; views and
        axis (the model's axis of revolution or None), when given, were made for that model ahead."""
        return Stage(model, self.cfg, self.refiner, self.renderer, views, self.sparse_cfg, self.counts, axis)

    # ------------------------------------------------------------------ the verb
    def run(self, obs: Observation, poses: np.ndarray, refine_iters: int | None = None, quick: bool = False, score: str | None = "dense", near: tuple[float, ...] = (),
            margin: float = 0.1, ms: dict | None = None, colour: bool | None = None) -> StageResult:
        """Refine (refine_iters, default the config's; 0 skips), polish (when the config has it on; quick and
        colour as in `polish`), then score ("dense", "sparse", or None) poses N x 4 x 4 (or one 4 x 4).
        `ms` (optional) is a dict the steps' milliseconds are added to; the result carries it."""
        ms = {} if ms is None else ms
        T = np.asarray(poses, dtype=np.float64)
        T = T[None] if T.ndim == 2 else T
        T = self.refine(obs, T, self.cfg.refine_iters if refine_iters is None else refine_iters, ms)
        if self.cfg.use_polish:
            T = self.polish(obs, T, quick=quick, ms=ms, colour=colour)
        sc = None if score is None else self.score(obs, T, dense=score == "dense", near=near, margin=margin, ms=ms)
        return StageResult(T, sc, ms)

    # ------------------------------------------------------------------ its steps
    def refine(self, obs: Observation, T: np.ndarray, iters: int, ms: dict | None = None) -> np.ndarray:
        if self.refiner is None or iters <= 0:
            return T
        ms = {} if ms is None else ms
        LOOP_GATE.give_way()
        t = time.perf_counter()
        before = dict(self.refiner.timings)
        T_in = T
        T = self.refiner.refine(self.model, obs.rgb, obs.depth, obs.K, T, iterations=iters)
        if not self.cfg.refiner_spin and (axis := self.axis) is not None:
            T = without_spin(T_in, T, axis)
        for k, v in self.refiner.timings.items():
            ms[f"refiner_{k}"] = ms.get(f"refiner_{k}", 0.0) + (v - before[k]) * 1e3
        _add(ms, "refine", t)
        return T

    def polish(self, obs: Observation, T: np.ndarray, quick: bool = False, ms: dict | None = None,
               kind: str | None = None, colour: bool | None = None, iterations: int | None = None,
               points: int | None = None) -> np.ndarray:
        """Polish poses N x 4 x 4 (ungated: `run` checks use_polish). kind overrides the config's polish;
        colour (default: the config's use_colour) lets the texture in; iterations/points: sparse only."""
        ms = {} if ms is None else ms
        t = time.perf_counter()
        rgb = obs.rgb if (self.cfg.use_colour if colour is None else colour) else None
        if (kind or self.cfg.polish) == "sparse":
            its = QUICK_SPARSE_ITERATIONS if quick and iterations is None else iterations
            if points is not None and len(T) > 1:   # a triage of many poses on few points: all at once
                out = _gated(sparse_polish_many)(self.model, obs.depth, obs.K, T, self.sparse_cfg, rgb=rgb,
                                                 vs=self.views, iterations=its or self.sparse_cfg.iterations,
                                                 points=points)
            else:
                out = np.stack([_gated(sparse_polish)(self.model, obs.depth, obs.K, h, self.sparse_cfg, rgb=rgb,
                                                      vs=self.views, iterations=its, points=points).T for h in T])
        else:
            icp_cfg = QUICK_ICP if quick else IcpConfig(iterations=self.cfg.icp_iterations)
            icp_cfg = replace(icp_cfg, point_weight=self.cfg.point_weight)
            out = np.stack([_gated(icp)(self.model, obs.depth, obs.K, h, icp_cfg, self.renderer, obs_mask=obs.mask,
                                        rgb=rgb).T for h in T])
        _add(ms, "icp", t)
        return out

    def score(self, obs: Observation, T: np.ndarray, dense: bool = True, near: tuple[float, ...] = (),
              margin: float = 0.1, ms: dict | None = None, occluded: bool = False) -> np.ndarray:
        """Confidence per pose. Dense: render and compare (times the silhouette IoU with obs.mask when
        there is one). Sparse: on the view sphere's points, re-checked densely where it sits within
        `margin` of one of the `near` thresholds. `occluded`: the confidence that excuses an occluder the
        depth shows in front of the pose (tracker/stage/occlusion.py), for the decisions that may."""
        ms = {} if ms is None else ms
        T = np.asarray(T)
        T = T[None] if T.ndim == 2 else T
        if dense:
            return self._dense(obs, T, ms, occluded)
        t = time.perf_counter()
        key = "occluded" if occluded else "confidence"
        ss = [_gated(sparse_score)(self.model, obs.rgb, obs.depth, obs.K, x, self.sparse_cfg, self.views) for x in T]
        s = np.array([getattr(x, key) for x in ss])
        _add(ms, "score", t)
        # ...and one with too few of its points in the image to judge (an object mostly past the edge), which the
        # dense score judges on its crop cut to the image
        close = np.array([bool(near) and (min(abs(v - th) for th in near) < margin or x.points < SPARSE_FEW_POINTS)
                          for v, x in zip(s, ss)])
        if close.any():
            s[close] = self._dense(obs, T[close], ms, occluded)
        return s

    def _dense(self, obs: Observation, T: np.ndarray, ms: dict, occluded: bool = False) -> np.ndarray:
        return self.dense_pair(obs, T, ms)[1 if occluded else 0]

    def dense_pair(self, obs: Observation, T: np.ndarray, ms: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The dense confidence per pose (N x 4 x 4) and, from the same render, the one with an occluder the
        depth shows in front excused."""
        ms = {} if ms is None else ms
        LOOP_GATE.give_way()
        t = time.perf_counter()
        sc = score_poses(self.model, obs.rgb, obs.depth, obs.K, T, ScoreConfig(), self.renderer)
        s, occ = np.array([x.confidence for x in sc]), np.array([x.occluded for x in sc])
        if obs.mask is not None:
            iou = mask_iou(self.model, T, obs.mask, obs.K, self.renderer)
            s, occ = s * iou, occ * iou
        self.counts["dense"] += len(T)
        _add(ms, "score_dense", t)
        return s, occ
