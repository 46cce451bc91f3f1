"""Where illuminance comes from when a view or a measurement asks for it.

:class:`AerialLighting` answers from the aerial light map L (floor) and its
facade twin (or the paper's facade approximation: L below the point, dimmed
with height); :class:`TotalLighting` adds the improved maps I and the cache.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nightbake.stages.bake import facade_factor
from nightbake.core.raster import Grid


@dataclass(frozen=True)
class AerialLighting:
    """The light of the lamps never computed: L on the floor; on facades its twin (the lamps'
    unoccluded illuminance per facade texel, ``facades``) or, without it, the paper's approximation."""

    L: np.ndarray          # (H, W) float32 lux
    grid: Grid
    lamp_height: float     # typical mounting height, m (facade dimming)
    triangles: np.ndarray  # (n, 3, 3) building triangles
    normals: np.ndarray    # (n, 3)
    facades: np.ndarray | None = None  # (T,) float32 lux over the flat atlas array
    atlases: object = None             # AtlasSet, with ``facades``

    def floor(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self.grid.sample(self.L, x, y).astype(np.float64)

    def surface(self, tri: np.ndarray, u: np.ndarray, v: np.ndarray, p: np.ndarray) -> np.ndarray:
        if self.facades is not None:
            return self.atlases.lookup(self.facades, tri, u, v)
        # the paper: L read a step in front of the wall, on the lit side, dimmed with height
        q = p[:, :2] + 0.1 * self.normals[tri, :2]
        return self.floor(q[:, 0], q[:, 1]) * facade_factor(p[:, 2], self.lamp_height)


@dataclass
class TotalLighting:
    """E_total = Σ lamps only in L (aerial) + Σ lamps in I but not in C (improved) + Σ lamps in C (cached).

    ``L`` is the map of the lamps never computed. ``I_floor`` and ``I_facade`` arrive holding
    every computed lamp; the cached lamps' share is taken out here with the very same
    downsampling that put it in (linear, so the sum of the cached maps is downsampled once),
    and their full-resolution maps are added instead. Rounding can leave texels a hair below
    zero after the subtraction; they are clamped and the largest clamp is kept in ``clamped``.
    """

    aerial: AerialLighting
    improved: object               # ImprovedMaps (its grid and coverage)
    I_floor: np.ndarray            # (h, w) lux on the improved grid, the cached lamps' share taken out
    cached_floor: list             # [(image (n, n) lux, Grid)] of the cached lamps
    atlases: object                # AtlasSet
    I_facade: dict                 # atlas → (h', w') lux at the improved facade resolution
    C_facade: np.ndarray           # (T,) lux: the cache's facade pages, flat
    clamped: float = 0.0

    @classmethod
    def build(cls, aerial: AerialLighting, improved, cached_floor: list, C_facade: np.ndarray,
              improve_texel: float) -> TotalLighting:
        from nightbake.stages.improve import down_facade

        floor = improved.floor.astype(np.float64)
        for image, grid in cached_floor:
            win, share = improved.floor_share(image, grid, improve_texel)
            floor[win] -= share
        facades = {}
        clamp = float(max(0.0, -floor.min(initial=0.0)))
        for a, coarse in improved.facades.items():
            f = coarse.astype(np.float64) - down_facade(C_facade, improved.atlases, a)
            clamp = max(clamp, float(-f.min(initial=0.0)))
            facades[a] = np.maximum(f, 0.0).astype(np.float32)
        return cls(aerial, improved, np.maximum(floor, 0.0).astype(np.float32), cached_floor,
                   improved.atlases, facades, C_facade, clamp)

    def floor(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        e = self.aerial.floor(x, y) + self.improved.floor_lux(self.I_floor, x, y)
        for image, g in self.cached_floor:
            near = (x >= g.x0) & (x <= g.x1) & (y >= g.y0) & (y <= g.y1)
            if near.any():
                e[near] += g.sample(image, x[near], y[near])
        return e

    def floor_grid(self, grid: Grid) -> np.ndarray:
        """E_total at a grid's texel centres (what measure --source total reads)."""
        xs, ys = grid.centres()
        X, Y = np.meshgrid(xs, ys)
        return self.floor(X.ravel(), Y.ravel()).reshape(grid.shape)

    def surface(self, tri: np.ndarray, u: np.ndarray, v: np.ndarray, p: np.ndarray) -> np.ndarray:
        from nightbake.stages.improve import facade_coarse_index

        e = self.aerial.surface(tri, u, v, p) + self.atlases.lookup(self.C_facade, tri, u, v)
        a, row, col = facade_coarse_index(self.atlases, tri, u, v)
        for at in np.unique(a[a >= 0]):
            sel = a == at
            img = self.I_facade[int(at)]
            r = np.clip(row[sel], 0, img.shape[0] - 1)
            c = np.clip(col[sel], 0, img.shape[1] - 1)
            e[sel] += img[r, c]
        return e
