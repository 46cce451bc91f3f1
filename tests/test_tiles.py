"""Tiled city-wide maps: the layout, reading per tile, and stages that give the same maps whatever the tiles."""

from __future__ import annotations

import numpy as np
import pytest

from nightbake import pipeline
from nightbake.config import load_scene
from nightbake.core.imageio import read_exr
from nightbake.core.raster import Grid
from nightbake.stages.bake import aerial_map
from nightbake.store.manifest import tile_file
from nightbake.store.tiles import TiledMap, Tiling

from conftest import write_camera, write_scene


def tiled(image: np.ndarray, tiling: Tiling) -> TiledMap:
    return TiledMap(tiling, lambda t: image[tiling.window(t)], image.shape[2] if image.ndim == 3 else 1, keep=2)


@pytest.mark.parametrize("side", [16, 48, 1024])
def test_a_tiled_map_reads_as_the_whole_map(side):
    rng = np.random.default_rng(3)
    grid = Grid(-7.0, 3.0, 0.5, 101, 77)  # neither side a multiple of the tiles
    image = rng.random((77, 101, 3)).astype(np.float32)
    tiling = Tiling(grid, side)
    assert sum(1 for _ in tiling) == len(tiling) == -(-77 // side) * -(-101 // side)
    m = tiled(image, tiling)
    np.testing.assert_array_equal(m.whole(), image)
    np.testing.assert_array_equal(m.read(slice(5, 60), slice(17, 99)), image[5:60, 17:99])
    x = rng.uniform(grid.x0 - 2, grid.x1 + 2, 5000)
    y = rng.uniform(grid.y0 - 2, grid.y1 + 2, 5000)
    np.testing.assert_array_equal(m.sample(x, y), grid.sample(image, x, y))  # bit for bit
    i, j = rng.integers(0, 77, (40, 30)), rng.integers(0, 101, (40, 30))
    np.testing.assert_array_equal(m.texels(i, j), image[i, j])


def test_tile_membership_is_every_point_within_reach_of_a_tile():
    rng = np.random.default_rng(5)
    tiling = Tiling(Grid(0.0, 0.0, 0.5, 300, 200), 64)
    points = rng.uniform(-40, 190, (300, 2))
    reach = 12.5
    got = tiling.members(points, reach)
    b = tiling.bounds()
    for t in tiling:
        x0, y0, x1, y1 = b[t]
        dx = np.maximum(np.maximum(x0 - points[:, 0], points[:, 0] - x1), 0)
        dy = np.maximum(np.maximum(y0 - points[:, 1], points[:, 1] - y1), 0)
        want = np.flatnonzero(dx * dx + dy * dy <= reach * reach)
        np.testing.assert_array_equal(got.get(t, np.zeros(0, np.int64)), want, err_msg=str(t))


def test_the_tiles_a_texel_rectangle_overlaps():
    tiling = Tiling(Grid(0.0, 0.0, 1.0, 100, 70), 32)
    for col, row, w, h in [(0, 0, 1, 1), (31, 31, 2, 2), (-10, -10, 5, 5), (90, 60, 40, 40), (-5, 20, 200, 3)]:
        want = sorted({(r // 32, c // 32) for r in range(max(row, 0), min(row + h, 70))
                       for c in range(max(col, 0), min(col + w, 100))})
        assert sorted(tiling.overlapping(col, row, w, h)) == want


def _scene(folder, tile: int):
    lamps = [dict(id=f"L{k}", x=-30.0 + 17.0 * k, y=(-1) ** k * 6.0, z=8.0, flux_lm=5000.0 + 300 * k,
                  profile="cosine:2") for k in range(5)]
    extra = f"[aerial]\nr_max_m = 20.0\n\n[photons]\nper_lamp = 5000\n\n[tiles]\ntexels = {tile}\n"
    scene = write_scene(folder, lamps, boxes=[(-6.0, 10.0, 6.0, 22.0, 12.0), (14.0, -20.0, 24.0, -10.0, 9.0)],
                        extra=extra)
    write_camera(folder / "street.json", position=[0, -14, 1.7], look_at=[0, 0, 2], width=40, height=24)
    return scene


def _run(tmp_path, tag: str, tile: int) -> pipeline.Workspace:
    ws = pipeline.Workspace(load_scene(_scene(tmp_path / f"scene-{tag}", tile)), tmp_path / f"out-{tag}")
    pipeline.run_preprocess(ws)
    pipeline.run_bake(ws)
    pipeline.run_trace(ws, ["L1", "L2"])
    pipeline.run_improve(ws)
    return ws


def test_maps_and_views_do_not_depend_on_the_tile_size(tmp_path):
    """16-texel tiles (dozens per map) give the very bits one tile per map gives, and L is the whole bake."""
    small, one = _run(tmp_path, "small", 16), _run(tmp_path, "one", 4096)
    L = small.tiled("L")
    assert len(L.tiling) > 50 and len(one.tiled("L").tiling) == 1
    np.testing.assert_array_equal(L.whole(), aerial_map(small.lamps, small.aerial_grid(), 20.0))
    for name in ("L", "L_remaining", "I_floor"):
        np.testing.assert_array_equal(small.load(name), one.load(name), err_msg=name)
    n = small.prepared.atlases.n_atlases
    assert len(small.facade_pages()) > 2 and len(one.facade_pages()) == 2
    for name in ("L_facade", "L_facade_remaining", "I_facade"):  # baked and summed in pages of 16² texels
        assert len(small.manifest.outputs[name].info["pages"]) == len(small.facade_pages()) - 1
        for a in range(n):
            lux = [ws.facades(name).atlas(a) for ws in (small, one)]  # None: on a page with no file, all zeros
            if any(x is None for x in lux):
                assert not any(x is not None and x.any() for x in lux), (name, a)
            else:
                np.testing.assert_array_equal(*lux, err_msg=f"{name} atlas {a}")
    assert any(small.facades("I_facade").atlas(a) is not None for a in range(n))
    pages = sorted(p.name for p in (small.out / "cache").glob("facade_*.exr"))
    assert pages == sorted(p.name for p in (one.out / "cache").glob("facade_*.exr")) and pages
    for name in pages:
        np.testing.assert_array_equal(read_exr(small.out / "cache" / name), read_exr(one.out / "cache" / name))
    lit = small.load("I_floor") > 0  # the coverage is kept on the tiles a share reaches
    np.testing.assert_array_equal(small.load("I_coverage")[lit], one.load("I_coverage")[lit])
    assert small.load("I_floor").any() and not np.array_equal(small.load("L"), small.load("L_remaining"))
    views = [pipeline.run_compose(ws, ws.scene.root / "street.json") for ws in (small, one)]
    np.testing.assert_array_equal(*(ws.load(f"view:{v.stem}:exr") for ws, v in zip((small, one), views)))
    # a tile no lamp reaches has no file
    files = {p.name for p in (small.out / "aerial_L").glob("*.exr")}
    assert 0 < len(files) < len(L.tiling)


def test_a_view_and_a_measurement_read_only_the_tiles_they_touch(tmp_path, monkeypatch):
    ws = _run(tmp_path, "view", 16)
    opened = []
    real = pipeline.Workspace.tiled

    def spy(self, name, keep=8):
        m = real(self, name, keep)
        opened.append((name, m))
        return m
    monkeypatch.setattr(pipeline.Workspace, "tiled", spy)
    # 12 m above the floor looking down: a floor patch of about 14 m, of a map of 8 m tiles
    down = write_camera(ws.scene.root / "down.json", position=[-4, -4, 12], look_at=[-4, -4, 0], up=[0, 1, 0],
                        width=32, height=32)
    pipeline.run_compose(ws, down, trace=False)
    total = len(ws.tiled("L_remaining").tiling)
    read = {name: sum(m.tiles_read for n, m in opened if n == name) for name, _ in opened}
    assert total > 50 and 0 < read["L_remaining"] <= 9 and read.get("I_floor", 0) <= 9, (read, total)
    opened.clear()
    x0, y0 = ws.scene.origin
    pipeline.run_measure(ws, (x0 + 1.0, y0 + 1.0, x0 + 5.0, y0 + 5.0), 0.5, "total")  # 4 m: 2 × 2 tiles at most
    read = {name: sum(m.tiles_read for n, m in opened if n == name) for name, _ in opened}
    assert 0 < read["L_remaining"] <= 4 and read.get("I_floor", 0) <= 4, read


def test_a_changed_tile_size_lays_the_maps_out_again(tmp_path):
    ws = _run(tmp_path, "relay", 16)
    before = {n: ws.load(n) for n in ("L", "L_remaining", "I_floor")}
    text = (ws.scene.path).read_text().replace("texels = 16", "texels = 32")
    ws.scene.path.write_text(text)
    again = pipeline.Workspace(load_scene(ws.scene.path), ws.out)
    pipeline.run_all(again)
    assert again.tiled("L").tiling.side == 32 and again.tiled("I_floor").tiling.side == 32
    assert again.manifest.outputs_intact(["L", "L_remaining", "I_floor", "I_coverage"])
    for name, folder in (("L", "aerial_L"), ("I_floor", "improved_floor")):  # no tile of the old layout is left
        kept = {tile_file(t) for t, (_, sha) in again.manifest.outputs[name].info["tiles"].items() if sha}
        assert {p.name for p in (ws.out / folder).iterdir()} == kept, name
    for n, a in before.items():
        np.testing.assert_array_equal(again.load(n), a, err_msg=n)


def test_the_geotiff_written_tile_by_tile_is_the_one_written_whole(tmp_path):
    rasterio = pytest.importorskip("rasterio")
    bands = []
    for tag, side in (("small", 16), ("one", 4096)):
        ws = _run(tmp_path, tag, side)
        with pytest.warns(UserWarning, match="no \\[scene\\] crs"):
            path = pipeline.run_export(ws, "geotiff")
        with rasterio.open(path) as src:
            assert src.descriptions == ("E_total", "L", "I") and src.driver == "GTiff"
            bands.append(src.read())
    assert bands[0].shape[0] == 3 and bands[0][2].any()
    np.testing.assert_array_equal(bands[0], bands[1])
    np.testing.assert_array_equal(bands[0][1][::-1], ws.load("L"))  # north row first


def test_a_map_stored_whole_by_an_earlier_version_is_replaced_by_its_tiles(tmp_path):
    ws = _run(tmp_path, "old", 16)
    m = ws.manifest
    for name, rel in (("L", "aerial_L.exr"), ("I_floor", "improved_floor.exr")):  # as the last version wrote them
        ws.save_exr(name, rel, ws.load(name), "lux", ws.aerial_grid() if name == "L" else ws.light.grid)
    m.save()
    np.testing.assert_array_equal(ws.tiled("L").whole(), ws.load("L"))  # read as one tile meanwhile
    again = pipeline.Workspace(load_scene(ws.scene.path), ws.out)
    again.light.ensure_traced(["L3"])
    pipeline.run_all(again)
    assert not (ws.out / "aerial_L.exr").exists() and not (ws.out / "improved_floor.exr").exists()
    assert again.manifest.outputs["L"].info["kind"] == "tiles" and again.manifest.outputs_intact(list(m.outputs))
