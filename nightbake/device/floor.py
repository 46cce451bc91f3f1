"""The floor under the buildings: the one definition every stage uses.

A floor point is *under a building* when the first surface straight above it
is a building seen from below (the lowest non-vertical triangle over it faces
up): ``kernels/photons.cl: floor_mask``. Trace splats and gathers only on the
free floor, I divides by each texel's free share (:meth:`FloorMasks.coverage`),
and measure leaves the texels under buildings out — all from these masks.

Masks of the global floor-texel lattice (texel (a, b) centred at ((a + ½) t,
(b + ½) t)) are kept in tiles with a least-recently-used policy, so memory stays
bounded on any city; a grid off that lattice is evaluated at its own centres.
With a ``store`` folder (keyed by all a mask depends on) each tile is made once,
written there and read back by every later process: a cluster's workers and the
runs after them do not remake the masks near their lamps.
"""

from __future__ import annotations

import zipfile
from collections import OrderedDict
from pathlib import Path

import numpy as np

from nightbake.core import budget
from nightbake.core.raster import Grid
from nightbake.core.region import NearTriangles
from nightbake.device.contract import BLOCK
from nightbake.device.facades import Surfaces
from nightbake.device.runtime import runtime

BAND_TEXELS = 1 << 22  # fine texels per band of a whole-grid mask (bounded memory)


class FloorMasks:
    """Under-building masks (1 = under a building) and splat normalisers of the floor-texel lattice.

    Tile (i, j) holds texels [i·TILE, (i+1)·TILE) × [j·TILE, ...) with a border of R texels (the
    splat's reach) for the normalisers, which are made only when photons are splatted."""

    TILE = 128

    def __init__(self, near: NearTriangles, texel: float, splat_radius: float, capacity: int = 1024,
                 store: Path | None = None):
        self.near, self.capacity, self.store = near, capacity, store
        self.texel = texel
        self.R = int(np.ceil(splat_radius / texel))
        budget.require(capacity * (self.TILE + 2 * self.R) ** 2, "mask texels held", f"[photons] splat_radius_m = "
                       f"{splat_radius:g} at [photons] floor_texel_m = {texel:g} ({self.R} texels)",
                       1 + 4 * self.TILE**2 / (self.TILE + 2 * self.R) ** 2,
                       "lower [photons] splat_radius_m or raise [photons] floor_texel_m")
        self.kr2 = 1.0 / (splat_radius / texel) ** 2
        self.tiles: OrderedDict = OrderedDict()  # key → bordered mask (T + 2R)², uint8
        self.norms: OrderedDict = OrderedDict()  # key → normaliser T², float32

    # ------------------------------------------------------------------ the kernel
    def _masks(self, corners: np.ndarray, side: int, texel: float, origin: tuple[float, float] = (0.0, 0.0)
               ) -> np.ndarray:
        """(n, side, side) uint8 masks of square regions whose texel (0, 0) is centred at
        origin + (corner + ½) texel."""
        import pyopencl.cltypes as clt

        n = len(corners)
        if not len(self.near.b):  # an empty floor: nothing is under a building
            return np.zeros((n, side, side), np.uint8)
        rt = runtime()
        half = side * texel / 2
        near = [self.near.near(origin[0] + (x + side / 2) * texel, origin[1] + (y + side / 2) * texel, half)
                for x, y in corners]
        start = np.concatenate([[0], np.cumsum([len(k) for k in near])]).astype(np.int32)
        tri = np.concatenate(near + [np.zeros(1, np.int64)])
        held, local = np.unique(tri, return_inverse=True)  # the kernel reads these triangles alone
        surf = Surfaces(self.near.b.subset(held))
        mask = rt.empty((n, side, side), np.uint8)
        blocks = -(-side // BLOCK)
        rt.launch(rt.kernel("photons", "floor_mask"), (blocks, blocks, n), np.int32(n), np.int32(side),
                  rt.to_device(np.asarray(corners, np.int32)), np.float32(texel),
                  clt.make_float2(*origin), rt.to_device(start), rt.to_device(local.astype(np.int32)),
                  surf.frames, surf.tri_normal, mask)
        return rt.from_device(mask, (n, side, side), np.uint8)

    # ------------------------------------------------------------------ lattice tiles
    def _compute(self, keys: list[tuple[int, int]]) -> None:
        T, R = self.TILE, self.R
        if self.store is not None:
            keys = [key for key in keys if not self._read(key)]
        for a in range(0, len(keys), 64):
            part = keys[a:a + 64]
            m = self._masks(np.array([(i * T - R, j * T - R) for i, j in part]), T + 2 * R, self.texel)
            for k, key in enumerate(part):
                self.tiles[key] = m[k].copy()  # not a view: an evicted tile frees its bytes, not held by its batch
                if self.store is not None:
                    self._write(key, m[k])

    def _file(self, key: tuple[int, int]) -> Path:
        return self.store / f"{key[0]}_{key[1]}.npz"

    def _read(self, key: tuple[int, int]) -> bool:
        """Take tile ``key`` from the store; False when it is not there (or not a whole tile)."""
        side = self.TILE + 2 * self.R
        try:
            with np.load(self._file(key)) as f:
                m = f["mask"]
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):  # absent, or not a tile
            return False
        if m.shape != (side, side) or m.dtype != np.uint8:
            return False
        self.tiles[key] = m
        return True

    def _write(self, key: tuple[int, int], mask: np.ndarray) -> None:
        from nightbake.core.imageio import atomic_path

        with atomic_path(self._file(key)) as tmp:  # workers may write the same tile: each renames whole bytes
            np.savez_compressed(tmp, mask=mask)  # mostly zeros: the sample city's 17 kB tiles take 250–330 bytes

    def _normalise(self, keys: list[tuple[int, int]]) -> None:
        rt, T, R = runtime(), self.TILE, self.R
        if not keys:
            return
        n = len(keys)
        norm = rt.empty((n, T, T), np.float32)
        rt.launch(rt.kernel("photons", "floor_normaliser"), (T, T, n), np.int32(n), np.int32(T + 2 * R), np.int32(R),
                  np.float32(self.kr2), rt.to_device(np.stack([self.tiles[k] for k in keys])), norm)
        nm = rt.from_device(norm, (n, T, T), np.float32)
        for k, key in enumerate(keys):
            self.norms[key] = nm[k].copy()

    def _keys(self, ix: int, iy: int, w: int, h: int) -> tuple[range, range]:
        T = self.TILE
        return range(ix // T, (ix + w - 1) // T + 1), range(iy // T, (iy + h - 1) // T + 1)

    def prefetch(self, corners: np.ndarray, side: int) -> None:
        """Make the masks of the slots at ``corners`` (n, 2) in one go, as far as the cache holds them (so that
        no slot waits for a mask behind the work the device has queued)."""
        keys = []
        for ix, iy in corners:
            tx, ty = self._keys(int(ix) - 1, int(iy) - 1, side + 2, side + 2)
            keys += [(i, j) for j in ty for i in tx]
        self._compute([k for k in dict.fromkeys(keys) if k not in self.tiles][:self.capacity // 2])

    def slot(self, ix: int, iy: int, side: int, normaliser: bool = True, height: int | None = None
             ) -> tuple[np.ndarray, np.ndarray | None]:
        """Mask and (if asked) normaliser of lattice texels [ix, ix+side) × [iy, iy+height)."""
        T, R = self.TILE, self.R
        w, h = side, side if height is None else height
        tx, ty = self._keys(ix, iy, w, h)
        keys = [(i, j) for j in ty for i in tx]
        self._compute([k for k in keys if k not in self.tiles])
        if normaliser:
            self._normalise([k for k in keys if k not in self.norms])
        mask = np.empty((len(ty) * T, len(tx) * T), np.uint8)
        norm = np.empty((len(ty) * T, len(tx) * T), np.float32) if normaliser else None
        for a, j in enumerate(ty):
            for b, i in enumerate(tx):
                self.tiles.move_to_end((i, j))
                mask[a * T:(a + 1) * T, b * T:(b + 1) * T] = self.tiles[(i, j)][R:R + T, R:R + T]
                if normaliser:
                    self.norms.move_to_end((i, j))
                    norm[a * T:(a + 1) * T, b * T:(b + 1) * T] = self.norms[(i, j)]
        for cache in (self.tiles, self.norms):
            while len(cache) > self.capacity:
                cache.popitem(last=False)
        oy, ox = iy - ty[0] * T, ix - tx[0] * T
        return mask[oy:oy + h, ox:ox + w], None if norm is None else norm[oy:oy + h, ox:ox + w]

    def state(self, ix: int, iy: int, side: int) -> np.ndarray:
        """(side, side) uint8 for the gather: 0 free floor, 1 under a building (the mask), 2 free
        floor with a building texel among its eight neighbours (its sub-texel points are checked)."""
        mask = self.slot(ix - 1, iy - 1, side + 2, normaliser=False)[0]
        near = np.zeros((side, side), bool)
        for dy in range(3):
            for dx in range(3):
                near |= mask[dy:dy + side, dx:dx + side] > 0
        inner = mask[1:-1, 1:-1] > 0
        return np.where(inner, 1, np.where(near, 2, 0)).astype(np.uint8)

    # ------------------------------------------------------------------ any grid
    def under(self, grid: Grid) -> np.ndarray:
        """(H, W) uint8: 1 where a grid's texel centre is under a building."""
        off = grid.lattice_offset(Grid(0.0, 0.0, self.texel, 1, 1))
        if off is not None:
            return self.slot(*off, grid.width, normaliser=False, height=grid.height)[0].copy()
        T = self.TILE
        rows, cols = -(-grid.height // T), -(-grid.width // T)
        corners = np.array([(c * T, r * T) for r in range(rows) for c in range(cols)])
        out = np.zeros((rows * T, cols * T), np.uint8)
        for a in range(0, len(corners), 64):
            m = self._masks(corners[a:a + 64], T, grid.texel, (grid.x0, grid.y0))
            for k, (x, y) in enumerate(corners[a:a + 64]):
                out[y:y + T, x:x + T] = m[k]
        return out[:grid.height, :grid.width]

    def coverage(self, grid: Grid) -> np.ndarray:
        """(H, W) float32 free-floor share of each texel of a grid on the lattice whose texel is a whole
        number f of floor texels: the mean over its f × f floor texels of (1 − mask)."""
        f = round(grid.texel / self.texel)
        ix, iy = grid.lattice_offset(Grid(0.0, 0.0, grid.texel, 1, 1))
        out = np.empty(grid.shape, np.float32)
        band = max(1, BAND_TEXELS // max(grid.width * f * f, 1))
        for r0 in range(0, grid.height, band):
            r1 = min(grid.height, r0 + band)
            m = self.slot(ix * f, (iy + r0) * f, grid.width * f, normaliser=False, height=(r1 - r0) * f)[0]
            free = 1.0 - m.reshape(r1 - r0, f, grid.width, f).astype(np.float64).mean(axis=(1, 3))
            out[r0:r1] = free.astype(np.float32)
        return out
