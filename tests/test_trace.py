"""Photon tracing (the paper's estimator): convergence to the closed form, energy bookkeeping, shadows,
glass, determinism."""

import math

import numpy as np
import pytest
from scipy.signal import convolve2d

from nightbake.oracles import rays as oracle

from nightbake import pipeline

from nightbake.stages import trace
from nightbake.stages.bake import lamp_illuminance
from nightbake.config import load_scene
from nightbake.core.geometry import GLASS
from nightbake.device.contract import splat_weight
from nightbake.tolerances import VERTICAL_EPS2

from conftest import write_scene


def workspace(tmp_path, lamps, boxes=None, names=None, extra="", **overrides):
    """A prepared scene whose lamps are traced with the paper's photon estimator (these tests are its)."""
    scene = write_scene(tmp_path / "scene", lamps, boxes=boxes, names=names, extra=extra)
    overrides.setdefault("photons", {}).setdefault("direct", "photons")
    ws = pipeline.Workspace(load_scene(scene, overrides), tmp_path / "out")
    pipeline.run_preprocess(ws)
    return ws


def kernel_weights(settings):
    r = settings.splat_texels
    k = np.arange(-r, r + 1)
    return splat_weight(k[:, None] ** 2 + k[None, :] ** 2, (settings.floor_texel_m / settings.splat_radius_m) ** 2)


def test_empty_floor_map_converges_to_the_aerial_pattern(tmp_path, sample_profile):
    """10⁶ photons of an asymmetric street optic: χ² per texel against photon noise ≈ 1, no bias."""
    (tmp_path / "scene").mkdir()
    (tmp_path / "scene" / "street.ies").write_text(open(sample_profile.meta["path"]).read())
    lamp = dict(id="L", x=0.3, y=-0.2, z=8.0, flux_lm=10000.0, profile="street.ies", azimuth_deg=30.0)
    # a 0.5 m splat keeps neighbouring texels nearly independent, so the χ² mean is itself precise
    ws = workspace(tmp_path, [lamp], photons={"per_lamp": 1_000_000, "splat_radius_m": 0.5})
    (res,) = list(ws.light.tracer.trace(ws.lamps))
    s, g, lamps = ws.light.settings, res.floor_grid, ws.lamps
    prof = lamps.profiles[0]
    # texel averages of E (closed form, 4 × 4 samples) and of the second moment's density i²/pdf · h/d³
    sub = (np.arange(4) + 0.5) / 4
    xs = g.x0 + (np.arange(g.width)[:, None] + sub[None, :]).ravel() * g.texel
    ys = g.y0 + (np.arange(g.height)[:, None] + sub[None, :]).ravel() * g.texel
    X, Y = np.meshgrid(xs, ys)
    e_bar = lamp_illuminance(lamps, 0, X, Y, s.r_max_m).reshape(g.height, 4, g.width, 4).mean(axis=(1, 3))
    d = np.stack([X - 0.3, Y + 0.2, np.full_like(X, -8.0)], -1)
    local = np.einsum("ij,...j->...i", lamps.rotation[0], d)
    th = np.arctan2(np.hypot(local[..., 0], local[..., 1]), -local[..., 2])
    ph = np.mod(np.arctan2(local[..., 1], local[..., 0]), 2 * math.pi)
    dist = np.linalg.norm(d, axis=-1)
    inside = (X - 0.3) ** 2 + (Y + 0.2) ** 2 <= s.r_max_m**2
    dens = np.where(inside, prof.intensity(th, ph) ** 2 / prof.pdf(th, ph) * 8.0 / dist**3, 0.0)
    h_bar = dens.reshape(g.height, 4, g.width, 4).mean(axis=(1, 3)) * g.texel**2
    K = kernel_weights(s)
    S, A, N, flux = K.sum(), g.texel**2, s.photons, 10000.0
    mu = convolve2d(e_bar, K, mode="same") / S
    var = flux**2 / N * convolve2d(h_bar, K**2, mode="same") / (S * A) ** 2 - mu**2 / N
    ok = mu > 0.05 * mu.max()
    chi2 = np.mean((res.floor[ok] - mu[ok]) ** 2 / var[ok])
    bias = np.mean((res.floor[ok] - mu[ok]) / mu[ok])
    print(f"χ²/texel {chi2:.3f}, mean relative error {bias:+.4%} over {ok.sum()} texels")
    assert 0.9 <= chi2 <= 1.1
    assert abs(bias) < 0.01
    # and the smoothing is small: against the unsmoothed aerial pattern itself
    assert abs(res.floor[ok].sum() / e_bar[ok].sum() - 1) < 0.01


def test_energy_bookkeeping(tmp_path):
    boxes = [(5, -5, 15, 5, 12), (-20, 8, -8, 20, 25)]
    lamps = [dict(id="a", x=0, y=0, z=8, flux_lm=12000, profile="cosine:1"),
             dict(id="b", x=-3, y=3, z=30, flux_lm=5000, profile="isotropic")]
    for bounces in (0, 2):
        ws = workspace(tmp_path / f"b{bounces}", lamps, boxes=boxes, names=["x/0", "x/1"],
                       photons={"per_lamp": 50000, "diffuse_bounces": bounces})
        for res in ws.light.tracer.trace(ws.lamps):
            st = res.stats
            out = st["floor"] + st["facades"] + st["absorbed"] + st["escaped"] + st["outside"]
            assert abs(out - (st["emitted"] + st["bounced"])) <= 1e-6 * st["emitted"]
            assert abs(st["emitted"] / res.stats["flux_lm"] - 1) < 0.02      # the flux leaves the lamp
            assert st["floor"] > 0 and st["facades"] > 0
            if bounces:
                assert st["bounced"] > 0
            if res.lamp_id == "b":                                           # an isotropic lamp lights the sky
                assert st["escaped"] > 0.3 * st["emitted"]


def reference_first_hits(tri, o, d, r_max, centre):
    """numpy: first hit of each photon on the triangles or the floor, within the lamp's reach."""
    t_bf, idx = oracle.brute_force_hits(tri, o, d)
    t_floor = np.where(d[:, 2] < 0, -o[:, 2] / np.where(d[:, 2] < 0, d[:, 2], -1), np.inf)
    p = o - centre
    a = (d[:, :2] ** 2).sum(1)
    b = (p[:, :2] * d[:, :2]).sum(1)
    c = (p[:, :2] ** 2).sum(1) - r_max**2
    t_exit = np.where(a > VERTICAL_EPS2, (-b + np.sqrt(np.maximum(b * b - a * c, 0))) / np.maximum(a, 1e-300), np.inf)
    t = np.minimum(t_bf, t_floor)
    kind = np.where(t > t_exit, -1, np.where(t_floor < t_bf, -2, idx))
    return kind, o + np.minimum(t, 1e9)[:, None] * d


def test_shadow_of_a_box_matches_a_numpy_reference(tmp_path):
    box = (4, -6, 12, 6, 15)
    ws = workspace(tmp_path, [dict(id="L", x=0, y=0, z=8, flux_lm=10000, profile="cosine:1")], boxes=[box],
                   names=["b/0"], photons={"per_lamp": 20000})
    tr = ws.light.tracer
    o, d, w = tr.emitted_rays(ws.lamps)
    hits, prim, _ = tr.trace_rays(o, d, w, ws.lamps.position[0, :2])
    kind, p = reference_first_hits(ws.prepared.buildings.triangles.astype(np.float64), o.astype(np.float64),
                                   d.astype(np.float64), 30.0, np.array([0.0, 0.0, 0.0]))
    got = np.where(prim[:, 0] == -1, -1, prim[:, 0])
    agree = got == kind
    assert agree.mean() > 0.999
    fl = agree & (kind == -2)
    np.testing.assert_allclose(hits[fl, 0, :2], p[fl, :2], atol=2e-3)
    # the shadow: floor hits behind the box (x > 12, |y| small) are absent
    behind = (p[:, 0] > 13) & (np.abs(p[:, 1]) < 2) & (kind == -2)
    assert behind.sum() == 0 and (got == -2).sum() > 1000
    # and on the map: the lit floor in front of the box, darkness behind it
    res = next(tr.trace(ws.lamps))
    g = res.floor_grid
    col = lambda x: int((x - g.x0) / g.texel)  # noqa: E731
    row = int((0 - g.y0) / g.texel)
    assert res.floor[row, col(2)] > 10 * (res.floor[row, col(20)] + 1e-3)


def fresnel_unpolarised(theta, n=1.5):
    ci = np.cos(theta)
    st = np.sin(theta) / n
    ct = np.sqrt(1 - st**2)
    rs = ((ci - n * ct) / (ci + n * ct)) ** 2
    rp = ((ct - n * ci) / (ct + n * ci)) ** 2
    return 0.5 * (rs + rp)


@pytest.mark.parametrize("deg", [0.0, 45.0, 85.0])
def test_glass_reflects_with_the_fresnel_fraction(tmp_path, deg):
    # a big glass pane in the plane x = 10, facing -x; photons hit it at the given incidence
    folder = tmp_path / "glass"
    folder.mkdir()
    import trimesh

    v = np.array([[10, -40, 0], [10, 40, 0], [10, 40, 30], [10, -40, 30.0]])
    f = np.array([[0, 2, 1], [0, 3, 2]])  # normal -x
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.Trimesh(v, f, process=False), node_name="b/glass", geom_name="b/glass")
    scene.export(str(folder / "glass.glb"))
    (folder / "lamps.csv").write_text("id,x,y,z,flux_lm\nL,0,0,10,1000\n")
    (folder / "scene.toml").write_text('[scene]\nname = "g"\n[lamps]\nfile = "lamps.csv"\n'
                                       '[buildings]\nmesh = "glass.glb"\n')
    ws = pipeline.Workspace(load_scene(folder), tmp_path / "out")
    pipeline.run_preprocess(ws)
    assert (ws.prepared.buildings.material == GLASS).all()
    th = math.radians(deg)
    # into the pane (+x) at incidence θ, tilted downward: the reflection comes back to the floor
    d = np.array([math.cos(th), 0.0, -math.sin(th)])
    p_hit = np.array([10.0, 0.0, 15.0])
    o = p_hit - 2.0 * d
    hits, prim, led = ws.light.tracer.trace_rays(o[None], d[None], np.array([1.0]), np.array([0.0, 0.0]))
    f = fresnel_unpolarised(th)
    assert led["absorbed"] == pytest.approx(1 - f, rel=1e-5)
    if deg == 0.0:  # straight back, level: it leaves the lamp's reach with the reflected share
        assert f == pytest.approx(0.04)
        assert led["escaped"] + led["outside"] == pytest.approx(f, rel=1e-5)
        return
    assert prim[0, 0] == -2 and hits[0, 0, 3] == pytest.approx(f, rel=1e-5)  # the reflected energy, on the floor
    # at the mirrored point: the reflected direction followed down to z = 0
    r = d * np.array([-1, 1, 1])
    landing = p_hit + (-p_hit[2] / r[2]) * r
    np.testing.assert_allclose(hits[0, 0, :2], landing[:2], atol=1e-3)


def test_maps_are_bit_identical_however_the_work_is_split(tmp_path, monkeypatch):
    """In any order, in groups or one lamp at a time (each group reads only the atlases within its reach),
    in any chunks of photons: the same bits."""
    boxes = [(5, -5, 15, 5, 12), (-45, -5, -35, 5, 9), (40, -5, 50, 5, 15)]
    lamps = [dict(id=f"L{i}", x=float(i * 16 - 22), y=float(i % 3), z=8.0, flux_lm=9000.0, profile="cosine:2")
             for i in range(4)]
    ws = workspace(tmp_path, lamps, boxes=boxes, names=["b/0", "c/0", "d/0"], extra="[aerial]\nr_max_m = 25.0\n",
                   photons={"per_lamp": 30000, "diffuse_bounces": 1})
    reach = [ws.light.tracer.neighbourhood(ws.lamps.subset(k)).sel.index.tolist() for k in ([0], [3], [0, 1, 2, 3])]
    assert reach[0] != reach[1] and len(reach[2]) == 3

    def run(order, together=True):
        sub = ws.lamps.subset(order)
        res = list(ws.light.tracer.trace(sub)) if together else [r for k in order for r in ws.light.tracer.trace(
            ws.lamps.subset([k]))]
        return {r.lamp_id: (r.floor, r.facade_index, r.facade_value, r.stats) for r in res}

    base = run([0, 1, 2, 3])
    others = [run([3, 1, 0, 2]), run([0, 1, 2, 3], together=False)]
    monkeypatch.setattr(trace, "CHUNK", 4096)
    monkeypatch.setattr(trace, "BATCH_PHOTONS", 10000)
    others.append(run([2, 0, 3, 1]))
    for other in others:
        for k, (fl, fi, fv, st) in base.items():
            assert np.array_equal(fl, other[k][0])
            assert np.array_equal(fi, other[k][1]) and np.array_equal(fv, other[k][2])
            assert st == other[k][3]
    assert sum(len(v[1]) for v in base.values()) > 0  # photons landed on the facades
    ws2 = workspace(tmp_path / "seed", lamps, boxes=boxes, names=["b/0", "c/0", "d/0"],
                    extra="[aerial]\nr_max_m = 25.0\n", photons={"per_lamp": 30000, "diffuse_bounces": 1, "seed": 2})
    r2 = next(ws2.light.tracer.trace(ws2.lamps.subset([0])))
    assert not np.array_equal(r2.floor, base["L0"][0])
    assert abs(r2.stats["floor"] / base["L0"][3]["floor"] - 1) < 0.02  # same light, other noise


def test_floor_maps_leave_the_ground_under_buildings_dark(tmp_path):
    ws = workspace(tmp_path, [dict(id="L", x=0, y=0, z=8, flux_lm=10000, profile="isotropic")],
                   boxes=[(3, -4, 9, 4, 6)], names=["b/0"], photons={"per_lamp": 100000})
    res = next(ws.light.tracer.trace(ws.lamps))
    g = res.floor_grid
    xs, ys = g.centres()
    under = ws.prepared.buildings.inside(xs[None, :], ys[:, None])
    assert under.any() and not res.floor[under].any()  # the splat never leaks into the building
    # the light that fell near the walls stayed on the free floor: map total = floor ledger
    assert res.stats["floor"] == pytest.approx(res.stats["stored"] - res.stats["facades"], rel=1e-6)


def test_bounces_read_the_floor_reflectance_near_their_lamps_only(tmp_path, monkeypatch):
    """A group's photons read a window of the floor reflectance around its lamps' reach: the same bits as
    reading all of it."""
    from nightbake.core.imageio import write_png

    folder = tmp_path / "scene"
    folder.mkdir()
    rng = np.random.default_rng(8)
    write_png(folder / "ortho.png", rng.integers(0, 255, (120, 200, 3), dtype=np.uint8))
    lamps = [dict(id=f"L{i}", x=-60.0 + 40.0 * i, y=0.0, z=8.0, flux_lm=9000.0, profile="cosine:1") for i in range(4)]
    ws = workspace(tmp_path, lamps, boxes=[(-5, 8, 5, 18, 10)], names=["b/0"],
                   extra='[aerial]\nr_max_m = 15.0\n[floor]\northophoto = "ortho.png"\n'
                         'bounds = [-100.0, -30.0, 100.0, 30.0]\n',
                   photons={"per_lamp": 20000, "diffuse_bounces": 2})
    tracer = ws.light.tracer
    scene, *_, window = tracer._scene_args(tracer.neighbourhood(ws.lamps.subset([0])).scene, True,
                                           ws.lamps.subset([0]))
    whole = tracer.floor_image.grid
    assert 0 < scene["aw"] * scene["ah"] < whole.width * whole.height / 4
    got = {r.lamp_id: r for r in tracer.trace(ws.lamps)}
    plain = tracer._scene_args
    monkeypatch.setattr(tracer, "_scene_args", lambda scene, store_direct=True, lamps=None: plain(scene, store_direct))
    for r in tracer.trace(ws.lamps):
        assert np.array_equal(r.floor, got[r.lamp_id].floor) and r.stats == got[r.lamp_id].stats
        assert np.array_equal(r.facade_value, got[r.lamp_id].facade_value)
    assert got["L1"].stats["floor"] > 0
