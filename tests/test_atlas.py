"""Facade atlases in pages: Morton order, pages of consecutive atlases, their texels read by range."""

from __future__ import annotations

import os

import numpy as np
import pytest

from nightbake.core.atlas import AtlasMaps, TexelArrays, atlas_sums, build_atlases, morton_order
from nightbake.core.geometry import load_buildings
from nightbake.core.imageio import write_npz

from conftest import write_boxes

SIDE = 8  # blocks on a side: 8 × 8 separate boxes, 10 m apart


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    rng = np.random.default_rng(4)
    boxes = [(20.0 * i, 20.0 * j, 20.0 * i + 10, 20.0 * j + 10, float(rng.uniform(6, 20)))
             for j in range(SIDE) for i in range(SIDE)]
    folder = tmp_path_factory.mktemp("city")
    b = load_buildings(write_boxes(folder / "city.ply", boxes), np.zeros(2))
    return b, build_atlases(b, 1.0)


def test_pages_are_runs_of_consecutive_atlases_within_the_budget(city):
    _, at = city
    for budget in (1, 500, 5000, at.n_texels):
        starts = at.pages(budget)
        assert starts[0] == 0 and starts[-1] == at.n_atlases and np.all(np.diff(starts) > 0)
        size = at.offset[starts[1:]] - at.offset[starts[:-1]]
        alone = np.diff(starts) == 1  # an atlas larger than the budget is a page alone
        assert np.all((size <= budget) | alone)
        # as full as the budget allows: the next atlas would not have fitted
        nxt = at.offset[np.minimum(starts[1:-1] + 1, at.n_atlases)] - at.offset[starts[:-2]]
        assert np.all(nxt > budget)
    assert len(at.pages(at.n_texels)) == 2


def test_a_page_is_its_atlases_alone(city):
    """Each page's local owners, charts and rectangles are the whole set's, renumbered."""
    b, at = city
    starts = at.pages(at.n_texels // 5)
    assert len(starts) > 4
    seen = []
    for a0, a1 in zip(starts[:-1], starts[1:]):
        page = at.page(int(a0), int(a1))
        p = page.atlases
        c0, c1 = at.chart_range(int(a0), int(a1))
        assert page.offset[0] == at.offset[a0] and p.n_texels == at.offset[a1] - at.offset[a0]
        np.testing.assert_array_equal(p.chart_rect[:, 1:], at.chart_rect[c0:c1, 1:])
        np.testing.assert_array_equal(p.chart_rect[:, 0] + a0, at.chart_rect[c0:c1, 0])
        owner, chart = at.owner[at.offset[a0]:at.offset[a1]], at.chart[at.offset[a0]:at.offset[a1]]
        np.testing.assert_array_equal(np.where(p.owner >= 0, page.triangles[p.owner], -1), owner)
        np.testing.assert_array_equal(np.where(p.chart >= 0, p.chart + c0, -1), chart)
        np.testing.assert_array_equal(p.tri_uv, at.tri_uv[page.triangles])
        assert np.all(at.tri_atlas[page.triangles] - a0 == p.tri_atlas)
        for k in range(a1 - a0):
            flat = np.arange(p.n_texels, dtype=np.float32)
            np.testing.assert_array_equal(p.image(flat, k), at.image(np.r_[np.zeros(page.offset[0]), flat], a0 + k))
        seen.append(page.triangles)
    lit = np.flatnonzero(at.tri_atlas >= 0)
    np.testing.assert_array_equal(np.sort(np.concatenate(seen)), lit)  # every charted triangle in one page


def test_any_atlases_selected_are_their_atlases_alone(city):
    """A selection of atlases that are not consecutive: owners, charts and texels renumbered, and its flat
    texel indices mapped back to the whole set's."""
    b, at = city
    pick = np.array([1, 4, 5, 9, at.n_atlases - 1])
    sel = at.select(pick)
    p = sel.atlases
    assert p.n_atlases == len(pick) and p.n_charts == len(sel.charts)
    np.testing.assert_array_equal(at.chart_rect[sel.charts, 1:], p.chart_rect[:, 1:])
    np.testing.assert_array_equal(pick[p.chart_rect[:, 0]], at.chart_rect[sel.charts, 0])
    for k, a in enumerate(pick):
        own, ch = p.atlas_texels("owner", k), p.atlas_texels("chart", k)
        np.testing.assert_array_equal(np.where(own >= 0, sel.triangles[own], -1), at.atlas_texels("owner", a))
        np.testing.assert_array_equal(np.where(ch >= 0, sel.charts[ch], -1), at.atlas_texels("chart", a))
    idx = np.flatnonzero(p.owner >= 0)
    np.testing.assert_array_equal(at.owner[sel.flat(idx)], sel.triangles[p.owner[idx]])
    np.testing.assert_array_equal(sel.charts[p.tri_chart], at.tri_chart[sel.triangles])


def test_consecutive_atlases_are_compact_patches(city):
    """In Morton order a page of a sixteenth of the atlases is a patch, not a strip across the city."""
    _, at = city
    extent = SIDE * 20.0 - 10.0
    starts = np.arange(0, at.n_atlases + 1, at.n_atlases // 16)
    boxes = np.array([at.page_box(int(a0), int(a1)) for a0, a1 in zip(starts[:-1], starts[1:])])
    longest = np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
    assert longest.mean() < 0.3 * extent  # 2 × 2 blocks: 0.2; half a row of blocks (input order): 0.47
    order = morton_order(np.array([[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]))
    assert order.tolist() == [0, 2, 3, 1]


def test_texel_arrays_read_by_range_from_the_file_are_the_arrays(tmp_path):
    rng = np.random.default_rng(2)
    owner, chart = rng.integers(-1, 1000, 12345).astype(np.int32), rng.integers(-1, 50, 12345).astype(np.int32)
    path = tmp_path / "prepared.npz"
    write_npz(path, before=np.arange(7.0), owner=owner, chart=chart, after=np.ones((3, 4)))
    t = TexelArrays(path=path)
    for lo, hi in [(0, 12345), (0, 1), (17, 4000), (12344, 12345), (100, 100)]:
        np.testing.assert_array_equal(t.range("owner", lo, hi), owner[lo:hi])
        np.testing.assert_array_equal(t.range("chart", lo, hi), chart[lo:hi])
    # a newer file renamed into its place (a preprocess since) does not change what it reads
    write_npz(tmp_path / "new.npz", owner=-owner, chart=chart)
    os.replace(tmp_path / "new.npz", path)
    np.testing.assert_array_equal(t.whole("owner"), owner)


def test_atlas_sums_are_the_bits_of_one_whole_sum():
    rng = np.random.default_rng(9)
    offset = np.concatenate([[0], np.cumsum(rng.integers(1, 40, 30))])
    parts = []
    for _ in range(12):
        idx = np.sort(rng.choice(offset[-1], rng.integers(0, 60), replace=False))
        parts.append((idx, rng.random(len(idx)) * 10 ** rng.uniform(-3, 3)))
    whole = np.bincount(np.concatenate([i for i, _ in parts]), np.concatenate([v for _, v in parts]), offset[-1])
    got = dict(atlas_sums(offset, parts))
    for a in range(30):
        want = whole[offset[a]:offset[a + 1]]
        if a in got:
            np.testing.assert_array_equal(got[a], want)
        else:
            assert not want.any()
    page = dict(atlas_sums(offset, parts, 7, 19))
    assert set(page) <= set(range(7, 19)) and all(np.array_equal(page[a], got[a]) for a in page)


def test_a_map_read_atlas_by_atlas_looks_up_each_texel_centre(city):
    """At a texel's centre the bilinear lookup within its chart is the texel's value; only the atlases hit
    are read, and no more than ``keep`` are held."""
    b, at = city
    rng = np.random.default_rng(6)
    flat = rng.uniform(1, 2, at.n_texels).astype(np.float32)
    read = []
    maps = AtlasMaps(at, lambda a: read.append(a) or at.image(flat, a), keep=3)
    idx = np.flatnonzero(at.owner >= 0)
    idx = idx[at.tri_atlas[at.owner[idx]] < 10]  # texels of the first ten atlases
    tri, uv, _ = at.texel_points(idx, b.triangles)
    got = maps.lookup(tri, uv[:, 0], uv[:, 1])
    np.testing.assert_allclose(got, flat[idx], rtol=1e-4)
    assert sorted(read) == list(range(10)) and len(maps._kept) == 3
    assert maps.lookup(np.flatnonzero(at.tri_atlas < 0)[:3], np.zeros(3), np.zeros(3)).tolist() == [0.0] * min(
        3, int((at.tri_atlas < 0).sum()))


def test_atlases_built_run_by_run_and_on_disk_are_the_atlases_built_whole(city, tmp_path, monkeypatch):
    """Rasterised a few atlases at a time into files, the owners, charts and chart rectangles are those
    of one pass in memory, and the prepared file's bytes are the same."""
    import nightbake.core.atlas as atlas

    b, _ = city
    monkeypatch.setattr(atlas, "CHUNK_TEXELS", 1 << 40)
    whole = build_atlases(b, 1.0)
    monkeypatch.setattr(atlas, "CHUNK_TEXELS", 700)
    runs = build_atlases(b, 1.0, scratch=tmp_path)
    assert len(atlas.atlas_runs(runs.offset, 700)) > 20 and len(list(tmp_path.glob(".*.partial-*.npy"))) == 2
    for name in ("owner", "chart"):
        np.testing.assert_array_equal(runs.texels.whole(name), whole.texels.whole(name))
    np.testing.assert_array_equal(runs.chart_rect, whole.chart_rect)
    write_npz(tmp_path / "a.npz", owner=whole.owner, chart=whole.chart)
    write_npz(tmp_path / "b.npz", owner=runs.texels.chunked("owner"), chart=runs.texels.chunked("chart"))
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    runs.texels.discard()
    assert not list(tmp_path.glob(".*.partial-*.npy"))
