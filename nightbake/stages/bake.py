"""Stage 2, bake: the aerial light map L (paper §3.2).

L holds, for every floor texel centre P, the exact unoccluded direct
illuminance of every lamp within ``r_max`` (horizontal distance):

    E(P) = Φ i(θ, φ) cos θ / d²      (lux; i in cd/lm, d = |P - lamp|)

summed over lamps. It is computed in ``kernels/aerial.cl`` (one work-item per
strip of 8 texels, one work-group per tile, which loops over the lamps whose reach meets
the tile: :func:`tile_lamps`); ``nightbake.oracles.bakes`` holds
the numpy reference the tests compare it with. Its facade twin, :func:`facade_map`,
holds the same unoccluded illuminance on every facade texel (the default facade
light of untraced lamps); the paper's approximation, :func:`facade_factor`, dims
L below a wall point with its height.
"""

from __future__ import annotations

import math

import numpy as np

from nightbake.core import budget
from nightbake.device.contract import AERIAL_STRIP as STRIP, AERIAL_TILE as TILE
from nightbake.device.runtime import runtime
from nightbake.device.facades import FacadeTexels
from nightbake.core.lamps import Lamps
from nightbake.photometry.profile import TABLE, pack
from nightbake.core.raster import Grid
from nightbake.tolerances import MIN_LAMP_HEIGHT

BAND_ROWS = 1024   # rows per kernel launch (bounded launches); a multiple of TILE


def lamp_illuminance(lamps: Lamps, i: int, x: np.ndarray, y: np.ndarray, r_max: float,
                     octahedral: int = 0) -> np.ndarray:
    """Closed-form unoccluded floor illuminance (lux) of lamp ``i`` at local floor points, float64
    (``octahedral``: the profile read as :func:`aerial_map` reads it with that argument)."""
    q = lamps.position[i]
    dx, dy = np.asarray(x, np.float64) - q[0], np.asarray(y, np.float64) - q[1]
    r2 = dx * dx + dy * dy
    d2 = r2 + q[2] ** 2
    d = np.stack(np.broadcast_arrays(dx, dy, np.full_like(dx, -q[2])), axis=-1)
    e = lamps.intensity(i, d, octahedral) * q[2] / (d2 * np.sqrt(d2))
    return np.where(r2 <= r_max * r_max, e, 0.0)


def aerial_map(lamps: Lamps, grid: Grid, r_max: float, rows: slice | None = None,
               cols: slice | None = None, octahedral: int = 0) -> np.ndarray:
    """(H, W) float32 aerial light map L in lux, computed in OpenCL.

    ``rows``/``cols`` (starting on multiples of TILE) bake only that window of the
    grid, bit-identical to the same texels of a whole bake: texel centres are computed
    from the grid's origin and each texel sums the same lamps in the same order (its
    tile's, in lamp order). Lamps are launched in groups of one profile kind (the kernel
    is specialised per kind), each group adding onto the map in a fixed order. ``octahedral`` = n > 0
    reads table profiles resampled on an n × n octahedral map (``[aerial] lookup = "resampled"``).
    """
    import pyopencl as cl

    rows = rows or slice(0, grid.height)
    cols = cols or slice(0, grid.width)
    if rows.start % TILE or cols.start % TILE:
        raise ValueError("a window of the aerial map must start on a tile")
    height, width = rows.stop - rows.start, cols.stop - cols.start
    budget.require(height * width, "texels in L", f"[aerial] texel_m = {grid.texel:g} over a "
                   f"{grid.width * grid.texel:.4g} × {grid.height * grid.texel:.4g} m floor",
                   budget.BYTES_PER_FLOOR_TEXEL, "raise [aerial] texel_m")
    out = np.zeros((height, width), np.float32)
    if len(lamps) == 0 or height <= 0 or width <= 0:
        return out
    rt = runtime()
    kinds = np.array([p.kind for p in lamps.profiles], np.int32)[lamps.profile_index]
    prof_bufs = [rt.to_device(a) for a in pack(lamps.profiles, octahedral)]
    lamp_bufs = [rt.to_device(a) for a in (np.concatenate([lamps.position, lamps.flux[:, None]], 1).astype(np.float32),
                                           lamps.rotation.astype(np.float32).ravel(),
                                           lamps.profile_index.astype(np.int32))]
    tiles_x = math.ceil(width / TILE)
    for r0 in range(0, height, BAND_ROWS):
        band = min(BAND_ROWS, height - r0)
        row0, col0 = rows.start + r0, cols.start
        tiles_y = math.ceil(band / TILE)
        dev_out = rt.empty((band, width), np.float32)
        launched = 0
        for kind in np.unique(kinds[lamps.flux > 0]):
            start, members = tile_lamps(lamps, np.flatnonzero((kinds == kind) & (lamps.flux > 0)), grid, row0, col0,
                                        tiles_x, tiles_y, r_max)
            if not len(members):
                continue
            kernel = rt.kernel("aerial", "aerial", {"KIND": int(kind), "OCTA": octahedral})
            kernel(rt.queue, (tiles_x * TILE // STRIP, tiles_y * TILE), (TILE // STRIP, TILE),
                   np.int32(width), np.int32(band), np.float32(grid.x0), np.float32(grid.y0), np.int32(col0),
                   np.int32(row0), np.float32(grid.texel), np.float32(r_max), np.int32(tiles_x),
                   np.int32(launched > 0), rt.to_device(start), rt.to_device(members), *lamp_bufs, *prof_bufs,
                   dev_out)
            launched += 1
        if launched:
            cl.enqueue_copy(rt.queue, out[r0:r0 + band], dev_out)
    return out


def resampling_errors(lamps: Lamps, cells: int) -> dict[str, float]:
    """The largest |I_map - I| over the peak of each measured profile the lamps use, read from a cells²
    octahedral map as :func:`aerial_map` reads it with ``octahedral=cells``, by profile name."""
    used = [lamps.profiles[k] for k in np.unique(lamps.profile_index)]
    return {p.name: p.resampling_error(cells) for p in used if p.kind == TABLE}


def tile_lamps(lamps: Lamps, idx: np.ndarray, grid: Grid, row0: int, col0: int, tiles_x: int, tiles_y: int,
               r_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Each tile's lamps among ``idx``, as CSR: (tiles + 1,) int32 starts and int32 lamp indices, in lamp
    order within a tile; tiles of TILE² texels from texel (row0, col0), row-major. A lamp is listed for a
    tile when its reach (a hair wider: the kernel decides per texel in float32) meets the tile."""
    span = TILE * grid.texel
    x = lamps.position[idx, 0] - (grid.x0 + col0 * grid.texel)
    y = lamps.position[idx, 1] - (grid.y0 + row0 * grid.texel)
    reach = r_max * (1 + 1e-6) + 1e-3 * grid.texel
    i0, i1 = (np.clip(np.floor((x + s * reach) / span), 0, tiles_x - 1).astype(np.int64) for s in (-1, 1))
    j0, j1 = (np.clip(np.floor((y + s * reach) / span), 0, tiles_y - 1).astype(np.int64) for s in (-1, 1))
    inside = (x + reach >= 0) & (x - reach <= tiles_x * span) & (y + reach >= 0) & (y - reach <= tiles_y * span)
    nx, ny = np.where(inside, i1 - i0 + 1, 0), np.where(inside, j1 - j0 + 1, 0)
    count = nx * ny
    lamp = np.repeat(np.arange(len(idx)), count)
    k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    ti, tj = i0[lamp] + k % nx[lamp], j0[lamp] + k // nx[lamp]
    # the tile's nearest point to the lamp: within reach, or the lamp lights none of its texels
    cx = np.clip(x[lamp], ti * span, (ti + 1) * span) - x[lamp]
    cy = np.clip(y[lamp], tj * span, (tj + 1) * span) - y[lamp]
    near = cx * cx + cy * cy <= reach * reach
    tile, lamp = (tj * tiles_x + ti)[near], lamp[near]
    order = np.lexsort((lamp, tile))
    start = np.concatenate([[0], np.cumsum(np.bincount(tile, minlength=tiles_x * tiles_y))])
    return start.astype(np.int32), idx[lamp[order]].astype(np.int32)


def facade_map(lamps: Lamps, texels: FacadeTexels, r_max: float, octahedral: int = 0) -> np.ndarray:
    """(T,) float32 lux over the flat array of ``texels``' atlases (a scene's, or a page's): the facade twin
    of L, every lamp's exact unoccluded illuminance E = Φ i(θ, φ) cos θ / d² at each facade texel centre
    within its reach (``octahedral``: the profiles read as :func:`aerial_map` reads them). Each block sums
    its lamps in lamp order, so a page gives the very bits of the same texels of a whole bake, with any
    superset of the lamps that reach it."""
    blk = texels.blocks[0]
    out = np.zeros(texels.atlases.n_texels, np.float32)
    if not len(blk) or not len(lamps):
        return out
    pairs = np.stack(texels.lit_pairs(lamps, r_max), axis=1)
    if not len(pairs):
        return out
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    used, first = np.unique(pairs[:, 0], return_index=True)
    start = np.append(first, len(pairs)).astype(np.int32)
    rt = runtime()
    buf = rt.to_device(out, writable=True)
    pos = np.concatenate([lamps.position, lamps.flux[:, None]], axis=1).astype(np.float32)
    rt.launch(rt.kernel("aerial", "aerial_facades", {"OCTA": octahedral}), (len(used),), np.int32(len(used)),
              rt.to_device(np.concatenate([np.zeros((len(used), 1), np.int64), blk[used]], 1).astype(np.int32)),
              rt.to_device(start), rt.to_device(pairs[:, 1].astype(np.int32)), np.float32(r_max), rt.to_device(pos),
              rt.to_device(lamps.rotation.astype(np.float32).ravel()), rt.to_device(lamps.profile_index.astype(np.int32)),
              *(rt.to_device(a) for a in pack(lamps.profiles, octahedral)), texels.tri_normal, *texels.bufs, buf)
    return rt.from_device(buf, out.shape, np.float32)


def lamps_near_box(lamps: Lamps, box: np.ndarray | None, r_max: float) -> np.ndarray:
    """Indices (ascending) of the lamps within r_max (horizontally) of a box (xmin, ymin, xmax, ymax)."""
    if box is None or not len(lamps):
        return np.zeros(0, np.int64)
    p = lamps.position
    dx = np.maximum(np.maximum(box[0] - p[:, 0], p[:, 0] - box[2]), 0.0)
    dy = np.maximum(np.maximum(box[1] - p[:, 1], p[:, 1] - box[3]), 0.0)
    return np.flatnonzero(dx * dx + dy * dy <= r_max**2)


def facade_factor(z: np.ndarray, lamp_height: float) -> np.ndarray:
    """Paper's facade dimming: a wall point at height z gets L below it × this factor.

    Linear from 1 at the floor to 0 at twice the typical lamp height: walls
    are lit most near the lamps' level and fade above them.
    """
    h = max(float(lamp_height), MIN_LAMP_HEIGHT)
    return np.clip(1.0 - np.asarray(z, np.float64) / (2.0 * h), 0.0, 1.0)
