"""Frame and Intrinsics: the typed container every source yields and every consumer reads."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np


class FrameError(ValueError):
    """A frame or its intrinsics are malformed (wrong shape, dtype or geometry)."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels for an image of width x height (OpenCV convention)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(v) for v in vals):
            raise FrameError(f"intrinsics contain non-finite values: {vals}")
        if self.fx <= 0 or self.fy <= 0:
            raise FrameError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise FrameError(f"image size must be positive, got {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int, dist: tuple[float, ...] = ()) -> "Intrinsics":
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height),
                   tuple(float(d) for d in dist))

    def window(self, x0: int, y0: int, w: int, h: int) -> "Intrinsics":
        """Intrinsics of the crop [x0, x0+w) x [y0, y0+h) (may extend past the image)."""
        return Intrinsics(self.fx, self.fy, self.cx - x0, self.cy - y0, int(w), int(h), self.dist)

    def scaled(self, sx: float, sy: float | None = None) -> "Intrinsics":
        sy = sx if sy is None else sy
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
                          int(round(self.width * sx)), int(round(self.height * sy)), self.dist)

    def check_fits(self, width: int, height: int, where: str = "") -> None:
        """Raise FrameError when these intrinsics do not describe an image of the given size."""
        at = f" ({where})" if where else ""
        if (width, height) != (self.width, self.height):
            raise FrameError(f"intrinsics are for {self.width}x{self.height} but the image is {width}x{height}{at}")
        if not (0 <= self.cx <= width and 0 <= self.cy <= height):
            raise FrameError(f"principal point ({self.cx:.1f}, {self.cy:.1f}) lies outside the "
                             f"{width}x{height} image{at}")

    def to_dict(self) -> dict[str, Any]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width,
                "height": self.height, "dist": list(self.dist)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Intrinsics":
        try:
            return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]),
                       int(d["height"]), tuple(float(x) for x in d.get("dist", ()) or ()))
        except KeyError as e:
            raise FrameError(f"intrinsics lack the field {e.args[0]!r}") from None


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame: RGB uint8 HxWx3, depth float32 metres HxW (0 = invalid), aligned to colour."""

    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    stamp_ns: int
    index: int
    mask: np.ndarray | None = None
    gt: Mapping[str, np.ndarray] | None = None
    extras: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        rgb, depth = self.rgb, self.depth
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise FrameError(f"rgb must be HxWx3 uint8, got {rgb.shape} {rgb.dtype}")
        if depth.ndim != 2 or depth.dtype != np.float32:
            raise FrameError(f"depth must be HxW float32 metres, got {depth.shape} {depth.dtype}")
        if depth.shape != rgb.shape[:2]:
            raise FrameError(f"depth {depth.shape[1]}x{depth.shape[0]} and rgb {rgb.shape[1]}x{rgb.shape[0]} "
                             "differ in size")
        self.intrinsics.check_fits(rgb.shape[1], rgb.shape[0], f"frame {self.index}")
        if self.mask is not None and (self.mask.shape != depth.shape or self.mask.dtype != bool):
            raise FrameError(f"mask must be HxW bool like the depth, got {self.mask.shape} {self.mask.dtype}")

    @property
    def height(self) -> int:
        return self.depth.shape[0]

    @property
    def width(self) -> int:
        return self.depth.shape[1]
