"""Buildings: blocks from names or touching footprints, courtyard facades, degenerate triangles."""

import re

import numpy as np
import pytest
import trimesh

from nightbake.core.atlas import build_atlases
from nightbake.errors import NightbakeWarning
from nightbake.core import geometry
from nightbake.core.geometry import EXTERIOR, INTERIOR, ROOF, UNDERSIDE, WALL, equal_rows, load_buildings

from conftest import box_mesh, write_boxes

# a courtyard block: four boxes around a 10 x 10 m hole, plus a lone tower
RING = [(0, 0, 30, 10, 12), (0, 20, 30, 30, 15), (0, 10, 10, 20, 9), (20, 10, 30, 20, 18)]
TOWER = (50, 0, 60, 10, 40)


def test_computed_blocks_and_courtyard_facades(tmp_path):
    b = load_buildings(write_boxes(tmp_path / "city.ply", RING + [TOWER]), np.zeros(2))
    assert len(b.block_names) == 2  # touching footprints form one block
    ring = b.block[np.argmin(b.triangles[:, :, 0].min(axis=1))]
    assert set(np.unique(b.block[b.triangles[:, :, 0].min(axis=1) >= 50])) == {1 - ring}
    inner = b.side == INTERIOR
    assert inner.any()
    c = b.triangles[inner].mean(axis=1)
    # interior facades lie on the courtyard's edges and face into it
    assert np.all((c[:, 0] >= 10 - 1e-6) & (c[:, 0] <= 20 + 1e-6) & (c[:, 1] >= 10 - 1e-6) & (c[:, 1] <= 20 + 1e-6))
    towards = np.array([15.0, 15.0]) - c[:, :2]
    assert np.all((b.normals[inner, :2] * towards).sum(axis=1) > 0)
    assert np.all(b.material[inner] == WALL)
    # 4 courtyard walls of 2 triangles each, split where boxes meet: at least 8 triangles
    assert inner.sum() >= 8
    assert np.all(b.side[b.block == 1 - ring] == EXTERIOR)
    assert (b.material == ROOF).sum() == 10 and (b.material == UNDERSIDE).sum() == 10


def test_blocks_from_node_names(tmp_path):
    names = ["north/a", "north/b", "south/a", "south/glass"]
    boxes = [(0, 0, 10, 10, 10), (40, 0, 50, 10, 10), (0, 40, 10, 50, 10), (0, 39.9, 10, 39.95, 5)]
    b = load_buildings(write_boxes(tmp_path / "named.glb", boxes, names), np.zeros(2))
    assert b.block_names == ("north", "south")  # names win over geometry: north's boxes do not touch
    assert (b.material == 2).sum() == 12  # the part named glass is glass


def test_degenerate_triangles_are_dropped_and_counted(tmp_path):
    m = box_mesh(0, 0, 10, 10, 10)
    v = np.vstack([m.vertices, [[0, 0, 0], [1, 1, 1], [2, 2, 2]]])
    f = np.vstack([m.faces, [[8, 9, 10], [0, 0, 1]]])
    trimesh.Trimesh(v, f, process=False).export(str(tmp_path / "d.ply"))
    b = load_buildings(tmp_path / "d.ply", np.zeros(2))
    assert len(b) == 12 and b.dropped == 2


@pytest.mark.parametrize("collide", [False, True])
def test_equal_rows_labels_rows_as_np_unique_does(monkeypatch, collide):
    rng = np.random.default_rng(3)
    rows = rng.integers(-2, 3, (3 * geometry.ROWS_AT_ONCE + 17, 4)) * 10**12  # many repeats, large words
    if collide:  # every hash alike: the check finds it and np.unique answers
        monkeypatch.setattr(geometry, "_row_hash", lambda r: np.zeros(len(r), np.uint64))
    label, first = equal_rows(lambda i: rows[i], len(rows))
    _, want_first, want = np.unique(rows, axis=0, return_index=True, return_inverse=True)
    assert sorted(first) == sorted(want_first) and len(first) == 625  # the first of each of the 5⁴ rows
    assert np.array_equal(rows[first[label]], rows)  # each row is its label's first
    same = label[:, None] == label[None, :300]
    assert np.array_equal(same, want.ravel()[:, None] == want.ravel()[None, :300])


def square(x0: float, y0: float, side: float, z: float = 5.0) -> list:
    """Two roof triangles (counter-clockwise) covering a square."""
    a, b, c, d = (x0, y0, z), (x0 + side, y0, z), (x0 + side, y0 + side, z), (x0, y0 + side, z)
    return [(a, b, c), (a, c, d)]


def test_footprints_made_a_step_of_groups_at_a_time_are_each_group_s_union(monkeypatch):
    import shapely

    wall = [((0, 0, 0), (4, 0, 0), (4, 0, 3)), ((0, 0, 0), (4, 0, 3), (0, 0, 3))]
    groups = [square(0, 0, 1) + square(1, 0, 1),   # two squares side by side: one 2 × 1 rectangle
              wall,                                # no roof: the hull of its corners, a segment
              [((0, 0, 5), (1, 0, 5), (0.5, 1e-9, 5))],  # a sliver roof (5e-10 m², below MIN_AREA_M2): nothing
              square(0, 0, 1) + square(3, 0, 2),   # apart: two polygons, 1 + 4 m²
              square(0, 0, 1) + wall]              # a roof and a wall: the roof's square
    tri = np.array([t for g in groups for t in g], np.float64)
    label = np.repeat(np.arange(len(groups)), [len(g) for g in groups])
    material = np.where(label == 1, WALL, ROOF)
    material[len(tri) - 2:] = WALL
    monkeypatch.setattr(geometry, "FOOTPRINTS_AT_ONCE", 2)  # three steps, one of one group
    prints = geometry._footprints(tri, material, label, len(groups))
    assert [round(p.area, 9) for p in prints] == [2.0, 0.0, 0.0, 5.0, 1.0]
    assert prints[0].geom_type == "Polygon" and prints[3].geom_type == "MultiPolygon" and prints[2].is_empty
    assert prints[1].geom_type == "LineString" and prints[1].length == 4.0
    monkeypatch.setattr(geometry, "FOOTPRINTS_AT_ONCE", 8192)
    assert [shapely.to_wkb(p) for p in geometry._footprints(tri, material, label, len(groups))] == \
        [shapely.to_wkb(p) for p in prints]


def test_world_coordinates_become_local_exactly(tmp_path):
    origin = np.array([500000.0, 6700000.0])
    shifted = [(x0 + origin[0], y0 + origin[1], x1 + origin[0], y1 + origin[1], h) for x0, y0, x1, y1, h in RING]
    a = load_buildings(write_boxes(tmp_path / "a.glb", RING, ["r/0", "r/1", "r/2", "r/3"]), np.zeros(2))
    b = load_buildings(write_boxes(tmp_path / "b.glb", shifted, ["r/0", "r/1", "r/2", "r/3"], origin=origin), origin)
    np.testing.assert_allclose(a.triangles, b.triangles, atol=1e-6)


def test_atlases_cover_every_lit_triangle(tmp_path):
    b = load_buildings(write_boxes(tmp_path / "city.ply", RING + [TOWER]), np.zeros(2))
    at = build_atlases(b, 0.25)
    lit = b.material != UNDERSIDE
    assert np.all(at.tri_atlas[lit] >= 0) and np.all(at.tri_atlas[~lit] == -1)
    # one exterior atlas per block, one interior for the courtyard block
    assert sorted(zip(at.block.tolist(), at.side.tolist())) == sorted([(0, 0), (0, 1), (1, 0)])
    # xatlas keeps the scale: a texel is 0.25 m on a side, and the texel count matches the area
    np.testing.assert_allclose(at.tri_texel_area[lit], 0.0625, rtol=0.02)
    owned = np.bincount(at.owner[at.owner >= 0], minlength=len(b))
    area = 0.5 * np.linalg.norm(np.cross(b.triangles[:, 1] - b.triangles[:, 0], b.triangles[:, 2] - b.triangles[:, 0]),
                                axis=1)
    total = owned[lit].sum() * 0.0625
    assert abs(total / area[lit].sum() - 1) < 0.05
    # texels of one chart never carry another chart's id
    assert np.all(at.chart[at.owner >= 0] == at.tri_chart[at.owner[at.owner >= 0]])


CALLS = [0]  # pack calls in this process


def hang_once(verts, faces, texel_m, keep=None, marker=None):
    """pack_chart, except that the second call of one process (the first process there, the file
    ``marker`` says) never returns: a hung xatlas, after an atlas sent."""
    import os
    import time

    from nightbake.core.atlas import pack_chart

    CALLS[0] += 1
    if CALLS[0] == 2:
        try:  # created atomically: of two workers starting together, one alone hangs
            os.close(os.open(marker, os.O_CREAT | os.O_EXCL))
            time.sleep(3600)
        except FileExistsError:
            pass
    return pack_chart(verts, faces, texel_m, keep)


def slow_start(verts, faces, texel_m, keep=None):
    """pack_chart, slower than the pool's patience for a process's first atlas only."""
    import time

    from nightbake.core.atlas import pack_chart

    CALLS[0] += 1
    if CALLS[0] == 1:
        time.sleep(2.0)
    return pack_chart(verts, faces, texel_m, keep)


def box_jobs(tmp_path) -> list:
    """The (verts, faces) meshes of 8 box buildings' atlases."""
    b = load_buildings(write_boxes(tmp_path / "city.ply", [(10.0 * k, 0, 10.0 * k + 6, 6, 5 + k) for k in range(8)]),
                       np.zeros(2))
    jobs = []
    for blk in range(len(b.block_names)):
        sel = np.flatnonzero((b.block == blk) & (b.material != UNDERSIDE))
        uniq, inv = np.unique(np.round(b.triangles[sel].reshape(-1, 3), 4), axis=0, return_inverse=True)
        jobs.append((uniq.astype(np.float32), inv.reshape(-1, 3).astype(np.uint32)))
    return jobs


def assert_same_atlases(here: list, pooled: list) -> None:
    assert len(pooled) == len(here)
    for (w, h, uv, ch), (w2, h2, uv2, ch2) in zip(here, pooled):
        assert (w, h) == (w2, h2)
        np.testing.assert_array_equal(uv, uv2)
        np.testing.assert_array_equal(ch, ch2)


def test_packing_in_processes_gives_the_same_atlases_and_outlives_a_hung_xatlas(tmp_path):
    from functools import partial

    from nightbake.core.atlas import pack_all

    jobs = box_jobs(tmp_path)
    here = pack_all(jobs, 0.5, workers=1)  # xatlas in this process could hang the suite (pack_stream)
    with pytest.warns(NightbakeWarning, match="xatlas hung 1 time in 8 facade atlases"):
        pooled = pack_all(jobs, 0.5, pack=partial(hang_once, marker=tmp_path / "hung"), workers=2, seconds=1.0)
    assert (tmp_path / "hung").exists()
    assert_same_atlases(here, pooled)


def test_a_process_first_atlas_may_take_longer_than_the_patience_for_the_others(tmp_path):
    import warnings

    from nightbake.core.atlas import POOL_FIRST, pack_all

    jobs = box_jobs(tmp_path)
    assert 1.0 * POOL_FIRST > 2.0 + 5.0  # the sleep and a process's start-up
    with warnings.catch_warnings():
        warnings.simplefilter("error", NightbakeWarning)  # a worker killed as hung would warn
        pooled = pack_all(jobs, 0.5, pack=slow_start, workers=1, seconds=1.0)
    assert_same_atlases(pack_all(jobs, 0.5, workers=1), pooled)


# ----------------------------------------------------------------------------- tiles

def blocks_as_sets(b) -> set:
    """Each block as the set of its triangles' rounded corner rows, with their sides and materials."""
    rows = np.round(b.triangles.reshape(len(b), 9), 4)
    return {frozenset((tuple(r), int(s), int(m)) for r, s, m in zip(rows[b.block == k], b.side[b.block == k],
                                                                     b.material[b.block == k]))
            for k in range(len(b.block_names))}


def spread_city() -> list[tuple]:
    """The courtyard ring and the tower, repeated on a 3 × 2 grid of 100 m: in 50 m tiles, none
    crossing a tile edge."""
    return [(x0 + dx, y0 + dy, x1 + dx, y1 + dy, h) for dx in (0, 100, 200) for dy in (0, 100)
            for x0, y0, x1, y1, h in RING + [TOWER]]


@pytest.mark.parametrize("named", [False, True], ids=["one part", "named blocks"])
def test_tiles_find_the_blocks_and_courtyards_of_the_whole_city(tmp_path, named):
    from nightbake.core.geometry import load_building_tiles

    boxes = spread_city()
    names = [f"c{k // 5}/{'tower' if k % 5 == 4 else 'ring'}{k % 5}" for k in range(len(boxes))] if named else None
    if named:  # the ring and the tower of a cell are apart: one block by name, two by geometry
        names = [f"{n.split('/')[0]}{'t' * ('tower' in n)}/{n.split('/')[1]}" for n in names]
    path = write_boxes(tmp_path / ("city.glb" if named else "city.ply"), boxes, names)
    whole = load_buildings(path, np.zeros(2))
    tiles = list(load_building_tiles(path, np.zeros(2), 50.0))
    assert len(tiles) == 12  # six cells, two 50 m tiles each: the ring's and the tower's
    tiled = load_buildings(path, np.zeros(2), 50.0)
    assert len(whole.block_names) == len(tiled.block_names) == 12
    assert len(set(tiled.block_names)) == 12
    assert blocks_as_sets(tiled) == blocks_as_sets(whole)
    assert (tiled.side == INTERIOR).sum() == (whole.side == INTERIOR).sum() >= 6 * 8
    assert sorted(p.area for p in tiled.footprints) == pytest.approx(sorted(p.area for p in whole.footprints))


@pytest.mark.parametrize("cols, rows", [(1, 1), (1, 7), (2, 2), (8, 8), (24, 24), (13, 5), (3, 40), (7, 9)])
def test_tiles_follow_a_curve_of_neighbours_in_compact_runs(cols, rows):
    """The tiles' order (:func:`curve_ranks`): every cell once; cells one after the other side by side
    (one diagonal step at most, where both sides are odd); a run of 16 within a box of 8 × 8 cells at
    most, where a run of a row numbered row by row spans the grid's width."""
    from nightbake.core.geometry import curve_ranks

    rank = curve_ranks(cols, rows)
    assert rank.shape == (rows, cols) and sorted(rank.ravel().tolist()) == list(range(cols * rows))
    path = np.argwhere(rank >= 0)[np.argsort(rank.ravel())]  # (row, col) in the curve's order
    step = np.abs(np.diff(path, axis=0))
    assert (step.max(axis=1, initial=0) == 1).all() and (step.sum(axis=1) == 2).sum() <= (cols % 2) * (rows % 2)
    if min(cols, rows) >= 8:
        for k in range(len(path) - 15):
            assert (np.ptp(path[k:k + 16], axis=0) < 8).all()


def test_a_grid_too_large_for_the_curve_is_cut_into_the_same_tiles_row_by_row(tmp_path, monkeypatch):
    from nightbake.core.geometry import load_building_tiles

    path = write_boxes(tmp_path / "city.ply", spread_city())
    curve = [blocks_as_sets(b) for b in load_building_tiles(path, np.zeros(2), 50.0)]
    monkeypatch.setattr(geometry, "CURVE_TILES", 4)  # fewer than the city's 7 × 4 tiles
    rows = [blocks_as_sets(b) for b in load_building_tiles(path, np.zeros(2), 50.0)]
    assert len(curve) == len(rows) == 12 and curve != rows  # the same tiles in another order
    assert set(map(frozenset, curve)) == set(map(frozenset, rows))  # each tile with the same blocks


def test_a_block_crossing_a_tile_edge_is_cut_there(tmp_path):
    from nightbake.core.geometry import load_building_tiles

    # two touching boxes, one each side of x = 50 from the south-west corner at x = 0
    boxes = [(0, 0, 10, 10, 5), (30, 0, 49, 10, 8), (49, 0, 70, 10, 8)]
    path = write_boxes(tmp_path / "edge.ply", boxes)
    assert len(load_buildings(path, np.zeros(2)).block_names) == 2
    cut = load_buildings(path, np.zeros(2), 50.0)
    assert len(cut.block_names) == 3 and len(list(load_building_tiles(path, np.zeros(2), 50.0))) == 2
    assert cut.block_names == ("block_0000", "block_0001", "block_0002")


def test_a_vertex_no_face_uses_makes_no_tile(tmp_path):
    """A one-part mesh's tiles come from its faces' parts: a stray vertex 5 km off adds none."""
    from nightbake.core.geometry import load_building_tiles

    path = write_boxes(tmp_path / "city.ply", spread_city())
    mesh = trimesh.load(str(path), process=False)
    stray = tmp_path / "stray.ply"
    trimesh.Trimesh(np.vstack([mesh.vertices, [[5000.0, 5000.0, 0.0]]]), mesh.faces, process=False).export(str(stray))
    a, b = list(load_building_tiles(path, np.zeros(2), 50.0)), list(load_building_tiles(stray, np.zeros(2), 50.0))
    assert len(a) == len(b) == 12
    for x, y in zip(a, b):
        assert np.array_equal(x.triangles, y.triangles) and x.block_names == y.block_names


def test_a_city_within_one_tile_is_loaded_as_it_was_whole(tmp_path):
    path = write_boxes(tmp_path / "city.ply", RING + [TOWER])
    a, b = load_buildings(path, np.zeros(2)), load_buildings(path, np.zeros(2), 61.0)
    for name in ("triangles", "normals", "material", "block", "side"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.block_names == b.block_names


def test_a_binary_ply_is_read_as_trimesh_reads_it_its_faces_left_in_the_file(tmp_path, monkeypatch):
    from nightbake.core import geometry as g

    path = write_boxes(tmp_path / "city.ply", spread_city())
    fast = g.read_mesh(path)
    assert _buffer(fast.faces[0]) is _buffer(fast.verts[0]) is fast.maps[0]  # views of the file's map
    monkeypatch.setattr(g, "_read_binary_ply", lambda p: None)
    slow = g.read_mesh(path)
    assert fast.names == slow.names and fast.glass == slow.glass
    assert np.array_equal(fast.verts[0], slow.verts[0]) and np.array_equal(fast.faces[0], slow.faces[0])
    monkeypatch.undo()
    a, b = load_buildings(path, np.zeros(2), 50.0), None
    monkeypatch.setattr(g, "_read_binary_ply", lambda p: None)
    b = load_buildings(path, np.zeros(2), 50.0)
    for name in ("triangles", "normals", "material", "block", "side"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def _buffer(a: np.ndarray):
    """The object holding an array's memory, under its views."""
    while True:
        if isinstance(a, memoryview):
            a = a.obj
        elif isinstance(a, np.ndarray) or type(a).__name__ == "DummyArray":  # DummyArray: numpy's as_strided
            a = a.base
        else:
            return a


def _resident_kb(path) -> int | None:
    """kB of this process's maps of ``path`` resident now (Linux's smaps), None where there is no smaps."""
    try:
        lines = open("/proc/self/smaps").read().splitlines()
    except OSError:
        return None
    kb, mine = 0, False
    for ln in lines:
        if re.match(r"[0-9a-f]+-[0-9a-f]+ ", ln):  # a map's header: its address range … its file
            mine = ln.rstrip().endswith(str(path))
        elif mine and ln.startswith("Rss:"):
            kb += int(ln.split()[1])
    return kb


def test_a_binary_ply_s_pages_read_leave_the_process_when_dropped_its_arrays_unchanged(tmp_path):
    from nightbake.core import geometry as g

    path = write_boxes(tmp_path / "city.ply", spread_city())
    m = g.read_mesh(path)
    faces, verts = np.array(m.faces[0]), np.array(m.verts[0])  # reading every page
    if _resident_kb(path) is None:
        pytest.skip("no /proc/self/smaps here")
    assert _resident_kb(path) > 0
    m.drop_pages()
    assert _resident_kb(path) == 0
    assert np.array_equal(m.faces[0], faces) and np.array_equal(m.verts[0], verts)  # read again from the file
    assert _resident_kb(path) > 0


def test_a_ply_of_polygons_or_text_is_left_to_trimesh(tmp_path):
    from nightbake.core.geometry import _read_binary_ply

    m = box_mesh(0, 0, 10, 10, 10)
    m.export(str(tmp_path / "text.ply"), encoding="ascii")
    assert _read_binary_ply(tmp_path / "text.ply") is None
    quads = (b"ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
             b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
             + np.array([[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], "<f4").tobytes()
             + bytes([4]) + np.array([0, 1, 2, 3], "<i4").tobytes())
    (tmp_path / "quad.ply").write_bytes(quads)
    assert _read_binary_ply(tmp_path / "quad.ply") is None
    b = load_buildings(tmp_path / "quad.ply", np.zeros(2))  # trimesh makes two triangles of the quad
    assert len(b) == 2 and np.all(b.material == ROOF)


@pytest.mark.parametrize("shape", ["random", "chain", "shuffled chain"])
def test_vertex_parts_are_the_connected_components(shape, monkeypatch):
    """The chunked hook-and-point labelling partitions the vertices as scipy's graph search does, over
    several chunks, and for a strip whose vertex numbers run against it (many hooking rounds)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    rng = np.random.default_rng(5)
    n = 3000
    if shape == "random":  # sparse: hundreds of parts, some single vertices
        faces = rng.integers(0, n, (1200, 3))
    else:  # one long strip of triangles (i, i+1, i+2)
        ids = np.arange(n) if shape == "chain" else rng.permutation(n)
        faces = ids[np.arange(n - 2)[:, None] + np.arange(3)]
    monkeypatch.setattr(geometry, "FACES_AT_ONCE", 97)  # many chunks a round
    label = geometry.vertex_parts(faces, n)
    edges = np.concatenate([faces[:, :2], faces[:, 1:]])
    k, want = connected_components(coo_matrix((np.ones(len(edges)), edges.T), shape=(n, n)), directed=False)
    pairs = np.unique(np.stack([label, want], axis=1), axis=0)
    assert len(pairs) == k == len(np.unique(label))  # one label per part, one part per label
    assert (label[faces] == label[faces[:, :1]]).all()
