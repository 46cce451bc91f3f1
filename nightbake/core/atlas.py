"""Facade UV atlases: two per block (exterior with roofs, interior courtyards), made by xatlas.

All atlases of a scene live in one flat texel array (atlas ``a`` occupies
``offset[a] : offset[a+1]``, row-major ``height × width``), so kernels and
light maps address facade texels with a single index. ``owner`` rasterises
which triangle covers each texel centre, and ``chart`` which chart, so that
splats and lookups never bleed between charts that are neighbours only in UV
space.

The atlases are in the Morton order of their blocks, so that a run of consecutive
atlases — a **page** (:meth:`AtlasSet.pages`) — covers a compact part of the city:
the stages that light facades work page by page, reading a page's texels from the
prepared file (:class:`TexelArrays`), and never hold a whole city's facade map.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from nightbake.core.geometry import EXTERIOR, INTERIOR, UNDERSIDE, Buildings, index_groups
from nightbake.core.imageio import PARTIAL, Chunked, FileArray, NpyAppender, npy_member, npz_members
from nightbake.core.recent import Recent
from nightbake.tolerances import DIV_EPS, UV_AREA_EPS, WEIGHT_EPS

PADDING = 2  # xatlas keeps charts 2·PADDING texels apart: each owns a gutter of 2 (exports/lightmaps.py)
TEXEL_ARRAYS = ("owner", "chart")  # the per-texel arrays of an atlas set
CHUNK_TEXELS = 1 << 20  # texels a step of the atlas building holds temporaries for (4 MB a map)
PART_TEXELS = CHUNK_TEXELS // 16  # texels whose per-texel temporaries (60 to 160 bytes) a step makes at once
PART_TRIANGLES = 1 << 16  # triangles whose temporaries (about 100 bytes each) a step makes at once


class TexelArrays:
    """The per-texel arrays of an atlas set (``owner``, ``chart``, (T,) int32): held in memory, or left in
    files (:class:`FileArray`) — the uncompressed .npz they were saved in, or one .npy each (``files``:
    name → path) while preprocess makes them. A city's are gigabytes; a stage reads the pages it works on."""

    def __init__(self, held: dict[str, np.ndarray] | None = None, path: Path | None = None,
                 files: dict[str, Path] | None = None):
        self.held, self.path, self.files = dict(held or {}), path, dict(files or {})
        self.stored: dict[str, FileArray] = {}
        if path is not None:
            self.stored = {k: FileArray(path, *v) for k, v in npz_members(path).items() if k in TEXEL_ARRAYS}
        for k, f in self.files.items():
            self.stored[k] = FileArray(f, *npy_member(f))

    def __getstate__(self) -> dict:  # pickled by path (a cluster's worker opens the file itself)
        return {"held": self.held if self.path is None and not self.files else {}, "path": self.path,
                "files": self.files}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["held"], state["path"], state["files"])

    def discard(self) -> None:
        """Remove its .npy files (it can still read them while it lives)."""
        for f in self.files.values():
            Path(f).unlink(missing_ok=True)

    def _array(self, name: str) -> np.ndarray | FileArray:
        return self.held[name] if name in self.held else self.stored[name]

    def size(self, name: str) -> int:
        return len(self._array(name))

    def whole(self, name: str) -> np.ndarray:
        """The whole (T,) array, read once and kept."""
        if name not in self.held:
            self.held[name] = np.asarray(self.stored[name])
        return self.held[name]

    def range(self, name: str, start: int, stop: int) -> np.ndarray:
        """Texels ``start:stop`` of the array (a copy when read from a file)."""
        return self._array(name)[start:stop]

    def chunked(self, name: str) -> Chunked:
        """The array as pieces of CHUNK_TEXELS, for :func:`write_npz` to write without holding it."""
        n = self.size(name)
        return Chunked(self._array(name).dtype, (n,), lambda: (self.range(name, t, min(t + CHUNK_TEXELS, n))
                                                              for t in range(0, n, CHUNK_TEXELS)))


class TexelWriter:
    """Owner and chart arrays made run by run of atlases: held, or appended to one .npy each in
    ``scratch`` (temporary names a killed run's successor removes)."""

    def __init__(self, scratch: Path | None):
        self.parts: dict[str, list] = {k: [] for k in TEXEL_ARRAYS}
        self.files = {} if scratch is None else {k: NpyAppender(scratch / f".{k}{PARTIAL}{os.getpid()}.npy", np.int32)
                                                 for k in TEXEL_ARRAYS}

    def write(self, **arrays: np.ndarray) -> None:
        for k, a in arrays.items():
            if k in self.files:
                self.files[k].append(a)
            else:
                self.parts[k].append(a.astype(np.int32))

    def arrays(self) -> TexelArrays:
        if self.files:
            return TexelArrays(files={k: f.close() for k, f in self.files.items()})
        return TexelArrays({k: np.concatenate(v + [np.zeros(0, np.int32)]) for k, v in self.parts.items()})

    def discard(self) -> None:
        """Remove its files."""
        for f in self.files.values():
            f.close()
            f.path.unlink(missing_ok=True)


@dataclass(frozen=True)
class AtlasSet:
    texel_m: float
    block: np.ndarray       # (A,) int32 block of each atlas
    side: np.ndarray        # (A,) uint8 EXTERIOR / INTERIOR
    width: np.ndarray       # (A,) int32
    height: np.ndarray      # (A,) int32
    offset: np.ndarray      # (A+1,) int64 start of each atlas in the flat texel array
    tri_atlas: np.ndarray   # (n,) int32 atlas of each triangle, -1 for undersides
    tri_uv: np.ndarray      # (n, 3, 2) float32 corner positions in texels (x right, y down the rows)
    tri_chart: np.ndarray   # (n,) int32 chart id, unique over the scene
    tri_texel_area: np.ndarray  # (n,) float32 m² of surface per texel (xatlas keeps scale, ~texel_m²)
    chart_rect: np.ndarray  # (C, 5) int32 per chart: atlas, x0, y0, width, height of its texels
    chart_box: np.ndarray   # (C, 4) float32 per chart: xmin, ymin, xmax, ymax of its triangles, m
    texels: TexelArrays     # owner: (T,) int32 triangle covering each texel centre, -1 none;
                            # chart: (T,) int32 chart of each texel, -1 none
    by_atlas: tuple[np.ndarray, np.ndarray] | None = None  # triangles_by_atlas, as saved (else made when asked)

    @property
    def owner(self) -> np.ndarray:
        return self.texels.whole("owner")

    @property
    def chart(self) -> np.ndarray:
        return self.texels.whole("chart")

    @property
    def n_charts(self) -> int:
        return len(self.chart_rect)

    @property
    def n_texels(self) -> int:
        return int(self.offset[-1])

    @property
    def n_atlases(self) -> int:
        return len(self.block)

    def mip_offsets(self, level: int) -> np.ndarray:
        """(A + 1,) start of each atlas at mip ``level`` (sides divided by 2^level, rounded up) in their flat
        concatenation; made once a level (every traced lamp and every atlas a view reads asks)."""
        memo = self.__dict__.setdefault("_mip_offsets", {})  # a frozen dataclass: a cache beside its fields
        if level not in memo:
            f = 2**level
            sizes = -(-self.height.astype(np.int64) // f) * -(-self.width.astype(np.int64) // f)
            memo[level] = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        return memo[level]

    def pages(self, max_texels: int) -> np.ndarray:
        """(P + 1,) first atlas of each page: runs of consecutive atlases of at most ``max_texels`` texels
        (an atlas larger than that is a page alone)."""
        return atlas_runs(self.offset, max_texels)

    def chart_range(self, a0: int, a1: int) -> tuple[int, int]:
        """The charts of atlases ``a0:a1``: consecutive, as charts are numbered in atlas order."""
        return int(self.atlas_charts[a0]), int(self.atlas_charts[a1])

    def page_box(self, a0: int, a1: int) -> np.ndarray | None:
        """(4,) xmin, ymin, xmax, ymax (m) of the triangles of atlases ``a0:a1``; None without any."""
        c0, c1 = self.chart_range(a0, a1)
        bb = self.chart_box[c0:c1]
        bb = bb[np.isfinite(bb).all(axis=1)]
        return None if not len(bb) else np.r_[bb[:, :2].min(axis=0), bb[:, 2:].max(axis=0)].astype(np.float64)

    def page(self, a0: int, a1: int) -> AtlasSelection:
        """Atlases ``a0:a1`` as an atlas set of their own (:meth:`select`)."""
        return self.select(np.arange(a0, a1))

    def select(self, atlases: np.ndarray) -> AtlasSelection:
        """Some atlases (ascending indices) as an atlas set of their own: local atlas, chart, triangle and
        texel indices, in the order of the whole set's; their texels read from the file, run by run."""
        atl = np.asarray(atlases, np.int64)
        t_start, tri_order = self.atlas_triangles
        c_start = self.atlas_charts
        tri = np.sort(tri_order[np.concatenate([np.arange(t_start[a], t_start[a + 1]) for a in atl]
                                               + [np.zeros(0, np.int64)])])
        n_charts = c_start[atl + 1] - c_start[atl]
        base = np.concatenate([[0], np.cumsum(n_charts)])  # each atlas's first local chart
        charts = np.repeat(c_start[atl] - base[:-1], n_charts) + np.arange(base[-1])
        local_atlas = np.full(self.n_atlases, -1, np.int64)
        local_atlas[atl] = np.arange(len(atl))
        sizes = (self.offset[atl + 1] - self.offset[atl]).astype(np.int64)
        # texels of consecutive atlases in one read each
        runs = np.flatnonzero(np.r_[True, np.diff(atl) != 1]) if len(atl) else np.zeros(0, np.int64)
        stops = np.r_[runs[1:], len(atl)]
        owner, chart = ([self.texels.range(k, int(self.offset[atl[r0]]), int(self.offset[atl[r1 - 1] + 1]))
                         for r0, r1 in zip(runs, stops)] for k in TEXEL_ARRAYS)
        owner = np.concatenate(owner + [np.zeros(0, np.int32)])
        chart = np.concatenate(chart + [np.zeros(0, np.int32)]).astype(np.int32, copy=False)
        # global chart → local, texel by texel, in the files' 4 bytes: a page has 10⁶ texels
        shift = np.repeat((c_start[atl] - base[:-1]).astype(np.int32), sizes)
        local_owner = np.searchsorted(tri, owner).astype(np.int32)
        local_owner[owner < 0] = -1
        del owner
        rect = self.chart_rect[charts].copy()
        rect[:, 0] = local_atlas[rect[:, 0]]
        tc = self.tri_chart[tri].astype(np.int64)
        tc_shift = (c_start[self.tri_atlas[tri]] - base[local_atlas[self.tri_atlas[tri]]])
        local = AtlasSet(self.texel_m, self.block[atl], self.side[atl], self.width[atl], self.height[atl],
                         np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
                         local_atlas[self.tri_atlas[tri]].astype(np.int32), self.tri_uv[tri],
                         np.where(tc >= 0, tc - tc_shift, -1).astype(np.int32), self.tri_texel_area[tri], rect,
                         self.chart_box[charts],
                         TexelArrays({"owner": local_owner, "chart": np.where(chart >= 0, chart - shift, np.int32(-1))}))
        return AtlasSelection(atl, tri, charts, self.offset[atl].astype(np.int64), local)

    @cached_property
    def atlas_triangles(self) -> tuple[np.ndarray, np.ndarray]:
        """CSR of the triangles of each atlas (:func:`triangles_by_atlas`)."""
        return self.by_atlas if self.by_atlas is not None else triangles_by_atlas(self.tri_atlas, self.n_atlases)

    @cached_property
    def atlas_charts(self) -> np.ndarray:
        """(A + 1,) first chart of each atlas (charts are numbered in atlas order)."""
        return np.searchsorted(self.chart_rect[:, 0], np.arange(self.n_atlases + 1), side="left").astype(np.int64)

    def atlas_texels(self, name: str, a: int) -> np.ndarray:
        """(height, width) of a per-texel array (``owner``, ``chart``) over atlas ``a`` alone."""
        return self.texels.range(name, int(self.offset[a]), int(self.offset[a + 1])).reshape(self.height[a],
                                                                                               self.width[a])

    def image(self, flat: np.ndarray, a: int) -> np.ndarray:
        """View atlas ``a`` of a flat (T, ...) array as (height, width, ...)."""
        return flat[self.offset[a]:self.offset[a + 1]].reshape(self.height[a], self.width[a], *flat.shape[1:])

    def texel_points(self, idx: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where texels lie on the buildings: their owner triangle (k,) and the barycentrics u, v (k,)
        of their centres (flat indices ``idx`` of owned texels; ``triangles`` (n, 3, 3)), and the
        centres (k, 3) float64."""
        idx = np.asarray(idx, np.int64)
        o = self.owner[idx]
        at = self.tri_atlas[o]
        local = idx - self.offset[at]
        c = np.stack([local % self.width[at] + 0.5, local // self.width[at] + 0.5], 1)
        uv = self.tri_uv[o].astype(np.float64)
        e1, e2, q = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0], c - uv[:, 0]
        det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        u = (q[:, 0] * e2[:, 1] - q[:, 1] * e2[:, 0]) / det
        v = (e1[:, 0] * q[:, 1] - e1[:, 1] * q[:, 0]) / det
        t = np.asarray(triangles, np.float64)[o]
        p = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
        return o, np.stack([u, v], axis=1), p

@dataclass(frozen=True)
class AtlasSelection:
    """Some atlases of a set as a set of their own (:meth:`AtlasSet.select`)."""

    index: np.ndarray       # (k,) int64 the whole set's index of each of its atlases (ascending)
    triangles: np.ndarray   # (n,) int64 the whole set's index of each of its triangles (ascending)
    charts: np.ndarray      # (c,) int64 the whole set's index of each of its charts (ascending)
    offset: np.ndarray      # (k,) int64 where each of its atlases starts in the whole set's flat array
    atlases: AtlasSet       # its atlases, charts, triangles and texels, numbered from 0

    def flat(self, idx: np.ndarray) -> np.ndarray:
        """The whole set's flat texel indices of its flat texel indices ``idx`` (order kept)."""
        idx = np.asarray(idx, np.int64)
        a = np.searchsorted(self.atlases.offset, idx, side="right") - 1
        return self.offset[a] + idx - self.atlases.offset[a]


class AtlasMaps:
    """A facade map read atlas by atlas as points ask for it: ``read(a)`` gives atlas a's (h, w) lux, or
    None for an unlit one. The last ``keep`` atlases read are kept (a view of a city sees many)."""

    def __init__(self, atlases: AtlasSet, read: Callable[[int], np.ndarray | None], keep: int = 4096):
        self.atlases, self._read = atlases, read
        self._kept = Recent(self._make, keep)

    def atlas(self, a: int) -> tuple[np.ndarray, np.ndarray]:
        """Atlas a's (texels,) values and charts."""
        return self._kept(a)

    def _make(self, a: int) -> tuple[np.ndarray, np.ndarray]:
        img = self._read(a)
        n = int(self.atlases.offset[a + 1] - self.atlases.offset[a])
        return (np.zeros(n, np.float32) if img is None else np.asarray(img).ravel(),
                self.atlases.atlas_texels("chart", a).ravel())

    def lookup(self, tri: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Bilinear lookup at surface points, within each point's chart: ``tri`` (k,) triangle indices,
        ``u, v`` (k,) barycentrics of the hit. Texels of other charts get no weight; a point with no
        valid neighbour reads its nearest texel; a point on no atlas (an underside) reads 0."""
        at = self.atlases
        tri = np.asarray(tri, np.int64)
        a_of = at.tri_atlas[tri]
        out = np.zeros(len(tri), np.float64)
        for a in np.unique(a_of[a_of >= 0]):
            sel = np.flatnonzero(a_of == a)
            values, chart = self.atlas(int(a))
            t, uu, vv = tri[sel], np.asarray(u)[sel], np.asarray(v)[sel]
            uv = at.tri_uv[t]
            p = (1 - uu - vv)[:, None] * uv[:, 0] + uu[:, None] * uv[:, 1] + vv[:, None] * uv[:, 2]
            fx, fy = p[:, 0] - 0.5, p[:, 1] - 0.5
            x0, y0 = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
            ax, ay = fx - x0, fy - y0
            w, h = int(at.width[a]), int(at.height[a])
            mine = at.tri_chart[t]
            acc, wsum = np.zeros(len(t)), np.zeros(len(t))
            for dx, dy, wt in ((0, 0, (1 - ax) * (1 - ay)), (1, 0, ax * (1 - ay)), (0, 1, (1 - ax) * ay),
                               (1, 1, ax * ay)):
                xi, yi = x0 + dx, y0 + dy
                inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
                idx = np.where(inside, yi * w + xi, 0)
                good = inside & (chart[idx] == mine)
                acc += np.where(good, wt * values[idx], 0.0)
                wsum += np.where(good, wt, 0.0)
            nearest = np.clip(np.round(fy), 0, h - 1).astype(np.int64) * w + np.clip(np.round(fx), 0, w - 1).astype(
                np.int64)
            out[sel] = np.where(wsum > WEIGHT_EPS, acc / np.maximum(wsum, DIV_EPS), values[nearest])
        return out


def triangles_by_atlas(tri_atlas: np.ndarray, n_atlases: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR of the triangles of each atlas: (A + 1,) starts into (n,) triangle indices, ascending within
    an atlas (``tri_atlas`` (n,): each triangle's atlas, -1 none)."""
    tri = np.flatnonzero(tri_atlas >= 0)
    tri = tri[np.argsort(tri_atlas[tri], kind="stable")]
    start = np.concatenate([[0], np.cumsum(np.bincount(tri_atlas[tri], minlength=n_atlases))])
    return start.astype(np.int64), tri


def atlas_runs(offset: np.ndarray, max_texels: int) -> np.ndarray:
    """(P + 1,) first atlas of each run of consecutive atlases of at most ``max_texels`` texels (an atlas
    larger than that is a run alone), for atlases starting at ``offset`` (A + 1,)."""
    n = len(offset) - 1
    starts, a = [0], 0
    while a < n:
        a = max(int(np.searchsorted(offset, offset[a] + max_texels, side="right")) - 1, a + 1)
        starts.append(min(a, n))
    return np.array(starts if n else [0], np.int64)


def atlas_sums(offset: np.ndarray, parts: list[tuple[np.ndarray, np.ndarray]], a0: int = 0,
               a1: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """The sum of sparse flat maps, atlas by atlas: for each atlas in ``a0:a1`` that one of the ``parts``
    ((k,) int64 flat indices, (k,) values) touches, (atlas, (texels,) float64 sum), summed in the order
    of the parts — the bits of one sum over the whole flat array, without holding it (``offset`` (A + 1,)
    the atlases' starts)."""
    a1 = len(offset) - 1 if a1 is None else a1
    idx = np.concatenate([np.asarray(i, np.int64) for i, _ in parts] + [np.zeros(0, np.int64)])
    val = np.concatenate([np.asarray(v, np.float64) for _, v in parts] + [np.zeros(0)])
    keep = (idx >= offset[a0]) & (idx < offset[a1])
    idx, val = idx[keep], val[keep]
    atlas = np.searchsorted(offset, idx, side="right") - 1
    order = np.argsort(atlas, kind="stable")  # stable: each atlas keeps the order of the parts
    atlas, idx, val = atlas[order], idx[order], val[order]
    cuts = np.flatnonzero(np.diff(atlas)) + 1
    for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(atlas)]):
        if hi > lo:
            a = int(atlas[lo])
            yield a, np.bincount(idx[lo:hi] - offset[a], val[lo:hi], int(offset[a + 1] - offset[a]))


def block_order(b: Buildings, groups: list[np.ndarray] | None = None) -> np.ndarray:
    """The blocks (B,) in the Morton order of their triangles' mean corner: the order of the atlases, and of
    the prepared triangles (:func:`nightbake.core.region.in_block_order`). ``groups``: each block's triangles."""
    groups = index_groups(b.block, len(b.block_names)) if groups is None else groups
    centre = np.array([b.triangles[g, :, :2].reshape(-1, 2).mean(axis=0) if len(g) else (0.0, 0.0) for g in groups])
    return morton_order(centre.reshape(-1, 2))


def morton_order(xy: np.ndarray) -> np.ndarray:
    """Indices sorting points (k, 2) along a Morton (Z-order) curve over their bounding box: runs of
    consecutive points are compact patches."""
    xy = np.asarray(xy, np.float64)
    if not len(xy):
        return np.zeros(0, np.int64)
    lo, span = xy.min(axis=0), max(float(np.ptp(xy, axis=0).max()), 1e-9)
    q = np.clip((xy - lo) / span * 65535, 0, 65535).astype(np.uint64)
    code = np.zeros(len(xy), np.uint64)
    for bit in range(16):
        for axis in range(2):
            code |= ((q[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(2 * bit + axis)
    return np.argsort(code, kind="stable")


def pack_chart(verts: np.ndarray, faces: np.ndarray, texel_m: float, keep: list | None = None
               ) -> tuple[int, int, np.ndarray, np.ndarray]:
    """xatlas charts of one mesh (welded (v, 3) float32 corners, (m, 3) uint32 faces) packed into one
    atlas at ``texel_m``: width, height, (m, 3, 2) float32 corner positions in texels and (m,) int64
    chart of each face (beyond int32: a face xatlas could not chart). With ``keep``, the xatlas object
    is appended to it, for the caller to destroy when it is safe to hang there (:func:`pack_all`)."""
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(verts, faces)
    pack_opts = xatlas.PackOptions()
    pack_opts.texels_per_unit = 1.0 / texel_m
    pack_opts.padding = PADDING
    pack_opts.bilinear = True
    atlas.generate(xatlas.ChartOptions(), pack_opts)
    vmap, idx, uv = atlas[0]
    charts = atlas.get_mesh_vertex_assignment(0)[1][idx[:, 0]].astype(np.int64)
    uv = (uv * np.array([atlas.width, atlas.height]))[idx].astype(np.float32)
    if keep is not None:
        keep.append(atlas)
    return int(atlas.width), int(atlas.height), uv, charts


POOL_SECONDS = 0.25    # a worker silent this long (plus 1 ms per face of its mesh) is hung: killed, restarted
POOL_FIRST = 40.0      # times that for a process's first atlas: its start-up, or the atlas a worker was killed on
POOL_RESTARTS = 1000


POOL_CHUNK = 32        # jobs a worker is given at once: it waits for the next chunk only once per chunk
POOL_AHEAD = 64        # chunks packed ahead of the first result not yet taken: what is buffered stays bounded


def _worker_context(multiprocessing):
    """A forkserver context whose server has imported the packer; a spawning one where there is none
    (Windows)."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["__main__", "nightbake.core.atlas", "xatlas"])  # read when the server starts
    return ctx


def _pack_worker(conn, texel_m: float, pack) -> None:
    """In a worker process, until it is killed: pack the chunks of (k, verts, faces) it is sent, sending
    each result before its xatlas object is destroyed — the step that can hang."""
    while True:
        for k, verts, faces in conn.recv():
            keep: list = []
            conn.send((k, pack(verts, faces, texel_m, keep)))
            keep.clear()


def pack_stream(jobs: Iterable[tuple[object, np.ndarray, np.ndarray]], texel_m: float, pack=pack_chart,
                workers: int | None = None, seconds: float = POOL_SECONDS) -> Iterator[tuple[object, tuple]]:
    """(tag, ``pack`` of (verts, faces)) of each (tag, verts, faces) of ``jobs``, in order, each job made
    only as a worker is about to need it, so that a city's meshes and atlases are never all held.

    Worker processes share the jobs a chunk at a time, which uses the cores and survives xatlas: its
    task scheduler can miss its shutdown wake-up and wait forever in ``xatlas::Destroy`` (here 1 to 3
    times in 10⁴ atlases, so a test suite's thousands of small packings would hang in-process now and
    then). A worker sends each atlas before destroying it, and one silent for ``seconds`` is killed and
    restarted on the rest of its chunk, so a hang costs ``seconds`` and loses nothing. Workers are
    forked from a server process that has the packer loaded (tens of milliseconds each, where a spawned
    one takes a second). A box building packs in half a millisecond and the slowest of 1,800
    timed in a city in 4 ms: 0.25 s is 60 times that, and the first atlas of a process, which may be one
    too slow for that (or the start-up of the process), is given ``POOL_FIRST`` times as long; an atlas
    killed for being slow is packed again, as a first atlas."""
    import multiprocessing
    import time
    from multiprocessing.connection import wait

    from nightbake.core.budget import cores
    from nightbake.errors import NightbakeError

    jobs = iter(jobs)
    ctx = _worker_context(multiprocessing)
    tags: dict[int, object] = {}     # job → tag, from when it is sent until it is yielded
    ready: dict[int, tuple] = {}     # results come in out of order, and leave in order
    running: dict = {}  # worker → [process, connection, time of its last news, its unfinished jobs, fresh]
    sent = done = restarts = 0
    left = True  # jobs not yet made

    def start(w: int, chunk: list) -> None:
        here, there = ctx.Pipe()
        proc = ctx.Process(target=_pack_worker, args=(there, texel_m, pack), daemon=True)
        proc.start()
        there.close()
        running[w] = [proc, here, time.monotonic(), chunk, True]
        here.send(chunk)

    def next_chunk() -> list:  # only an idle worker is sent one: it is reading, so no send can block
        nonlocal sent, left
        chunk = []
        while left and len(chunk) < POOL_CHUNK and sent - done < POOL_AHEAD * POOL_CHUNK:
            try:
                tags[sent], verts, faces = next(jobs)
            except StopIteration:
                left = False
                break
            chunk.append((sent, verts, faces))
            sent += 1
        return chunk

    try:
        for w in range(workers or cores()):
            if chunk := next_chunk():
                start(w, chunk)
        while left or done < sent:
            while done in ready:
                yield tags.pop(done), ready.pop(done)
                done += 1
            if not left and done == sent:
                break
            by_conn = {r[1]: w for w, r in running.items()}
            for conn in wait(list(by_conn), timeout=1.0):
                w = by_conn[conn]
                r = running[w]
                try:
                    k, result = conn.recv()
                except (EOFError, OSError):
                    r[0].join(5.0)
                    if r[0].exitcode:  # an error, not a hang: its traceback is on stderr
                        raise NightbakeError(f"packing the facade atlases failed in a worker process (exit code "
                                             f"{r[0].exitcode})") from None
                    r[2] = -np.inf  # gone without a word: restarted below
                    continue
                ready[k] = result
                r[2], r[3], r[4] = time.monotonic(), r[3][1:], False
            now = time.monotonic()
            for w, (proc, conn, last, chunk, fresh) in list(running.items()):
                patience = (seconds + 1e-3 * len(chunk[0][2])) * (POOL_FIRST if fresh else 1.0) if chunk else np.inf
                if last == -np.inf or now - last > patience:  # gone without a word, or silent too long on a job
                    proc.kill()
                    conn.close()
                    restarts += 1
                    if restarts > POOL_RESTARTS:
                        raise NightbakeError(f"xatlas hung {restarts} times packing the facade atlases")
                    start(w, chunk or next_chunk())
                elif not chunk and (c := next_chunk()):
                    running[w][2:4] = [now, c]
                    conn.send(c)
    finally:
        for proc, conn, *_ in running.values():
            proc.kill()  # a worker whose last atlas hangs in xatlas::Destroy
            conn.close()
    if restarts:
        import warnings

        from nightbake.errors import NightbakeWarning

        warnings.warn(f"xatlas hung {restarts} time{'s' if restarts > 1 else ''} in {sent} facade atlases; "
                      f"each cost {seconds:g} s before its worker was restarted", NightbakeWarning, stacklevel=2)


def pack_all(jobs: list[tuple[np.ndarray, np.ndarray]], texel_m: float, **options) -> list:
    """``pack`` of every (verts, faces) job, in order (:func:`pack_stream`)."""
    return [r for _, r in pack_stream(((None, v, f) for v, f in jobs), texel_m, **options)]


def atlas_meshes(b: Buildings) -> Iterator[tuple[tuple, np.ndarray, np.ndarray]]:
    """((block, side, triangles), welded corners, faces) of each atlas to pack, made one at a time, in
    the Morton order of the blocks: pages of consecutive atlases are compact patches."""
    groups = index_groups(b.block, len(b.block_names))
    lit = b.material != UNDERSIDE
    for blk in block_order(b, groups):
        members = groups[blk]
        for side in (EXTERIOR, INTERIOR):
            sel = members[(b.side[members] == side) & lit[members]]
            if len(sel):
                verts = b.triangles[sel].reshape(-1, 3).astype(np.float64)
                # weld shared corners so xatlas sees connected charts, not a triangle soup
                uniq, inv = np.unique(np.round(verts, 4), axis=0, return_inverse=True)
                yield (blk, side, sel), uniq.astype(np.float32), inv.reshape(-1, 3).astype(np.uint32)


class AtlasParts:
    """The packed atlases of n triangles, as they come (:meth:`add`), made an :class:`AtlasSet` once all
    have (:meth:`finish`)."""

    def __init__(self, n: int):
        self.tri_atlas = np.full(n, -1, np.int32)
        self.tri_uv = np.zeros((n, 3, 2), np.float32)
        self.tri_chart = np.full(n, -1, np.int32)
        self.blocks: list[int] = []
        self.sides: list[int] = []
        self.widths: list[int] = []
        self.heights: list[int] = []
        self.charts = 0

    def add(self, tag: tuple, packed: tuple) -> None:
        """One (block, side, triangles) mesh's atlas: ``pack_chart``'s width, height, corners and charts."""
        blk, side, sel = tag
        width, height, uv, charts = packed
        # xatlas leaves the faces it cannot chart (degenerate in float32) at chart -1 (as uint32):
        # like undersides, they get no texels
        charted = charts <= np.iinfo(np.int32).max
        if not charted.any():
            return
        sel, charts = sel[charted], charts[charted]
        self.tri_atlas[sel] = len(self.blocks)
        self.tri_uv[sel] = uv[charted]
        self.tri_chart[sel] = self.charts + charts
        self.charts += int(charts.max()) + 1
        self.blocks.append(int(blk))
        self.sides.append(side)
        self.widths.append(width)
        self.heights.append(height)

    def finish(self, b: Buildings, texel_m: float, writer: TexelWriter, first_triangle: int = 0,
               first_chart: int = 0) -> AtlasSet:
        """The atlas set of ``b``, its owner and chart rasters made a run of atlases at a time into
        ``writer``, there numbered from ``first_triangle`` and ``first_chart`` (the set's own ids count from 0;
        its texels are the writer's)."""
        widths_a = np.array(self.widths, np.int32)
        heights_a = np.array(self.heights, np.int32)
        offset = np.concatenate([[0], np.cumsum(widths_a.astype(np.int64) * heights_a)]).astype(np.int64)
        texel_area = _texel_area(b.triangles, self.tri_uv, texel_m)
        extent = _ChartExtent(self.charts)
        by_atlas = triangles_by_atlas(self.tri_atlas, len(widths_a))
        runs = atlas_runs(offset, CHUNK_TEXELS)
        for a0, a1 in zip(runs[:-1], runs[1:]):  # a run of atlases at a time: a city has 10⁸ texels
            tris = np.sort(by_atlas[1][by_atlas[0][a0]:by_atlas[0][a1]])
            owner = _rasterise(self.tri_uv, self.tri_atlas, widths_a, heights_a, offset, tris, int(offset[a0]),
                               int(offset[a1]))
            chart = np.where(owner >= 0, self.tri_chart[np.maximum(owner, 0)], -1).astype(np.int32)
            extent.add(chart, int(offset[a0]), offset, widths_a)
            writer.write(owner=np.where(owner >= 0, owner + first_triangle, -1),
                         chart=np.where(chart >= 0, chart + first_chart, -1))
        rect, box = _chart_bounds(b, self.tri_chart, self.tri_atlas, self.tri_uv, extent, widths_a, heights_a)
        return AtlasSet(texel_m, np.array(self.blocks, np.int32), np.array(self.sides, np.uint8), widths_a,
                        heights_a, offset, self.tri_atlas, self.tri_uv, self.tri_chart, texel_area, rect, box,
                        TexelArrays(), by_atlas)


def build_atlases(b: Buildings, texel_m: float, scratch: Path | None = None) -> AtlasSet:
    """Pack the facades (and roofs) of each block into xatlas charts at ``texel_m``. Their owner and
    chart rasters are made a run of atlases at a time, and with ``scratch`` (a folder) written there, not
    held: the set reads them from the files."""
    parts = AtlasParts(len(b))
    for tag, packed in pack_stream(atlas_meshes(b), texel_m):
        parts.add(tag, packed)
    writer = TexelWriter(scratch)
    return replace(parts.finish(b, texel_m, writer), texels=writer.arrays())


def _texel_area(triangles: np.ndarray, tri_uv: np.ndarray, texel_m: float) -> np.ndarray:
    """(n,) float32 m² of surface per texel of each triangle (texel_m² where its UV triangle is degenerate),
    PART_TRIANGLES at a time: a city's million triangles made 100 MB of temporaries at once."""
    out = np.empty(len(triangles), np.float32)
    for s in range(0, len(triangles), PART_TRIANGLES):
        t, uv = triangles[s:s + PART_TRIANGLES], tri_uv[s:s + PART_TRIANGLES]
        world_area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
        e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
        uv_area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        out[s:s + PART_TRIANGLES] = np.where(uv_area > UV_AREA_EPS, world_area / np.maximum(uv_area, UV_AREA_EPS),
                                          texel_m**2)
    return out


class _ChartExtent:
    """The texel rectangle of every chart, grown run by run of its texels."""

    def __init__(self, n_charts: int):
        self.x0 = np.full(n_charts, np.iinfo(np.int64).max)
        self.y0 = np.full(n_charts, np.iinfo(np.int64).max)
        self.x1 = np.full(n_charts, -1)
        self.y1 = np.full(n_charts, -1)

    def add(self, chart: np.ndarray, t0: int, offset: np.ndarray, width: np.ndarray) -> None:
        """Charts (k,) of the texels t0 … t0 + k of the flat array, PART_TEXELS at a time."""
        for s in range(0, len(chart), PART_TEXELS):
            part = chart[s:s + PART_TEXELS]
            texels = t0 + s + np.flatnonzero(part >= 0)
            c = part[texels - t0 - s]
            a = np.searchsorted(offset, texels, side="right") - 1
            local = texels - offset[a]
            x, y = local % width[a], local // width[a]
            np.minimum.at(self.x0, c, x)
            np.minimum.at(self.y0, c, y)
            np.maximum.at(self.x1, c, x)
            np.maximum.at(self.y1, c, y)


def _chart_bounds(b: Buildings, tri_chart: np.ndarray, tri_atlas: np.ndarray, tri_uv: np.ndarray,
                  extent: _ChartExtent, width: np.ndarray, height: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Texel rectangle (atlas, x0, y0, w, h) and xy box of every chart."""
    n_charts = len(extent.x0)
    rect = np.zeros((n_charts, 5), np.int32)
    box = np.zeros((n_charts, 4), np.float32)
    if n_charts == 0:
        return rect, box
    has = tri_chart >= 0
    atlas_of = np.zeros(n_charts, np.int64)
    atlas_of[tri_chart[has]] = tri_atlas[has]
    lo = np.full((n_charts, 2), np.inf)
    hi = np.full((n_charts, 2), -np.inf)
    np.minimum.at(lo, tri_chart[has], b.triangles[has, :, :2].min(axis=1))
    np.maximum.at(hi, tri_chart[has], b.triangles[has, :, :2].max(axis=1))
    box[:] = np.concatenate([lo, hi], axis=1)
    x0, y0, x1, y1 = extent.x0, extent.y0, extent.x1, extent.y1
    for k in np.flatnonzero(x1 < 0):  # a chart too small to hold a texel centre: the texel it lies in
        t = np.flatnonzero(tri_chart == k)[0]
        p = tri_uv[t].mean(axis=0)
        x0[k] = x1[k] = int(np.clip(np.floor(p[0]), 0, width[atlas_of[k]] - 1))
        y0[k] = y1[k] = int(np.clip(np.floor(p[1]), 0, height[atlas_of[k]] - 1))
    rect[:, 0] = atlas_of
    rect[:, 1], rect[:, 2] = x0, y0
    rect[:, 3], rect[:, 4] = x1 - x0 + 1, y1 - y0 + 1
    return rect, box


def _rasterise(tri_uv: np.ndarray, tri_atlas: np.ndarray, width: np.ndarray, height: np.ndarray,
               offset: np.ndarray, tris: np.ndarray, t0: int, t1: int, chunk: int = PART_TEXELS) -> np.ndarray:
    """(t1 - t0,) int32: a triangle (of ``tris``, whose atlases hold texels t0 … t1) whose UV triangle
    holds each texel centre, -1 none. ``chunk`` candidate texels are tested at a time, each with some
    160 bytes of temporaries (a quarter of CHUNK_TEXELS made preprocessing's peak).

    Texel centres on an edge shared by two triangles go to either; both lie in one chart.
    """
    owner = np.full(t1 - t0, -1, np.int32)
    if len(tris) == 0:
        return owner
    uv = tri_uv[tris].astype(np.float64)
    lo = np.floor(uv.min(axis=1) - 0.5).astype(np.int64)
    hi = np.ceil(uv.max(axis=1) - 0.5).astype(np.int64)
    bw, bh = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
    cost = bw * bh
    start = 0
    while start < len(tris):
        stop = start + max(1, int(np.searchsorted(np.cumsum(cost[start:]), chunk)))
        sl = slice(start, min(stop, len(tris)))
        k = np.repeat(np.arange(sl.start, sl.stop), cost[sl])
        local = np.arange(len(k)) - np.repeat(np.cumsum(cost[sl]) - cost[sl], cost[sl])
        x = lo[k, 0] + local % bw[k]
        y = lo[k, 1] + local // bw[k]
        px, py = x + 0.5, y + 0.5
        a, b_, c = uv[k, 0], uv[k, 1], uv[k, 2]

        def edge(p, q):
            return (q[:, 0] - p[:, 0]) * (py - p[:, 1]) - (q[:, 1] - p[:, 1]) * (px - p[:, 0])

        w0, w1, w2 = edge(b_, c), edge(c, a), edge(a, b_)
        inside = ((w0 >= 0) & (w1 >= 0) & (w2 >= 0)) | ((w0 <= 0) & (w1 <= 0) & (w2 <= 0))
        at = tri_atlas[tris[k]]
        inside &= (x >= 0) & (y >= 0) & (x < width[at]) & (y < height[at])
        idx = offset[at[inside]] + y[inside] * width[at[inside]] + x[inside] - t0
        owner[idx] = tris[k[inside]]
        start = sl.stop
    return owner
