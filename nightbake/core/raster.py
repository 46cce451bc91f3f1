"""Axis-aligned floor rasters and their world↔texel transforms.

Texel (row i, column j) of a :class:`Grid` has its centre at
``x = x0 + (j + 0.5) * texel``, ``y = y0 + (i + 0.5) * texel_y`` (local
metres; ``texel_y`` defaults to ``texel``); row 0 lies at ``y0`` (the south
edge), as in OpenGL textures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nightbake.tolerances import LATTICE_EPS, SNAP_EPS, TEXEL_REL_EPS


@dataclass(frozen=True)
class Grid:
    x0: float
    y0: float
    texel: float
    width: int
    height: int
    texel_y_m: float | None = None  # only images with non-square pixels (orthophotos) set it

    @property
    def texel_y(self) -> float:
        return self.texel if self.texel_y_m is None else self.texel_y_m

    @classmethod
    def covering(cls, xmin: float, ymin: float, xmax: float, ymax: float, texel: float,
                 anchor: float | None = None) -> Grid:
        """Smallest grid of ``texel`` covering the rectangle, its corner on multiples of ``anchor``."""
        a = texel if anchor is None else anchor
        x0 = math.floor(xmin / a) * a
        y0 = math.floor(ymin / a) * a
        x1 = math.ceil(xmax / a) * a
        y1 = math.ceil(ymax / a) * a
        return cls(x0, y0, texel, max(1, math.ceil((x1 - x0) / texel - SNAP_EPS)),
                   max(1, math.ceil((y1 - y0) / texel - SNAP_EPS)))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @property
    def x1(self) -> float:
        return self.x0 + self.width * self.texel

    @property
    def y1(self) -> float:
        return self.y0 + self.height * self.texel_y

    @property
    def texel_area(self) -> float:
        return self.texel * self.texel_y

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Texel-centre coordinates: xs (W,), ys (H,) float64, m."""
        return (self.x0 + (np.arange(self.width) + 0.5) * self.texel,
                self.y0 + (np.arange(self.height) + 0.5) * self.texel_y)

    def transform(self, origin: np.ndarray | None = None) -> dict:
        """JSON description of the world↔texel mapping (for the manifest)."""
        o = np.zeros(2) if origin is None else np.asarray(origin, np.float64)
        return {"texel_m": self.texel, "texel_y_m": self.texel_y, "width": self.width, "height": self.height,
                "min_local": [self.x0, self.y0], "min_world": [self.x0 + o[0], self.y0 + o[1]],
                "row0": "ymin", "texel_centre": "x = min_x + (col + 0.5) * texel_m, "
                                                "y = min_y + (row + 0.5) * texel_y_m"}

    def exr_attributes(self, origin: np.ndarray) -> dict:
        """The EXR header attributes that place a map in the world (row 0 at ymin)."""
        return {"texel_m": self.texel, "min_world_x": self.x0 + origin[0], "min_world_y": self.y0 + origin[1],
                "row0": "ymin"}

    def lattice_offset(self, other: Grid) -> tuple[int, int] | None:
        """(columns, rows) from ``other``'s corner to this grid's when both share the texel and its
        lattice (to LATTICE_EPS texel), else None."""
        t = other.texel
        if abs(self.texel - t) > TEXEL_REL_EPS * t or self.texel_y != self.texel or other.texel_y != t:
            return None
        fc, fr = (self.x0 - other.x0) / t, (self.y0 - other.y0) / t
        c, r = round(fc), round(fr)
        return (c, r) if abs(fc - c) < LATTICE_EPS and abs(fr - r) < LATTICE_EPS else None

    @classmethod
    def from_transform(cls, t: dict) -> Grid:
        ty = float(t.get("texel_y_m", t["texel_m"]))
        return cls(float(t["min_local"][0]), float(t["min_local"][1]), float(t["texel_m"]),
                   int(t["width"]), int(t["height"]), None if ty == float(t["texel_m"]) else ty)

    def sample(self, image: np.ndarray, x: np.ndarray, y: np.ndarray, outside: float = 0.0) -> np.ndarray:
        """Bilinear lookup of an (H, W) or (H, W, C) image at local points; ``outside`` beyond the grid."""
        return self.sample_with(lambda i, j: image[i, j], x, y, image.ndim == 3, outside)

    def sample_with(self, fetch, x: np.ndarray, y: np.ndarray, channels: bool = False,
                    outside: float = 0.0) -> np.ndarray:
        """Bilinear lookup at local points of the map whose texels ``fetch(rows, cols)`` gives
        (``channels``: with a trailing channel axis); ``outside`` beyond the grid."""
        fx = (np.asarray(x, np.float64) - self.x0) / self.texel - 0.5
        fy = (np.asarray(y, np.float64) - self.y0) / self.texel_y - 0.5
        inside = (fx >= -0.5) & (fx <= self.width - 0.5) & (fy >= -0.5) & (fy <= self.height - 0.5)
        fx = np.clip(fx, 0.0, self.width - 1.0)
        fy = np.clip(fy, 0.0, self.height - 1.0)
        j0 = np.minimum(np.floor(fx).astype(np.int64), max(self.width - 2, 0))
        i0 = np.minimum(np.floor(fy).astype(np.int64), max(self.height - 2, 0))
        j1 = np.minimum(j0 + 1, self.width - 1)
        i1 = np.minimum(i0 + 1, self.height - 1)
        ax, ay = fx - j0, fy - i0
        if channels:
            ax, ay, inside = ax[..., None], ay[..., None], inside[..., None]
        v = ((1 - ay) * ((1 - ax) * fetch(i0, j0) + ax * fetch(i0, j1))
             + ay * ((1 - ax) * fetch(i1, j0) + ax * fetch(i1, j1)))
        return np.where(inside, v, outside)

    def window(self, x0: float, y0: float, x1: float, y1: float) -> tuple[slice, slice]:
        """Row and column slices of the texels whose centres lie in [x0, x1) × [y0, y1)."""
        c0 = max(0, math.ceil((x0 - self.x0) / self.texel - 0.5))
        c1 = min(self.width, math.ceil((x1 - self.x0) / self.texel - 0.5))
        r0 = max(0, math.ceil((y0 - self.y0) / self.texel_y - 0.5))
        r1 = min(self.height, math.ceil((y1 - self.y0) / self.texel_y - 0.5))
        return slice(r0, max(r0, r1)), slice(c0, max(c0, c1))
