"""Exact shadows of a point lamp on a plane, as polygons: the shadow rasterisation of the gather.

A triangle blocks the segment from a point P of a receiving plane to the lamp L exactly when P
lies in the central projection from L, onto the plane, of the triangle's part between the two
(the slab 0 < s < s_L, with s the height above the plane and s_L the lamp's). That projection
is a convex polygon, so "is P in shadow" is a handful of half-plane tests per nearby polygon —
the same answer as a shadow ray through the BVH, without the traversal. The polygons of a
receiver (a lamp's floor slot, or a planar facade chart) are binned into tiles of TILE × TILE
texels so a block of texels tests only those that can cover it.

Receivers are described in their own 2-D texel frame: a point of the plane at texel coordinates
(x, y) (x along the first axis, y along the second, in texels from the receiver's corner). Edges
are kept as normalised half-planes a·x + b·y + c ≥ 0, padded to MAX_EDGES with always-true ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nightbake.device.contract import MAX_EDGES, SHADOW_TILE as TILE
from nightbake.tolerances import EDGE_EPS, POLY_AREA_EPS, SHADOW_REL_FAR, SLAB_EPS

CELL_M = 32.0    # cell of the triangle grid that finds the triangles near a lamp


class BoxGrid:
    """Uniform grid over xy boxes: the boxes near a point, fast.

    Boxes are kept as given (float32: a min or max of float32 corners is exact), and the cells as a CSR
    over their sorted keys: a city's million triangles take 20 bytes each, not a dict per cell."""

    def __init__(self, lo_xy: np.ndarray, hi_xy: np.ndarray, z_lo: np.ndarray, cell: float = CELL_M,
                 keep: np.ndarray | None = None):
        self.cell = cell
        self.lo_xy, self.hi_xy, self.z_lo = lo_xy, hi_xy, z_lo
        self.c0, self.ny = np.zeros(2, np.int64), 1
        self.keys, self.start, self.members = np.zeros(0, np.int64), np.zeros(1, np.int64), np.zeros(0, np.int32)
        kept = np.arange(len(lo_xy), dtype=np.int32) if keep is None else np.flatnonzero(keep).astype(np.int32)
        if not len(kept):
            return
        c0 = np.floor(lo_xy[kept] / cell).astype(np.int64)
        c1 = np.floor(hi_xy[kept] / cell).astype(np.int64)
        self.c0, self.ny = c0.min(axis=0), int(c1[:, 1].max() - c0[:, 1].min()) + 1
        span = c1 - c0 + 1
        n = span[:, 0] * span[:, 1]
        k = np.repeat(np.arange(len(kept)), n)
        local = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
        key = self._key(c0[k, 0] + local % span[k, 0], c0[k, 1] + local // span[k, 0])
        del local
        order = np.argsort(key, kind="stable")
        key, self.members = key[order], kept[k[order]]
        first = np.concatenate([[True], key[1:] != key[:-1]])
        self.keys = key[first]
        self.start = np.append(np.flatnonzero(first), len(key))

    def _key(self, cx: np.ndarray, cy: np.ndarray) -> np.ndarray:
        return (np.asarray(cx, np.int64) - self.c0[0]) * self.ny + (np.asarray(cy, np.int64) - self.c0[1])

    def near(self, x: float, y: float, radius: float, z_below: float = np.inf) -> np.ndarray:
        """Indices of the boxes that come within ``radius`` of (x, y) (square test) and reach below
        ``z_below``, sorted."""
        c = self.cell
        cx = np.arange(int(np.floor((x - radius) / c)), int(np.floor((x + radius) / c)) + 1)
        cy = np.arange(int(np.floor((y - radius) / c)), int(np.floor((y + radius) / c)) + 1)
        cy = cy[(cy >= self.c0[1]) & (cy < self.c0[1] + self.ny)]  # beyond, a key would name a cell of another column
        key = self._key(*np.meshgrid(cx, cy, indexing="ij")).ravel()
        at = np.clip(np.searchsorted(self.keys, key), 0, max(len(self.keys) - 1, 0))
        hit = at[self.keys[at] == key] if len(self.keys) else at[:0]
        if not len(hit):
            return np.zeros(0, np.int64)
        k = np.unique(np.concatenate([self.members[self.start[h]:self.start[h + 1]] for h in hit])).astype(np.int64)
        return k[boxes_near(self.lo_xy[k], self.hi_xy[k], self.z_lo[k], x, y, radius, z_below)]


def boxes_near(lo_xy: np.ndarray, hi_xy: np.ndarray, z_lo: np.ndarray, x: float, y: float, radius: float,
               z_below: float) -> np.ndarray:
    """(k,) bool: which xy boxes come within ``radius`` of (x, y) (square test) and reach below ``z_below``,
    tested in double as given."""
    lo, hi = lo_xy.astype(np.float64), hi_xy.astype(np.float64)
    return ((lo[:, 0] <= x + radius) & (hi[:, 0] >= x - radius) & (lo[:, 1] <= y + radius)
            & (hi[:, 1] >= y - radius) & (z_lo.astype(np.float64) < z_below))


class TriangleGrid(BoxGrid):
    """A :class:`BoxGrid` over the triangles' xy bounding boxes: the triangles near a point."""

    def __init__(self, triangles: np.ndarray, cell: float = CELL_M):
        tri = np.asarray(triangles)
        if not len(tri):
            super().__init__(np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), np.zeros(0, np.float32), cell)
            return
        super().__init__(tri[:, :, :2].min(axis=1), tri[:, :, :2].max(axis=1), tri[:, :, 2].min(axis=1), cell)


@dataclass(frozen=True)
class Receivers:
    """Shadow polygons of several receivers, binned into tiles.

    ``edges`` (P, MAX_EDGES, 4) float32 half-planes (a, b, c, 0) in each receiver's texel frame;
    ``tile_start`` (R · tiles_x · tiles_y + 1) int32 CSR into ``tile_poly`` (K,) int32: the polygons
    that may cover tile t of receiver r are tile_poly[tile_start[r·T + t] : tile_start[r·T + t + 1]].
    """

    edges: np.ndarray
    tile_start: np.ndarray
    tile_poly: np.ndarray
    tiles_x: np.ndarray   # (R,) int32 tiles along each receiver's x
    tile_base: np.ndarray  # (R,) int32 index of each receiver's first tile


def clip_slab(tri: np.ndarray, s: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Clip triangles to lo ≤ s ≤ hi, with s (m, 3) the vertices' heights above the plane.

    ``tri`` (m, 3, 3); returns polygons (m, 9, 3) and a validity mask (m, 9): vertices in order
    around each polygon (at most five valid)."""
    m = len(tri)
    out = np.zeros((m, 9, 3))
    ok = np.zeros((m, 9), bool)
    for e in range(3):
        a, b = tri[:, e], tri[:, (e + 1) % 3]
        sa, sb = s[:, e], s[:, (e + 1) % 3]
        out[:, 3 * e] = a
        ok[:, 3 * e] = (sa >= lo) & (sa <= hi)
        ds = sb - sa
        safe = np.where(np.abs(ds) > SLAB_EPS, ds, 1.0)
        cand = []
        for bound in (lo, hi):
            t = (bound - sa) / safe
            cross = (np.abs(ds) > SLAB_EPS) & (t > 0) & (t < 1)
            cand.append((np.where(cross, t, 2.0), cross))
        (t1, c1), (t2, c2) = cand
        first = t1 <= t2
        for slot, (t, c) in ((1, (np.where(first, t1, t2), np.where(first, c1, c2))),
                             (2, (np.where(first, t2, t1), np.where(first, c2, c1)))):
            out[:, 3 * e + slot] = a + np.clip(t, 0, 1)[:, None] * (b - a)
            ok[:, 3 * e + slot] = c
    return out, ok


def shadow_polygons(tri: np.ndarray, lamp: np.ndarray, normal: np.ndarray, offset: np.ndarray,
                    to_2d: np.ndarray, rel_far: float = SHADOW_REL_FAR) -> tuple[np.ndarray, np.ndarray]:
    """Shadows of triangles from point lamps on planes, as half-planes in the planes' 2-D frames.

    Per pair k: triangle ``tri[k]`` (3, 3), lamp ``lamp[k]`` (3,), plane n·X = offset with unit
    ``normal[k]`` (3,) facing the lamp, and the affine map ``to_2d[k]`` (2, 4) from 3-D points
    (homogeneous) to the plane's texel frame. The triangle is clipped to the slab between the
    plane and the lamp, leaving out a sliver of relative thickness ``rel_far`` at the lamp (whose
    shadow lies farther than 1/rel_far times the sliver's distance: beyond any receiver). Returns
    ``edges`` (m, MAX_EDGES, 4) float32 and ``box`` (m, 4) float64 (xmin, ymin, xmax, ymax) in
    texels, for the pairs whose shadow is not empty, and the indices of those pairs."""
    tri = np.asarray(tri, np.float64)
    s = np.einsum("kvi,ki->kv", tri, normal) - offset[:, None]
    s_lamp = np.einsum("ki,ki->k", lamp, normal) - offset
    poly, ok = clip_slab(tri, s, np.zeros(len(tri)), s_lamp * (1.0 - rel_far))
    sp = np.einsum("kvi,ki->kv", poly, normal) - offset[:, None]
    gap = s_lamp[:, None] - sp  # > 0 for every kept vertex: the slab stops short of the lamp
    scale = np.where(ok, s_lamp[:, None] / np.where(ok, gap, 1.0), 0.0)
    proj = lamp[:, None, :] + (poly - lamp[:, None, :]) * scale[..., None]
    uv = np.einsum("kji,kvi->kvj", to_2d[:, :, :3], proj) + to_2d[:, None, :, 3]
    # compact the valid vertices to the front, keeping their order
    order = np.argsort(~ok, axis=1, kind="stable")
    uv = np.take_along_axis(uv, order[..., None], axis=1)
    count = ok.sum(axis=1)
    keep = count >= 3
    uv, count = uv[keep], count[keep]
    idx = np.flatnonzero(keep)
    n = len(uv)
    if not n:
        return np.zeros((0, MAX_EDGES, 4), np.float32), np.zeros((0, 4)), idx
    j = np.arange(MAX_EDGES)
    valid = j[None, :] < count[:, None]
    nxt = np.where(j[None, :] + 1 < count[:, None], j[None, :] + 1, 0)
    p = uv[:, :MAX_EDGES]
    q = np.take_along_axis(uv, nxt[..., None], axis=1)
    x0, y0, x1, y1 = p[..., 0], p[..., 1], q[..., 0], q[..., 1]
    area = 0.5 * np.where(valid, x0 * y1 - x1 * y0, 0.0).sum(axis=1)
    sign = np.where(area >= 0, 1.0, -1.0)[:, None]
    a, b = -(y1 - y0) * sign, (x1 - x0) * sign
    norm = np.hypot(a, b)
    good = valid & (norm > EDGE_EPS)
    a, b = np.where(good, a / np.where(good, norm, 1), 0.0), np.where(good, b / np.where(good, norm, 1), 0.0)
    c = np.where(good, -(a * x0 + b * y0), 1.0)
    edges = np.stack([a, b, c, np.zeros_like(a)], axis=-1).astype(np.float32)
    pv = np.where(valid[..., None], p, np.nan)
    box = np.concatenate([np.nanmin(pv, axis=1), np.nanmax(pv, axis=1)], axis=1)
    big = np.abs(area) > POLY_AREA_EPS
    return edges[big], box[big], idx[big]


def bin_tiles(box: np.ndarray, receiver: np.ndarray, width: np.ndarray, height: np.ndarray,
              edges: np.ndarray) -> Receivers:
    """Bin polygons (their texel boxes ``box`` (m, 4) on receivers ``receiver`` (m,)) into the TILE ×
    TILE tiles of receivers of ``width`` × ``height`` texels (R,)."""
    tiles_x = -(-np.asarray(width, np.int64) // TILE)
    tiles_y = -(-np.asarray(height, np.int64) // TILE)
    base = np.concatenate([[0], np.cumsum(tiles_x * tiles_y)]).astype(np.int64)
    n_tiles = int(base[-1])
    if not len(box):
        return Receivers(np.zeros((1, MAX_EDGES, 4), np.float32), np.zeros(n_tiles + 1, np.int32),
                         np.zeros(1, np.int32), tiles_x.astype(np.int32), base[:-1].astype(np.int32))
    r = receiver.astype(np.int64)
    t0x = np.clip(np.floor(box[:, 0] / TILE), 0, tiles_x[r] - 1).astype(np.int64)
    t1x = np.clip(np.floor(box[:, 2] / TILE), -1, tiles_x[r] - 1).astype(np.int64)
    t0y = np.clip(np.floor(box[:, 1] / TILE), 0, tiles_y[r] - 1).astype(np.int64)
    t1y = np.clip(np.floor(box[:, 3] / TILE), -1, tiles_y[r] - 1).astype(np.int64)
    inside = (box[:, 2] >= 0) & (box[:, 3] >= 0) & (box[:, 0] < tiles_x[r] * TILE) & (box[:, 1] < tiles_y[r] * TILE)
    nx = np.where(inside, t1x - t0x + 1, 0)
    ny = np.where(inside, t1y - t0y + 1, 0)
    n = np.maximum(nx, 0) * np.maximum(ny, 0)
    k = np.repeat(np.arange(len(box)), n)
    local = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    tile = base[r[k]] + (t0y[k] + local // np.maximum(nx[k], 1)) * tiles_x[r[k]] + t0x[k] + local % np.maximum(nx[k], 1)
    order = np.argsort(tile, kind="stable")
    start = np.concatenate([[0], np.cumsum(np.bincount(tile, minlength=n_tiles))]).astype(np.int32)
    return Receivers(edges if len(edges) else np.zeros((1, MAX_EDGES, 4), np.float32), start,
                     k[order].astype(np.int32) if len(k) else np.zeros(1, np.int32), tiles_x.astype(np.int32),
                     base[:-1].astype(np.int32))
