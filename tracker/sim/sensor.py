"""The RGB-D sensor model of the realistic simulator: what a stereo / structured-light camera does to a
clean rendering.

Depth: ragged edges (lateral jitter of the depth image), the shadow band that a second viewpoint to one
side cannot see (computed from the geometry: a point is invalid when a nearer surface hides it from
the projector / second camera), axial noise sigma = k z^2 split into a per-pixel part and a spatially
smooth part, disparity quantisation, holes on grazing surfaces and speckle.
Colour: the rendering is linear; exposure and white balance, vignetting, optical blur, Poisson-Gaussian
noise (shot noise with a Gaussian approximation, plus read noise), then 8-bit sRGB encoding.

`SensorEffects` carries every strength; 0 switches an effect off. Functions take the focal length of the
real sensor (`sensor_fx`) so that crops resampled from a camera frame get the camera's pixel-scale effects.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class SensorEffects:
    shadow: float = 0.06      # m: baseline to the projector / second camera (+x side; negative: -x); 0 = off
    jitter: float = 0.5       # px (sensor): std of the lateral jitter of the depth image (ragged edges)
    axial: float = 0.004      # 1/m: axial sigma = axial * z^2
    smooth: float = 0.5       # fraction of the axial noise variance that is spatially smooth (low frequency)
    holes: float = 0.01       # fraction of speckle holes; also switches holes on grazing surfaces
    quant: float = 0.125      # disparity quantisation step, px (baseline 7.5 cm); 0 = off
    exposure: float = 0.2     # +- relative exposure drift over a sequence
    wb: float = 0.05          # +- per-channel white-balance drift over a sequence
    vignette: float = 0.3     # relative fall-off at the image corners
    blur: float = 0.8         # px (sensor): optical blur sigma
    photons: float = 600.0    # electrons at full white: shot noise ~ sqrt(signal); 0 = no shot or read noise
    read: float = 2.0         # read noise, electrons
    srgb: float = 1.0         # 1: render linear and encode sRGB; 0: shade and store display values directly

    def off(self, *names: str) -> "SensorEffects":
        from dataclasses import replace
        return replace(self, **{n: 0.0 for n in names})


NONE = SensorEffects(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)

# ---------------------------------------------------------------------------------------------- colour

_LIN_LUT = ((np.arange(256) / 255.0 + 0.055) / 1.055) ** 2.4
_LIN_LUT[:11] = np.arange(11) / 255.0 / 12.92
_LIN_LUT = _LIN_LUT.astype(np.float32)
_ENC_N = 4096
_x = np.arange(_ENC_N + 1) / _ENC_N
_ENC_LUT = np.clip(np.round(255 * np.where(_x <= 0.0031308, 12.92 * _x, 1.055 * _x ** (1 / 2.4) - 0.055)),
                   0, 255).astype(np.uint8)


def to_working(rgb_u8: np.ndarray, eff: SensorEffects) -> np.ndarray:
    """Albedo (uint8 sRGB texture values) in the working space: linear [0, 1] with srgb on, else value/255."""
    if eff.srgb:
        return _LIN_LUT[rgb_u8]
    return rgb_u8.astype(np.float32) / 255.0


def encode(img: np.ndarray, eff: SensorEffects) -> np.ndarray:
    """Working-space image in [0, 1] -> uint8 (sRGB-encoded with srgb on)."""
    if eff.srgb:
        idx = np.clip(img * _ENC_N + 0.5, 0, _ENC_N).astype(np.int32)
        return _ENC_LUT[idx]
    return np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)


_VIG: dict = {}


def vignetting(w: int, h: int, strength: float, cx: float | None = None, cy: float | None = None,
               half_diag: float | None = None) -> np.ndarray:
    """1 at the optical centre falling to 1 - strength at the corners (cos^4-like, r^2 + r^4 profile)."""
    key = (w, h, strength, cx, cy, half_diag)
    if key not in _VIG:
        cx = (w - 1) / 2 if cx is None else cx
        cy = (h - 1) / 2 if cy is None else cy
        half_diag = half_diag or np.hypot(w / 2, h / 2)
        u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        r2 = ((u - cx) ** 2 + (v - cy) ** 2) / half_diag ** 2
        _VIG[key] = (1 - strength * (0.6 * r2 + 0.4 * r2 * r2)).astype(np.float32)
        if len(_VIG) > 64:
            _VIG.pop(next(iter(_VIG)))
    return _VIG[key]


def camera_colour(img: np.ndarray, eff: SensorEffects, rng: np.random.Generator, gain: np.ndarray,
                  scale: float = 1.0, vignette_map: np.ndarray | None = None) -> np.ndarray:
    """Working-space image (H, W, 3 float) -> uint8: gain (exposure x white balance), vignetting, blur,
    Poisson-Gaussian noise, encoding. scale = image pixels per sensor pixel (crops)."""
    out = img * np.asarray(gain, np.float32)[None, None, :]
    if eff.vignette and vignette_map is not None:
        out = out * vignette_map[..., None]
    sigma = eff.blur * scale
    if sigma > 0.05:
        out = cv2.GaussianBlur(out, (0, 0), sigma)
    if eff.photons > 0:
        sig = np.clip(out, 0, None)
        # Gaussian approximation of the Poisson shot noise (exact in mean and variance), plus read noise
        std = np.sqrt(sig / eff.photons + (eff.read / eff.photons) ** 2)
        # a resampled crop averages neighbouring sensor pixels: less noise per crop pixel when scale < 1
        std *= np.float32(min(1.0, scale))
        out = out + rng.standard_normal(out.shape, dtype=np.float32) * std
    return encode(out, eff)


def drift(n: int, rng: np.random.Generator, fps: float, amplitude: float, channels: int = 1,
          period_s: tuple[float, float] = (3.0, 12.0)) -> np.ndarray:
    """n x channels smooth random factors 1 + a*s(t), s in [-1, 1], reaching the bounds over the sequence."""
    t = np.arange(n) / fps
    out = np.zeros((n, channels))
    for c in range(channels):
        per = rng.uniform(*period_s, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        s = sum(np.sin(2 * np.pi * t / p + q) for p, q in zip(per, ph))
        s = s / max(np.abs(s).max(), 1e-6) if n > 1 else s / 3
        out[:, c] = 1 + amplitude * s
    return out


# ---------------------------------------------------------------------------------------------- depth

def stereo_shadow(depth: np.ndarray, fx: float, baseline: float, margin: float = 0.25) -> np.ndarray:
    """Pixels whose point the second viewpoint (baseline m along +x, or -x when negative) cannot see.

    In the rectified pair a point at column u, depth z lands at u' = u - fx * b / z in the second view,
    on the same row. It is hidden when a surface sampled at another column w of the row, on the side of
    the second viewpoint, lands at or before it (w' < u'): that surface is nearer along the second ray.
    Invalid pixels hide nothing. Computed per row as a running minimum, so it is exact to the pixel grid."""
    valid = depth > 0
    if baseline == 0 or not valid.any():
        return np.zeros_like(valid)
    z = np.where(valid, depth, np.inf).astype(np.float32)
    d = fx * abs(baseline) / z
    cols = np.arange(depth.shape[1], dtype=np.float32)[None, :]
    if baseline > 0:
        up = np.where(valid, cols - d, np.inf)
        # minimum of w' over w > u: reversed running minimum, shifted by one column
        rev = np.minimum.accumulate(up[:, ::-1], axis=1)[:, ::-1]
        nxt = np.concatenate([rev[:, 1:], np.full((len(up), 1), np.inf, np.float32)], axis=1)
        return valid & (up > nxt + margin)
    up = np.where(valid, cols + d, -np.inf)
    run = np.maximum.accumulate(up, axis=1)
    prv = np.concatenate([np.full((len(up), 1), -np.inf, np.float32), run[:, :-1]], axis=1)
    return valid & (up < prv - margin)


def smooth_field(shape: tuple[int, int], rng: np.random.Generator, cell: float) -> np.ndarray:
    """Unit-variance spatially smooth noise with correlation length about `cell` pixels."""
    h, w = shape
    gh, gw = max(2, int(np.ceil(h / cell)) + 1), max(2, int(np.ceil(w / cell)) + 1)
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    f = cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
    s = float(f.std())
    return (f / np.float32(s)).astype(np.float32) if s > 1e-6 else f


def jitter_depth(depth: np.ndarray, rng: np.random.Generator, std_px: float) -> np.ndarray:
    """Resample the depth image at laterally displaced positions (nearest): ragged, shifted edges."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    # half per-pixel, half correlated over a few pixels: edges wander and fray
    k = np.float32(std_px / np.sqrt(2))
    dx = (rng.standard_normal((h, w), dtype=np.float32) + smooth_field((h, w), rng, 3.0)) * k
    dy = (rng.standard_normal((h, w), dtype=np.float32) + smooth_field((h, w), rng, 3.0)) * k
    return cv2.remap(depth, u + dx, v + dy, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)


def sensor_depth_real(depth: np.ndarray, normals: np.ndarray, rays: np.ndarray, fx_img: float,
                      eff: SensorEffects, rng: np.random.Generator, sensor_fx: float | None = None) -> np.ndarray:
    """Clean depth (0 = no surface) -> sensor depth (float32 m, 0 = invalid). fx_img: the image's focal
    length; sensor_fx: the camera's (differs for a resampled crop)."""
    sensor_fx = sensor_fx or fx_img
    scale = fx_img / sensor_fx
    z = depth.astype(np.float32)
    if eff.jitter > 0:
        z = jitter_depth(z, rng, eff.jitter * scale)
    valid = z > 0
    if eff.shadow:
        valid &= ~stereo_shadow(z, fx_img, eff.shadow)
    out = np.where(valid, z, 0).astype(np.float32)
    if eff.axial > 0:
        n = rng.standard_normal(z.shape, dtype=np.float32) * np.float32(np.sqrt(1 - eff.smooth))
        if eff.smooth > 0:
            n += smooth_field(z.shape, rng, 24.0 * scale) * np.float32(np.sqrt(eff.smooth))
        out = np.where(valid, out + n * np.float32(eff.axial) * out * out, 0).astype(np.float32)
    if eff.quant > 0:
        b = 0.075
        disp = np.where(valid, sensor_fx * b / np.maximum(out, 1e-6), 0)
        disp = np.round(disp / eff.quant) * eff.quant
        out = np.where(disp > 0, sensor_fx * b / np.maximum(disp, 1e-6), 0).astype(np.float32)
    if eff.holes > 0:
        cosang = np.abs(np.einsum("hwc,hwc->hw", normals, rays))
        grazing = valid & (cosang < 0.2) & (rng.random(z.shape, dtype=np.float32) < 0.8)
        speckle = rng.random(z.shape, dtype=np.float32) < eff.holes
        out[grazing | speckle] = 0
    return out


# ---------------------------------------------------------------------------------------------- one image

def unit_rays(K: np.ndarray, w: int, h: int) -> np.ndarray:
    u, v = np.meshgrid((np.arange(w) - K[0, 2]) / K[0, 0], (np.arange(h) - K[1, 2]) / K[1, 1])
    ray = np.dstack([u, v, np.ones_like(u)]).astype(np.float32)
    return ray / np.linalg.norm(ray, axis=2, keepdims=True)


def observe(depth: np.ndarray, rgb: np.ndarray, normals: np.ndarray, K: np.ndarray, eff: SensorEffects,
            rng: np.random.Generator, gain, sensor_K: np.ndarray | None = None,
            sensor_size: tuple[int, int] = (640, 480)) -> tuple[np.ndarray, np.ndarray]:
    """A clean composite (depth, working-space colour, normals) as the sensor delivers it: (depth, uint8 RGB).

    K: the image's intrinsics; sensor_K / sensor_size: the camera's, when the image is a crop resampled from
    its frame (pixel-scale effects and the vignetting follow the camera)."""
    h, w = depth.shape
    sensor_K = K if sensor_K is None else sensor_K
    scale = float(K[0, 0] / sensor_K[0, 0])
    d = sensor_depth_real(depth, normals, unit_rays(K, w, h), float(K[0, 0]), eff, rng, float(sensor_K[0, 0]))
    vig = None
    if eff.vignette:
        half = float(np.hypot(sensor_size[0] / 2, sensor_size[1] / 2)) * scale
        vig = vignetting(w, h, eff.vignette, float(K[0, 2]), float(K[1, 2]), half)
    return d, camera_colour(rgb, eff, rng, gain, scale, vig)


def random_effects(rng: np.random.Generator) -> SensorEffects:
    """Strengths drawn around the realistic defaults (training data): every effect on, varied."""
    return SensorEffects(shadow=float(rng.choice([-1, 1]) * rng.uniform(0.04, 0.08)), jitter=float(rng.uniform(0.2, 0.8)),
                         axial=float(rng.uniform(0.002, 0.006)), smooth=float(rng.uniform(0.3, 0.7)),
                         holes=float(rng.uniform(0.003, 0.02)), vignette=float(rng.uniform(0.1, 0.4)),
                         blur=float(rng.uniform(0.4, 1.2)), photons=float(rng.uniform(300, 1500)))


def random_gain(rng: np.random.Generator, eff: SensorEffects, base: float = 0.75) -> np.ndarray:
    """One frame's exposure x white balance, anywhere in the drift ranges of a sequence."""
    return (base if eff.srgb else 1.0) * rng.uniform(1 - eff.exposure, 1 + eff.exposure) * \
        rng.uniform(1 - eff.wb, 1 + eff.wb, 3)
