"""Stage 4, improve (paper §3.4, push-pull): accurate per-lamp results flow into city-wide maps.

- The **improved floor map** I (``improved_floor.exr``) covers the floor domain at
  ``[improve] texel_m``. A computed lamp's floor photon map — whose slot is aligned
  with I's grid and whose texels divide I's by a power of two — is box-averaged down
  to I's texels (OpenImageIO's ImageBufAlgo.resize with a box filter: the exact mip
  of the map) and added in place. The average keeps the lamp's flux.
- The **improved facade atlases** (``improved/facade_A.exr``) holds each facade atlas
  at half the facade texel (mip level 1). Texels outside the charts hold no surface, so
  the average is over the chart texels only (box-resize of E·coverage divided by
  box-resize of the coverage): illuminance stays right at chart edges and the flux is kept.
- Every computed lamp leaves L: ``aerial_L_remaining.exr`` is L of the lamps that
  were never computed. It is rebuilt exactly — the aerial kernel re-run over the
  tile-aligned region each computed lamp reached, from the remaining lamps — never
  by subtracting patterns (which would leave rounding residue and negative texels).

I holds every computed lamp, cached or not, as the paper's far views need. A view
of a close camera removes the cached lamps' share with the very same downsampling
(:func:`down_floor`, :func:`down_facade`) and adds their full-resolution maps.
"""

from __future__ import annotations

import math

import numpy as np

from nightbake.core.atlas import AtlasSet
from nightbake.stages.bake import TILE, aerial_map
from nightbake.core.lamps import Lamps
from nightbake.core.raster import Grid

FACADE_LEVEL = 1  # the improved facade atlas is this many mip levels below the cache's


def _box(image: np.ndarray, factor: int) -> np.ndarray:
    """(H, W) → (H/factor, W/factor) box average by OpenImageIO (an exact mip for integer factors)."""
    import OpenImageIO as oiio

    if factor == 1:
        return image.astype(np.float32)
    h, w = image.shape
    buf = oiio.ImageBuf(np.ascontiguousarray(image, np.float32)[:, :, None])
    out = oiio.ImageBufAlgo.resize(buf, "box", roi=oiio.ROI(0, w // factor, 0, h // factor, 0, 1, 0, 1))
    return np.asarray(out.get_pixels(oiio.FLOAT))[:, :, 0]


def down_floor(floor: np.ndarray, floor_texel: float, improve_texel: float) -> np.ndarray:
    """A floor photon map (side, side) box-averaged to the improved map's texels."""
    return _box(floor, round(improve_texel / floor_texel))


def coarse_shape(atlases: AtlasSet, a: int) -> tuple[int, int]:
    f = 2**FACADE_LEVEL
    return math.ceil(atlases.height[a] / f), math.ceil(atlases.width[a] / f)


def down_facade(values: np.ndarray, atlases: AtlasSet, a: int) -> np.ndarray:
    """Atlas ``a`` of a flat (T,) facade map — or an (H, W) image of that atlas alone — averaged
    over chart texels to mip level FACADE_LEVEL."""
    f = 2**FACADE_LEVEL
    h, w = atlases.height[a], atlases.width[a]
    ch, cw = coarse_shape(atlases, a)
    img = np.zeros((ch * f, cw * f), np.float32)
    cov = np.zeros((ch * f, cw * f), np.float32)
    img[:h, :w] = values if values.ndim == 2 else atlases.image(values, a)
    cov[:h, :w] = atlases.image(atlases.chart, a) >= 0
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


class ImprovedMaps:
    """I: the improved floor map and the improved facade atlases, in memory.

    ``coverage`` is the free (not built-over) share of each I texel, from the same
    floor masks the photon splat uses: a texel's illuminance on its free floor is
    ``floor / coverage``, which keeps the flux exactly where buildings cut texels.
    """

    def __init__(self, grid: Grid, atlases: AtlasSet, floor: np.ndarray | None = None,
                 facades: dict[int, np.ndarray] | None = None, coverage: np.ndarray | None = None):
        self.grid, self.atlases = grid, atlases
        self.floor = np.zeros(grid.shape, np.float32) if floor is None else floor
        self.coverage = np.ones(grid.shape, np.float32) if coverage is None else coverage
        self.facades = facades if facades is not None else {
            a: np.zeros(coarse_shape(atlases, a), np.float32) for a in range(atlases.n_atlases)}

    def slot_window(self, floor_grid: Grid, improve_texel: float) -> tuple[slice, slice]:
        """Where a lamp's (aligned) floor slot lands in I."""
        c0 = round((floor_grid.x0 - self.grid.x0) / improve_texel)
        r0 = round((floor_grid.y0 - self.grid.y0) / improve_texel)
        n = round(floor_grid.width * floor_grid.texel / improve_texel)
        return slice(r0, r0 + n), slice(c0, c0 + n)

    def floor_share(self, floor: np.ndarray, floor_grid: Grid, improve_texel: float) -> tuple[tuple, np.ndarray]:
        """A lamp's floor photon map as it sits in I: (window, downsampled values), clipped to I."""
        rows, cols = self.slot_window(floor_grid, improve_texel)
        small = down_floor(floor, floor_grid.texel, improve_texel).astype(np.float64)
        r0, c0 = max(rows.start, 0), max(cols.start, 0)
        r1, c1 = min(rows.stop, self.grid.height), min(cols.stop, self.grid.width)
        return ((slice(r0, r1), slice(c0, c1)),
                small[r0 - rows.start:r1 - rows.start, c0 - cols.start:c1 - cols.start])

    def add(self, floor: np.ndarray, floor_grid: Grid, improve_texel: float, facade_index: np.ndarray,
            facade_value: np.ndarray, built: np.ndarray) -> None:
        """Fold one computed lamp into I; ``built`` (side, side) marks its slot's texels under buildings."""
        win, share = self.floor_share(floor, floor_grid, improve_texel)
        self.floor[win] = (self.floor[win].astype(np.float64) + share).astype(np.float32)
        _, free = self.floor_share((built == 0).astype(np.float32), floor_grid, improve_texel)
        self.coverage[win] = free.astype(np.float32)
        for a, coarse in self.facade_shares(facade_index, facade_value).items():
            self.facades[a] = (self.facades[a].astype(np.float64) + coarse).astype(np.float32)

    def floor_lux(self, floor: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Illuminance on the free floor at local points from an I-grid map (piecewise constant)."""
        g = self.grid
        col = np.floor((x - g.x0) / g.texel).astype(np.int64)
        row = np.floor((y - g.y0) / g.texel).astype(np.int64)
        ok = (col >= 0) & (col < g.width) & (row >= 0) & (row < g.height)
        c, r = np.where(ok, col, 0), np.where(ok, row, 0)
        cov = self.coverage[r, c]
        return np.where(ok & (cov > 0), floor[r, c] / np.maximum(cov, 1e-12), 0.0)

    def facade_shares(self, index: np.ndarray, value: np.ndarray) -> dict[int, np.ndarray]:
        """A sparse facade map, per atlas it touches, at I's resolution."""
        a = self.atlases
        if not len(index):
            return {}
        atlas = np.searchsorted(a.offset, index, side="right") - 1
        out = {}
        for at in np.unique(atlas):
            img = np.zeros(a.height[at] * a.width[at], np.float32)
            sel = atlas == at
            img[index[sel] - a.offset[at]] = value[sel]
            out[int(at)] = down_facade(img.reshape(a.height[at], a.width[at]), a, int(at)).astype(np.float64)
        return out


def remaining_aerial(L: np.ndarray, grid: Grid, lamps: Lamps, aerial_ids: set[str], regions: list[Grid],
                     r_max: float) -> np.ndarray:
    """L of the lamps in ``aerial_ids`` only: the map re-baked over each region (tile-aligned,
    so every texel sums the same lamps in the same order as a full bake would)."""
    out = L.copy()
    keep = np.array([i in aerial_ids for i in lamps.ids], bool)
    remaining = lamps.subset(np.flatnonzero(keep))
    span = TILE * grid.texel
    for reg in regions:
        c0 = max(0, math.floor((reg.x0 - grid.x0) / span) * TILE)
        r0 = max(0, math.floor((reg.y0 - grid.y0) / span) * TILE)
        c1 = min(grid.width, math.ceil((reg.x1 - grid.x0) / span) * TILE)
        r1 = min(grid.height, math.ceil((reg.y1 - grid.y0) / span) * TILE)
        if c1 <= c0 or r1 <= r0:
            continue
        out[r0:r1, c0:c1] = aerial_map(remaining, grid, r_max, rows=slice(r0, r1), cols=slice(c0, c1))
    return out


def remaining_facades(base: np.ndarray | None, texels, lamps: Lamps, aerial_ids: set[str], new_ids: list[str] | None,
                      r_max: float) -> np.ndarray:
    """The facade twin of L for the lamps in ``aerial_ids`` only: all of it (``new_ids`` None), or
    ``base`` re-baked on the blocks the newly computed lamps ``new_ids`` light (the same texels a
    whole bake gives, bit for bit)."""
    from nightbake.stages.bake import facade_map

    keep = np.array([i in aerial_ids for i in lamps.ids], bool)
    remaining = lamps.subset(np.flatnonzero(keep))
    if new_ids is None:
        return facade_map(remaining, texels, r_max)
    rows = [texels.lit_blocks(lamps, lamps.index_of(i), r_max) for i in new_ids]
    rows = np.unique(np.concatenate(rows + [np.zeros(0, np.int64)]))
    return facade_map(remaining, texels, r_max, rows=rows, base=base)
