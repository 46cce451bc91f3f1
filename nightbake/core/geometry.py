"""Buildings: triangles in the local frame, their materials, blocks and facades.

A block is a group of buildings whose footprints touch; its facades are
*exterior* (facing the streets) or *interior* (facing a courtyard: a hole of
the block's footprint). Roofs go with the exterior facades; undersides
(triangles facing down, at z = 0) are never lit and get no texels.
"""

from __future__ import annotations

import gc
import mmap
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.lib.recfunctions import structured_to_unstructured

from nightbake.core.budget import MAX_COORD_M
from nightbake.core.packed import Packed, Strings
from nightbake.device.contract import MAT_GLASS as GLASS, MAT_ROOF as ROOF, MAT_UNDERSIDE as UNDERSIDE
from nightbake.device.contract import MAT_WALL as WALL
from nightbake.errors import NightbakeError
from nightbake.tolerances import (COURTYARD_OVERLAP_M, COURTYARD_STEP_M, DIV_EPS, MIN_AREA_M2, REPEAT_DECIMALS,
                                  TOUCH_M)

EXTERIOR, INTERIOR = 0, 1
MAX_HEIGHT_M = 1e5


class Footprints(Packed):
    """The blocks' footprints as WKB, each made a shapely geometry when read: a city's are 300,000 Python
    objects, and no stage but preprocess looks at more than a few."""

    def _decode(self, raw: bytes):
        import shapely

        return shapely.from_wkb(raw)

    @classmethod
    def of(cls, *groups: Sequence) -> Footprints:
        """The footprints of the groups (shapely geometries, or Footprints) one after the other."""
        import shapely

        return cls.concat([g if isinstance(g, Footprints) else cls.of_bytes(shapely.to_wkb(f) for f in g)
                           for g in groups])


@dataclass(frozen=True)
class Buildings:
    """n triangles; arrays in the local frame (world - origin), metres."""

    triangles: np.ndarray  # (n, 3, 3) float32
    normals: np.ndarray    # (n, 3) float32, unit, outward (counter-clockwise winding)
    material: np.ndarray   # (n,) uint8: WALL, ROOF, GLASS, UNDERSIDE
    block: np.ndarray      # (n,) int32 index into block_names
    side: np.ndarray       # (n,) uint8: EXTERIOR or INTERIOR
    block_names: Sequence[str]  # (B,) a name per block (Strings: each made when read)
    footprints: Sequence   # per block, a shapely (Multi)Polygon in local xy (Footprints: each made when read)
    dropped: int = 0       # degenerate (zero-area) and repeated triangles removed at load

    def __len__(self) -> int:
        return len(self.triangles)

    def bounds_xy(self) -> tuple[float, float, float, float] | None:
        if not len(self):
            return None
        lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
        for s in range(0, len(self), ROWS_AT_ONCE):  # a file's triangles are read a part at a time
            xy = np.asarray(self.triangles[s:s + ROWS_AT_ONCE])[..., :2]
            lo, hi = np.minimum(lo, xy.min(axis=(0, 1))), np.maximum(hi, xy.max(axis=(0, 1)))
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    def inside(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Boolean mask of floor points (any shape) covered by a building footprint."""
        import shapely

        x = np.asarray(x, np.float64)
        out = np.zeros(np.broadcast(x, y).shape, bool)
        if not self.footprints:
            return out
        union = _union(self.footprints)
        shapely.prepare(union)
        xb, yb = np.broadcast_arrays(x, np.asarray(y, np.float64))
        return shapely.contains_xy(union, xb, yb)

    def subset(self, tri: np.ndarray) -> Buildings:
        """The triangles ``tri`` (k,) alone (blocks and footprints as they are)."""
        return replace(self, triangles=self.triangles[tri], normals=self.normals[tri], material=self.material[tri],
                       block=self.block[tri], side=self.side[tri])

    @staticmethod
    def join(tiles: list[Buildings]) -> Buildings:
        """The tiles' buildings one after the other, their blocks numbered on (the list is emptied: each
        array is freed once joined)."""
        if len(tiles) == 1:
            return tiles.pop()
        first = np.cumsum([0] + [len(t.block_names) for t in tiles])
        names = Strings.concat([Strings.of(t.block_names) for t in tiles])
        prints = Footprints.of(*(t.footprints for t in tiles))
        dropped = sum(t.dropped for t in tiles)
        columns = {k: [getattr(t, k) for t in tiles] for k in ("triangles", "normals", "material", "block", "side")}
        columns["block"] = [b + np.int32(f) for b, f in zip(columns["block"], first)]
        tiles.clear()
        joined = {}
        for k in list(columns):
            joined[k] = np.concatenate(columns.pop(k)) if columns[k] else getattr(Buildings.empty(), k)
        return Buildings(**joined, block_names=names, footprints=prints, dropped=dropped)

    @staticmethod
    def empty() -> Buildings:
        return Buildings(np.zeros((0, 3, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros(0, np.uint8),
                         np.zeros(0, np.int32), np.zeros(0, np.uint8), Strings.of(()), ())


def index_groups(labels: np.ndarray, n: int) -> list[np.ndarray]:
    """For labels (k,) in [0, n): the ascending indices of each label — one sort, not n scans of the array
    (a city has tens of thousands of blocks)."""
    labels = np.asarray(labels)
    order = np.argsort(labels, kind="stable")
    if len(order) < 2**31:  # views of it outlive the call: a city's faces' in 4 bytes each, not 8
        order = order.astype(np.int32)
    cuts = np.searchsorted(labels[order], np.arange(n + 1))
    return [order[cuts[k]:cuts[k + 1]] for k in range(n)]


FACES_AT_ONCE = 1 << 18  # faces read per step of a mesh's passes over them (a city has 10⁶)


def vertex_parts(faces: np.ndarray, n: int) -> np.ndarray:
    """(n,) int32: for each of n vertices a label of its connected part (faces (m, 3) sharing vertices;
    equal labels, one part). Each face hooks its corners' roots to the smallest, a chunk of faces at a
    time, then every vertex is pointed at its root, until nothing moves: scipy's graph of a city's edges
    would be 50 bytes a face, all at once."""
    label = np.arange(n, dtype=np.int32)
    while True:
        before = label.copy()
        for s in range(0, len(faces), FACES_AT_ONCE):
            r = label[np.asarray(faces[s:s + FACES_AT_ONCE])]  # (k, 3) each corner's root
            np.minimum.at(label, r.ravel(), np.repeat(r.min(axis=1), 3))
        while not np.array_equal(up := label[label], label):  # every vertex to its root
            label = up
        if np.array_equal(label, before):
            return label


ROWS_AT_ONCE = 1 << 16  # rows hashed per step of equal_rows


def equal_rows(rows: Callable[[np.ndarray], np.ndarray], n: int) -> tuple[np.ndarray, np.ndarray]:
    """Which of n rows of integers, ``rows(indices)`` → (k, m) int64, are equal: a label (n,) int64 per
    row (equal rows, equal labels; dense from 0) and the first row (L,) of each label.

    Rows are compared by a 64-bit hash, a chunk at a time, and every row is then checked against its
    label's first: np.unique over the rows themselves would hold several copies of all of them (a city
    has 10⁶ triangles). A hash collision falls back to that.
    """
    def chunks():  # made as asked: the index arrays of all chunks would be 8 bytes a row more at the peak
        return (np.arange(s, min(n, s + ROWS_AT_ONCE)) for s in range(0, n, ROWS_AT_ONCE))
    h = np.concatenate([_row_hash(rows(c)) for c in chunks()] + [np.zeros(0, np.uint64)])
    _, first, label = np.unique(h, return_index=True, return_inverse=True)
    del h
    if all(np.array_equal(rows(c), rows(first[label[c]])) for c in chunks()):
        return label.ravel(), first
    _, first, label = np.unique(rows(np.arange(n)), axis=0, return_index=True, return_inverse=True)
    return label.ravel(), first


def _row_hash(rows: np.ndarray) -> np.ndarray:
    """(k,) uint64 hash of rows (k, m) int64: splitmix64's finaliser over the row's words."""
    words = np.ascontiguousarray(rows, np.int64).view(np.uint64)
    h = np.full(len(rows), rows.shape[1], np.uint64)
    for w in words.T:
        z = h ^ w
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        h = z ^ (z >> np.uint64(31))
    return h


def _union(geoms):
    import shapely

    return shapely.union_all(list(geoms))


@dataclass(frozen=True)
class MeshParts:
    """A mesh file as read: each part's vertices and faces, as the file shares them (a city's triangles
    made three corners each in float64 would be 72 bytes a triangle, of all of them at once)."""

    verts: list[np.ndarray]  # per part (v, 3) float64 or, from a binary PLY, the file's floats; world
    faces: list[np.ndarray]  # per part (m, 3) int64 into its verts
    names: list[str]         # each part's node name
    glass: list[bool]        # whether each part is glass
    maps: list[mmap.mmap] = field(default_factory=list)  # the file maps the arrays view, if any

    def drop_pages(self) -> None:
        """Let the pages of the mapped file read so far go from this process (they stay in the system's
        cache, read again if touched): else a pass over a city's mesh keeps all of it resident (21 MB of
        100,000 lamps' city) through preprocess."""
        for m in self.maps:
            if hasattr(m, "madvise") and hasattr(mmap, "MADV_DONTNEED"):  # Linux; elsewhere the system's policy
                m.madvise(mmap.MADV_DONTNEED)

    def triangles(self, part: int, faces: np.ndarray | None = None) -> np.ndarray:
        """(m, 3, 3) float64 world corners of a part's faces (all, or the indices ``faces``)."""
        f = self.faces[part] if faces is None else self.faces[part][faces]
        return np.asarray(self.verts[part][f], np.float64)

    def bounds_xy(self) -> np.ndarray:
        """(4,) world xmin, ymin, xmax, ymax of the faces' corners."""
        boxes = []
        for v, f in zip(self.verts, self.faces):
            used = np.zeros(len(v), bool)
            for s in range(0, len(f), FACES_AT_ONCE):
                used[np.asarray(f[s:s + FACES_AT_ONCE]).ravel()] = True
            boxes.append(np.r_[v[used, :2].min(axis=0), v[used, :2].max(axis=0)])
        return np.r_[np.min(boxes, axis=0)[:2], np.max(boxes, axis=0)[2:]]


def read_mesh(path: Path) -> MeshParts:
    """Read any trimesh-readable file (a binary PLY of triangles without trimesh: its faces are left in the
    file), checking that every vertex is finite, in metres and referred to correctly."""
    if path.suffix.lower() == ".ply" and (parts := _read_binary_ply(path)) is not None:
        return parts
    import trimesh

    kwargs = {"split_objects": True, "group_material": False} if path.suffix.lower() == ".obj" else {}
    try:
        scene = trimesh.load(str(path), force="scene", process=False, **kwargs)
    except Exception as e:  # trimesh raises many types for bad files
        raise NightbakeError(f"cannot read mesh: {e}", path) from None
    parts = MeshParts([], [], [], [])
    for node in scene.graph.nodes_geometry:
        transform, gname = scene.graph[node]
        geom = scene.geometry[gname]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        v = np.asarray(geom.vertices, np.float64) @ transform[:3, :3].T + transform[:3, 3]
        material = getattr(getattr(geom.visual, "material", None), "name", None) or ""
        _add_part(parts, str(node), f"{node} {gname} {material}", v, np.asarray(geom.faces, np.int64), path)
    if not parts.faces:  # trimesh reads many files it does not understand as nothing at all
        raise NightbakeError("no triangles in the file: not a mesh trimesh can read (leave out [buildings] "
                             "for an empty floor)", path)
    del scene, geom
    gc.collect()  # a trimesh scene is a web of cycles: its arrays (60 MB for a city's PLY) would outlive it
    return parts


def _add_part(parts: MeshParts, node: str, label: str, v: np.ndarray, f: np.ndarray, path: Path) -> None:
    """Check a part's world vertices (v, 3) and faces (m, 3) and add it; ``label`` says whether it is glass."""
    if not np.isfinite(v).all():
        bad = int(np.argwhere(~np.isfinite(v).all(axis=1))[0, 0])
        raise NightbakeError(f"object {node!r}: vertex {bad} is not finite ({v[bad].tolist()})", path)
    far = np.abs(v) > np.array([MAX_COORD_M, MAX_COORD_M, MAX_HEIGHT_M])
    if far.any():
        bad = int(np.argwhere(far.any(axis=1))[0, 0])
        raise NightbakeError(f"object {node!r}: vertex {bad} at {v[bad].tolist()} lies beyond ±{MAX_COORD_M:g} m "
                             f"(x, y) or ±{MAX_HEIGHT_M:g} m (z): not metres?", path)
    if f.min() < 0 or f.max() >= len(v):
        raise NightbakeError(f"object {node!r}: a face refers to a missing vertex", path)
    parts.names.append(node)
    parts.glass.append("glass" in label.lower())
    parts.verts.append(v)
    parts.faces.append(f)


PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2", "ushort": "u2",
             "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4",
             "double": "f8", "float64": "f8"}


def _read_binary_ply(path: Path) -> MeshParts | None:
    """A little-endian binary PLY whose vertices (x, y, z first) come before faces of three corners each,
    left in the file (memory maps; x, y, z copied out only where they differ in type). None for any
    other PLY (trimesh reads it)."""
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    end = head.find(b"end_header\n")
    if not head.startswith(b"ply\n") or end < 0:
        return None
    lines = [ln.split() for ln in head[:end].decode("latin1").splitlines()[1:]]
    elements: list[list] = []  # [name, count, [(property, dtype)], list property's (count, index) types]
    for w in lines:
        if not w or w[0] in ("comment", "obj_info"):
            continue
        if w[0] == "format" and w[1:] != ["binary_little_endian", "1.0"]:
            return None
        if w[0] == "element":
            elements.append([w[1], int(w[2]), [], None])
        elif w[0] == "property" and elements:
            if w[1] == "list":
                if elements[-1][2] or elements[-1][3] or w[2] not in PLY_TYPES or w[3] not in PLY_TYPES:
                    return None
                elements[-1][3] = (PLY_TYPES[w[2]], PLY_TYPES[w[3]])
            elif w[1] in PLY_TYPES and elements[-1][3] is None:
                elements[-1][2].append((w[2], "<" + PLY_TYPES[w[1]]))
            else:
                return None
    if len(elements) < 2 or [e[0] for e in elements[:2]] != ["vertex", "face"]:
        return None
    (_, nv, vprops, vlist), (_, nf, fprops, flist) = elements[:2]
    if vlist is not None or fprops or flist is None or [p for p, _ in vprops[:3]] != ["x", "y", "z"]:
        return None
    if np.dtype(flist[1]).kind not in "iu":
        return None
    start = end + len(b"end_header\n")
    vdt = np.dtype(vprops)
    fdt = np.dtype([("n", "<" + flist[0]), ("v", "<" + flist[1], (3,))])
    if path.stat().st_size < start + nv * vdt.itemsize + nf * fdt.itemsize or nv == 0 or nf == 0:
        return None
    with open(path, "rb") as fh:
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    vm = np.frombuffer(mm, vdt, nv, start)
    fm = np.frombuffer(mm, fdt, nf, start + nv * vdt.itemsize)
    if any((fm["n"][s:s + FACES_AT_ONCE] != 3).any() for s in range(0, nf, FACES_AT_ONCE)):
        return None  # polygons: trimesh triangulates them
    v = structured_to_unstructured(vm[["x", "y", "z"]], copy=False)  # a view where they share a type
    parts = MeshParts([], [], [], [], [mm])
    _add_part(parts, path.name, f"{path.name} {path.name}", v, fm["v"], path)
    parts.drop_pages()
    return parts


def load_mesh_triangles(path: Path) -> tuple[np.ndarray, list[str], np.ndarray, list[bool]]:
    """Read any trimesh-readable file as world triangles.

    Returns ``tri`` (n, 3, 3) float64, the node name of every part, ``part``
    (n,) int32 (each triangle's part) and whether each part is glass.
    """
    m = read_mesh(path)
    tris = [m.triangles(p) for p in range(len(m.faces))]
    part = np.concatenate([np.full(len(f), p, np.int32) for p, f in enumerate(m.faces)])
    return (tris[0] if len(tris) == 1 else np.concatenate(tris)), m.names, part, m.glass


CURVE_TILES = 1 << 16  # tiles ordered along the curve at most (its ranks are made in Python: under a second)


def curve_ranks(cols: int, rows: int) -> np.ndarray:
    """(rows, cols) int64: each cell's place along a generalised Hilbert curve over the grid (Červený's
    "gilbert", for any width and height): cells one after the other are side by side (at most one step
    is diagonal, where both sides are odd), and a run of them is a compact patch, where a run of cells
    numbered row by row jumps across the grid at each row's end."""
    rank = np.zeros((rows, cols), np.int64)
    stack = [(0, 0, cols, 0, 0, rows) if cols >= rows else (0, 0, 0, rows, cols, 0)]
    k = 0
    while stack:  # (x, y) a corner, (ax, ay) the long side, (bx, by) the other: split until a line
        x, y, ax, ay, bx, by = stack.pop()
        w, h = abs(ax + ay), abs(bx + by)
        da, db = (int(np.sign(ax)), int(np.sign(ay))), (int(np.sign(bx)), int(np.sign(by)))
        if h == 1 or w == 1:
            step, n = (da, w) if h == 1 else (db, h)
            i = np.arange(n)
            rank[y + i * step[1], x + i * step[0]] = k + i
            k += n
            continue
        ax2, ay2, bx2, by2 = ax // 2, ay // 2, bx // 2, by // 2
        if 2 * w > 3 * h:  # long: two halves along it
            if abs(ax2 + ay2) % 2 and w > 2:
                ax2, ay2 = ax2 + da[0], ay2 + da[1]
            stack += [(x + ax2, y + ay2, ax - ax2, ay - ay2, bx, by), (x, y, ax2, ay2, bx, by)]
        else:  # up the short side, along the long one, back down
            if abs(bx2 + by2) % 2 and h > 2:
                bx2, by2 = bx2 + db[0], by2 + db[1]
            stack += [(x + (ax - da[0]) + (bx2 - db[0]), y + (ay - da[1]) + (by2 - db[1]), -bx2, -by2,
                       -(ax - ax2), -(ay - ay2)), (x + bx2, y + by2, ax, ay, bx - bx2, by - by2),
                      (x, y, bx2, by2, ax2, ay2)]
    return rank


def tile_pieces(m: MeshParts, tile_m: float) -> list[list[tuple[int, np.ndarray | None]]]:
    """The mesh cut into square tiles of ``tile_m`` from its south-west corner, along a curve of neighbours
    (:func:`curve_ranks`: the blocks, and so the facade atlases and their pages, go tile by tile, and a
    page of a few tiles is a patch of the city): per tile its pieces, (part, faces or None for all). A
    named block goes whole to the tile of its centre; a mesh of one part is cut into its connected parts
    (faces sharing vertices), each going whole to the tile of its centre. A city smaller than a tile is
    one tile, its parts in their order."""
    whole = [[(p, None) for p in range(len(m.names))]]
    lo, hi = np.split(m.bounds_xy(), 2)
    if np.all(hi - lo < tile_m):
        return whole

    cols, rows = (int(n) for n in (hi - lo) // tile_m + 1)
    # a grid of more tiles (a city 128 km across in tiles of 500 m) is numbered row by row instead
    rank = curve_ranks(cols, rows) if cols * rows <= CURVE_TILES else None

    def tile_of(centre: np.ndarray) -> np.ndarray:  # (k, 2) world xy → (k,) the tile's place on the curve
        cell = np.floor((centre - lo) / tile_m).astype(np.int64)
        return cell[:, 1] * cols + cell[:, 0] if rank is None else rank[cell[:, 1], cell[:, 0]]

    if len(m.names) > 1:  # named blocks: the centre of a block is its parts' box centres, averaged
        block = np.unique([nm.split("/")[0] for nm in m.names], return_inverse=True)[1].ravel()
        centre = np.array([(v[:, :2].min(axis=0) + v[:, :2].max(axis=0)) / 2 for v in m.verts])
        n = np.bincount(block)
        tile = tile_of(np.stack([np.bincount(block, centre[:, k]) / n for k in range(2)], axis=1))[block]
        kept, dense = np.unique(tile, return_inverse=True)
        return whole if len(kept) == 1 else [[(p, None) for p in g] for g in index_groups(dense, len(kept))]
    # one part: the centre of a connected part is its vertices' mean; tiles are numbered per part, not
    # per face (np.unique's inverse over a city's faces would hold 5 copies of them)
    f, xy = m.faces[0], m.verts[0][:, :2]
    root = vertex_parts(f, len(xy))
    of_face = np.concatenate([root[np.asarray(f[s:s + FACES_AT_ONCE, 0])]  # each face's part
                              for s in range(0, len(f), FACES_AT_ONCE)])
    used = np.zeros(len(xy), bool)  # the roots of faces: a vertex no face uses is a part of its own
    used[of_face] = True
    roots = np.flatnonzero(used)
    n = np.bincount(root, minlength=len(xy))[roots]
    centre = np.stack([np.bincount(root, xy[:, k], len(xy))[roots] for k in range(2)], axis=1) / n[:, None]
    kept, dense = np.unique(tile_of(centre), return_inverse=True)
    if len(kept) == 1:
        return whole
    tile = np.zeros(len(xy), np.int32)  # per root
    tile[roots] = dense.ravel()
    of_face = tile[of_face]
    del root, tile
    return [[(0, g)] for g in index_groups(of_face, len(kept))]  # ascending within a tile: faces in their order


def load_building_tiles(path: Path, origin: np.ndarray, tile_m: float = np.inf,
                        count: Callable[[int], None] | None = None) -> Iterator[Buildings]:
    """The buildings of each tile of ``tile_m`` (:func:`tile_pieces`), one at a time: a tile's blocks, facade
    sides and repeated triangles are found within it, so a block crossing a tile edge is cut there.
    ``count`` is told how many tiles there are before the first."""
    m = read_mesh(path)
    blocks = dropped = 0
    tiles = tile_pieces(m, tile_m)
    m.drop_pages()
    if count is not None:
        count(len(tiles))
    for pieces in tiles:
        b = _tile_buildings(m, pieces, origin, blocks)
        m.drop_pages()
        blocks, dropped = blocks + len(b.block_names), dropped + b.dropped
        yield b
    if blocks == 0:
        raise NightbakeError(f"all {dropped} triangles are degenerate (zero area)", path)


def load_buildings(path: Path, origin: np.ndarray, tile_m: float = np.inf) -> Buildings:
    """Load the buildings mesh, drop degenerate triangles, find blocks and facade sides (by tile: see
    :func:`load_building_tiles`)."""
    return Buildings.join(list(load_building_tiles(path, origin, tile_m)))


def _tile_buildings(m: MeshParts, pieces: list, origin: np.ndarray, first_block: int) -> Buildings:
    """The buildings of one tile's pieces (part, faces), its computed blocks numbered from ``first_block``."""
    tri = np.concatenate([m.triangles(p, f) for p, f in pieces]) if len(pieces) > 1 else m.triangles(*pieces[0])
    part = np.concatenate([np.full(len(m.faces[p]) if f is None else len(f), p, np.int32) for p, f in pieces])
    names, glass = m.names, m.glass
    tri -= np.array([origin[0], origin[1], 0.0])
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(n, axis=1)
    keep = area2 > 2 * MIN_AREA_M2
    dropped = int((~keep).sum())
    if dropped:
        tri, n, area2, part = tri[keep], n[keep], area2[keep], part[keep]
    # a triangle given twice is one surface: light gathered on both copies would count it twice
    scale = 10.0 ** REPEAT_DECIMALS

    def corners(i: np.ndarray) -> np.ndarray:  # (k, 9) rounded, in one order whatever the winding
        r = np.rint(tri[i] * scale).astype(np.int64)
        order = np.lexsort((r[..., 2], r[..., 1], r[..., 0]), axis=-1)
        return np.take_along_axis(r, order[..., None], axis=1).reshape(len(i), 9)

    unique = np.zeros(len(tri), bool)
    unique[equal_rows(corners, len(tri))[1]] = True
    if not unique.all():
        dropped += int((~unique).sum())
        tri, n, area2, part = tri[unique], n[unique], area2[unique], part[unique]
    if len(tri) == 0:
        return replace(Buildings.empty(), dropped=dropped)
    normals = n / area2[:, None]
    del n, area2
    is_glass = np.asarray(glass, bool)[part]
    material = np.where(is_glass, GLASS,
                        np.where(normals[:, 2] > 0.5, ROOF, np.where(normals[:, 2] < -0.5, UNDERSIDE, WALL)))

    if len(names) > 1:
        here = np.unique(part)
        block_of_part = {p: names[p].split("/")[0] for p in here}
        block_names = sorted(set(block_of_part.values()))
        index = {b: i for i, b in enumerate(block_names)}
        local = np.zeros(len(names), np.int32)
        local[here] = [index[block_of_part[p]] for p in here]
        block = local[part]
        footprints = _footprints(tri, material, block, len(block_names))
    else:
        block, footprints = _computed_blocks(tri, material)
        block_names = [f"block_{i:04d}" for i in range(first_block, first_block + len(footprints))]
    side = _facade_sides(tri, normals, material, block, footprints)
    tri = tri.astype(np.float32)  # one at a time: a float64 array is freed before the next is copied
    normals = normals.astype(np.float32)
    return Buildings(tri, normals, material.astype(np.uint8),
                     block.astype(np.int32), side, Strings.of(block_names), Footprints.of(footprints), dropped)


FOOTPRINTS_AT_ONCE = 8192  # groups per step of _footprints: a city's flat triangles as shapely objects are 100 MB


def _footprints(tri: np.ndarray, material: np.ndarray, label: np.ndarray, n: int) -> np.ndarray:
    """(n,) object: the footprint of each of n groups of triangles (``label`` (k,) in [0, n)): the union
    of the xy projections of its horizontal-ish triangles (roofs, undersides), or the convex hull of its
    corners where it has none. Shapely makes them a step of groups at a time, in a few calls a step."""
    import shapely

    groups = index_groups(label, n)
    flat = (material == ROOF) | (material == UNDERSIDE)
    out = np.empty(n, object)
    for g0 in range(0, n, FOOTPRINTS_AT_ONCE):
        members = groups[g0:g0 + FOOTPRINTS_AT_ONCE]
        idx = np.concatenate(members + [np.zeros(0, np.int64)])
        of = np.repeat(np.arange(len(members)), [len(m) for m in members])[flat[idx]]
        xy = tri[idx[flat[idx]], :, :2]
        polys = shapely.polygons(np.concatenate([xy, xy[:, :1]], axis=1))
        big = shapely.area(polys) > MIN_AREA_M2
        unions = shapely.buffer(_unions(polys[big], of[big], len(members)), 0)
        has_flat = np.bincount(of, minlength=len(members)) > 0
        out[g0:g0 + len(members)] = [unions[k] if has_flat[k] else
                                     shapely.MultiPoint(tri[m][..., :2].reshape(-1, 2)).convex_hull
                                     for k, m in enumerate(members)]
    return out


def _unions(geoms: np.ndarray, label: np.ndarray, n: int) -> np.ndarray:
    """(n,) object: shapely.union_all of each label's geometries (``label`` (k,) in [0, n), each label's in
    their order), one call for all the labels of one count."""
    import shapely

    order = np.argsort(label, kind="stable")
    count = np.bincount(label, minlength=n)
    start = np.concatenate([[0], np.cumsum(count)])
    out = np.empty(n, object)
    for c in np.unique(count):
        which = np.flatnonzero(count == c)
        out[which] = shapely.union_all(geoms[order[start[which, None] + np.arange(c)]].reshape(len(which), c), axis=1)
    return out


def _computed_blocks(tri: np.ndarray, material: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Connected parts (shared vertices) → footprints → touching footprints form a block."""
    import shapely
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    verts = tri.reshape(-1, 3)
    vid = equal_rows(lambda i: np.rint(verts[i] * 1e5).astype(np.int64), len(verts))[0].reshape(-1, 3)
    nv = int(vid.max()) + 1
    # parts numbered by their first triangle
    _, first, of_tri = np.unique(vertex_parts(vid, nv)[vid[:, 0]], return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    part = rank[of_tri.ravel()]
    prints = _footprints(tri, material, part, part.max() + 1)
    a, b = shapely.STRtree(prints).query(prints, predicate="dwithin", distance=TOUCH_M)
    _, group = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(len(prints),) * 2),
                                    directed=False)
    return group[part].astype(np.int32), _unions(prints, group, group.max() + 1)


def _facade_sides(tri: np.ndarray, normals: np.ndarray, material: np.ndarray, block: np.ndarray,
                  footprints: np.ndarray) -> np.ndarray:
    """INTERIOR for walls and glass that face a hole (courtyard) of their block's footprint."""
    import shapely

    side = np.zeros(len(tri), np.uint8)
    vertical = (material == WALL) | (material == GLASS)
    of_block = index_groups(block, len(footprints))
    # a convex footprint (a box building's) closes without holes: only the others are closed
    hull_area = np.concatenate([np.zeros(0)] + [shapely.area(shapely.convex_hull(footprints[s:s + FOOTPRINTS_AT_ONCE]))
                                                for s in range(0, len(footprints), FOOTPRINTS_AT_ONCE)])
    bent = np.flatnonzero(shapely.area(footprints) < hull_area)
    for b, closed in zip(bent, shapely.buffer(shapely.buffer(footprints[bent], TOUCH_M), -TOUCH_M)):
        holes = [shapely.Polygon(r) for g in getattr(closed, "geoms", [closed])
                 if isinstance(g, shapely.Polygon) for r in g.interiors]
        if not holes:
            continue
        courtyards = shapely.union_all(holes)
        sel = of_block[b][vertical[of_block[b]]]
        n_xy = normals[sel, :2]
        n_xy = n_xy / np.maximum(np.linalg.norm(n_xy, axis=1, keepdims=True), DIV_EPS)
        # the wall's footprint segment, a step outward: does it run along a courtyard?
        xy = tri[sel, :, :2]
        along = np.stack([-n_xy[:, 1], n_xy[:, 0]], axis=1)
        s_ = np.einsum("kvi,ki->kv", xy, along)
        ends = np.stack([xy[np.arange(len(sel)), s_.argmin(axis=1)], xy[np.arange(len(sel)), s_.argmax(axis=1)]], 1)
        probe = shapely.linestrings(ends + COURTYARD_STEP_M * n_xy[:, None, :])
        runs = shapely.length(shapely.intersection(probe, courtyards)) > COURTYARD_OVERLAP_M
        side[sel[runs]] = INTERIOR
    return side
