"""Push-pull: conservation between C and I, no double counting, exact L for untraced lamps,
eviction while composing, and a golden image."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from nightbake import pipeline
from nightbake.stages.bake import aerial_map
from nightbake.stages.compose import tone_map
from nightbake.stages.improve import _box
from nightbake.config import load_camera, load_scene
from nightbake.core.imageio import read_exr, write_exr, write_png
from nightbake.light.lighting import view_lighting

from conftest import write_camera, write_scene

GOLDEN = Path(__file__).parent / "golden"
LAMPS = [dict(id="A", x=0.0, y=0.0, z=8.0, flux_lm=10000.0, profile="cosine:2"),
         dict(id="B", x=18.0, y=4.0, z=6.0, flux_lm=6000.0, profile="isotropic"),
         dict(id="C", x=-15.0, y=-6.0, z=10.0, flux_lm=14000.0, profile="cosine:4")]
BOX = [(4.0, 6.0, 12.0, 14.0, 15.0)]


def workspace(tmp_path, lamps=LAMPS, capacity=8, photons=40000):
    scene = write_scene(tmp_path / "s", lamps, boxes=BOX, names=["blk/0"],
                        extra=f"[cache]\ncapacity_lamps = {capacity}\n[photons]\nper_lamp = {photons}\n")
    ws = pipeline.Workspace(load_scene(scene), tmp_path / "out")
    pipeline.run_preprocess(ws)
    pipeline.run_bake(ws)
    return ws


def total_flux(ws):
    """E_total over the whole improved-map grid (it holds all light), at the floor texel."""
    g = ws.floor_grid(ws.scene.improve.texel_m)
    m = pipeline.run_measure(ws, (g.x0, g.y0, g.x1, g.y1), ws.scene.photons.floor_texel_m, "total")
    return m.summary()["flux_lm"], m


@pytest.mark.parametrize("factor", [1, 2, 4])
def test_box_is_the_mean_of_the_texels_each_coarse_texel_covers(factor):
    image = np.random.default_rng(factor).random((8 * factor, 12 * factor)).astype(np.float32) ** 4 * 1e4
    want = image.astype(np.float64).reshape(8, factor, 12, factor).mean(axis=(1, 3))
    got = _box(image, factor)
    assert got.dtype == np.float32 and got.shape == (8, 12)
    assert np.allclose(got, want, rtol=4 * factor**2 * np.finfo(np.float32).eps, atol=0)


def test_flux_is_kept_when_a_lamp_moves_between_cache_and_I(tmp_path):
    ws = workspace(tmp_path)
    ws.light.ensure_traced(["A", "B", "C"])
    f_cached, _ = total_flux(ws)
    ws.light.evict(["A"])
    ws.light.update()  # records the move: A now lives in I only
    assert ws.manifest.lamps["A"].state == "improved"
    f_improved, _ = total_flux(ws)
    ws.light.ensure_traced(["A"])  # back into the cache (traced again: the same map, bit for bit)
    f_back, _ = total_flux(ws)
    phi = sum(lp["flux_lm"] for lp in LAMPS)
    assert abs(f_improved - f_cached) / phi < 1e-4
    assert abs(f_back - f_cached) / phi < 1e-9


def test_no_lamp_counted_twice_or_lost(tmp_path):
    ws = workspace(tmp_path)
    ws.light.ensure_traced(["A", "B", "C"])
    _, cached = total_flux(ws)
    ws.light.evict(["A", "B", "C"])
    ws.light.update()
    assert {v.state for v in ws.manifest.lamps.values()} == {"improved"}
    _, improved = total_flux(ws)
    f = round(ws.scene.improve.texel_m / ws.scene.photons.floor_texel_m)

    def at_I(m):  # box-average the floor (NaN inside buildings → 0 energy) down to I's texels
        a = np.nan_to_num(m.lux.astype(np.float64))
        h, w = (a.shape[0] // f) * f, (a.shape[1] // f) * f
        return a[:h, :w].reshape(h // f, f, w // f, f).mean(axis=(1, 3))

    a, b = at_I(cached), at_I(improved)
    assert np.abs(a - b).sum() / np.abs(a).sum() < 1e-3
    assert (improved.lux[np.isfinite(improved.lux)] >= 0).all()


def test_an_untraced_lamp_contributes_exactly_its_aerial_pattern(tmp_path):
    ws = workspace(tmp_path)
    ws.light.ensure_traced(["A"])
    rem = ws.load("L_remaining")
    grid = ws.aerial_grid()
    others = ws.lamps.subset([ws.lamps.index_of("B"), ws.lamps.index_of("C")])
    assert np.array_equal(rem, aerial_map(others, grid, 30.0))  # A left L, exactly
    # far from A's floor map, E_total is L of B and C, to the last bit
    xs, ys = grid.centres()
    light = view_lighting(ws.light, close=True)
    _, g = ws.light.floor_map("A")
    cols = np.flatnonzero((xs < g.x0 - 1) | (xs > g.x1 + 1))
    X, Y = np.meshgrid(xs[cols], ys)
    np.testing.assert_array_equal(light.floor(X.ravel(), Y.ravel()).reshape(X.shape),
                                  rem[:, cols].astype(np.float64))


def test_eviction_while_composing_a_view_that_needs_ten_lamps(tmp_path):
    lamps = [dict(id=f"L{i}", x=float(-40 + 9 * i), y=float(3 * (i % 2)), z=8.0, flux_lm=9000.0,
                  profile="cosine:2") for i in range(10)]
    ws = workspace(tmp_path, lamps, capacity=1, photons=20000)
    cam = write_camera(tmp_path / "street.json", position=[-45.0, -8.0, 1.7], look_at=[40.0, 0.0, 2.0],
                       width=96, height=54, fov_deg=70)
    needed = pipeline.close_lamps(ws, load_camera(cam, ws.scene.origin))
    assert len(needed) == 10
    pipeline.run_compose(ws, cam)
    m = json.loads((tmp_path / "out" / "manifest.json").read_text())
    src = m["views"]["street"]["sources"]
    assert src["aerial"] == [] and len(src["improved"]) == 9 and len(src["cached"]) == 1
    assert [m["cache"]["entries"][k]["lamp"] for k in m["cache"]["lru"]] == src["cached"]
    assert m["cache"]["evictions"] >= 9
    first = read_exr(tmp_path / "out" / "views" / "street.exr")
    # again, from a fresh workspace on the same folder: same picture, bit for bit
    ws2 = pipeline.Workspace(load_scene(tmp_path / "s"), tmp_path / "out2")
    pipeline.run_preprocess(ws2)
    pipeline.run_bake(ws2)
    pipeline.run_compose(ws2, cam)
    assert np.array_equal(first, read_exr(tmp_path / "out2" / "views" / "street.exr"))
    assert np.isfinite(first).all() and first.min() >= 0


def test_measure_total_is_what_compose_shows(tmp_path):
    ws = workspace(tmp_path)
    cam = write_camera(tmp_path / "down.json", position=[-2.0, -2.0, 6.0], look_at=[-2.0, -2.0, 0.0], up=[0, 1, 0],
                       fov_deg=40, width=41, height=41)
    pipeline.run_compose(ws, cam)  # a close camera: traces what it sees
    img = read_exr(tmp_path / "out" / "views" / "down.exr")
    m = pipeline.run_measure(ws, (-2.01, -2.01, -1.99, -1.99), 0.02, "total")
    e = float(np.nanmean(m.lux))
    rho = ws.scene.floor.albedo
    assert img[20, 20, 0] == pytest.approx(rho * e / np.pi, rel=2e-3)


def test_golden_tiny_street(tmp_path):
    """A small seeded view, compared by relative RMS error; actual, reference and difference are
    written on failure. NIGHTBAKE_UPDATE_GOLDEN=1 rewrites the reference."""
    folder = tmp_path / "g"
    scene = write_scene(folder, LAMPS[:2], boxes=BOX, names=["blk/0"],
                        extra="[photons]\nper_lamp = 30000\n[floor]\nalbedo = 0.25\n")
    cam = write_camera(folder / "cam.json", position=[-10.0, -12.0, 2.0], look_at=[8.0, 8.0, 3.0], width=64,
                       height=48, fov_deg=60, exposure=0.5)
    ws = pipeline.Workspace(load_scene(scene), tmp_path / "out")
    pipeline.run_preprocess(ws)
    pipeline.run_bake(ws)
    pipeline.run_compose(ws, cam)
    actual = read_exr(tmp_path / "out" / "views" / "cam.exr")
    ref_path = GOLDEN / "tiny_street.exr"
    if os.environ.get("NIGHTBAKE_UPDATE_GOLDEN") == "1":
        GOLDEN.mkdir(exist_ok=True)
        write_exr(ref_path, actual)
    reference = read_exr(ref_path)
    rel_rmse = float(np.sqrt(np.mean((actual - reference) ** 2)) / np.sqrt(np.mean(reference**2)))
    if rel_rmse >= 1e-3:
        out = tmp_path / "golden-failure"
        for name, img in (("actual", actual), ("reference", reference), ("difference", np.abs(actual - reference))):
            write_png(out / f"{name}.png", tone_map(img, 0.5 if name != "difference" else 50.0))
        pytest.fail(f"relative RMS error {rel_rmse:.2e} ≥ 1e-3; images in {out}")
