"""City-wide floor maps stored and read as square tiles.

A map on a :class:`~nightbake.core.raster.Grid` is cut into tiles of ``side`` × ``side``
texels (:class:`Tiling`; the last row and column of tiles are cut short), one EXR file
each, ``FOLDER/r{row}_c{col}.exr``. A tile that would hold only zeros has no file.
The manifest keeps one record per map, with each tile's *key* (a digest of everything
its pixels depend on: the lamps that reach it, the shares that overlap it) and its
file's hash, so a stage recomputes only the tiles whose key changed, and a tile whose
key another map already holds is linked, not computed (L_remaining starts as L).

:class:`TiledMap` reads a map a tile at a time, keeping a few in memory: compose,
measure and the exports touch only the tiles their points fall in, and no stage holds
a whole city-wide map.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from nightbake.core.raster import Grid
from nightbake.core.recent import Recent

TileId = tuple[int, int]  # (tile row, tile column)


def tile_key(t: TileId) -> str:
    """How the manifest names a tile: "ROW_COL"."""
    return f"{t[0]}_{t[1]}"


@dataclass(frozen=True)
class Tiling:
    """The tiles of ``side`` texels of a grid, row-major from its (xmin, ymin) corner."""

    grid: Grid
    side: int

    @property
    def rows(self) -> int:
        return math.ceil(self.grid.height / self.side)

    @property
    def cols(self) -> int:
        return math.ceil(self.grid.width / self.side)

    def __len__(self) -> int:
        return self.rows * self.cols

    def __iter__(self) -> Iterator[TileId]:
        return ((r, c) for r in range(self.rows) for c in range(self.cols))

    def window(self, t: TileId) -> tuple[slice, slice]:
        """Row and column slices of the grid that tile ``t`` covers."""
        r, c = t
        s = self.side
        return slice(r * s, min((r + 1) * s, self.grid.height)), slice(c * s, min((c + 1) * s, self.grid.width))

    def tile_grid(self, t: TileId) -> Grid:
        rows, cols = self.window(t)
        g = self.grid
        return Grid(g.x0 + cols.start * g.texel, g.y0 + rows.start * g.texel_y, g.texel, cols.stop - cols.start,
                    rows.stop - rows.start, g.texel_y_m)

    def bounds(self) -> np.ndarray:
        """(rows, cols, 4) local [xmin, ymin, xmax, ymax] of every tile, m."""
        g, s = self.grid, self.side
        c = np.arange(self.cols)
        r = np.arange(self.rows)
        x0, x1 = g.x0 + c * s * g.texel, g.x0 + np.minimum((c + 1) * s, g.width) * g.texel
        y0, y1 = g.y0 + r * s * g.texel_y, g.y0 + np.minimum((r + 1) * s, g.height) * g.texel_y
        return np.stack(np.broadcast_arrays(x0[None], y0[:, None], x1[None], y1[:, None]), axis=-1)

    def members(self, points: np.ndarray, reach: float) -> dict[TileId, np.ndarray]:
        """For each tile, the indices (ascending) of the points (k, 2) within ``reach`` (horizontally) of it;
        tiles no point reaches are left out."""
        g, s = self.grid, self.side
        if not len(points):
            return {}
        span_x, span_y = s * g.texel, s * g.texel_y
        lo_c = np.clip(np.floor((points[:, 0] - reach - g.x0) / span_x), 0, self.cols - 1).astype(np.int64)
        hi_c = np.clip(np.floor((points[:, 0] + reach - g.x0) / span_x), 0, self.cols - 1).astype(np.int64)
        lo_r = np.clip(np.floor((points[:, 1] - reach - g.y0) / span_y), 0, self.rows - 1).astype(np.int64)
        hi_r = np.clip(np.floor((points[:, 1] + reach - g.y0) / span_y), 0, self.rows - 1).astype(np.int64)
        nx, ny = hi_c - lo_c + 1, hi_r - lo_r + 1
        k = np.repeat(np.arange(len(points)), nx * ny)
        step = np.arange(len(k)) - np.repeat(np.cumsum(nx * ny) - nx * ny, nx * ny)
        c, r = lo_c[k] + step % nx[k], lo_r[k] + step // nx[k]
        b = self.bounds()[r, c]
        dx = np.maximum(np.maximum(b[:, 0] - points[k, 0], points[k, 0] - b[:, 2]), 0.0)
        dy = np.maximum(np.maximum(b[:, 1] - points[k, 1], points[k, 1] - b[:, 3]), 0.0)
        near = dx * dx + dy * dy <= reach * reach
        tile, k = (r * self.cols + c)[near], k[near]
        order = np.lexsort((k, tile))
        tile, k = tile[order], k[order]
        cuts = np.flatnonzero(np.diff(tile)) + 1
        return {(int(t[0]) // self.cols, int(t[0]) % self.cols): idx
                for t, idx in zip(np.split(tile, cuts), np.split(k, cuts))}

    def overlapping(self, col: int, row: int, width: int, height: int) -> list[TileId]:
        """The tiles a rectangle of texels (corner column, row from the grid's corner; may lie outside) meets."""
        s = self.side
        c0, c1 = max(col, 0) // s, min(col + width, self.grid.width) - 1
        r0, r1 = max(row, 0) // s, min(row + height, self.grid.height) - 1
        if c1 < max(col, 0) or r1 < max(row, 0):
            return []
        return [(r, c) for r in range(r0, r1 // s + 1) for c in range(c0, c1 // s + 1)]

    def describe(self) -> dict:
        """What the manifest records of the layout (a map stored with another layout is made again)."""
        return {"side": self.side, "rows": self.rows, "cols": self.cols}


class TiledMap:
    """A (H, W[, C]) float32 map read a tile at a time; ``load(t)`` gives a tile's pixels or None (zeros).

    The last ``keep`` tiles read stay in memory; ``tiles_read`` counts the loads (what a view touched).
    """

    def __init__(self, tiling: Tiling, load: Callable[[TileId], np.ndarray | None], channels: int = 1,
                 keep: int = 8):
        self.tiling, self._load, self.channels = tiling, load, channels
        self.tile = Recent(self._read, keep)
        self.tiles_read = 0

    @property
    def grid(self) -> Grid:
        return self.tiling.grid

    @property
    def shape(self) -> tuple[int, ...]:
        return self.grid.shape + ((self.channels,) if self.channels > 1 else ())

    def _read(self, t: TileId) -> np.ndarray:
        rows, cols = self.tiling.window(t)
        shape = (rows.stop - rows.start, cols.stop - cols.start) + ((self.channels,) if self.channels > 1 else ())
        pixels = self._load(t)
        self.tiles_read += 1
        return np.zeros(shape, np.float32) if pixels is None else np.asarray(pixels, np.float32).reshape(shape)

    def texels(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Values at integer texel (row i, column j) indices inside the grid (any equal shapes; (..., C) for
        several channels), reading each tile they fall in once."""
        i, j = np.asarray(i, np.int64), np.asarray(j, np.int64)
        out = np.zeros(i.shape + ((self.channels,) if self.channels > 1 else ()), np.float32)
        s, cols = self.tiling.side, self.tiling.cols
        tile = (i // s) * cols + j // s
        order = np.argsort(tile.ravel(), kind="stable")
        flat_t = tile.ravel()[order]
        cuts = np.flatnonzero(np.diff(flat_t)) + 1
        fi, fj = i.ravel(), j.ravel()
        flat_out = out.reshape((-1,) + out.shape[i.ndim:])
        for sel in np.split(order, cuts):
            if not len(sel):
                continue
            t = int(tile.ravel()[sel[0]])
            r, c = divmod(t, cols)
            flat_out[sel] = self.tile((r, c))[fi[sel] - r * s, fj[sel] - c * s]
        return out

    def sample(self, x: np.ndarray, y: np.ndarray, outside: float = 0.0) -> np.ndarray:
        """Bilinear lookup at local points, as :meth:`Grid.sample` of the whole map gives it."""
        return self.grid.sample_with(self.texels, x, y, self.channels > 1, outside)

    def read(self, rows: slice, cols: slice) -> np.ndarray:
        """A window of the map, assembled from the tiles it overlaps."""
        s = self.tiling.side
        out = np.zeros((rows.stop - rows.start, cols.stop - cols.start) + self.shape[2:], np.float32)
        for r in range(rows.start // s, -(-rows.stop // s)):
            for c in range(cols.start // s, -(-cols.stop // s)):
                tr, tc = self.tiling.window((r, c))
                a0, a1 = max(tr.start, rows.start), min(tr.stop, rows.stop)
                b0, b1 = max(tc.start, cols.start), min(tc.stop, cols.stop)
                if a1 > a0 and b1 > b0:
                    out[a0 - rows.start:a1 - rows.start, b0 - cols.start:b1 - cols.start] = \
                        self.tile((r, c))[a0 - tr.start:a1 - tr.start, b0 - tc.start:b1 - tc.start]
        return out

    def whole(self) -> np.ndarray:
        """The whole map in memory: for small scenes, tests and studies only."""
        return self.read(slice(0, self.grid.height), slice(0, self.grid.width))
