"""The gather estimator of direct light: closed forms on the floor and on walls, exact shadows (raster
against BVH rays), photons only for glass and bounces, energy books, determinism."""

import math

import numpy as np
import pytest
import trimesh

from nightbake import pipeline
from nightbake.stages.bake import aerial_map, lamp_illuminance
from nightbake.config import load_scene
from nightbake.stages.trace import gather_pattern
from nightbake.tolerances import ABOVE_FLOOR

from conftest import shared, write_scene

LAMP = dict(id="L", x=0.3, y=-0.2, z=8.0, flux_lm=10000.0, azimuth_deg=30.0)
SMALL_REACH = "[aerial]\nr_max_m = 12.0\n"  # small slots: the fine quadratures of the references stay quick


def workspace(tmp_path, lamps, boxes=None, names=None, extra="", **photons):
    scene = write_scene(tmp_path / "scene", lamps, boxes=boxes, names=names, extra=extra)
    ws = pipeline.Workspace(load_scene(scene, {"photons": photons} if photons else None), tmp_path / "out")
    pipeline.run_preprocess(ws)
    return ws


def texel_average(ws, grid, m=24, rows=None, cols=None):
    """(h, w) float64 texel averages of lamp 0's unoccluded floor illuminance by an m × m midpoint rule,
    over the given rows and columns of the grid (default all)."""
    rows = np.arange(grid.height) if rows is None else np.atleast_1d(rows)
    cols = np.arange(grid.width) if cols is None else np.atleast_1d(cols)
    sub = (np.arange(m) + 0.5) / m
    xs = grid.x0 + (cols[:, None] + sub[None, :]).ravel() * grid.texel
    ys = grid.y0 + (rows[:, None] + sub[None, :]).ravel() * grid.texel
    X, Y = np.meshgrid(xs, ys)
    e = lamp_illuminance(ws.lamps, 0, X, Y, ws.scene.aerial.r_max_m)
    return e.reshape(len(rows), m, len(cols), m).mean(axis=(1, 3))


def away_from_reach_edge(ws, grid, lamp):
    """Texels that the reach circle does not cut (their average is smooth)."""
    xs, ys = grid.centres()
    d = np.hypot(xs[None, :] - lamp["x"], ys[:, None] - lamp["y"])
    return np.abs(d - ws.scene.aerial.r_max_m) > grid.texel


def test_pattern_is_a_rotated_grid():
    for n in (1, 4, 9, 16):
        p = gather_pattern(n)
        assert p.shape == (n, 2) and (p > 0).all() and (p < 1).all()
        # one point in each of the k × k cells, and no two points in one row or column of the n × n grid
        k = math.isqrt(n)
        cells = {(int(x * k), int(y * k)) for x, y in p}
        assert len(cells) == n
        assert len(set(np.floor(p[:, 0] * n).astype(int))) == n and len(set(np.floor(p[:, 1] * n).astype(int))) == n
    assert np.array_equal(gather_pattern(1), [[0.5, 0.5]])
    with pytest.raises(ValueError):
        gather_pattern(5)


@pytest.mark.parametrize("profile", ["isotropic", "cosine:3", "ies"])
def test_empty_floor_equals_the_closed_form(tmp_path, profile, sample_profile):
    """The texel averages of E = I cos θ / d², by fine quadrature: within 1e-4 (relative)."""
    lamp = dict(LAMP, profile=profile)
    for n in (4, 64):
        if profile == "ies":  # a real luminaire file: bilinear between measured angles, kinked at each
            (tmp_path / str(n) / "scene").mkdir(parents=True)
            (tmp_path / str(n) / "scene" / "real.ies").write_bytes(shared("ies/aec-italo1-s05.ies").read_bytes())
            lamp["profile"] = "real.ies"
        ws = workspace(tmp_path / str(n), [lamp], extra=SMALL_REACH, gather_samples=n)
        (res,) = list(ws.light.tracer.trace(ws.lamps))
        assert res.stats["photons"] == 0  # an empty floor needs no photons at all
        g = res.floor_grid
        ref = texel_average(ws, g, 24)
        ok = away_from_reach_edge(ws, g, lamp) & (ref > 0.01 * ref.max())
        rel = np.abs(res.floor[ok] - ref[ok]) / ref[ok]
        print(f"{profile} N={n}: max {rel.max():.2e}, rms {np.sqrt(np.mean(rel**2)):.2e}")
        if profile != "ies" or n == 64:
            assert rel.max() < 1e-4
        else:  # four points per texel: the kinks of the measured table cost a little, on average not
            assert np.sqrt(np.mean(rel**2)) < 1e-4


def test_gathered_map_is_the_aerial_pattern(tmp_path, sample_profile):
    """The consistency L, C and I rest on: over an empty floor a lamp's map is its aerial pattern —
    at the texel centres with one point per texel (the very texels L holds), at the pattern's points
    with more."""
    for sub in ("one", "four"):
        (tmp_path / sub / "scene").mkdir(parents=True)
        (tmp_path / sub / "scene" / "street.ies").write_text(open(sample_profile.meta["path"]).read())
    lamp = dict(LAMP, profile="street.ies")
    ws = workspace(tmp_path / "one", [lamp], gather_samples=1)
    (res,) = list(ws.light.tracer.trace(ws.lamps))
    L = aerial_map(ws.lamps, res.floor_grid, ws.scene.aerial.r_max_m)
    np.testing.assert_allclose(res.floor, L, rtol=2e-6, atol=2e-6 * L.max())
    ws4 = workspace(tmp_path / "four", [lamp], gather_samples=4)
    (res4,) = list(ws4.light.tracer.trace(ws4.lamps))
    g, p = res4.floor_grid, gather_pattern(4).astype(np.float64)
    cols, rows = np.meshgrid(np.arange(g.width), np.arange(g.height))
    e = sum(lamp_illuminance(ws4.lamps, 0, g.x0 + (cols + px) * g.texel, g.y0 + (rows + py) * g.texel, 30.0)
            for px, py in p) / len(p)
    np.testing.assert_allclose(res4.floor, e, rtol=2e-6, atol=2e-6 * e.max())


def test_box_shadow_is_exact(tmp_path):
    """A box beside a lamp: the dark floor ends within a texel of the projection of the box's top edges,
    and the lit floor is the closed form."""
    lamp = dict(id="L", x=0.0, y=0.0, z=12.0, flux_lm=10000.0, profile="cosine:1")
    ws = workspace(tmp_path, [lamp], boxes=[(4.0, -6.0, 12.0, 6.0, 5.0)], names=["b/0"], gather_samples=16)
    (res,) = list(ws.light.tracer.trace(ws.lamps))
    g = res.floor_grid
    xs, ys = g.centres()
    t = g.texel
    far_x, far_y = 12.0 * 12.0 / 7.0, 6.0 * 12.0 / 7.0  # the top edges x = 12 and |y| = 6 at z = 5, projected
    row0 = int(np.argmin(np.abs(ys)))
    behind = (xs > 12.0 + t) & (xs < far_x - t)
    beyond = (xs > far_x + t) & (xs < 28.0)
    assert not res.floor[row0, behind].any()
    ref = texel_average(ws, g, 32, rows=row0)[0]
    np.testing.assert_allclose(res.floor[row0, beyond], ref[beyond], rtol=1e-4)
    col = int(np.argmin(np.abs(xs - 16.0)))
    inside = np.abs(ys) < far_y - t
    outside = (np.abs(ys) > far_y + t) & (np.abs(ys) < 18.0)
    assert not res.floor[inside, col].any()
    ref = texel_average(ws, g, 32, cols=col)[:, 0]
    np.testing.assert_allclose(res.floor[outside, col], ref[outside], rtol=1e-4)
    # and the shadow rays through the BVH draw the very same map as the shadow polygons
    s = ws.light.tracer.s
    slot = np.rint(s.slot_origin(ws.lamps.position[:, :2]) / s.floor_texel_m).astype(np.int64)
    tr = ws.light.tracer
    rays = tr._gather_floor(ws.lamps, slot, tr.neighbourhood(ws.lamps), raster=False).result()[0]
    assert np.array_equal(rays, res.floor)


def texel_points(ws, idx):
    """3-D centres and normals of facade texels (flat atlas indices)."""
    o, _, p = ws.prepared.atlases.texel_points(idx, ws.prepared.buildings.triangles)
    return p, ws.prepared.buildings.normals[o].astype(np.float64)


def test_wall_facing_a_lamp_gets_the_closed_form(tmp_path):
    lamp = dict(id="L", x=0.0, y=0.0, z=8.0, flux_lm=10000.0, profile="isotropic")
    ws = workspace(tmp_path, [lamp], boxes=[(10.0, -20.0, 14.0, 20.0, 20.0)], names=["w/0"], gather_samples=1)
    (res,) = list(ws.light.tracer.trace(ws.lamps))
    p, n = texel_points(ws, res.facade_index)
    w = np.array([0.0, 0.0, 8.0]) - p
    d = np.linalg.norm(w, axis=1)
    closed = 10000.0 / (4 * math.pi) * np.einsum("ki,ki->k", w, n) / d**3
    west = n[:, 0] < -0.99
    # the whole wall facing the lamp is lit (its chart: 161 × 81 texel centres from edge to edge), nothing else
    assert west.sum() >= 40 * 20 / 0.25**2
    assert (~west).sum() == 0 or res.facade_value[~west].max() < 1e-6
    np.testing.assert_allclose(res.facade_value[west], closed[west], rtol=1e-5)
    area = ws.prepared.atlases.tri_texel_area[ws.prepared.atlases.owner[res.facade_index]]
    assert res.stats["gathered_facades"] == pytest.approx(float((closed[west] * area[west]).sum()), rel=1e-5)


def glass_scene(tmp_path, **photons):
    folder = tmp_path / "glass"
    folder.mkdir(parents=True)
    v = np.array([[10, -20, 0], [10, 20, 0], [10, 20, 25], [10, -20, 25.0]])
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.Trimesh(v, [[0, 2, 1], [0, 3, 2]], process=False), node_name="b/glass",
                       geom_name="b/glass")
    wall = trimesh.creation.box(extents=(2, 6, 12))
    wall.apply_translation((-6, 4, 6))
    scene.add_geometry(wall, node_name="c/wall", geom_name="c/wall")
    scene.export(str(folder / "glass.glb"))
    (folder / "lamps.csv").write_text("id,x,y,z,flux_lm,profile\nL,0,0,8,10000,cosine:1\n")
    (folder / "scene.toml").write_text('[scene]\nname = "g"\n[lamps]\nfile = "lamps.csv"\n'
                                       '[buildings]\nmesh = "glass.glb"\n')
    ws = pipeline.Workspace(load_scene(folder, {"photons": photons}), tmp_path / "out")
    pipeline.run_preprocess(ws)
    return ws


def test_glass_is_traced_and_nothing_counted_twice(tmp_path):
    """Gathered direct light plus photon-traced glass reflections: the books balance, the photons'
    first hits (direct light) are left to the gather, and the sum matches the photon estimator."""
    ws = glass_scene(tmp_path / "g", per_lamp=400_000)
    (res,) = list(ws.light.tracer.trace(ws.lamps))
    st = res.stats
    assert st["photons"] == 400_000  # the scene has glass: photons are traced for it
    books = st["stored"] + st["direct"] + st["absorbed"] + st["escaped"] + st["outside"]
    assert books == pytest.approx(st["emitted"], rel=1e-9)
    assert st["stored"] > 0 and st["direct"] > 0.5 * st["emitted"]
    # the photons' estimate of direct light agrees with the gathered one (their noise: ~0.3 %)
    assert st["gathered_floor"] + st["gathered_facades"] == pytest.approx(st["direct"], rel=0.01)
    # the maps hold gathered direct + reflected light: against the paper's estimator, the same light
    ph = glass_scene(tmp_path / "p", per_lamp=400_000, direct="photons")
    (ref,) = list(ph.light.tracer.trace(ph.lamps))
    assert st["floor"] + st["facades"] == pytest.approx(ref.stats["floor"] + ref.stats["facades"], rel=0.01)
    assert st["floor"] - st["gathered_floor"] == pytest.approx(st["stored"] - (st["facades"] - st["gathered_facades"]),
                                                                rel=1e-6)


def test_bounces_add_only_indirect_light(tmp_path):
    lamps = [dict(id="L", x=0.0, y=0.0, z=8.0, flux_lm=10000.0, profile="cosine:1")]
    boxes = [(5.0, -5.0, 15.0, 5.0, 12.0)]
    g = workspace(tmp_path / "g", lamps, boxes=boxes, names=["b/0"], per_lamp=300_000, diffuse_bounces=1)
    p = workspace(tmp_path / "p", lamps, boxes=boxes, names=["b/0"], per_lamp=300_000, diffuse_bounces=1,
                  direct="photons")
    (rg,), (rp,) = list(g.light.tracer.trace(g.lamps)), list(p.light.tracer.trace(p.lamps))
    assert rg.stats["photons"] == 300_000 and rg.stats["bounced"] > 0
    for key in ("floor", "facades"):
        assert rg.stats[key] > rg.stats[f"gathered_{key}"]  # the bounce light comes on top
    assert rg.stats["floor"] == pytest.approx(rp.stats["floor"], rel=0.01)
    # facades: the same light on the texels inside the charts (a chart's edge texels stick out half a texel
    # beyond the surface; the gather gives them the surface's illuminance, a splat its energy over a texel)
    a = g.prepared.atlases
    inner = interior_texels(a)
    flux = [float((r.facade_value[inner[r.facade_index]] * a.tri_texel_area[a.owner[r.facade_index[
        inner[r.facade_index]]]]).sum()) for r in (rg, rp)]
    assert flux[0] == pytest.approx(flux[1], rel=0.01)


def interior_texels(a):
    """(T,) bool: texels whose eight neighbours belong to their chart."""
    out = np.zeros(a.n_texels, bool)
    for k in range(a.n_atlases):
        c = a.image(a.chart, k)
        ok = c >= 0
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                ok &= np.roll(np.roll(c, dy, 0), dx, 1) == c
        ok[[0, -1], :] = ok[:, [0, -1]] = False
        out[a.offset[k]:a.offset[k + 1]] = ok.ravel()
    return out


def test_maps_are_bit_identical_however_the_lamps_are_grouped(tmp_path, monkeypatch):
    from nightbake.stages import trace

    lamps = [dict(id=f"L{i}", x=float(i * 7 - 10), y=float(i % 3), z=8.0, flux_lm=9000.0, profile="cosine:2")
             for i in range(5)]
    ws = glass_scene(tmp_path, per_lamp=20_000)
    (ws.scene.lamps.file).write_text("id,x,y,z,flux_lm,profile\n" + "".join(
        f"{lp['id']},{lp['x']},{lp['y']},{lp['z']},{lp['flux_lm']},{lp['profile']}\n" for lp in lamps))
    ws.__dict__.pop("lamps", None)

    def run(order):
        return {r.lamp_id: (r.floor, r.facade_index, r.facade_value) for r in ws.light.tracer.trace(ws.lamps.subset(order))}

    base = run([0, 1, 2, 3, 4])
    monkeypatch.setattr(trace, "GROUP_LAMPS", 2)
    monkeypatch.setattr(trace, "BATCH_PHOTONS", 30_000)
    for other in (run([4, 2, 0, 1, 3]), run([3])):
        for k, (fl, fi, fv) in other.items():
            assert np.array_equal(fl, base[k][0]) and np.array_equal(fi, base[k][1])
            assert np.array_equal(fv, base[k][2])


def test_no_photons_without_glass_or_bounces(tmp_path):
    ws = workspace(tmp_path, [dict(LAMP, profile="cosine:2")], boxes=[(4.0, -6.0, 12.0, 6.0, 5.0)], names=["b/0"])
    assert not ws.light.tracer.traces_photons
    bounce = workspace(tmp_path / "b", [dict(LAMP, profile="cosine:2")], diffuse_bounces=1)
    assert bounce.light.tracer.traces_photons


def test_floor_masks_are_the_vertical_ray_rule(tmp_path):
    """Under a building: the first surface straight above is a roof seen from below — under a roof,
    inside overlapping boxes; not under an overhang (a bridge between two buildings) nor in a courtyard."""
    import trimesh

    parts = [trimesh.creation.box(extents=(8, 6, 10)), trimesh.creation.box(extents=(6, 8, 14)),
             trimesh.creation.box(extents=(4, 12, 3)),
             trimesh.creation.annulus(r_min=3.0, r_max=7.0, height=9.0, sections=24)]
    for m, at in zip(parts, [(4, 3, 5), (6, 4, 7), (20, 4, 7.5), (-14, 0, 4.5)]):  # the third floats: 6–9 m
        m.apply_translation(at)
    folder = tmp_path / "scene"
    folder.mkdir()
    trimesh.util.concatenate(parts).export(str(folder / "b.ply"))
    (folder / "lamps.csv").write_text("id,x,y,z,flux_lm\nL,0,-12,8,1000\n")
    (folder / "scene.toml").write_text('[scene]\nname = "m"\n[lamps]\nfile = "lamps.csv"\n[buildings]\nmesh = "b.ply"\n')
    ws = pipeline.Workspace(load_scene(folder), tmp_path / "out")
    pipeline.run_preprocess(ws)
    side = 200
    mask, _ = ws.light.tracer.masks.slot(-100, -60, side, normaliser=False)
    t = ws.light.settings.floor_texel_m
    ix, iy = np.meshgrid(np.arange(side) - 100, np.arange(side) - 60)
    o = np.stack([(ix.ravel() + 0.5) * t, (iy.ravel() + 0.5) * t, np.full(ix.size, ABOVE_FLOOR)], axis=1)
    _, prim, _, _ = ws.device.closest_hits(o, np.tile([0.0, 0.0, 1.0], (len(o), 1)), np.float32(50.0))
    rays = ((prim >= 0) & (ws.prepared.buildings.normals[np.maximum(prim, 0), 2] > 0)).reshape(side, side)
    assert rays.sum() > 1000 and np.mean(mask.astype(bool) != rays) < 1e-3
    under_bridge = (np.abs((ix + 0.5) * t - 20) < 1.5) & (np.abs((iy + 0.5) * t - 4) < 5)
    courtyard = np.hypot((ix + 0.5) * t + 14, (iy + 0.5) * t) < 2.5
    assert not mask[under_bridge].any() and not mask[courtyard].any()


def test_stored_mask_tiles_are_made_once_and_read_back_as_made(tmp_path, monkeypatch):
    from nightbake.device.floor import FloorMasks

    ws = workspace(tmp_path, [LAMP], boxes=[(4.0, -6.0, 12.0, 6.0, 5.0), (-9.0, 2.0, -3.0, 9.0, 7.0)],
                   names=["b/0", "b/1"])
    masks, p = ws.floor_masks, ws.scene.photons
    made, _ = masks.slot(-128, -128, 256, normaliser=False)
    stored = sorted(masks.store.glob("*.npz"))
    assert made.sum() > 1000 and len(stored) == 4  # 256 texels from -128: 2 × 2 tiles of 128
    unstored = FloorMasks(ws.prepared.near, p.floor_texel_m, p.splat_radius_m)
    np.testing.assert_array_equal(unstored.slot(-128, -128, 256, normaliser=False)[0], made)
    # another process's masks on the same store read every tile and make none
    again = FloorMasks(ws.prepared.near, p.floor_texel_m, p.splat_radius_m, store=masks.store)
    with monkeypatch.context() as m:
        m.setattr(FloorMasks, "_masks", lambda *a, **k: pytest.fail("a stored tile was made again"))
        np.testing.assert_array_equal(again.slot(-128, -128, 256, normaliser=False)[0], made)
    # damaged tiles (not a tile, empty, cut short) are made again, and stored whole
    stored[1].write_bytes(stored[1].read_bytes()[:40])
    stored[2].write_bytes(b"not a tile")
    stored[3].write_bytes(b"")
    mended = FloorMasks(ws.prepared.near, p.floor_texel_m, p.splat_radius_m, store=masks.store)
    np.testing.assert_array_equal(mended.slot(-128, -128, 256, normaliser=False)[0], made)
    for f in stored:
        assert np.load(f)["mask"].shape == (masks.TILE + 2 * masks.R,) * 2


def test_the_mask_cache_holds_no_more_bytes_than_its_capacity_of_tiles(tmp_path):
    """Tiles are made 64 at a time; an evicted tile's bytes go, not kept by the batch it was made in."""
    from nightbake.device.floor import FloorMasks

    ws = workspace(tmp_path, [LAMP], boxes=[(4.0, -6.0, 12.0, 6.0, 5.0)], names=["b/0"])
    p = ws.scene.photons
    small = FloorMasks(ws.prepared.near, p.floor_texel_m, p.splat_radius_m, capacity=4)
    whole = FloorMasks(ws.prepared.near, p.floor_texel_m, p.splat_radius_m)
    small.prefetch(np.array([[-512, -512]]), 1024)  # up to capacity // 2 tiles in one batch
    for y in range(-512, 512, 256):  # 16 tiles through a cache of 4, with their normalisers
        mask, norm = small.slot(-512, y, 1024, height=256)
        want = whole.slot(-512, y, 1024, height=256)
        np.testing.assert_array_equal(mask, want[0])
        np.testing.assert_array_equal(norm, want[1])
    for cache in (small.tiles, small.norms):
        held = {id(a if a.base is None else a.base): (a if a.base is None else a.base).nbytes for a in cache.values()}
        assert len(cache) == 4 and sum(held.values()) == sum(a.nbytes for a in cache.values())


def test_the_triangle_grid_finds_every_triangle_a_scan_of_their_boxes_finds():
    """Triangles spanning several cells, negative coordinates, points far outside, radii below and above
    the cell: the grid gives exactly the boxes within reach (in double) that reach below z."""
    from nightbake.core.shadows import TriangleGrid

    rng = np.random.default_rng(11)
    corner = rng.uniform(-150.0, 90.0, (400, 1, 3))
    tri = (corner + rng.uniform(0.0, 1.0, (400, 3, 3)) * rng.choice([1.0, 20.0, 90.0], (400, 1, 1))).astype(np.float32)
    tri[..., 2] = np.abs(tri[..., 2])
    grid = TriangleGrid(tri, cell=16.0)
    lo, hi = tri[:, :, :2].min(axis=1).astype(np.float64), tri[:, :, :2].max(axis=1).astype(np.float64)
    z = tri[:, :, 2].min(axis=1).astype(np.float64)
    for x, y in [*rng.uniform(-200.0, 200.0, (80, 2)), (1e4, -1e4), (float(lo[7, 0]) - 3.0, float(lo[7, 1]))]:
        for r, z_below in ((3.0, np.inf), (16.0, 40.0), (3.0 + 1e-7, 5.0), (70.0, np.inf)):
            want = np.flatnonzero((lo[:, 0] <= x + r) & (hi[:, 0] >= x - r) & (lo[:, 1] <= y + r)
                                  & (hi[:, 1] >= y - r) & (z < z_below))
            np.testing.assert_array_equal(grid.near(x, y, r, z_below), want)
    assert len(TriangleGrid(np.zeros((0, 3, 3), np.float32)).near(0.0, 0.0, 10.0)) == 0
