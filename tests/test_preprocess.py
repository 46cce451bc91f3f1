"""Histogram matching: the matched channels follow the night photo's CDF over its bright pixels."""

import numpy as np
import pytest

from nightbake.errors import NightbakeError
from nightbake.core.imageio import LUMA, read_image, srgb_to_linear
from nightbake.stages.preprocess import match_histograms, rgb3

from conftest import shared


def ks_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Kolmogorov–Smirnov distance between two samples' empirical CDFs."""
    a, b = np.sort(a.ravel()), np.sort(b.ravel())
    grid = np.union1d(a, b)
    return float(np.abs(np.searchsorted(a, grid, "right") / a.size - np.searchsorted(b, grid, "right") / b.size).max())


def test_matched_cdf_equals_bright_target_cdf():
    rng = np.random.default_rng(0)
    source = rng.beta(2, 5, (120, 160, 3))
    target = rng.beta(5, 2, (90, 110, 3)) * np.array([1.0, 0.6, 0.25])
    target[:30] = 0.004  # a dark sky that must not count
    out = match_histograms(source, target, dark_threshold=0.02)
    keep = srgb_to_linear(target) @ LUMA >= 0.02
    for c in range(3):
        # continuous source: the CDFs agree to the resolution of the samples
        assert ks_distance(out[..., c], target[..., c][keep]) < 2.0 / keep.sum() + 1.0 / source[..., c].size + 1e-3
        # and the order of source values is kept (a monotone map)
        order = np.argsort(source[..., c].ravel())
        assert np.all(np.diff(out[..., c].ravel()[order]) >= -1e-12)
    # ignoring the dark pixels brightens the result, as the paper wants
    with_dark = match_histograms(source, target, dark_threshold=0.0)
    assert out.mean() > with_dark.mean() + 0.05


def test_too_dark_target_is_a_clear_error():
    with pytest.raises(NightbakeError, match="dark_threshold"):
        match_histograms(np.zeros((4, 4, 3)), np.zeros((4, 4, 3)), 0.1)


def test_real_orthophoto_to_real_night_photo():
    ortho = rgb3(read_image(shared("orthophoto/neon-osbs-029-10cm.tif")))
    night = rgb3(read_image(shared("night/DSC00983.JPG")))
    out = match_histograms(ortho, night, 0.02)
    keep = srgb_to_linear(night) @ LUMA >= 0.02
    for c in range(3):
        # 8-bit sources have ties: the CDF can only be matched up to the largest tie
        _, counts = np.unique(ortho[..., c], return_counts=True)
        tie = counts.max() / ortho[..., c].size
        assert ks_distance(out[..., c], night[..., c][keep]) <= tie + 1.0 / keep.sum() + 1e-6
    # sodium light: the matched floor turns orange (R > G > B on average)
    m = out.reshape(-1, 3).mean(axis=0)
    assert m[0] > m[1] > m[2]


def test_facade_atlases_are_checked_against_what_packing_holds_and_what_the_disk_holds(tmp_path, monkeypatch):
    """Packing holds the largest blocks' atlases (one a core), the disk holds every raster and map; neither
    depends on the other's size."""
    import shutil

    from nightbake.config import load_scene
    from nightbake.core import budget
    from nightbake.core.geometry import load_buildings
    from nightbake.stages.preprocess import check_atlases

    from conftest import write_scene

    boxes = [(20.0 * i, 0.0, 20.0 * i + 8, 8, 10.0) for i in range(6)]
    scene = load_scene(write_scene(tmp_path / "s", [dict(id="A", x=0.0, y=-5.0, z=8.0, flux_lm=1000.0)],
                                   boxes=boxes, extra="[photons]\nfacade_texel_m = 0.05\n"))
    b = load_buildings(scene.buildings.mesh, scene.origin)
    check_atlases(scene, b, tmp_path)  # ~0.3 M texels a block: fits
    monkeypatch.setattr(budget, "cores", lambda: 1)
    monkeypatch.setattr(budget, "memory_bytes", lambda: 64 * 400_000)  # one block's atlas, not six
    check_atlases(scene, b, tmp_path)
    monkeypatch.setattr(budget, "cores", lambda: 2)
    with pytest.raises(NightbakeError, match="largest blocks' atlases") as e:
        check_atlases(scene, b, tmp_path)
    assert e.value.line is not None and "facade_texel_m = 0.05" in str(e.value)
    monkeypatch.setattr(budget, "cores", lambda: 1)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**9, 10**9, 24 * 1_000_000))
    with pytest.raises(NightbakeError, match="facade atlas texels"):
        check_atlases(scene, b, tmp_path)


def test_a_city_prepared_tile_by_tile_is_the_city_prepared_whole(tmp_path):
    """Six courtyard rings with their towers, 100 m apart, in 50 m tiles (12 of them) and in one: the same
    blocks, the same atlases, a BVH over the tiles' trees under a top tree that finds every ray's hit."""
    from nightbake.config import load_scene
    from nightbake.core import bvh
    from nightbake.device.rays import DeviceScene
    from nightbake.oracles import rays as oracle
    from nightbake.stages.preprocess import Prepared, write_prepared

    from conftest import write_scene
    from test_bvh import random_rays
    from test_geometry import blocks_as_sets, spread_city

    lamps = [dict(id="A", x=0.0, y=-5.0, z=8.0, flux_lm=1000.0)]
    made, prepared = {}, {}
    for tile in (500.0, 50.0):
        scene = load_scene(write_scene(tmp_path / f"s{tile:g}", lamps, boxes=spread_city(),
                                       extra="[photons]\nfacade_texel_m = 0.5\n"))
        scene = type(scene)(**{**scene.__dict__, "buildings": type(scene.buildings)(
            **{**scene.buildings.__dict__, "tile_m": tile})})
        said = []
        made[tile] = write_prepared(scene, tmp_path / f"p{tile:g}.npz", tmp_path, lambda *a: said.append(a))
        tiles = 12 if tile == 50.0 else 1  # each tile said as it is done
        assert said == [(k, tiles) for k in range(1, tiles + 1)]
        prepared[tile] = Prepared.load(tmp_path / f"p{tile:g}.npz")
    assert not list(tmp_path.glob(".*partial*"))  # the scratch columns are gone
    whole, tiled = prepared[500.0], prepared[50.0]
    assert made[50.0]["blocks"] == made[500.0]["blocks"] == 12
    assert made[50.0]["triangles"] == made[500.0]["triangles"]
    assert made[50.0]["atlas_texels"] == made[500.0]["atlas_texels"]
    assert made[50.0]["bvh_nodes"] == tiled.bvh.n_nodes

    def loaded(p):
        b = p.buildings
        return type(b)(*(np.asarray(getattr(b, k)) for k in ("triangles", "normals", "material", "block", "side")),
                       b.block_names, b.footprints)
    b = loaded(tiled)
    assert blocks_as_sets(b) == blocks_as_sets(loaded(whole))
    for k in range(len(b.block_names)):  # each block is one range, as the index says
        first, count = tiled.index.first[k], tiled.index.count[k]
        assert np.all(b.block[first:first + count] == k) and count == (b.block == k).sum()
    a = tiled.atlases
    assert sorted(zip(a.width, a.height)) == sorted(zip(whole.atlases.width, whole.atlases.height))
    owner, chart = a.owner, a.chart
    lit = owner >= 0  # each texel's triangle lies in the texel's atlas, and its chart is the texel's
    atlas_of_texel = np.searchsorted(a.offset, np.arange(len(owner)), side="right") - 1
    assert lit.sum() == (whole.atlases.owner >= 0).sum()
    assert np.array_equal(np.asarray(a.tri_atlas)[owner[lit]], atlas_of_texel[lit])
    assert np.array_equal(np.asarray(a.tri_chart)[owner[lit]], chart[lit])
    assert np.all(a.block[np.asarray(a.tri_atlas)[owner[lit]]] == b.block[owner[lit]])
    tree = bvh.BVH(*(np.asarray(getattr(tiled.bvh, k)) for k in ("lo", "hi", "child", "count", "order")),
                   tiled.bvh.depth)
    assert sorted(tree.order.tolist()) == list(range(len(b)))
    o, d = random_rays(3000, extent=260.0)
    t_bf, i_bf = oracle.brute_force_hits(b.triangles.astype(np.float64), o, d)
    t, prim, _, _ = DeviceScene(tree, b.triangles).closest_hits(o, d)
    hit = np.isfinite(t_bf) & (prim >= 0)
    assert hit.sum() > 300
    np.testing.assert_allclose(t[hit], t_bf[hit], rtol=1e-4, atol=1e-4)
    assert (prim[np.isfinite(t_bf)] >= 0).mean() > 0.99


@pytest.mark.parametrize("n", [0, 1, 9, 400])
def test_the_lamp_grid_written_a_cell_at_a_time_is_the_json_of_the_grid(n):
    """The grid's text, made a cell at a time, is what ``json.dump(indent=1)`` writes of the grid built
    lamp by lamp: cells in the order of their first lamp, ids (quotes, accents) escaped as JSON escapes."""
    import json
    import math

    from nightbake.core.lamps import Lamps
    from nightbake.stages.preprocess import lamp_grid

    rng = np.random.default_rng(n)
    position = np.c_[rng.uniform(-100, 300, (n, 2)), np.full(n, 8.0)]
    ids = [f'L{k}é"' if k % 3 else f"n/{k}" for k in range(n)]
    z = np.zeros(n)
    lamps = Lamps(tuple(ids), position, z + 1, np.zeros(n, np.int32), (), z, z)
    domain, cell = (-120.0, -110.5, 320.0, 330.0), 40.0
    cells: dict[str, list[str]] = {}
    for (x, y, _), lamp_id in zip(position, ids):
        cells.setdefault(f"{math.floor((x - domain[0]) / cell)},{math.floor((y - domain[1]) / cell)}", []).append(lamp_id)
    grid = {"cell_m": cell, "min_local": [domain[0], domain[1]], "domain_local": list(domain), "cols": 11, "rows": 12,
            "cells": cells}
    assert "".join(lamp_grid(lamps, cell, domain)) == json.dumps(grid, indent=1)
    assert n < 400 or len(cells) > 50  # many cells, each with several lamps
