"""Numerical stability at the extremes: finite, non-negative maps, the energy books balanced,
no crash — or a clear error where the input is truly invalid."""

import math

import numpy as np
import pytest
import trimesh

from nightbake import pipeline
from nightbake.stages.bake import aerial_map, lamp_illuminance
from nightbake.config import load_scene
from nightbake.errors import NightbakeError
from nightbake.core.imageio import write_exr
from nightbake.core.lamps import Lamps
from nightbake.photometry.profile import cosine, isotropic
from nightbake.core.raster import Grid

from conftest import raw_exr, write_camera, write_scene

BOX = [(4.0, -5.0, 12.0, 5.0, 10.0)]


ESTIMATORS = ["gather", "photons"]


def traced(tmp_path, lamps, boxes=BOX, names=("b/0",), n_photons=20000, extra="", mesh_name="buildings.glb",
           origin=(0.0, 0.0), direct="gather", **overrides):
    scene = write_scene(tmp_path / "s", lamps, boxes=boxes, names=list(names) if names else None, extra=extra,
                        origin=origin, mesh_name=mesh_name)
    over = {"photons": {"per_lamp": n_photons, "direct": direct}}
    for table, values in overrides.items():
        over.setdefault(table, {}).update(values)
    ws = pipeline.Workspace(load_scene(scene, over), tmp_path / "out")
    pipeline.run_preprocess(ws)
    pipeline.run_bake(ws)
    results = list(ws.light.tracer.trace(ws.lamps))
    return ws, results


def assert_sane(ws, results):
    L = ws.load("L")
    assert np.isfinite(L).all() and L.min() >= 0
    for r in results:
        st = r.stats
        assert np.isfinite(r.floor).all() and r.floor.min() >= 0
        assert np.isfinite(r.facade_value).all() and (r.facade_value >= 0).all()
        assert all(np.isfinite(v) for v in st.values() if isinstance(v, float))
        # the photons' books balance (none are traced by a gather in a scene without glass or bounces)
        books = st["stored"] + st["direct"] + st["absorbed"] + st["escaped"] + st["outside"]
        assert abs(books - (st["emitted"] + st["bounced"])) <= 1e-6 * max(st["emitted"], 1e-300)
        if st["estimator"] == "photons":
            assert abs(st["floor"] + st["facades"] - st["stored"]) <= 1e-6 * max(st["emitted"], 1e-300)
        else:  # direct light gathered never exceeds what the lamp emits
            assert st["gathered_floor"] + st["gathered_facades"] <= st["flux_lm"] * (1 + 1e-4) + 1e-9


def lamp(**kw):
    base = dict(id="L", x=0.0, y=0.0, z=8.0, flux_lm=10000.0, profile="cosine:2")
    base.update(kw)
    return base


# ----------------------------------------------------------------------------- photons and flux

@pytest.mark.parametrize("photons", [1, 10_000_000])
def test_one_photon_and_ten_million(tmp_path, photons):
    ws, res = traced(tmp_path, [lamp(profile="isotropic")], boxes=None, names=None, n_photons=photons,
                     direct="photons")
    assert_sane(ws, res)
    st = res[0].stats
    if photons > 1:
        # integer accumulation: ten million tiny deposits lose nothing (a float32 sum would drift ~1e-3)
        assert abs(st["floor"] - st["stored"]) <= 1e-9 * st["emitted"]
        assert abs(st["emitted"] / 10000.0 - 1) < 1e-3


@pytest.mark.parametrize("direct", ESTIMATORS)
@pytest.mark.parametrize("flux", [0.0, 1e9])
def test_zero_and_huge_flux(tmp_path, flux, direct):
    ws, res = traced(tmp_path, [lamp(flux_lm=flux)], direct=direct)
    assert_sane(ws, res)
    if flux == 0:
        assert not res[0].floor.any() and not ws.load("L").any()
    else:
        assert res[0].floor.max() > 1e6  # a 10⁹ lm lamp is bright, and still finite


@pytest.mark.parametrize("direct", ESTIMATORS)
@pytest.mark.parametrize("z", [0.01, 1000.0])
def test_lamp_at_one_centimetre_and_one_kilometre(tmp_path, z, direct):
    ws, res = traced(tmp_path, [lamp(z=z)], direct=direct)
    assert_sane(ws, res)
    L = ws.load("L")
    grid = ws.aerial_grid()
    xs, ys = grid.centres()
    r, c = np.argmin(np.abs(ys)), np.argmin(np.abs(xs))
    e = lamp_illuminance(ws.lamps, 0, xs[c], ys[r], 30.0)
    assert L[r, c] == pytest.approx(float(e), rel=1e-4)


# ----------------------------------------------------------------------------- awkward lamp positions

@pytest.mark.parametrize("direct", ESTIMATORS)
@pytest.mark.parametrize("where", ["inside", "on_facade", "on_edge", "map_edge", "outside_ortho", "twins"])
def test_awkward_lamp_positions(tmp_path, where, direct):
    lamps = {"inside": [lamp(x=8.0, y=0.0, z=5.0)],
             "on_facade": [lamp(x=4.0, y=0.0, z=5.0)],
             "on_edge": [lamp(x=4.0, y=5.0, z=10.0)],
             "map_edge": [lamp(x=0.0, y=0.0), lamp(id="M", x=200.0, y=200.0)],
             "outside_ortho": [lamp(x=-80.0, y=0.0)],
             "twins": [lamp(), lamp(id="T")]}[where]
    extra = ""
    if where == "outside_ortho":
        (tmp_path / "s").mkdir(parents=True)
        write_exr(tmp_path / "s" / "ortho.exr", np.full((8, 8, 3), 0.4, np.float32))
        extra = '[floor]\northophoto = "ortho.exr"\nbounds = [-10.0, -10.0, 10.0, 10.0]\n'
    ws, res = traced(tmp_path, lamps, extra=extra, direct=direct)
    assert_sane(ws, res)
    if where == "inside":  # the walls seen from behind stop everything: none of it reaches the street
        if direct == "photons":
            assert res[0].stats["absorbed"] == pytest.approx(res[0].stats["emitted"], rel=1e-6)
        assert not res[0].floor.any() and not res[0].facade_value.any()
    if where == "twins":  # two lamps at one spot: the same maps (their own random streams)
        assert res[0].stats["flux_lm"] == res[1].stats["flux_lm"]
        assert abs(res[0].stats["floor"] / res[1].stats["floor"] - 1) < (0.02 if direct == "photons" else 1e-12)
    if where == "outside_ortho":
        img = compose_once(ws, tmp_path)
        assert np.isfinite(img).all() and img.min() >= 0


def compose_once(ws, tmp_path):
    from nightbake.core.imageio import read_exr

    cam = write_camera(tmp_path / "cam.json", position=[-80.0, -30.0, 20.0], look_at=[-80.0, 0.0, 0.0])
    pipeline.run_compose(ws, cam)
    return read_exr(tmp_path / "out" / "views" / "cam.exr")


# ----------------------------------------------------------------------------- geometry

@pytest.mark.parametrize("direct", ESTIMATORS)
def test_degenerate_duplicated_and_open_meshes(tmp_path, direct):
    box = trimesh.creation.box(extents=(8, 10, 10))
    box.apply_translation((8, 0, 5))
    v = np.vstack([box.vertices, [[20, 0, 0], [20, 0, 0], [21, 1, 1]]])
    f = np.vstack([box.faces, box.faces[:4], [[8, 9, 10]]])  # duplicated faces, a zero-area one
    wall = trimesh.Trimesh([[-10, -10, 0], [-10, 10, 0], [-10, 10, 6]], [[0, 1, 2]])  # open: one triangle
    trimesh.util.concatenate([trimesh.Trimesh(v, f, process=False), wall]).export(str(tmp_path / "odd.ply"))
    folder = tmp_path / "s"
    folder.mkdir()
    (folder / "odd.ply").write_bytes((tmp_path / "odd.ply").read_bytes())
    ws, res = traced(tmp_path, [lamp()], boxes=None, names=None, extra='[buildings]\nmesh = "odd.ply"\n',
                     direct=direct)
    assert ws.prepared.buildings.dropped == 5  # the zero-area face and the four repeated ones
    assert_sane(ws, res)


@pytest.mark.parametrize("direct", ESTIMATORS)
def test_grazing_and_parallel_rays_stay_finite(tmp_path, direct):
    ws, res = traced(tmp_path, [lamp(x=0.0, y=-5.0, z=1e-4)], direct=direct)  # level with the floor, along a wall
    assert_sane(ws, res)
    o = np.array([[0.0, -5.0, 5.0], [0.0, 0.0, 1e-7]])
    d = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, -1e-9]])
    hits, prim, led = ws.light.tracer.trace_rays(o, d, np.ones(2), np.zeros(2))
    assert np.isfinite(hits).all() and all(np.isfinite(v) for v in led.values())


@pytest.mark.parametrize("direct", ESTIMATORS)
def test_utm_coordinates_give_the_same_maps(tmp_path, direct):
    lamps = [lamp(), lamp(id="B", x=15.0, y=9.0, profile="isotropic")]
    a, ra = traced(tmp_path / "a", lamps, direct=direct)
    off = (500000.0, 6700000.0)
    shifted = [dict(l, x=l["x"] + off[0], y=l["y"] + off[1]) for l in lamps]
    boxes = [(x0 + off[0], y0 + off[1], x1 + off[0], y1 + off[1], h) for x0, y0, x1, y1, h in BOX]
    b, rb = traced(tmp_path / "b", shifted, boxes=boxes, origin=off, direct=direct)
    la, lb = a.load("L"), b.load("L")
    assert la.shape == lb.shape
    np.testing.assert_allclose(lb, la, rtol=1e-5, atol=1e-5 * la.max())
    for x, y in zip(ra, rb):
        np.testing.assert_allclose(y.floor, x.floor, rtol=1e-5, atol=1e-5 * x.floor.max())
        assert abs(y.stats["floor"] / x.stats["floor"] - 1) < 1e-5


# ----------------------------------------------------------------------------- textures, reach, cache, counts

def test_one_texel_and_16384_squared_maps():
    lamps = Lamps(("L",), np.array([[0.0, 0.0, 8.0]]), np.array([10000.0]), np.zeros(1, np.int32), (cosine(2),),
                  np.zeros(1), np.zeros(1))
    one = aerial_map(lamps, Grid(-0.5, -0.5, 1.0, 1, 1), 30.0)
    assert one.shape == (1, 1) and one[0, 0] == pytest.approx(10000 * 3 / (2 * math.pi) / 64, rel=1e-4)
    big = aerial_map(lamps, Grid(-32.0, -32.0, 64.0 / 16384, 16384, 16384), 30.0)
    assert big.shape == (16384, 16384) and np.isfinite(big).all() and big.min() >= 0
    centre = float(lamp_illuminance(lamps, 0, -32.0 + 8192.5 * 64 / 16384, -32.0 + 8192.5 * 64 / 16384, 30.0))
    assert big[8192, 8192] == pytest.approx(centre, rel=1e-4)
    del big


@pytest.mark.parametrize("direct", ESTIMATORS)
def test_reach_smaller_than_a_texel(tmp_path, direct):
    ws, res = traced(tmp_path, [lamp()], aerial={"r_max_m": 0.1, "texel_m": 0.5},
                     photons={"splat_radius_m": 0.05, "floor_texel_m": 0.25}, direct=direct)
    assert_sane(ws, res)
    if direct == "photons":
        assert res[0].stats["outside"] > 0.99 * res[0].stats["emitted"] - res[0].stats["escaped"]
    else:  # exactly the texel points within 0.1 m of the lamp, each the closed form × its share of a texel
        from nightbake.stages.trace import gather_pattern

        t = 0.25
        a = np.arange(-2, 2)
        pts = ((a[:, None, None, None] + gather_pattern(4)[None, None, :, 0]) * t,
               (a[None, :, None, None] + gather_pattern(4)[None, None, :, 1]) * t)
        x, y = np.broadcast_arrays(*pts)
        e = lamp_illuminance(ws.lamps, 0, x.astype(np.float64), y.astype(np.float64), 0.1)
        assert (e > 0).sum() == 4
        assert res[0].stats["gathered_floor"] == pytest.approx(e.sum() * t * t / 4, rel=1e-5)


def test_cache_of_one_lamp_and_zero_lamps(tmp_path):
    lamps = [lamp(id=f"L{i}", x=float(6 * i)) for i in range(3)]
    scene = write_scene(tmp_path / "s", lamps, boxes=BOX, names=["b/0"],
                        extra="[cache]\ncapacity_lamps = 1\n[photons]\nper_lamp = 10000\n")
    ws = pipeline.Workspace(load_scene(scene), tmp_path / "out")
    pipeline.run_preprocess(ws)
    pipeline.run_bake(ws)
    ws.light.ensure_traced(["L0", "L1", "L2"])
    assert ws.light.cached_lamps() == ["L2"] and set(ws.light.computed()) == {"L0", "L1", "L2"}
    none = write_scene(tmp_path / "z", [])
    wz = pipeline.Workspace(load_scene(none), tmp_path / "zout")
    pipeline.run_all(wz)
    assert not wz.load("L").any()


def test_a_hundred_thousand_lamps_aerial(tmp_path):
    rng = np.random.default_rng(3)
    n = 100_000
    lamps = Lamps(tuple(map(str, range(n))), np.c_[rng.uniform(0, 2000, (n, 2)), rng.uniform(5, 12, n)],
                  rng.uniform(1000, 20000, n), np.zeros(n, np.int32), (isotropic(),), np.zeros(n), np.zeros(n))
    L = aerial_map(lamps, Grid(0.0, 0.0, 2.0, 1000, 1000), 30.0)
    assert np.isfinite(L).all() and L.min() >= 0 and L.mean() > 0


# ----------------------------------------------------------------------------- invalid input

def test_non_finite_input_is_a_clear_error(tmp_path):
    folder = tmp_path / "s"
    write_scene(folder, [lamp()])
    (folder / "lamps.csv").write_text("id,x,y,z,flux_lm\nL,0,0,8,inf\n")
    with pytest.raises(NightbakeError, match="must be finite") as e:
        pipeline.Workspace(load_scene(folder), tmp_path / "o").lamps
    assert e.value.line == 2 and e.value.where.endswith("lamps.csv")
    (folder / "lamps.csv").write_text("id,x,y,z,flux_lm\nL,0,0,8,100\n")
    m = trimesh.creation.box()
    v = m.vertices.copy()
    v[3] = np.nan
    trimesh.Trimesh(v, m.faces, process=False).export(str(folder / "nan.ply"))
    (folder / "scene.toml").write_text((folder / "scene.toml").read_text() + '[buildings]\nmesh = "nan.ply"\n')
    ws = pipeline.Workspace(load_scene(folder), tmp_path / "o")
    with pytest.raises(NightbakeError, match="not finite") as e:
        pipeline.run_preprocess(ws)
    assert "nan.ply" in str(e.value)
    (folder / "scene.toml").write_text('[scene]\nname = "x"\n[lamps]\nfile = "lamps.csv"\n'
                                       '[floor]\northophoto = "bad.exr"\nbounds = [0.0, 0.0, 1.0, 1.0]\n')
    bad = np.full((4, 4, 3), 0.5, np.float32)
    bad[2, 1, 0] = np.inf
    raw_exr(folder / "bad.exr", bad)
    ws = pipeline.Workspace(load_scene(folder), tmp_path / "o2")
    with pytest.raises(NightbakeError, match="row 2, column 1"):
        pipeline.run_preprocess(ws)
    (folder / "p.ies").write_text("IESNA:LM-63-2002\nTILT=NONE\n1 1000 1 2 1 1 2 0 0 0\n1 1 50\n0 90\n0\n"
                                  "100 nan\n")
    (folder / "lamps.csv").write_text("id,x,y,z,flux_lm,profile\nL,0,0,8,100,p.ies\n")
    (folder / "scene.toml").write_text('[scene]\nname = "x"\n[lamps]\nfile = "lamps.csv"\n')
    with pytest.raises(NightbakeError, match="not finite") as e:
        pipeline.Workspace(load_scene(folder), tmp_path / "o3").lamps
    assert e.value.where.endswith("p.ies") and e.value.line == 7
