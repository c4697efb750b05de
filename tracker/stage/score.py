"""Absolute render-and-compare confidence in [0, 1] for a pose, comparable across frames.

Inside the crop the rendered object is compared with the observation pixel by pixel:
- depth: a pixel is consistent when |d_obs - d_ren| < tau, occluded when the observation is in front,
  contradicting when we see *behind* where the surface should be (the pose is wrong there);
- visibility: enough consistent pixels, relative to the rendered silhouette;
- normals: observed normals (from depth gradients) agree with rendered ones;
- colour: `tracker.stage.twins.appearance_crop` over consistent pixels: locally normalised cross-correlation
  of the blurred colour channels (robust to exposure, white balance, shading and blur), the same term
  that decides between symmetric twins.
- separation: just outside the silhouette, the observed surface does not continue at the same depth.
`confidence()` combines them (the sparse score, tracker/stage/sparse.py, uses the same formula):
depth_ratio * visibility * (0.2 + 0.15 normal + 0.65 colour') * (0.3 + 0.7 separation'), with
separation' = clip((separation - 0.5) / 0.4, 0, 1) and colour' = clip((lncc - 0.1) / 0.5, 0, 1) on the
rendered albedo, blended towards a neutral 0.6 as the model's texture (local grey-level contrast) vanishes.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from tracker.stage.crop import crop_inside, crop_observed, render_crops
from tracker.stage.occlusion import expected_px, in_front, known_occluded, occlusion_expected_px
from tracker.stage.render import Renderer, default_renderer
from tracker.stage.twins import TwinConfig, appearance_crop

_TWIN_CFG = TwinConfig()

# Counts below which a term has nothing to judge: the pose scores 0 (too few rendered pixels: not in
# view; too few consistent ones: no surface to compare normals and colour on).
MIN_RENDERED_PX = 10
MIN_CONSISTENT_PX = 10
MIN_RING_PX = 10              # ring pixels needed to judge separation (else it counts as full)
NORMAL_AGREE_COS = 0.8        # observed and rendered normals within ~37 deg agree (depth-gradient noise)
RING_PX = 5                   # the separation ring: this kernel's dilation of the silhouette, minus it
CONTINUE_TAU = 0.5            # a ring pixel within this x tau of the contour's depth continues the surface
# colour' ramps from chance agreement (COLOUR_FLOOR of the blurred LNCC) to full credit COLOUR_SPAN above it;
# a plain model, whose colour says nothing either way, gets the neutral UNTEXTURED_COLOUR
COLOUR_FLOOR = 0.1
COLOUR_SPAN = 0.5
UNTEXTURED_COLOUR = 0.6
# separation' ramps from half the ring continuing the surface (no credit) to 90% stepping away (full)
SEPARATION_FLOOR = 0.5
SEPARATION_SPAN = 0.4
# The appearance factor: a base share that normals and colour (which tells twins apart) add to; sums to 1
BASE_W, NORMAL_W, COLOUR_W = 0.2, 0.15, 0.65
# The separation factor: a model sitting inside a bigger surface keeps SEP_BASE; sums to 1
SEP_BASE, SEP_W = 0.3, 0.7


def depth_agreement(d_obs, d_ren, both, tau: float, n_ren: int, full_visibility: float):
    """(consistent mask, its count, depth_ratio, visibility) of observed against rendered depth where
    `both` has them: consistent within tau against contradicting (seen behind the surface), and the
    consistent share of the silhouette's n_ren (full at `full_visibility`). Dense and sparse alike."""
    diff = d_obs - d_ren
    consistent = both & (np.abs(diff) < tau)
    n_con, n_contra = int(consistent.sum()), int((both & (diff >= tau)).sum())
    return consistent, n_con, n_con / (n_con + n_contra + 1.0), min(1.0, n_con / (full_visibility * n_ren))


def occluded_visibility(n_con: int, n_expected: int, full_visibility: float) -> float:
    """The visibility with an unknown occluder's pixels excused (n_expected: `occlusion_expected_px`)."""
    return min(1.0, n_con / (full_visibility * max(n_expected, 1)))


def confidence(depth_ratio: float, visibility: float, normal: float, colour: float, texture: float,
               separation: float, colour_floor: float = COLOUR_FLOOR) -> float:
    """The score formula, shared by the dense and the sparse score (whose colour measure has its own floor)."""
    colour_f = texture * float(np.clip((colour - colour_floor) / COLOUR_SPAN, 0.0, 1.0)) + \
        (1.0 - texture) * UNTEXTURED_COLOUR
    sep_f = float(np.clip((separation - SEPARATION_FLOOR) / SEPARATION_SPAN, 0.0, 1.0))
    return depth_ratio * visibility * (BASE_W + NORMAL_W * normal + COLOUR_W * colour_f) * (SEP_BASE + SEP_W * sep_f)


@dataclass(frozen=True)
class ScoreConfig:
    S: int = 64
    crop_scale: float = 1.3
    tau_frac: float = 0.03      # depth tolerance as a fraction of the diameter
    tau_min_m: float = 0.006
    full_visibility: float = 0.5   # consistent fraction of the silhouette that earns full visibility

    def tau(self, diameter: float) -> float:
        """The depth tolerance (metres) for an object of this diameter."""
        return max(self.tau_frac * diameter, self.tau_min_m)


@dataclass(frozen=True)
class Score:
    confidence: float
    depth_ratio: float
    visibility: float
    normal: float
    colour: float
    rendered_px: int
    consistent_px: int
    separation: float = 1.0
    occluded: float = 0.0   # the confidence with an occluder the depth shows in front excused (occlusion.py)


def score_poses(model, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, T: np.ndarray,
                cfg: ScoreConfig = ScoreConfig(), renderer: Renderer | None = None) -> list[Score]:
    """Scores for poses N x 4 x 4 (or one 4 x 4) against one frame."""
    renderer = renderer or default_renderer()
    S = cfg.S
    # the window cut to the image: a pose mostly past its edge keeps the crop's resolution (a sliver of 80 px of
    # 64 x 64 left appearance too few pixels to judge colour)
    T, win, ren = render_crops(renderer, model, rgb, K, T, S, cfg.crop_scale, clip=True)
    o_rgb, o_xyz, o_valid, Ks = crop_observed(rgb, depth, K, win, S)
    tau = cfg.tau(model.diameter)
    out = []
    for i in range(len(T)):
        # the part of the object beyond the image's edge is neither seen nor expected (as in the sparse score)
        r_mask = ren.mask[i] & crop_inside(win[i], S, depth.shape)
        out.append(_score_one(ren.depth[i], ren.normals[i], ren.rgb[i], r_mask, o_xyz[i], o_rgb[i],
                              o_valid[i], tau, cfg))
    return out


def _obs_normals(xyz: np.ndarray) -> np.ndarray:
    dx = np.zeros_like(xyz)
    dy = np.zeros_like(xyz)
    dx[:, 1:-1] = xyz[:, 2:] - xyz[:, :-2]
    dy[1:-1] = xyz[2:] - xyz[:-2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    return n / np.maximum(norm, 1e-12)


def _score_one(r_depth, r_nrm, r_rgb, r_mask, o_xyz, o_rgb, o_valid, tau, cfg: ScoreConfig) -> Score:
    d_obs = o_xyz[..., 2]
    hidden = known_occluded(d_obs)
    n_ren = expected_px(r_mask, hidden)   # what another tracked object hides is not expected
    if n_ren < MIN_RENDERED_PX:
        return Score(0.0, 0.0, 0.0, 0.0, 0.0, n_ren, 0)
    both = r_mask & o_valid
    consistent, n_con, depth_ratio, visibility = depth_agreement(d_obs, r_depth, both, tau, n_ren,
                                                                 cfg.full_visibility)
    n_exp = occlusion_expected_px(r_mask, hidden, in_front(d_obs, r_depth, both, hidden, tau))
    if n_con < MIN_CONSISTENT_PX:
        return Score(0.0, depth_ratio, visibility, 0.0, 0.0, n_ren, n_con)
    on = _obs_normals(o_xyz)
    cosang = np.abs(np.sum(on[consistent] * r_nrm[consistent], axis=1))
    normal = float(np.mean(cosang > NORMAL_AGREE_COS))
    # colour: the same exposure / white-balance / shading-robust comparison that decides symmetric twins
    app = appearance_crop(r_rgb, r_mask, o_rgb, consistent, _TWIN_CFG)
    colour, texture = app.score, app.texture
    # just outside the silhouette the observation should step away (background) or towards us
    # (occluder); a surface that continues at the same depth means the model sits inside a bigger one
    kernel = np.ones((RING_PX, RING_PX), np.uint8)
    ring = cv2.dilate(r_mask.astype(np.uint8), kernel) > 0
    ring &= ~r_mask & o_valid
    if ring.sum() >= MIN_RING_PX:
        near_d = cv2.dilate(np.where(r_mask, r_depth, 0).astype(np.float32), kernel)
        cont = np.abs(d_obs[ring] - near_d[ring]) < tau * CONTINUE_TAU
        separation = 1.0 - float(cont.mean())
    else:
        separation = 1.0
    conf = confidence(depth_ratio, visibility, normal, colour, texture, separation)
    occ = confidence(depth_ratio, occluded_visibility(n_con, n_exp, cfg.full_visibility), normal, colour, texture,
                     separation)
    return Score(float(conf), float(depth_ratio), float(visibility), normal, colour, n_ren, n_con, separation,
                 float(max(occ, conf)))
