"""Stage 4, improve (paper §3.4, push-pull): accurate per-lamp results flow into city-wide maps.

- A computed lamp's **share** of I (:class:`Share`): its floor photon map — whose slot
  is aligned with I's grid and whose texels divide I's by a power of two — box-averaged
  down to I's texels (each coarse texel the mean of the fine texels it covers: the exact
  mip of the map), and its facade map at half the facade texel (mip level 1, averaged over
  chart texels only: box-resize of E·coverage divided by box-resize of the coverage, so
  illuminance stays right at chart edges and the flux is kept). Shares are kept per lamp
  (``improved/lamps/KEY.npz``) after the lamp leaves the cache.
- The **improved maps** I (:class:`ImprovedMaps`: the tiles of ``improved_floor/``,
  ``improved/facade_A.exr``) are the sum of the computed lamps' shares, each scaled by
  its flux over the flux it was computed with (maps are linear in flux), summed in
  float64 in the order of the lamp ids: I is a function of which lamps are computed,
  not of the order they were traced. A floor tile is summed from the shares that
  overlap it, and only when they changed.
- Every computed lamp leaves L: the tiles of ``aerial_L_remaining/`` hold L of the lamps
  never computed, re-baked exactly on the tiles where a lamp came or went, the others
  linked from L's — never by subtracting patterns.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nightbake.core.atlas import AtlasSet, atlas_sums
from nightbake.core.imageio import atomic_path
from nightbake.core.raster import Grid
from nightbake.core.recent import Recent
from nightbake.store.tiles import TiledMap

FACADE_LEVEL = 1  # the improved facade atlas is this many mip levels below the cache's
FACADES_KEPT = 4096  # improved facade atlases a view keeps


def _box(image: np.ndarray, factor: int) -> np.ndarray:
    """(H, W) → (H/factor, W/factor) float32 box average, H and W multiples of ``factor``: the sum of
    the factor² strided sub-images (a lamp's share makes several of these: OpenImageIO's resize took
    40× as long on a 320² floor map)."""
    image = np.asarray(image, np.float32)
    if factor == 1:
        return image.copy()
    out = np.zeros((image.shape[0] // factor, image.shape[1] // factor), np.float32)
    for i in range(factor):
        for j in range(factor):
            out += image[i::factor, j::factor]
    return out * np.float32(1.0 / factor**2)


def coarse_shape(atlases: AtlasSet, a: int) -> tuple[int, int]:
    f = 2**FACADE_LEVEL
    return math.ceil(atlases.height[a] / f), math.ceil(atlases.width[a] / f)


def coarse_offsets(atlases: AtlasSet) -> np.ndarray:
    """(A + 1,) start of each improved facade atlas in their flat concatenation."""
    return atlases.mip_offsets(FACADE_LEVEL)


def down_facade(values: np.ndarray, atlases: AtlasSet, a: int) -> np.ndarray:
    """Atlas ``a`` of a flat (T,) facade map — or an (H, W) image of that atlas alone — averaged
    over chart texels to mip level FACADE_LEVEL."""
    f = 2**FACADE_LEVEL
    h, w = atlases.height[a], atlases.width[a]
    ch, cw = coarse_shape(atlases, a)
    img = np.zeros((ch * f, cw * f), np.float32)
    cov = np.zeros((ch * f, cw * f), np.float32)
    img[:h, :w] = values if values.ndim == 2 else atlases.image(values, a)
    cov[:h, :w] = atlases.atlas_texels("chart", a) >= 0
    e, c = _box(img * cov, f), _box(cov, f)
    return np.where(c > 0, e / np.maximum(c, 1e-12), 0.0).astype(np.float32)


def facade_coarse_index(atlases: AtlasSet, tri: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, ...]:
    """Atlas, row and column of the improved-facade texel holding each surface point."""
    f = 2**FACADE_LEVEL
    a = atlases.tri_atlas[tri]
    uv = atlases.tri_uv[tri]
    p = (1 - u - v)[:, None] * uv[:, 0] + u[:, None] * uv[:, 1] + v[:, None] * uv[:, 2]
    col = np.floor(p[:, 0] / f).astype(np.int64)
    row = np.floor(p[:, 1] / f).astype(np.int64)
    return a, row, col


@dataclass(frozen=True)
class Share:
    """One computed lamp at I's resolution, at the flux it was computed with."""

    col: int                     # I-lattice index (x / improve texel) of the floor window's corner
    row: int
    floor: np.ndarray            # (n, n) float32 lux
    facade_index: np.ndarray     # (k,) int64 into the flat improved facade atlases (:func:`coarse_offsets`)
    facade_value: np.ndarray     # (k,) float32 lux

    @classmethod
    def of(cls, floor: np.ndarray, floor_grid: Grid, improve_texel: float, facade_index: np.ndarray,
           facade_value: np.ndarray, atlases: AtlasSet) -> Share:
        """A lamp's share from its floor photon map (on ``floor_grid``) and sparse facade map."""
        small = _box(floor, round(improve_texel / floor_grid.texel))
        idx, val = [np.zeros(0, np.int64)], [np.zeros(0, np.float32)]
        if len(facade_index):
            off, coff = atlases.offset, coarse_offsets(atlases)
            atlas = np.searchsorted(off, facade_index, side="right") - 1
            for at in np.unique(atlas):
                img = np.zeros(atlases.height[at] * atlases.width[at], np.float32)
                sel = atlas == at
                img[facade_index[sel] - off[at]] = facade_value[sel]
                coarse = down_facade(img.reshape(atlases.height[at], atlases.width[at]), atlases, int(at)).ravel()
                nz = np.flatnonzero(coarse)
                idx.append(coff[at] + nz)
                val.append(coarse[nz])
        return cls(round(floor_grid.x0 / improve_texel), round(floor_grid.y0 / improve_texel), small,
                   np.concatenate(idx), np.concatenate(val))

    @property
    def window(self) -> list[int]:
        """[column, row, width, height] of its floor map on I's lattice."""
        return [self.col, self.row, self.floor.shape[1], self.floor.shape[0]]

    def atlases(self, atlases: AtlasSet) -> list[int]:
        """[first, last + 1] of the facade atlases it lights ([0, 0]: none)."""
        if not len(self.facade_index):
            return [0, 0]
        a = np.searchsorted(coarse_offsets(atlases), self.facade_index[[0, -1]], side="right") - 1
        return [int(a[0]), int(a[1]) + 1]

    def save(self, path: Path) -> None:
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, corner=np.array([self.col, self.row]), floor=self.floor, facade_index=self.facade_index,
                         facade_value=self.facade_value)

    @classmethod
    def load(cls, path: Path) -> Share:
        with np.load(path, allow_pickle=False) as z:
            c, r = (int(v) for v in z["corner"])
            return cls(c, r, z["floor"], z["facade_index"], z["facade_value"])


class ImprovedMaps:
    """I: the improved floor map (read per tile) and the improved facade atlases.

    ``coverage`` is the free (not under a building) share of each I texel, from the floor
    masks (:mod:`nightbake.device.floor`): a texel's illuminance on its free floor is
    ``floor / coverage``, which keeps the flux exactly where buildings cut texels. It is
    kept only on the tiles some computed lamp reaches (elsewhere I is zero).
    """

    def __init__(self, atlases: AtlasSet, floor: TiledMap, facade: Callable[[int], np.ndarray],
                 coverage: TiledMap | None):
        """``facade``: the (h, w) improved atlas a, asked for the atlases a view sees (the last ones kept)."""
        self.atlases, self.floor, self.coverage = atlases, floor, coverage
        self.facade = Recent(facade, FACADES_KEPT)

    @property
    def grid(self) -> Grid:
        return self.floor.grid

    @staticmethod
    def floor_tile(tile: Grid, shares: list[tuple[Share, float]]) -> np.ndarray:
        """(h, w) float32 sum over a tile of I's grid of (share, flux scale) pairs, in the order given
        (float64, then float32: the same bits whatever tile a texel falls in)."""
        floor = np.zeros(tile.shape)
        c0, r0 = round(tile.x0 / tile.texel), round(tile.y0 / tile.texel)
        for sh, scale in shares:
            n, m = sh.floor.shape[1], sh.floor.shape[0]
            x0, y0 = sh.col - c0, sh.row - r0
            xa, ya = max(x0, 0), max(y0, 0)
            xb, yb = min(x0 + n, tile.width), min(y0 + m, tile.height)
            if xb > xa and yb > ya:
                floor[ya:yb, xa:xb] += scale * sh.floor[ya - y0:yb - y0, xa - x0:xb - x0].astype(np.float64)
        return floor.astype(np.float32)

    @staticmethod
    def facade_sums(atlases: AtlasSet, shares: list[tuple[Share, float]], a0: int, a1: int) -> dict[int, np.ndarray]:
        """Improved facade atlas a in ``a0:a1`` → (h, w) float32 sum of the shares' facade values, in the
        order given."""
        parts = [(sh.facade_index, scale * sh.facade_value.astype(np.float64)) for sh, scale in shares]
        sums = dict(atlas_sums(coarse_offsets(atlases), parts, a0, a1))
        return {a: sums[a].reshape(coarse_shape(atlases, a)).astype(np.float32) if a in sums
                else np.zeros(coarse_shape(atlases, a), np.float32) for a in range(a0, a1)}

    def floor_lux(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Illuminance on the free floor at local points (piecewise constant over I's texels)."""
        g = self.grid
        col = np.floor((np.asarray(x, np.float64) - g.x0) / g.texel).astype(np.int64)
        row = np.floor((np.asarray(y, np.float64) - g.y0) / g.texel).astype(np.int64)
        ok = (col >= 0) & (col < g.width) & (row >= 0) & (row < g.height)
        if self.coverage is None or not ok.any():
            return np.zeros(np.shape(col))
        c, r = col[ok], row[ok]
        cov = self.coverage.texels(r, c)
        out = np.zeros(np.shape(col))
        out[ok] = np.where(cov > 0, self.floor.texels(r, c) / np.maximum(cov, 1e-12), 0.0)
        return out

    def facade_lux(self, tri: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Illuminance at surface points from the improved facade atlases (piecewise constant)."""
        e = np.zeros(len(tri))
        a, row, col = facade_coarse_index(self.atlases, tri, u, v)
        for at in np.unique(a[a >= 0]):
            sel = a == at
            img = self.facade(int(at))
            e[sel] = img[np.clip(row[sel], 0, img.shape[0] - 1), np.clip(col[sel], 0, img.shape[1] - 1)]
        return e
