"""The triangles near a place, found block by block, against a scan of every triangle."""

import numpy as np
import pytest

from nightbake import pipeline
from nightbake.config import load_scene
from nightbake.core.geometry import Buildings
from nightbake.core.region import BlockIndex, NearTriangles, in_block_order, ranges
from nightbake.core.shadows import TriangleGrid

from conftest import write_scene


def random_city(n_blocks=60, seed=4) -> Buildings:
    """Blocks of 1 to 30 random triangles around random centres, blocks interleaved in the input order;
    some blocks are empty."""
    rng = np.random.default_rng(seed)
    sizes = rng.integers(0, 30, n_blocks)
    block = rng.permutation(np.repeat(np.arange(n_blocks), sizes)).astype(np.int32)
    centre = rng.uniform(-300.0, 200.0, (n_blocks, 3))
    centre[:, 2] = 0.0
    spread = rng.choice([2.0, 15.0, 70.0], n_blocks)
    tri = (centre[block][:, None] + rng.normal(0.0, 1.0, (len(block), 3, 3)) * spread[block][:, None, None])
    tri[..., 2] = np.abs(tri[..., 2])
    n = len(block)
    return Buildings(tri.astype(np.float32), np.tile(np.float32([0, 0, 1]), (n, 1)), np.zeros(n, np.uint8), block,
                     np.zeros(n, np.uint8), tuple(f"b{k}" for k in range(n_blocks)), ())


def test_block_order_keeps_each_blocks_triangles_and_makes_them_one_range():
    b = random_city()
    order = np.random.default_rng(1).permutation(len(b.block_names))
    s = in_block_order(b, order)
    rank = np.argsort(order)
    assert np.all(np.diff(rank[s.block]) >= 0)
    for k in (0, 7, 33):  # a block's triangles, in their own order
        np.testing.assert_array_equal(s.triangles[s.block == k], b.triangles[b.block == k])
    index = BlockIndex.of(s)
    for k in range(len(s.block_names)):
        np.testing.assert_array_equal(ranges(index.first[k:k + 1], index.count[k:k + 1]), np.flatnonzero(s.block == k))
    with pytest.raises(ValueError, match="block order"):
        BlockIndex.of(b)
    assert index.z_max == float(b.triangles[..., 2].max())


@pytest.mark.parametrize("kept", [1 << 20, 50])
def test_near_is_what_a_grid_of_every_triangle_finds(monkeypatch, kept):
    """Points inside, between and far outside the blocks, radii below and above the cells, heights that cut
    some triangles: the same sorted triangles as the grid over all of them, whether the boxes of the blocks
    used last are kept or dropped at once."""
    from nightbake.core import region

    monkeypatch.setattr(region, "BOXES_KEPT", kept)
    b = random_city()
    s = in_block_order(b, np.random.default_rng(5).permutation(len(b.block_names)))
    near, grid = NearTriangles(s, BlockIndex.of(s), cell=40.0), TriangleGrid(s.triangles, cell=16.0)
    rng = np.random.default_rng(6)
    found = 0
    for x, y in [*rng.uniform(-400.0, 300.0, (60, 2)), (1e4, -1e4), tuple(s.triangles[5, 0, :2])]:
        for r, z_below in ((3.0, np.inf), (25.0, 20.0), (90.0, np.inf), (0.0, 5.0)):
            want = grid.near(x, y, r, z_below)
            np.testing.assert_array_equal(near.near(x, y, r, z_below), want)
            found += len(want)
    assert found > 1000 and near._held == sum(len(v) for v in near._boxes.values())
    last = near.blocks.near(*s.triangles[5, 0, :2], 0.0, 5.0)  # the blocks of the last query
    assert near._held <= kept or len(near._boxes) == len(last)


def test_in_boxes_holds_every_triangle_that_meets_a_box_and_whole_blocks_only():
    b = random_city(seed=9)
    s = in_block_order(b, np.arange(len(b.block_names)))
    near = NearTriangles(s, BlockIndex.of(s))
    lo, hi = s.triangles[:, :, :2].min(axis=1), s.triangles[:, :, :2].max(axis=1)
    rng = np.random.default_rng(3)
    for n in (1, 4):
        corner = rng.uniform(-350.0, 200.0, (n, 2))
        boxes = np.c_[corner, corner + rng.uniform(5.0, 80.0, (n, 2))]
        got = near.in_boxes(boxes)
        meets = np.zeros(len(s), bool)
        for x0, y0, x1, y1 in boxes:
            meets |= (lo[:, 0] <= x1) & (hi[:, 0] >= x0) & (lo[:, 1] <= y1) & (hi[:, 1] >= y0)
        assert meets.any() and np.isin(np.flatnonzero(meets), got).all()
        assert np.all(np.diff(got) > 0)
        blocks = np.unique(s.block[got])
        np.testing.assert_array_equal(got, np.flatnonzero(np.isin(s.block, blocks)))  # whole blocks
        assert len(got) < len(s)


def test_the_prepared_triangles_are_in_block_order_and_read_from_the_file(tmp_path):
    """Preprocess stores the blocks' triangles as ranges in the atlases' block order; a stage maps the
    file instead of reading it, and the index it loads is the index of what it loaded."""
    boxes = [(40.0 * (k % 4), 40.0 * (k // 4), 40.0 * (k % 4) + 20.0, 40.0 * (k // 4) + 15.0, 8.0 + k)
             for k in range(8)]
    scene = write_scene(tmp_path / "scene", [dict(id="L", x=30.0, y=30.0, z=8.0, flux_lm=1000.0, profile="cosine:1")],
                        boxes=boxes[::-1], names=[f"b{k}/0" for k in range(8)])
    ws = pipeline.Workspace(load_scene(scene), tmp_path / "out")
    pipeline.run_preprocess(ws)
    p = ws.prepared
    b, a = p.buildings, p.atlases
    from nightbake.core.imageio import FileArray

    assert isinstance(b.triangles, FileArray) and isinstance(a.tri_uv, FileArray)
    index = BlockIndex.of(b)  # raises unless each block is one range
    for got, want in zip((p.index.first, p.index.count, p.index.box), (index.first, index.count, index.box)):
        np.testing.assert_array_equal(got, want)
    atlas_blocks = list(dict.fromkeys(a.block.tolist()))
    assert list(dict.fromkeys(b.block.tolist())) == atlas_blocks  # the triangles follow the atlases' order
    # the charts near points, found through the blocks, are those a grid over every chart finds
    from nightbake.device.facades import BlockCharts, ChartGrid

    rng = np.random.default_rng(2)
    xy = np.r_[rng.uniform(-40.0, 200.0, (200, 2)), [[1e4, 1e4]]]
    for r in (2.0, 15.0, 60.0):
        got, want = BlockCharts(a, p.near).pairs_in_reach(xy, r), ChartGrid(a).pairs_in_reach(xy, r)
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w)
        assert 0 < len(want[0]) < len(xy) * a.n_charts


def test_a_file_array_is_the_array_and_reads_only_the_rows_asked_for(tmp_path, monkeypatch):
    """Slices, integers, index arrays (unsorted, repeated, negative, boolean, nested), then the rest of the
    key, operators and methods: what the array in memory gives. Rows far apart take one read each."""
    import os

    from nightbake.core.imageio import FileArray, npz_arrays, write_npz

    rng = np.random.default_rng(0)
    tri = rng.random((100_000, 3, 3)).astype(np.float32)
    path = tmp_path / "prepared.npz"
    write_npz(path, tri=tri, empty=np.zeros((0, 2), np.int32), small=np.arange(5))
    z = npz_arrays(path)
    fa = z["tri"]
    assert isinstance(fa, FileArray) and len(fa) == 100_000 and np.asarray(z["small"]).tolist() == list(range(5))
    keys = [slice(5, 9), slice(None, None, 7), slice(-3, None), 17, -1, (slice(2, 4), 1, 2), (..., 2),
            np.array([9, 3, 3, 99_999, -2]), [4, 1], np.array([[1, 2], [3, 4]]), rng.random(100_000) < 0.01,
            (np.array([5, 6]), slice(None), slice(0, 2)), np.zeros(0, np.int64)]
    for key in keys:
        np.testing.assert_array_equal(fa[key], tri[key])
    np.testing.assert_array_equal(np.asarray(fa), tri)
    assert fa.shape == tri.shape and fa.ndim == 3 and fa.dtype == np.float32
    assert float(fa.max()) == float(tri.max()) and (fa[:, 0, 0] > 0.5).sum() == (tri[:, 0, 0] > 0.5).sum()
    np.testing.assert_array_equal(fa * 2 + 1, tri * 2 + 1)
    assert len(z["empty"]) == 0 and np.asarray(z["empty"]).shape == (0, 2)
    with pytest.raises(IndexError):
        fa[100_000]
    read = []
    pread = os.pread
    monkeypatch.setattr(os, "pread", lambda fd, n, off: read.append(n) or pread(fd, n, off))
    got = fa[np.array([10, 12, 11, 60_000, 60_001])]
    np.testing.assert_array_equal(got, tri[[10, 12, 11, 60_000, 60_001]])
    assert read == [3 * 36, 2 * 36]  # two runs, each read alone


