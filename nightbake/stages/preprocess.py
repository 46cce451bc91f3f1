"""Stage 1, preprocess: floor reflectance, prepared geometry and the lamp grid.

- Floor reflectance: each RGB channel of the day orthophoto is matched to the
  histogram of the night photo, ignoring target pixels darker than
  ``dark_threshold`` (paper §3.1), and linearised.
- Geometry: the buildings' triangles, blocks and facade sides, the BVH that
  compose and trace traverse, and the xatlas facade atlases.
- The floor domain every light map covers, and the lamp grid (paper: 40 m cells).
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections import deque
from itertools import islice
from json.encoder import encode_basestring_ascii
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from nightbake.core import budget, bvh as bvh_mod
from nightbake.core.atlas import (PADDING, TEXEL_ARRAYS, AtlasParts, AtlasSet, TexelArrays, TexelWriter, atlas_meshes,
                                  block_order, pack_stream)
from nightbake.config import Scene
from nightbake.errors import NightbakeError, NightbakeWarning
from nightbake.core.geometry import UNDERSIDE, Buildings, Footprints, load_building_tiles
from nightbake.core.imageio import (LUMA, PARTIAL, Chunked, NpyAppender, npz_arrays, read_image, srgb_to_linear,
                                    write_npz)
from nightbake.core.lamps import Lamps
from nightbake.core.packed import Strings
from nightbake.core.raster import Grid
from nightbake.core.region import BlockIndex, NearTriangles, in_block_order

PREPARED_VERSION = 7  # bump when prepared.npz changes shape or order: older folders are preprocessed again
# the arrays per triangle, per chart and per BVH node stay in the prepared file, read as a stage asks
IN_FILE = ("tri", "normals", "material", "block", "side", "tri_atlas", "tri_uv", "tri_chart", "tri_texel_area",
           "chart_rect", "chart_box", "atlas_tri", "wkb", "wkb_offset", "block_name", "block_name_offset", "bvh_lo",
           "bvh_hi", "bvh_child", "bvh_count", "bvh_order")
MIN_TARGET_PIXELS = 16
FAR_M = 1e5  # data farther apart than this is not one city block: say where each part lies


# ----------------------------------------------------------------------------- histogram matching

def match_histograms(source: np.ndarray, target: np.ndarray, dark_threshold: float) -> np.ndarray:
    """Match each channel of ``source`` to ``target``'s histogram, ignoring dark target pixels.

    ``source`` (H, W, 3) and ``target`` (h, w, 3) are display-encoded (sRGB) values in
    [0, 1]; target pixels whose linear Rec. 709 luminance is below ``dark_threshold``
    do not count. Each source value maps to the target quantile of its mid-rank,
    so the output's per-channel CDF follows the kept target pixels' CDF.
    """
    lum = srgb_to_linear(target) @ LUMA
    keep = lum >= dark_threshold
    if keep.sum() < MIN_TARGET_PIXELS:
        raise NightbakeError(f"only {int(keep.sum())} night-photo pixels are brighter than dark_threshold="
                             f"{dark_threshold:g}; lower [night] dark_threshold")
    out = np.empty(source.shape, np.float64)
    for c in range(3):
        src = source[..., c].ravel()
        tgt = np.sort(target[..., c][keep].astype(np.float64))
        values, inverse, counts = np.unique(src, return_inverse=True, return_counts=True)
        mid_rank = (np.cumsum(counts) - 0.5 * counts) / src.size
        quantiles = (np.arange(len(tgt)) + 0.5) / len(tgt)
        out[..., c] = np.interp(mid_rank, quantiles, tgt)[inverse].reshape(source.shape[:2])
    return out


def rgb3(image: np.ndarray) -> np.ndarray:
    """(H, W, C) → (H, W, 3): grey replicated, alpha dropped."""
    if image.shape[2] >= 3:
        return image[..., :3]
    return np.repeat(image[..., :1], 3, axis=2)


def floor_reflectance(scene: Scene) -> tuple[np.ndarray, Grid] | None:
    """(H, W, 3) float32 linear reflectance with its grid (row 0 at ymin), or None without orthophoto."""
    fl = scene.floor
    if fl.orthophoto is None:
        return None
    ortho = rgb3(read_image(fl.orthophoto))
    if scene.night is not None and scene.night.photo is not None:
        night = rgb3(read_image(scene.night.photo))
        try:
            matched = match_histograms(ortho, night, scene.night.dark_threshold)
        except NightbakeError as e:
            raise NightbakeError(e.message, scene.night.photo) from None
    else:
        matched = ortho
    outside = (matched < 0) | (matched > 1)
    if outside.any():  # a float image (EXR) may hold anything; a reflectance lies in [0, 1]
        warnings.warn(NightbakeWarning(
            f"{fl.orthophoto}: {int(outside.sum())} values outside [0, 1] (from {matched.min():.3g} to "
            f"{matched.max():.3g}) clamped: a reflectance lies in [0, 1]"))
        matched = np.clip(matched, 0.0, 1.0)
    h, w = ortho.shape[:2]
    xmin, ymin, xmax, ymax = fl.bounds
    ox, oy = scene.origin
    grid = Grid(xmin - ox, ymin - oy, (xmax - xmin) / w, w, h, (ymax - ymin) / h)
    return np.ascontiguousarray(srgb_to_linear(matched)[::-1]).astype(np.float32), grid


# ----------------------------------------------------------------------------- prepared scene

@dataclass(frozen=True)
class Prepared:
    """Everything later stages need about the scene's geometry."""

    buildings: Buildings  # the triangles in block order (left in the file when loaded: FileArray)
    bvh: bvh_mod.BVH | None
    atlases: AtlasSet
    index: BlockIndex

    @cached_property
    def near(self) -> NearTriangles:
        """The triangles near a place, read by block."""
        return NearTriangles(self.buildings, self.index)

    @classmethod
    def load(cls, path: Path) -> Prepared:
        z = {k: v if k in IN_FILE else np.asarray(v) for k, v in npz_arrays(path).items() if k not in TEXEL_ARRAYS}
        prints = Footprints(z["wkb"], z["wkb_offset"])
        b = Buildings(z["tri"], z["normals"], z["material"], z["block"], z["side"],
                      Strings(z["block_name"], z["block_name_offset"]), prints, int(z["dropped"]))
        tree = None
        if "bvh_lo" in z:
            tree = bvh_mod.BVH(z["bvh_lo"], z["bvh_hi"], z["bvh_child"], z["bvh_count"], z["bvh_order"],
                               int(z["bvh_depth"]))
        a = AtlasSet(float(z["atlas_texel"]), z["atlas_block"], z["atlas_side"], z["atlas_width"],
                     z["atlas_height"], z["atlas_offset"], z["tri_atlas"], z["tri_uv"], z["tri_chart"],
                     z["tri_texel_area"], z["chart_rect"], z["chart_box"], TexelArrays(path=path),
                     (z["atlas_tri_start"], z["atlas_tri"]))
        return cls(b, tree, a, BlockIndex(z["block_first"], z["block_count"], z["block_box"]))


def domain_reach(scene: Scene) -> list[float]:
    """What the domain's margin around the lamps is made of: r_max, the splat, the floor and I texels."""
    p = scene.photons
    return [scene.aerial.r_max_m, p.splat_radius_m, p.floor_texel_m, scene.improve.texel_m]


def floor_domain(scene: Scene, lamps: Lamps, buildings: Buildings) -> tuple[float, float, float, float]:
    """Local rectangle covering every lamp's floor photon map, the buildings and the orthophoto."""
    r_max, splat, floor_texel, improve_texel = domain_reach(scene)
    # a floor slot reaches r_max, the splat and two texels of binning, snapped to I's grid
    r = r_max + splat + 2 * floor_texel + improve_texel
    boxes = []
    if len(lamps):
        p = lamps.position
        boxes.append((p[:, 0].min() - r, p[:, 1].min() - r, p[:, 0].max() + r, p[:, 1].max() + r))
    if (bb := buildings.bounds_xy()) is not None:
        boxes.append(bb)
    if scene.floor.bounds is not None:
        xmin, ymin, xmax, ymax = scene.floor.bounds
        ox, oy = scene.origin
        boxes.append((xmin - ox, ymin - oy, xmax - ox, ymax - oy))
    if not boxes:
        return (-r, -r, r, r)
    a = np.array(boxes)
    return float(a[:, 0].min()), float(a[:, 1].min()), float(a[:, 2].max()), float(a[:, 3].max())


# a prepared file's arrays made a tile at a time: dtype and the shape of a row (per triangle, BVH node,
# footprint byte, block, atlas and chart: a city has 10⁶ triangles and 10⁵ blocks and charts)
COLUMNS = {"tri": (np.float32, (3, 3)), "normals": (np.float32, (3,)), "material": (np.uint8, ()),
           "block": (np.int32, ()), "side": (np.uint8, ()), "tri_atlas": (np.int32, ()), "tri_uv": (np.float32, (3, 2)),
           "tri_chart": (np.int32, ()), "tri_texel_area": (np.float32, ()), "atlas_tri": (np.int64, ()),
           "bvh_lo": (np.float32, (3,)), "bvh_hi": (np.float32, (3,)), "bvh_child": (np.int32, ()),
           "bvh_count": (np.int32, ()), "bvh_order": (np.int32, ()), "wkb": (np.uint8, ()),
           "wkb_offset": (np.int64, ()), "block_name": (np.uint8, ()), "block_name_offset": (np.int64, ()),
           "block_first": (np.int64, ()), "block_count": (np.int64, ()),
           "block_box": (np.float32, (6,)), "atlas_block": (np.int32, ()), "atlas_side": (np.uint8, ()),
           "atlas_width": (np.int32, ()), "atlas_height": (np.int32, ()), "atlas_offset": (np.int64, ()),
           "atlas_tri_start": (np.int64, ()), "chart_rect": (np.int32, (5,)), "chart_box": (np.float32, (4,))}
ROWS_AT_ONCE = 1 << 16  # rows of a column copied into the prepared file at a time


class _Columns:
    """The per-triangle and per-node arrays of a prepared file, appended tile by tile to a .npy each in
    ``scratch`` (temporary names a killed run's successor removes)."""

    def __init__(self, scratch: Path):
        self.files = {k: NpyAppender(scratch / f".{k}{PARTIAL}{os.getpid()}.npy", dtype, shape)
                      for k, (dtype, shape) in COLUMNS.items()}

    def append(self, **arrays: np.ndarray) -> None:
        for k, a in arrays.items():
            self.files[k].append(a)

    def chunked(self, name: str, head=(), fn=None) -> Chunked:
        """The column for :func:`write_npz`, after the rows ``head`` if given, each piece ``fn(rows, piece)``."""
        a = self.files[name].array()
        head = np.array(head, a.dtype).reshape(-1, *a.shape[1:])
        n = len(a)

        def pieces():
            yield head
            for s in range(0, n, ROWS_AT_ONCE):
                rows = slice(s, min(n, s + ROWS_AT_ONCE))
                yield a[rows] if fn is None else fn(rows, a[rows])
        return Chunked(a.dtype, (len(head) + n, *a.shape[1:]), pieces)

    def discard(self) -> None:
        for f in self.files.values():
            f.close()
            f.path.unlink(missing_ok=True)


def write_prepared(scene: Scene, path: Path, scratch: Path, progress: Callable[[int, int], None] | None = None
                   ) -> dict:
    """Prepare the buildings (if any) a tile at a time into ``path`` (an open temporary .npz; no pickles):
    each tile's triangles, blocks, BVH and facade atlases are made and written to ``scratch`` before the
    next tiles are read, and the tiles' BVHs joined under a top tree over their boxes — preprocess holds
    a few tiles' work, the mesh as read (left in the file, for a binary PLY) and each tile's BVH root, not
    a city's arrays. ``progress`` is told the tiles done and their number as each is. Returns what the
    manifest records of it."""
    texel_m = scene.photons.facade_texel_m
    cols, texels = _Columns(scratch), TexelWriter(scratch)
    roots: list[tuple] = []  # per tile: its BVH root's box, child and count, and the tree's depth
    n = dict.fromkeys(("triangles", "blocks", "nodes", "atlases", "charts", "texels", "by_atlas", "wkb", "names",
                       "dropped", "tiles", "tiles_done"), 0)

    def done() -> None:
        n["tiles_done"] += 1
        if progress is not None:
            progress(n["tiles_done"], n["tiles"])

    queue: deque = deque()  # tiles read whose atlases are still being packed: (id, buildings, parts, bases)
    atlas_texels = 0.0

    def tiles() -> Iterator:
        nonlocal atlas_texels
        if scene.buildings is None:
            return
        for k, b in enumerate(load_building_tiles(scene.buildings.mesh, scene.origin, scene.buildings.tile_m,
                                                  count=lambda t: n.update(tiles=t))):
            n["dropped"] += b.dropped
            if not len(b):
                done()
                continue
            b = in_block_order(b, block_order(b))  # so a block's triangles are one range
            atlas_texels = check_atlases(scene, b, scratch, atlas_texels)
            first, index, tree = n["triangles"], BlockIndex.of(b), bvh_mod.build(b.triangles)
            cols.append(tri=b.triangles, normals=b.normals, material=b.material, block=b.block + np.int32(n["blocks"]),
                        side=b.side)
            names = Strings.of(b.block_names)
            cols.append(wkb=b.footprints.data, wkb_offset=b.footprints.offset[1:] + n["wkb"], block_name=names.data,
                        block_name_offset=names.offset[1:] + n["names"], block_first=index.first + first,
                        block_count=index.count, block_box=index.box)
            n["wkb"] += len(b.footprints.data)
            n["names"] += len(names.data)
            child = bvh_mod.tile_nodes(tree, first, n["nodes"])
            # copies: a view of the root would hold the tile's whole tree (a city's: 20 MB) to the end
            roots.append((tree.lo[0].copy(), tree.hi[0].copy(), child[0], tree.count[0], tree.depth))
            cols.append(bvh_lo=tree.lo[1:], bvh_hi=tree.hi[1:], bvh_child=child[1:], bvh_count=tree.count[1:],
                        bvh_order=tree.order + np.int32(first))
            queue.append((k, b, AtlasParts(len(b)), first, n["blocks"]))
            n["nodes"] += tree.n_nodes - 1
            n["triangles"] += len(b)
            n["blocks"] += len(b.block_names)
            yield from (((k, tag), v, f) for tag, v, f in atlas_meshes(b))

    def finish() -> None:  # the first tile of the queue, all its atlases packed
        _, b, parts, first, first_block = queue.popleft()
        a = parts.finish(b, texel_m, texels, first, n["charts"])
        cols.append(tri_atlas=np.where(a.tri_atlas >= 0, a.tri_atlas + n["atlases"], -1), tri_uv=a.tri_uv,
                    tri_chart=np.where(a.tri_chart >= 0, a.tri_chart + n["charts"], -1),
                    tri_texel_area=a.tri_texel_area, atlas_tri=a.by_atlas[1] + first)
        rect = a.chart_rect.copy()
        rect[:, 0] += n["atlases"]
        cols.append(atlas_block=a.block + first_block, atlas_side=a.side, atlas_width=a.width, atlas_height=a.height,
                    atlas_offset=a.offset[1:] + n["texels"], chart_rect=rect, chart_box=a.chart_box,
                    atlas_tri_start=a.by_atlas[0][1:] + n["by_atlas"])
        n["atlases"] += a.n_atlases
        n["charts"] += a.n_charts
        n["texels"] += a.n_texels
        n["by_atlas"] += len(a.by_atlas[1])
        done()

    try:
        for (k, tag), packed in pack_stream(tiles(), texel_m):
            while queue[0][0] != k:
                finish()
            queue[0][2].add(tag, packed)
        while queue:
            finish()

        starts = dict.fromkeys(("wkb_offset", "block_name_offset", "atlas_offset", "atlas_tri_start"), [0])  # from 0
        arrays = {k: cols.chunked(k, starts.get(k, ())) for k in COLUMNS if not k.startswith("bvh_")}
        stored = texels.arrays()
        arrays.update(dropped=np.array(n["dropped"]),
                      atlas_texel=np.array(texel_m), owner=stored.chunked("owner"), chart=stored.chunked("chart"),
                      version=np.array(PREPARED_VERSION))
        if roots:
            arrays.update(_joined_bvh(roots, cols))
        write_npz(path, **arrays)
    finally:
        cols.discard()
        texels.discard()
        budget.release_freed_memory()  # the mesh as read and its tiles' pieces, before the lamp grid
    return dict(triangles=n["triangles"], blocks=n["blocks"], atlases=n["atlases"], atlas_texels=n["texels"],
                bvh_nodes=len(roots) and n["nodes"] + 2 * len(roots) - 1, dropped=n["dropped"])


def _joined_bvh(roots: list[tuple], cols: _Columns) -> dict:
    """The BVH arrays of the tiles' trees (their nodes after their roots in ``cols``) under a top tree over
    their roots' boxes (:func:`bvh.join_roots`)."""
    top_lo, top_hi, top_child, top_count, depth = bvh_mod.join_roots(*(np.array(c) for c in zip(*roots)))
    m = len(top_child)
    counts = cols.files["bvh_count"].array()
    return dict(bvh_lo=cols.chunked("bvh_lo", top_lo), bvh_hi=cols.chunked("bvh_hi", top_hi),
                bvh_child=cols.chunked("bvh_child", top_child,
                                       lambda rows, c: np.where(counts[rows] == 0, c + np.int32(m), c)),
                bvh_count=cols.chunked("bvh_count", top_count), bvh_order=cols.chunked("bvh_order"),
                bvh_depth=np.array(depth))


def check_floor(scene: Scene, lamps: Lamps, buildings: Buildings, domain: tuple[float, float, float, float],
                out: Path) -> None:
    """Refuse a floor domain whose maps (L, I) cannot be stored in ``out`` or indexed, naming what made it
    so large: the reach [aerial] r_max_m, data far apart (lamps, buildings and [floor] bounds in
    different frames?) or the texel."""
    w, h = domain[2] - domain[0], domain[3] - domain[1]
    parts = []
    if len(lamps):
        p = lamps.position[:, :2] + scene.origin
        parts.append((f"the lamps ({scene.lamps.file.name})", p.min(axis=0), p.max(axis=0)))
    if (bb := buildings.bounds_xy()) is not None:
        parts.append((f"the buildings ({scene.buildings.mesh.name})", np.add(bb[:2], scene.origin),
                      np.add(bb[2:], scene.origin)))
    if scene.floor.bounds is not None:
        parts.append(("[floor] bounds", np.array(scene.floor.bounds[:2]), np.array(scene.floor.bounds[2:])))
    span = float(np.max(np.max([hi for *_, hi in parts], 0) - np.min([lo for _, lo, _ in parts], 0))) if parts else 0.0
    for table, what in (("aerial", "L"), ("improve", "I")):
        texel = getattr(scene, table).texel_m
        n = budget.grid_texels(w, h, texel)
        floor = f"a {w:.4g} × {h:.4g} m floor at [{table}] texel_m = {texel:g}"
        if 2 * scene.aerial.r_max_m > span:
            cause, key, hint = f"[aerial] r_max_m = {scene.aerial.r_max_m:g} ({floor})", ("aerial", "r_max_m"), \
                "lower [aerial] r_max_m"
        elif span > FAR_M:
            where = "; ".join(f"{name} x {lo[0]:.6g}..{hi[0]:.6g}, y {lo[1]:.6g}..{hi[1]:.6g}" for name, lo, hi in parts)
            cause, key, hint = f"{floor} ({where})", ("scene", "origin"), \
                "are all in one coordinate system, in metres?"
        else:
            cause, key, hint = f"[{table}] texel_m = {texel:g} over a {w:.4g} × {h:.4g} m floor", (table, "texel_m"), \
                f"raise [{table}] texel_m"
        check_map(n, max(w, h) / texel, what, cause, hint, out, scene.path, scene.line_of(*key))


def check_map(texels: float, side: float, what: str, cause: str, hint: str, out: Path, where: Path,
              line: int | None) -> None:
    """Refuse a tiled floor map whose side the kernels cannot index or whose tiles the disk cannot hold."""
    budget.require(side, f"texels along a side of {what}", cause, 0.0, hint, where, line)
    budget.require_disk(texels, f"texels in {what}", cause, budget.DISK_PER_FLOOR_TEXEL, out, hint, where, line)


def check_atlases(scene: Scene, b: Buildings, out: Path | None = None, before: float = 0.0) -> float:
    """Refuse facade atlases the kernels cannot index, blocks whose atlases xatlas cannot pack in memory
    (a worker per core packs one at a time), or (given the output folder ``out``) atlases whose rasters
    and maps its disk cannot hold: the stages after packing hold a page of them at a time. ``b`` may be a
    tile of the city, after tiles of ``before`` atlas texels; returns the texels with its own."""
    if not len(b):
        return before
    t = scene.photons.facade_texel_m
    lit = b.material != UNDERSIDE
    area = 0.5 * np.linalg.norm(np.cross(b.triangles[lit, 1] - b.triangles[lit, 0],
                                         b.triangles[lit, 2] - b.triangles[lit, 0]), axis=1).astype(np.float64)
    texels = np.bincount(b.block[lit], budget.ATLAS_PACKING * area / t**2 + (1 + 2 * PADDING) ** 2,
                         len(b.block_names))  # per block
    cause = f"[photons] facade_texel_m = {t:g} over {area.sum():.4g} m² of facades"
    hint, where = "raise [photons] facade_texel_m", (scene.path, scene.line_of("photons", "facade_texel_m"))
    total = before + float(texels.sum())
    budget.require(total, "facade atlas texels", cause, 0, hint, *where)
    budget.require(np.sort(texels)[-budget.cores():].sum(), "texels in the largest blocks' atlases", cause,
                   budget.BYTES_PER_ATLAS_TEXEL, hint, *where)
    if out is not None:
        budget.require_disk(total, "facade atlas texels", cause, budget.BYTES_PER_STORED_ATLAS_TEXEL, out,
                            hint, *where)
    return total


# ----------------------------------------------------------------------------- lamp grid

def lamp_grid(lamps: Lamps, cell_m: float, domain: tuple[float, float, float, float]) -> Iterator[str]:
    """Regular grid of ``cell_m`` cells over the domain, ``"col,row"`` → lamp ids, as the text of its JSON
    (what ``json.dump(grid, indent=1)`` writes; cells in the order of their first lamp, a cell's lamps in
    theirs) a cell at a time: a city's 100,000 ids as Python strings at once are 6 MB."""
    x0, y0 = domain[0], domain[1]
    head = json.dumps({"cell_m": cell_m, "min_local": [x0, y0], "domain_local": list(domain),
                       "cols": max(1, math.ceil((domain[2] - x0) / cell_m)),
                       "rows": max(1, math.ceil((domain[3] - y0) / cell_m)), "cells": {}}, indent=1)
    yield head.removesuffix("{}\n}")
    if not len(lamps):
        yield "{}\n}"
        return
    cell = np.stack([np.floor((lamps.position[:, 0] - x0) / cell_m), np.floor((lamps.position[:, 1] - y0) / cell_m)],
                    axis=1).astype(np.int64)
    _, first, which = np.unique(cell, axis=0, return_index=True, return_inverse=True)
    first_of = first[which.ravel()]  # per lamp, the first lamp of its cell
    order = np.argsort(first_of, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(first_of[order]) != 0])
    ids = map(encode_basestring_ascii, lamps.ids.take(order))  # decoded a few thousand at a time
    sep, between = "{\n", ",\n   "
    for (col, row), size in zip(cell[order[starts]].tolist(), np.diff(np.r_[starts, len(order)]).tolist()):
        yield f'{sep}  "{col},{row}": [\n   {between.join(islice(ids, size))}\n  ]'
        sep = ",\n"
    yield "\n }\n}"


def lamps_near(grid: dict, x: float, y: float, radius: float) -> list[str]:
    """Ids of the lamps in the grid cells that a disc of ``radius`` around (x, y) touches, column by
    column. Only the occupied cells are visited, so tiny cells cost no more than large ones."""
    c = grid["cell_m"]
    x0, y0 = grid["min_local"]
    cols = (math.floor((x - radius - x0) / c), math.floor((x + radius - x0) / c))
    rows = (math.floor((y - radius - y0) / c), math.floor((y + radius - y0) / c))
    keys = sorted((tuple(map(int, k.split(","))), k) for k in grid["cells"])
    return [i for (col, row), k in keys if cols[0] <= col <= cols[1] and rows[0] <= row <= rows[1]
            for i in grid["cells"][k]]

