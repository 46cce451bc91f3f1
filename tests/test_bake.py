"""The aerial light map L against the closed form E = I(θ, φ) cos θ / d²."""

import math

import numpy as np
import pytest

from nightbake.oracles.bakes import aerial_reference
from nightbake.stages.bake import aerial_map, facade_factor, facade_map
from nightbake.core.lamps import Lamps
from nightbake.photometry.profile import cosine, from_table, isotropic
from nightbake.core.raster import Grid

RTOL = 1e-4


def one_lamp(profile, x=3.3, y=-2.1, z=8.0, flux=10000.0, azimuth=0.0, tilt=0.0):
    return Lamps(("L",), np.array([[x, y, z]]), np.array([flux]), np.zeros(1, np.int32), (profile,),
                 np.array([azimuth]), np.array([tilt]))


def closed_form(profile, grid, x, y, z, flux, r_max, azimuth=0.0):
    xs, ys = grid.centres()
    dx, dy = xs[None, :] - x, ys[:, None] - y
    d2 = dx**2 + dy**2 + z**2
    a = math.radians(azimuth)
    # world → luminaire frame: rotate by -azimuth about z
    lx, ly = math.cos(a) * dx + math.sin(a) * dy, -math.sin(a) * dx + math.cos(a) * dy
    theta = np.arctan2(np.hypot(lx, ly), z)
    phi = np.mod(np.arctan2(ly, lx), 2 * math.pi)
    e = flux * profile.intensity(theta, phi) * (z / np.sqrt(d2)) / d2
    return e, dx**2 + dy**2 <= r_max**2


@pytest.mark.parametrize("profile", [isotropic(), cosine(1), cosine(4.5), cosine(60)])
def test_one_lamp_matches_closed_form(profile):
    grid = Grid(-40.0, -35.0, 0.5, 170, 150)
    L = aerial_map(one_lamp(profile), grid, 30.0)
    e, inside = closed_form(profile, grid, 3.3, -2.1, 8.0, 10000.0, 30.0)
    lit = inside & (e > 1e-9 * e.max())
    assert np.all(np.abs(L[lit] - e[lit]) <= RTOL * e[lit])
    assert np.all(L[~inside] == 0.0)  # truncated at r_max


def test_real_street_optic_is_rotated_by_azimuth(sample_profile):
    grid = Grid(-35.0, -35.0, 0.5, 140, 140)
    for az in (0.0, 90.0, 33.0):
        L = aerial_map(one_lamp(sample_profile, x=0.0, y=0.0, azimuth=az), grid, 30.0)
        e, inside = closed_form(sample_profile, grid, 0.0, 0.0, 8.0, 10000.0, 30.0, az)
        lit = inside & (e > 1e-6 * e.max())
        assert np.all(np.abs(L[lit] - e[lit]) <= RTOL * e[lit])
    # azimuth 90 turns the street side (C90, +y at azimuth 0) toward -x
    L0 = aerial_map(one_lamp(sample_profile, x=0.0, y=0.0), grid, 30.0)
    L90 = aerial_map(one_lamp(sample_profile, x=0.0, y=0.0, azimuth=90.0), grid, 30.0)
    np.testing.assert_allclose(np.rot90(L0, -1), L90, rtol=1e-4, atol=1e-6 * L0.max())


def test_a_table_of_unequal_intervals_matches_closed_form():
    # θ in steps of 1° to 10° and φ of 5° to 40°, as real files have: the kernel's interval search (a
    # uniform-bin LUT and one comparison) must find the cell the closed form's searchsorted finds
    theta = np.r_[0, 1, 2, 4, 7, 10, 15, 25, 35, 45, 55, 60, 62, 65, 70, 80, 90, 100, 120, 180]
    phi = np.r_[0, 5, 15, 20, 60, 90, 130, 170, 180, 220, 260, 265, 300, 340, 360]
    cd = np.random.default_rng(3).uniform(10, 1000, (len(theta), len(phi)))
    cd[:, -1] = cd[:, 0]  # φ = 360° is φ = 0°
    profile = from_table("UNEQUAL", theta, phi, cd)
    grid = Grid(-32.0, -32.0, 0.125, 512, 512)
    for azimuth in (0.0, 37.0):
        L = aerial_map(one_lamp(profile, x=0.0, y=0.0, azimuth=azimuth), grid, 30.0)
        e, inside = closed_form(profile, grid, 0.0, 0.0, 8.0, 10000.0, 30.0, azimuth)
        np.testing.assert_allclose(L[inside], e[inside], rtol=RTOL, atol=1e-6 * e.max())


def test_many_lamps_kernel_equals_numpy_reference(sample_profile):
    rng = np.random.default_rng(5)
    n = 60
    profiles = (isotropic(), cosine(2), sample_profile)
    lamps = Lamps(tuple(map(str, range(n))), np.c_[rng.uniform(-20, 120, n), rng.uniform(-20, 90, n),
                                                   rng.uniform(4, 12, n)],
                  rng.uniform(0, 20000, n), (np.arange(n) % 3).astype(np.int32), profiles,
                  rng.uniform(0, 360, n), rng.uniform(-10, 10, n))
    grid = Grid(0.0, 0.0, 0.25, 400, 280)  # lamps outside the map still light its edges
    got = aerial_map(lamps, grid, 25.0)
    ref = aerial_reference(lamps, grid, 25.0)
    assert got.dtype == np.float32 and got.shape == (280, 400)
    # texel centres within a micrometre of some lamp's r_max may fall either side in float32
    edge = aerial_reference(lamps, grid, 25.0 * (1 - 1e-7)) != aerial_reference(lamps, grid, 25.0 * (1 + 1e-7))
    assert edge.mean() < 1e-3
    np.testing.assert_allclose(got[~edge], ref[~edge], rtol=RTOL, atol=1e-6 * ref.max())


@pytest.mark.parametrize("n", [16, 33])
def test_the_resampled_lookup_is_its_numpy_reference(sample_profile, n):
    rng = np.random.default_rng(6)
    m = 40
    # tilts to ±100°: some of the floor is in a lamp's upper hemisphere, the map's folded corners
    lamps = Lamps(tuple(map(str, range(m))), np.c_[rng.uniform(0, 60, m), rng.uniform(0, 40, m),
                                                   rng.uniform(4, 12, m)],
                  rng.uniform(0, 20000, m), (np.arange(m) % 3).astype(np.int32),
                  (isotropic(), cosine(2), sample_profile), rng.uniform(0, 360, m), rng.uniform(-100, 100, m))
    grid = Grid(0.0, 0.0, 0.25, 240, 160)
    got = aerial_map(lamps, grid, 25.0, octahedral=n)
    ref = aerial_reference(lamps, grid, 25.0, octahedral=n)
    edge = aerial_reference(lamps, grid, 25.0 * (1 - 1e-7)) != aerial_reference(lamps, grid, 25.0 * (1 + 1e-7))
    np.testing.assert_allclose(got[~edge], ref[~edge], rtol=RTOL, atol=1e-6 * ref.max())
    exact = aerial_reference(lamps, grid, 25.0)
    assert np.abs(ref - exact).max() > 1e-3 * exact.max()  # the coarse map is not the exact lookup
    # the analytic profiles are read as they were
    closed = np.arange(m) % 3 < 2
    np.testing.assert_array_equal(aerial_map(lamps.subset(np.flatnonzero(closed)), grid, 25.0, octahedral=n),
                                  aerial_map(lamps.subset(np.flatnonzero(closed)), grid, 25.0))


def test_zero_flux_and_no_lamps():
    grid = Grid(0, 0, 1.0, 16, 16)
    assert not aerial_map(one_lamp(isotropic(), flux=0.0), grid, 30.0).any()
    assert not aerial_map(Lamps.empty(), grid, 30.0).any()


def test_facade_factor():
    np.testing.assert_allclose(facade_factor([0.0, 8.0, 16.0, 40.0], 8.0), [1.0, 0.5, 0.0, 0.0])


# ----------------------------------------------------------------------------- the facade twin of L

def whole_texels(ws):
    """Every facade texel of the scene on the device (the stages go page by page)."""
    from nightbake.device.facades import FacadeTexels

    return FacadeTexels(ws.prepared.buildings, ws.prepared.atlases)


def facade_workspace(tmp_path, lamps, extra=""):
    from nightbake import pipeline
    from nightbake.config import load_scene

    from conftest import write_scene

    boxes = [(10.0, -20.0, 14.0, 20.0, 20.0), (-12.0, 6.0, -6.0, 16.0, 9.0)]
    scene = write_scene(tmp_path / "s", lamps, boxes=boxes, names=["w/0", "v/0"],
                        extra="[photons]\ngather_samples = 1\n" + extra)
    ws = pipeline.Workspace(load_scene(scene), tmp_path / "out")
    pipeline.run_preprocess(ws)
    pipeline.run_bake(ws)
    return ws


LAMPS = [dict(id="A", x=0.0, y=0.0, z=8.0, flux_lm=10000.0, profile="isotropic"),
         dict(id="B", x=2.0, y=9.0, z=6.0, flux_lm=7000.0, profile="cosine:2"),
         dict(id="C", x=-3.0, y=-12.0, z=10.0, flux_lm=12000.0, profile="cosine:1")]


def test_facade_map_is_the_unoccluded_closed_form(tmp_path):
    """Every facade texel within a lamp's reach gets E = I cos θ / d² of it, shadows or not: where
    nothing stands between (one lamp, the walls it faces), exactly what the gather's texel centres see."""
    ws = facade_workspace(tmp_path, LAMPS[:1])
    flat = ws.load_facades("L_facade")
    (res,) = list(ws.light.tracer.trace(ws.lamps))
    lit = np.zeros_like(flat)
    lit[res.facade_index] = res.facade_value
    assert flat.any()
    np.testing.assert_allclose(flat, lit, rtol=1e-5, atol=1e-6 * flat.max())


def test_the_facade_twin_reads_the_resampled_table_as_l_does(tmp_path):
    from nightbake.photometry.write import street_luminaire_ies

    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "street.ies").write_text(street_luminaire_ies("T", 8000.0, 0.85))
    lamps = [dict(id="S", x=0.0, y=0.0, z=8.0, flux_lm=8000.0, profile="street.ies", azimuth_deg=20.0)]
    ws = facade_workspace(tmp_path, lamps, extra='[aerial]\nlookup = "resampled"\nlookup_cells = 16\n')
    got = ws.load_facades("L_facade")
    exact = facade_map(ws.lamps, whole_texels(ws), ws.scene.aerial.r_max_m)
    a, b = ws.prepared.atlases, ws.prepared.buildings
    idx = np.flatnonzero((exact > 0) | (got > 0))
    assert len(idx) > 100
    # E = I cos θ_s / d² at each texel centre, with I read from the same 16² octahedral map
    o, _, p = a.texel_points(idx, b.triangles)
    w = ws.lamps.position[0] - p  # surface → lamp
    d2 = (w * w).sum(1)
    ref = ws.lamps.intensity(0, -w, 16) * (b.normals[o] * w).sum(1) / (d2 * np.sqrt(d2))
    np.testing.assert_allclose(got[idx], ref, rtol=1e-3, atol=1e-6 * ref.max())
    assert np.abs(got - exact).max() > 1e-3 * exact.max()  # not the exact table


def test_facade_twin_is_pushed_and_pulled(tmp_path):
    """A traced lamp leaves the facade twin of L exactly: the remaining map is the bake of the others."""

    ws = facade_workspace(tmp_path, LAMPS)
    ws.light.ensure_traced(["A"])
    rest = ws.lamps.subset([1, 2])
    np.testing.assert_array_equal(ws.load_facades("L_facade_remaining"),
                                  facade_map(rest, whole_texels(ws), ws.scene.aerial.r_max_m))
    # compose reads the untraced lamps' facade light from it, not from the paper's dimming of L
    light = ws.aerial_lighting()
    assert light.facades is not None
    paper = facade_workspace(tmp_path / "paper", LAMPS, extra='[aerial]\nfacade_model = "paper"\n')
    paper.light.update()
    assert paper.aerial_lighting().facades is None
    assert not [n for n in paper.manifest.outputs if n.startswith("L_facade")]


def test_the_charts_a_lamp_reaches_are_every_chart_within_its_reach(tmp_path, monkeypatch):
    """The chart grid finds exactly the charts a scan of every chart's box finds, with cells smaller than
    the reach and points inside, at the edge of and far outside the buildings."""
    import nightbake.device.facades as facades

    monkeypatch.setattr(facades, "CHART_CELL_M", 3.0)
    ws = facade_workspace(tmp_path, LAMPS)
    texels = whole_texels(ws)
    bb = ws.prepared.atlases.chart_box
    rng = np.random.default_rng(4)
    for xy in [*rng.uniform(-40, 40, (60, 2)), np.array([500.0, -700.0])]:
        for r in (2.0, 9.0, 30.0):
            dx = np.maximum(np.maximum(bb[:, 0] - xy[0], xy[0] - bb[:, 2]), 0.0)
            dy = np.maximum(np.maximum(bb[:, 1] - xy[1], xy[1] - bb[:, 3]), 0.0)
            np.testing.assert_array_equal(texels.charts_in_reach(xy, r), np.flatnonzero(dx * dx + dy * dy <= r * r))
    assert len(texels.charts_in_reach(np.zeros(2), 30.0)) == len(bb) and texels.chart_grid._grid[3] > 3


def test_the_blocks_lamps_light_are_those_a_scan_of_every_block_finds(tmp_path, monkeypatch):
    """lit_pairs, for many lamps at once, finds exactly the (block, lamp) pairs a scan of every chart and
    block finds: within reach, in a chart whose front the lamp sees, not above a full cut-off optic."""
    import nightbake.device.facades as facades

    monkeypatch.setattr(facades, "CHART_CELL_M", 3.0)
    ws = facade_workspace(tmp_path, LAMPS)
    texels = whole_texels(ws)
    rng = np.random.default_rng(8)
    n = 90
    pos = np.c_[rng.uniform(-30, 30, (n, 2)), rng.uniform(1.0, 25.0, n)]
    lamps = Lamps(tuple(f"R{i}" for i in range(n)), pos, np.full(n, 1000.0), rng.integers(0, 2, n).astype(np.int32),
                  (isotropic(), cosine(2.0)), np.zeros(n), rng.choice([0.0, 0.0, 30.0], n))
    blk, start, lo, hi = texels.blocks
    a, b = ws.prepared.atlases, ws.prepared.buildings
    bb = a.chart_box
    r = 9.0
    rows, lamp = texels.lit_pairs(lamps, r, chunk=7)
    want = []
    for i, q in enumerate(pos):
        cut = (lamps.profiles[lamps.profile_index[i]].theta_reach + math.radians(abs(lamps.tilt_deg[i]))
               <= math.pi / 2)
        for c in range(a.n_charts):
            dx = max(bb[c, 0] - q[0], q[0] - bb[c, 2], 0.0)
            dy = max(bb[c, 1] - q[1], q[1] - bb[c, 3], 0.0)
            tri = np.flatnonzero(a.tri_chart == c)
            d = q - b.triangles[tri].astype(np.float64)  # (k, 3 vertices, xyz)
            faces = (np.einsum("kvi,ki->kv", d, b.normals[tri].astype(np.float64)) > 0).any()
            if dx * dx + dy * dy > r * r or not faces:
                continue
            for k in range(start[c], start[c + 1]):
                ex = max(lo[k, 0] - q[0], q[0] - hi[k, 0], 0.0)
                ey = max(lo[k, 1] - q[1], q[1] - hi[k, 1], 0.0)
                if ex * ex + ey * ey <= r * r and not (cut and lo[k, 2] > q[2]):
                    want.append((k, i))
    assert len(want) > 100 and len({i for _, i in want}) > 20  # lamps that light some walls, and some none
    got = list(zip(rows.tolist(), lamp.tolist()))
    assert got == sorted(want, key=lambda kv: (kv[1], kv[0]))


def test_the_facade_twin_baked_page_by_page_is_the_whole_bake(tmp_path):
    """Pages of a few atlases (64² texels) give the bits of one bake over every facade texel; moving a
    lamp bakes again only the pages within its reach, and L_facade_remaining links the pages no traced
    lamp reaches from L_facade."""
    from nightbake import pipeline
    from nightbake.config import load_scene

    from conftest import write_scene

    boxes = [(20.0 * i, 20.0 * j, 20.0 * i + 8, 20.0 * j + 8, 6.0 + i + j) for j in range(5) for i in range(5)]
    lamps = [dict(id=f"P{k}", x=14.0 + 20.0 * (k % 4), y=4.0 + 20.0 * (k // 4), z=7.0, flux_lm=8000.0,
                  profile="cosine:2") for k in range(8)]
    extra = "[aerial]\nr_max_m = 18.0\n[tiles]\ntexels = 64\n[photons]\nper_lamp = 2000\nfacade_texel_m = 1.0\n"
    ws = pipeline.Workspace(load_scene(write_scene(tmp_path / "s", lamps, boxes=boxes, extra=extra)), tmp_path / "out")
    pipeline.run_preprocess(ws)
    pipeline.run_bake(ws)
    starts = ws.facade_pages()
    assert len(starts) > 5 and np.diff(starts).max() > 1  # pages, some of several atlases
    whole = facade_map(ws.lamps, whole_texels(ws), 18.0)
    assert whole.any()
    np.testing.assert_array_equal(ws.load_facades("L_facade"), whole)

    pages = dict(ws.manifest.outputs["L_facade"].info["pages"])  # page → [key, sha256]
    assert set(pages) == {f"{a0}_{a1}" for a0, a1 in zip(starts[:-1], starts[1:])}
    lamps[0]["x"] += 3.0
    ws = pipeline.Workspace(load_scene(write_scene(tmp_path / "s", lamps, boxes=boxes, extra=extra)), tmp_path / "out")
    pipeline.run_bake(ws)
    np.testing.assert_array_equal(ws.load_facades("L_facade"), facade_map(ws.lamps, whole_texels(ws), 18.0))
    after = ws.manifest.outputs["L_facade"].info["pages"]
    moved = ws.lamps.position[0, :2]
    a = ws.prepared.atlases
    far = 0
    for a0, a1 in zip(starts[:-1].tolist(), starts[1:].tolist()):  # a page far from the lamp keeps its key and file
        box = a.page_box(a0, a1)
        if box is None or (np.maximum(np.maximum(box[:2] - moved, moved - box[2:]), 0) ** 2).sum() > (18.0 + 3.5) ** 2:
            assert after[f"{a0}_{a1}"] == pages[f"{a0}_{a1}"]
            far += 1
    assert 0 < far < len(pages) and after != pages

    ws.light.ensure_traced(["P5"])
    rest = ws.lamps.subset([k for k in range(8) if k != 5])
    np.testing.assert_array_equal(ws.load_facades("L_facade_remaining"), facade_map(rest, whole_texels(ws), 18.0))
    files = sorted((ws.out / "aerial_facades").glob("page_*.exr"))
    linked = [f for f in files if (ws.out / "aerial_facades_remaining" / f.name).is_file()
              and f.stat().st_ino == (ws.out / "aerial_facades_remaining" / f.name).stat().st_ino]
    assert 0 < len(linked) < len(files)
