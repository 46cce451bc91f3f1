"""Facade texels on the device: where every atlas texel lies on the buildings, in blocks of 4 × 4.

The kernels that light facade texels (the gather of direct light, the unoccluded facade map of
untraced lamps) work on blocks of 4 × 4 texels of one chart, sixteen lanes at a time. This module
uploads what they need for some atlases — a page, or those near a group of lamps — (each triangle's
vertices, material and normal, its UV → barycentric map, the atlases' texel owners and charts) and
finds, for many lamps at once, the blocks each can light: in its reach, in a chart it sees the front
of, not above a full cut-off optic.
"""

from __future__ import annotations

import math
from functools import cached_property

import numpy as np

from nightbake.core.atlas import AtlasSet
from nightbake.device.contract import BLOCK
from nightbake.device.runtime import runtime
from nightbake.core.region import NearTriangles
from nightbake.core.geometry import Buildings
from nightbake.core.lamps import Lamps
from nightbake.tolerances import UV_DET_EPS

CHART_CELL_M = 32.0  # cell side of the grid that finds the charts near a lamp


def ranks(sizes: np.ndarray) -> np.ndarray:
    """0 … size-1 for each of the sizes, concatenated."""
    sizes = np.asarray(sizes, np.int64)
    return np.arange(int(sizes.sum())) - np.repeat(np.cumsum(sizes) - sizes, sizes)


def surface_frames(b: Buildings) -> np.ndarray:
    """(n, 3, 4) float32 per triangle (original order): v0, e1 = v1 - v0, e2 = v2 - v0."""
    out = np.zeros((max(len(b), 1), 3, 4), np.float32)
    if len(b):
        t = b.triangles.astype(np.float64)
        out[:len(b), 0, :3], out[:len(b), 1, :3], out[:len(b), 2, :3] = t[:, 0], t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    return out


def uv_inverse(a: AtlasSet) -> np.ndarray:
    """(n, 2, 4) float32 per triangle: the matrix taking an atlas point's offset from the triangle's
    first UV corner to barycentrics (u, v), then that corner: ((m00, m01, m10, m11), (u0, v0, 0, 0))."""
    n = len(a.tri_uv)
    out = np.zeros((max(n, 1), 2, 4), np.float32)
    if n:
        uv = a.tri_uv.astype(np.float64)
        e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
        det = e1[:, 0] * e2[:, 1] - e2[:, 0] * e1[:, 1]
        ok = np.abs(det) > UV_DET_EPS
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        out[:n, 0] = np.stack([e2[:, 1] * inv, -e2[:, 0] * inv, -e1[:, 1] * inv, e1[:, 0] * inv], axis=1)
        out[:n, 1, :2] = uv[:, 0]
    return out


def chart_blocks(a: AtlasSet, charts: np.ndarray) -> np.ndarray:
    """(m, 3) int64 (chart, x0, y0): every 4 × 4 block of the charts' texel rectangles."""
    charts = np.asarray(charts, np.int64)
    if not len(charts):
        return np.zeros((0, 3), np.int64)
    rx, ry, rw, rh = (a.chart_rect[charts, k].astype(np.int64) for k in (1, 2, 3, 4))
    bw, bh = -(-rw // BLOCK), -(-rh // BLOCK)
    n = bw * bh
    k = np.repeat(np.arange(len(charts)), n)
    local = ranks(n)
    return np.stack([charts[k], rx[k] + BLOCK * (local % bw[k]), ry[k] + BLOCK * (local // bw[k])], axis=1)


class Surfaces:
    """A scene's triangles as the kernels read them (uploaded once): what the floor masks need."""

    def __init__(self, buildings: Buildings):
        self.b = buildings
        rt = runtime()
        nrm = np.zeros((max(len(buildings), 1), 4), np.float32)
        if len(buildings):
            nrm[:, :3] = buildings.normals
            nrm[:, 3] = buildings.material.astype(np.int32).view(np.float32)
        self.tri_normal = rt.to_device(nrm)  # xyz: normal, w: material (int bits)

    @cached_property
    def frames(self):
        """v0, e1, e2 of each triangle on the device, uploaded when first asked (a trace's BVH needs the
        normals alone)."""
        return runtime().to_device(surface_frames(self.b))


class ChartGrid:
    """The charts of an atlas set binned on a grid of cells (host only): the charts near a point."""

    def __init__(self, atlases: AtlasSet):
        self.atlases = atlases

    def charts_in_reach(self, xy: np.ndarray, r_max: float) -> np.ndarray:
        """Indices (ascending) of the charts whose triangles come within r_max of a point (horizontally)."""
        return self.pairs_in_reach(np.asarray(xy, np.float64).reshape(1, 2), r_max)[1]

    def pairs_in_reach(self, xy: np.ndarray, r_max: float) -> tuple[np.ndarray, np.ndarray]:
        """(point, chart) for every chart whose triangles come within r_max of one of the points
        ``xy`` (m, 2), horizontally: two (k,) int64 arrays, by point, charts ascending. The charts of the
        grid cells the reach overlaps, then their boxes tested exactly."""
        pt, cand = self._candidates(np.asarray(xy, np.float64), r_max)
        b, p = self.atlases.chart_box[cand], xy[pt]
        dx = np.maximum(np.maximum(b[:, 0] - p[:, 0], p[:, 0] - b[:, 2]), 0.0)
        dy = np.maximum(np.maximum(b[:, 1] - p[:, 1], p[:, 1] - b[:, 3]), 0.0)
        keep = dx * dx + dy * dy <= r_max**2
        return pt[keep], cand[keep]

    def _candidates(self, xy: np.ndarray, r_max: float) -> tuple[np.ndarray, np.ndarray]:
        """(point, chart) of the charts in the grid cells each point's reach overlaps, by point, charts ascending."""
        cell, x0, y0, cols, rows, start, charts = self._grid
        none = np.zeros(0, np.int64)
        if not len(charts) or not len(xy):
            return none, none
        c0, c1 = (np.clip(np.floor((xy[:, 0] + s * r_max - x0) / cell), 0, cols - 1).astype(np.int64) for s in (-1, 1))
        r0, r1 = (np.clip(np.floor((xy[:, 1] + s * r_max - y0) / cell), 0, rows - 1).astype(np.int64) for s in (-1, 1))
        # one run of the grid's CSR per (point, row of cells): cells c0 … c1 of that row
        pt = np.repeat(np.arange(len(xy)), r1 - r0 + 1)
        row = r0[pt] + ranks(r1 - r0 + 1)
        lo, hi = start[row * cols + c0[pt]], start[row * cols + c1[pt] + 1]
        pt = np.repeat(pt, hi - lo)
        cand = charts[np.repeat(lo, hi - lo) + ranks(hi - lo)]
        key = np.unique(pt * self.atlases.n_charts + cand)  # a chart in several cells counts once
        return key // self.atlases.n_charts, key % self.atlases.n_charts

    @cached_property
    def _grid(self) -> tuple[float, float, float, int, int, np.ndarray, np.ndarray]:
        """The charts binned by the cells of a square grid their boxes overlap: cell side (m), corner x,
        y, columns, rows, CSR starts (cells + 1,) and chart indices — a city's lamps each look at a few
        cells instead of every chart."""
        bb = self.atlases.chart_box.astype(np.float64)
        ok = np.flatnonzero(np.isfinite(bb).all(axis=1))  # a chart without triangles has no box
        if not len(ok):
            return 1.0, 0.0, 0.0, 1, 1, np.zeros(2, np.int64), np.zeros(0, np.int64)
        x0, y0 = bb[ok, 0].min(), bb[ok, 1].min()
        extent = max(bb[ok, 2].max() - x0, bb[ok, 3].max() - y0)
        cell = max(CHART_CELL_M, extent / 2048)  # at most 2048² cells
        c0, c1 = (np.floor((bb[ok, j] - x0) / cell).astype(np.int64) for j in (0, 2))
        r0, r1 = (np.floor((bb[ok, j] - y0) / cell).astype(np.int64) for j in (1, 3))
        cols, rows = int(c1.max()) + 1, int(r1.max()) + 1
        w, n = c1 - c0 + 1, (c1 - c0 + 1) * (r1 - r0 + 1)
        k = np.repeat(np.arange(len(ok)), n)
        local = ranks(n)
        cell_id = (r0[k] + local // w[k]) * cols + c0[k] + local % w[k]
        order = np.argsort(cell_id, kind="stable")
        start = np.concatenate([[0], np.cumsum(np.bincount(cell_id, minlength=cols * rows))]).astype(np.int64)
        return cell, x0, y0, cols, rows, start, ok[k[order]]


class BlockCharts(ChartGrid):
    """The charts near a point found through the blocks near it (:class:`NearTriangles`): no grid over all
    of a city's charts. A chart's box lies in its block's, so the blocks whose box comes within the reach
    (square test) hold every chart within it, and the answer is the grid's."""

    def __init__(self, atlases: AtlasSet, near: NearTriangles):
        super().__init__(atlases)
        self.near = near
        self.order = np.argsort(atlases.block, kind="stable")  # atlases by block: a block's are one run
        self.start = np.searchsorted(atlases.block[self.order], np.arange(len(near.index.count) + 1))

    def _candidates(self, xy: np.ndarray, r_max: float) -> tuple[np.ndarray, np.ndarray]:
        c_start = self.atlases.atlas_charts
        pts, cands = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
        for k, (x, y) in enumerate(xy):
            blk = self.near.blocks.near(x, y, r_max)
            n = self.start[blk + 1] - self.start[blk]
            atl = self.order[np.repeat(self.start[blk], n) + ranks(n)]
            m = c_start[atl + 1] - c_start[atl]
            cands.append(np.sort(np.repeat(c_start[atl], m) + ranks(m)))
            pts.append(np.full(len(cands[-1]), k, np.int64))
        return np.concatenate(pts), np.concatenate(cands)


class FacadeTexels:
    """A scene's facade texels as the lighting kernels read them (uploaded once) — or those of one page
    of its atlases (:meth:`AtlasSet.page`, with the page's triangles)."""

    def __init__(self, buildings: Buildings, atlases: AtlasSet, surfaces: Surfaces | None = None):
        self.b, self.atlases, self.chart_grid = buildings, atlases, ChartGrid(atlases)
        rt = self.rt = runtime()
        self.surfaces = surfaces or Surfaces(buildings)
        self.tri_normal = self.surfaces.tri_normal
        a = atlases
        self.width, self.offset, self.chart = (rt.to_device(x) for x in (
            a.width.astype(np.int32), a.offset[:-1].astype(np.int64), a.chart.astype(np.int32)))
        self.chart_rect = rt.to_device(a.chart_rect.astype(np.int32).ravel())
        # TEXEL_ARGS of kernels/gather.cl: surfaces, their UV maps, the atlases' owners and charts
        self.bufs = [self.surfaces.frames, rt.to_device(uv_inverse(a)), self.width, self.offset,
                     rt.to_device(a.owner.astype(np.int32)), self.chart, self.chart_rect]

    # ------------------------------------------------------------------ charts
    def charts_in_reach(self, xy: np.ndarray, r_max: float) -> np.ndarray:
        return self.chart_grid.charts_in_reach(xy, r_max)

    @cached_property
    def _chart_triangles(self) -> tuple[np.ndarray, np.ndarray]:
        """CSR of the triangles of each chart: (C + 1,) starts into (n,) triangle indices."""
        tc = self.atlases.tri_chart
        tri = np.flatnonzero(tc >= 0)
        tri = tri[np.argsort(tc[tri], kind="stable")]
        start = np.concatenate([[0], np.cumsum(np.bincount(tc[tri], minlength=self.atlases.n_charts))])
        return start.astype(np.int64), tri

    # ------------------------------------------------------------------ blocks
    @cached_property
    def blocks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The blocks of every chart that own a texel: (chart, x0, y0) (B, 3) int64 sorted by chart, the
        CSR starts of each chart's blocks (C + 1,), and the boxes of their texel centres, widened by a
        texel: lo, hi (B, 3) float64."""
        rt, a = self.rt, self.atlases
        if not a.n_charts:
            return np.zeros((0, 3), np.int64), np.zeros(1, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
        blk = chart_blocks(a, np.arange(a.n_charts))
        lo, hi = rt.empty((len(blk), 4), np.float32), rt.empty((len(blk), 4), np.float32)
        rt.launch(rt.kernel("gather", "facade_block_bounds"), (len(blk),), np.int32(len(blk)),
                  rt.to_device(np.concatenate([np.zeros((len(blk), 1), np.int64), blk], 1).astype(np.int32)),
                  self.tri_normal, *self.bufs, lo, hi)
        lo = rt.from_device(lo, (len(blk), 4), np.float32).astype(np.float64)
        hi = rt.from_device(hi, (len(blk), 4), np.float32).astype(np.float64)
        keep = lo[:, 3] > 0
        t = self.atlases.texel_m
        blk, lo, hi = blk[keep], lo[keep, :3] - t, hi[keep, :3] + t
        start = np.concatenate([[0], np.cumsum(np.bincount(blk[:, 0], minlength=a.n_charts))]).astype(np.int64)
        return blk, start, lo, hi

    def lit_pairs(self, lamps: Lamps, r_max: float, chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
        """(rows of :attr:`blocks`, lamp) for every block a lamp may light: within its reach, in a chart
        whose front it sees, and not above it when its optic is a full cut-off. Two (k,) int64 arrays, by
        lamp, rows ascending; ``chunk`` lamps at a time bound the temporaries."""
        parts = [self._lit_pairs(lamps, np.arange(i, min(i + chunk, len(lamps))), r_max)
                 for i in range(0, len(lamps), chunk)]
        if not parts:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return tuple(np.concatenate(x) for x in zip(*parts))

    def _lit_pairs(self, lamps: Lamps, idx: np.ndarray, r_max: float) -> tuple[np.ndarray, np.ndarray]:
        blk, start, lo, hi = self.blocks
        q = lamps.position[idx].astype(np.float64)
        pt, charts = self.chart_grid.pairs_in_reach(q[:, :2], r_max)
        # a chart gets direct light from a lamp only if the lamp sees the front of one of its triangles
        cs, tri = self._chart_triangles
        n = cs[charts + 1] - cs[charts]
        rows = tri[np.repeat(cs[charts], n) + ranks(n)]
        t = self.b.triangles[rows].astype(np.float64)
        d = q[np.repeat(pt, n)][:, None, :] - t
        facing = (np.einsum("kvi,ki->kv", d, self.b.normals[rows].astype(np.float64)) > 0).any(axis=1)
        sees = np.bincount(np.repeat(np.arange(len(charts)), n), weights=facing, minlength=len(charts)) > 0
        pt, charts = pt[sees], charts[sees]
        n = start[charts + 1] - start[charts]
        rows, pt = np.repeat(start[charts], n) + ranks(n), np.repeat(pt, n)
        p = q[pt]
        dx = np.maximum(np.maximum(lo[rows, 0] - p[:, 0], p[:, 0] - hi[rows, 0]), 0.0)
        dy = np.maximum(np.maximum(lo[rows, 1] - p[:, 1], p[:, 1] - hi[rows, 1]), 0.0)
        keep = dx * dx + dy * dy <= r_max**2
        reach = np.array([prof.theta_reach for prof in lamps.profiles])[lamps.profile_index[idx]] \
            + np.radians(np.abs(lamps.tilt_deg[idx]))
        cut = reach <= math.pi / 2  # a full cut-off optic lights nothing above the lamp
        keep &= ~cut[pt] | (lo[rows, 2] <= p[:, 2])
        return rows[keep], idx[pt[keep]]

    def block_texels(self, blk: np.ndarray) -> np.ndarray:
        """(m, 16) int64 flat texel indices of blocks (chart, x0, y0) (m, 3), lane k = texel
        (x0 + k % 4, y0 + k // 4); -1 for lanes beyond the chart's rectangle."""
        a = self.atlases
        lane = np.arange(BLOCK * BLOCK)
        x = blk[:, 1:2] + lane % BLOCK
        y = blk[:, 2:3] + lane // BLOCK
        at, rx, ry, rw, rh = (a.chart_rect[blk[:, 0], k].astype(np.int64)[:, None] for k in range(5))
        idx = a.offset[at] + y * a.width[at].astype(np.int64) + x
        return np.where((x < rx + rw) & (y < ry + rh), idx, -1)

    def flux(self, idx: np.ndarray, val: np.ndarray) -> float:
        """The flux (lm) of a sparse facade map: lux times each texel's surface area."""
        a = self.atlases
        owner = a.owner[idx]
        area = np.where(owner >= 0, a.tri_texel_area[np.maximum(owner, 0)], a.texel_m**2)
        return float((val.astype(np.float64) * area).sum())
