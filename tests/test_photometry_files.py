"""IES LM-63 and EULUMDAT files: real files, every symmetry, sampling, and clear errors."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

from nightbake.stages.bake import aerial_map
from nightbake.errors import NightbakeError
from nightbake.core.lamps import Lamps, load_lamps
from nightbake.photometry import resolve_profile, summary
from nightbake.photometry.ies import read_ies
from nightbake.photometry.ldt import read_ldt
from nightbake.photometry.profile import DEFENSIVE, cosine, isotropic
from nightbake.core.raster import Grid

from conftest import SHARED_DATA, ies_text, ldt_text, shared

REAL = ["aec-italo1-s05.ies", "outdoor-roadway-60w-4000k.ies", "rab-prt70-posttop.ies",
        "philips-townguide-two-sets.ldt", "synthetic-road-son-t-250w.ldt"]


def fine_integral(profile, d_theta=0.05, d_phi=0.25):
    """Midpoint rule on a 0.05° × 0.25° grid of the profile's own intensity(): a second, much finer quadrature."""
    t = np.radians(np.arange(d_theta / 2, 180, d_theta))
    p = np.radians(np.arange(d_phi / 2, 360, d_phi))
    total = 0.0
    for chunk in np.array_split(np.arange(len(t)), 12):
        total += (profile.intensity(t[chunk, None], p[None, :]) * np.sin(t[chunk])[:, None]).sum()
    return total * math.radians(d_theta) * math.radians(d_phi)


@pytest.mark.parametrize("name", REAL)
def test_real_files_parse_and_integrate(name, capsys):
    prof = resolve_profile(name, shared("ies"))
    s = summary(prof)
    integrated = prof.meta["integrated_lm"]
    # the profile is normalised to 1 lm: a finer, independent quadrature must agree within 0.5 %
    assert abs(fine_integral(prof) - 1.0) < 5e-3
    assert 0.0 <= s["downward_fraction"] <= 1.0 and abs(s["ulr"] + s["downward_fraction"] - 1) < 1e-9
    if name == "outdoor-roadway-60w-4000k.ies":  # an LED luminaire whose declared lumens are its output
        assert abs(integrated / 9155.7 - 1) < 0.01
    if s["declared_lm"] is not None:
        assert 0.3 < s["lor"] <= 1.0 + 1e-3   # the luminaire emits less than its lamps
    if "declared_lorl" in s:                 # EULUMDAT states its LOR: ours agrees within 1 % (points)
        assert abs(s["lor"] * 100 - s["declared_lorl"]) < 1.0
    with capsys.disabled():
        lor = "n/a (absolute)" if s["declared_lm"] is None else f"{s['lor']:.4f}"
        print(f"\n  {name}: declared {s['declared_lm']} lm, integrated {integrated:.1f} lm, LOR {lor}")


def test_ldt_lamp_sets_are_alternatives():
    one = resolve_profile("philips-townguide-two-sets.ldt", shared("ies"))
    two = resolve_profile("philips-townguide-two-sets.ldt#2", shared("ies"))
    assert one.meta["declared_lm"] == 9408.0 and two.meta["declared_lm"] == 10080.0
    # the same relative distribution, scaled by each set's flux
    assert two.meta["integrated_lm"] / one.meta["integrated_lm"] == pytest.approx(10080 / 9408, rel=1e-12)
    np.testing.assert_allclose(one.candela, two.candela, rtol=1e-12)


# ----------------------------------------------------------------------------- symmetry

V = np.array([0, 5, 15, 30, 45, 60, 70, 80, 90.0])


def quad_sym(v, h):
    """An intensity with both mirror symmetries (about C0–C180 and C90–C270)."""
    t, p = np.radians(v)[None, :], np.radians(h)[:, None]
    return 100 + 300 * np.sin(t) ** 2 * np.cos(p) ** 2 + 40 * np.cos(t)


def c0_sym(v, h):  # mirror about the C0–C180 plane only: I(φ) = I(-φ)
    t, p = np.radians(v)[None, :], np.radians(h)[:, None]
    return quad_sym(v, h) + 80 * np.sin(t) * np.cos(p)


def c90_sym(v, h):  # mirror about the C90–C270 plane only: I(φ) = I(180° - φ)
    t, p = np.radians(v)[None, :], np.radians(h)[:, None]
    return quad_sym(v, h) + 80 * np.sin(t) * np.sin(p)


def random_dirs(n=4000, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0, math.pi, n), rng.uniform(0, 2 * math.pi, n)


@pytest.mark.parametrize("h_part, fn", [
    (np.arange(0, 91, 15.0), quad_sym),
    (np.arange(0, 181, 15.0), c0_sym),
    (np.arange(90, 271, 15.0), c90_sym),
    (np.array([0.0]), lambda v, h: quad_sym(v, np.zeros(1))),
])
def test_ies_symmetries_equal_the_unfolded_file(tmp_path, h_part, fn):
    h_full = np.arange(0, 361, 15.0)
    (tmp_path / "part.ies").write_text(ies_text(V, h_part, fn(V, h_part)))
    full = fn(V, h_full) if len(h_part) > 1 else np.repeat(fn(V, np.zeros(1)), len(h_full), axis=0)
    (tmp_path / "full.ies").write_text(ies_text(V, h_full, full))
    a, b = read_ies(tmp_path / "part.ies"), read_ies(tmp_path / "full.ies")
    th, ph = random_dirs()
    np.testing.assert_allclose(a.intensity(th, ph), b.intensity(th, ph), rtol=1e-12, atol=1e-15)
    assert a.meta["integrated_lm"] == pytest.approx(b.meta["integrated_lm"], rel=1e-12)


@pytest.mark.parametrize("isym, fn", [(1, None), (2, c0_sym), (3, c90_sym), (4, quad_sym)])
def test_ldt_symmetries_equal_the_unfolded_file(tmp_path, isym, fn):
    c = np.arange(0, 360, 15.0)
    mc = len(c)
    g = V
    if isym == 1:
        full = np.repeat(quad_sym(g, np.zeros(1)), mc, axis=0)
        stored = full[:1]
    else:
        full = fn(g, c)
        idx = {2: np.arange(mc // 2 + 1), 3: (3 * mc // 4 + np.arange(mc // 2 + 1)) % mc,
               4: np.arange(mc // 4 + 1)}[isym]
        stored = full[idx]
    (tmp_path / "part.ldt").write_text(ldt_text(isym, c, g, stored))
    (tmp_path / "full.ldt").write_text(ldt_text(0, c, g, full))
    a, b = read_ldt(tmp_path / "part.ldt"), read_ldt(tmp_path / "full.ldt")
    th, ph = random_dirs(seed=isym)
    np.testing.assert_allclose(a.intensity(th, ph), b.intensity(th, ph), rtol=1e-12, atol=1e-15)
    # cd/klm × lamp flux / 1000: the declared 5000 lm and the file's LOR give the output
    assert b.meta["declared_lm"] == 5000.0


def test_vertical_ranges(tmp_path):
    h = np.array([0.0])
    for v in (np.arange(0, 91, 10.0), np.arange(90, 181, 10.0), np.arange(0, 181, 10.0)):
        (tmp_path / "v.ies").write_text(ies_text(v, h, np.full((1, len(v)), 100.0)))
        p = read_ies(tmp_path / "v.ies")
        inside = (math.radians(v[0]) + 0.01, math.radians(v[-1]) - 0.01)
        assert all(p.intensity(t, 0.0) > 0 for t in inside)
        outside = [t for t in (math.radians(v[0]) - 0.01, math.radians(v[-1]) + 0.01) if 0 <= t <= math.pi]
        assert all(p.intensity(t, 0.0) == 0 for t in outside)


def test_multiplier_ballast_and_absolute(tmp_path):
    v, h = np.arange(0, 91, 10.0), np.array([0.0])
    base = np.full((1, len(v)), 100.0)
    (tmp_path / "a.ies").write_text(ies_text(v, h, base))
    (tmp_path / "b.ies").write_text(ies_text(v, h, base, multiplier=2.5).replace("\n1 1 50\n", "\n0.8 1 50\n"))
    (tmp_path / "c.ies").write_text(ies_text(v, h, base, lumens=-1))
    a, b, c = (read_ies(tmp_path / f"{k}.ies") for k in "abc")
    assert b.meta["integrated_lm"] == pytest.approx(a.meta["integrated_lm"] * 2.5 * 0.8, rel=1e-12)
    assert c.meta["declared_lm"] is None and summary(c)["declared_lm"] is None
    assert a.meta["declared_lm"] == 1000.0


def test_tilt_include_is_read(tmp_path):
    v, h = np.arange(0, 91, 10.0), np.array([0.0])
    text = ies_text(v, h, np.full((1, len(v)), 100.0), tilt="INCLUDE")
    text = text.replace("TILT=INCLUDE\n", "TILT=INCLUDE\n1\n3\n0 45 90\n1.0 0.9 0.5\n")
    (tmp_path / "t.ies").write_text(text)
    (tmp_path / "lamps.csv").write_text("id,x,y,z,flux_lm,profile,tilt_deg\nA,0,0,8,,t.ies,45\nB,0,0,8,,t.ies,0\n")
    prof = read_ies(tmp_path / "t.ies")
    assert prof.meta["tilt"]["factors"] == [1.0, 0.9, 0.5]
    lamps = load_lamps(tmp_path / "lamps.csv", np.zeros(2), "isotropic")
    assert lamps.flux[0] == pytest.approx(0.9 * lamps.flux[1]) and lamps.flux[1] == pytest.approx(
        prof.meta["integrated_lm"])


# ----------------------------------------------------------------------------- sampling

def sampled_profiles():
    yield "isotropic", isotropic()
    yield "cosine:3", cosine(3)
    if SHARED_DATA.exists():
        for name in ("outdoor-roadway-60w-4000k.ies", "rab-prt70-posttop.ies", "synthetic-road-son-t-250w.ldt"):
            yield name, resolve_profile(name, SHARED_DATA / "ies")


@pytest.mark.parametrize("name, prof", list(sampled_profiles()))
def test_sampling_follows_intensity(name, prof):
    n = 4_000_000
    u = np.random.default_rng(11).random((n, 4))
    theta, phi = prof.sample(u)
    pdf = prof.pdf(theta, phi)
    assert np.all(pdf > 0)
    # E[1/pdf] = 4π: the sampler covers the whole sphere (a 1 % uniform share does it)
    assert np.mean(1 / pdf) == pytest.approx(4 * math.pi, rel=0.01)
    # and the estimator of flux ∫ I dω = E[I/pdf] is right
    assert np.mean(prof.intensity(theta, phi) / pdf) == pytest.approx(1.0, rel=0.01)
    if prof.kind != 2:
        return
    t = prof.table
    # the cell probabilities are the cells' share of ∫ I sin θ, checked by independent quadrature
    th_e, ph_e = t.theta, t.phi
    x, w = np.polynomial.legendre.leggauss(6)
    tq = (0.5 * np.diff(th_e)[:, None] * x + 0.5 * (th_e[:-1] + th_e[1:])[:, None])
    pq = (0.5 * np.diff(ph_e)[:, None] * x + 0.5 * (ph_e[:-1] + ph_e[1:])[:, None])
    wt = 0.5 * np.diff(th_e)[:, None] * w
    wp = 0.5 * np.diff(ph_e)[:, None] * w
    cells = np.einsum("ia,jb,iajb->ij", wt * np.sin(tq), wp,
                      prof.intensity(tq[:, :, None, None], pq[None, None, :, :]))
    np.testing.assert_allclose(t.cell_prob, cells / cells.sum(), rtol=1e-6, atol=1e-12)
    # histogram of the profile-following draws against it: chi-square over cells (pooled where few
    # are expected); the uniform share is told apart by u0 as in the sampler
    follow = u[:, 0] >= DEFENSIVE
    theta, phi, n = theta[follow], phi[follow], int(follow.sum())
    i = np.clip(np.searchsorted(th_e, theta, side="right") - 1, 0, len(th_e) - 2)
    j = np.clip(np.searchsorted(ph_e, phi, side="right") - 1, 0, len(ph_e) - 2)
    counts = np.bincount(i * (len(ph_e) - 1) + j, minlength=t.cell_prob.size)
    expected = t.cell_prob.ravel() * n
    order = np.argsort(expected)
    big = expected[order] >= 20
    obs = np.append(counts[order][big], counts[order][~big].sum())
    exp = np.append(expected[order][big], expected[order][~big].sum())
    keep = exp > 0
    chi2 = ((obs[keep] - exp[keep]) ** 2 / exp[keep]).sum()
    assert stats.chi2.sf(chi2, keep.sum() - 1) > 1e-3, f"{name}: chi2 {chi2:.0f} for {keep.sum() - 1} dof"


# ----------------------------------------------------------------------------- bad files

GOOD_V, GOOD_H = np.arange(0, 91, 30.0), np.array([0.0, 90.0])


def good_ies():
    return ies_text(GOOD_V, GOOD_H, np.full((2, 4), 100.0))


@pytest.mark.parametrize("mutate, message, line", [
    (lambda t: t[: t.rindex("100.000000")], "file ends early", 9),
    (lambda t: t.replace("1 1000.0 1.0 4 2", "1 1000.0 1.0 3 2"), "numbers after the candela table", 9),
    (lambda t: t.replace("1 1000.0 1.0 4 2", "1 1000.0 1.0 5 2"), "file ends early", 9),
    (lambda t: t.replace("100.000000 100.000000\n", "100.000000 abc\n", 1), "'abc' is not a number", 8),
    (lambda t: t.replace("100.000000 100.000000\n", "100.000000 -3\n", 1), "negative candela", 8),
    (lambda t: t.replace("1 1000.0 1.0 4 2 1 2", "1 1000.0 1.0 4 2 3 2"), "photometric type A", 4),
    (lambda t: t.replace("1 1000.0 1.0 4 2 1 2", "1 1000.0 1.0 4 2 2 2"), "photometric type B", 4),
    (lambda t: t.replace("TILT=NONE", "TILT=lamp.tlt"), "tilt file not found", 3),
    (lambda t: t.replace("TILT=NONE\n", ""), "no TILT= line", None),
    (lambda t: t.replace("0 30 60 90", "0 60 30 90"), "must increase", 6),
])
def test_bad_ies_files_name_file_and_line(tmp_path, mutate, message, line):
    f = tmp_path / "bad.ies"
    f.write_text(mutate(good_ies()))
    with pytest.raises(NightbakeError) as e:
        read_ies(f)
    assert message in str(e.value) and e.value.where == str(f)
    assert e.value.line == line, str(e.value)


def good_ldt():
    return ldt_text(1, np.array([0.0]), GOOD_V, np.full((1, 4), 100.0))


@pytest.mark.parametrize("mutate, message, line", [
    (lambda t: t[: t.rindex("100.000000")], "file ends early", 50),
    (lambda t: t + "100\n", "lines after the intensity table", 52),
    (lambda t: t.replace("\n100.000000\n", "\nabc\n", 1), "'abc' is not a number", 48),
    (lambda t: t.replace("\n100.000000\n", "\n-5\n", 1), "negative luminous intensity", 48),
    (lambda t: t.replace("nightbake test\n1\n1\n", "nightbake test\n1\n7\n"), "Isym = 7", 3),
])
def test_bad_ldt_files_name_file_and_line(tmp_path, mutate, message, line):
    f = tmp_path / "bad.ldt"
    f.write_text(mutate(good_ldt()))
    with pytest.raises(NightbakeError) as e:
        read_ldt(f)
    assert message in str(e.value) and e.value.where == str(f)
    assert e.value.line == line, str(e.value)


# ----------------------------------------------------------------------------- use in the pipeline

def test_flux_rule_in_lamps_csv(tmp_path):
    v, h = np.arange(0, 91, 10.0), np.array([0.0])
    (tmp_path / "p.ies").write_text(ies_text(v, h, np.full((1, len(v)), 100.0)))
    (tmp_path / "lamps.csv").write_text("id,x,y,z,flux_lm,profile\nA,0,0,8,,p.ies\nB,0,0,8,5000,p.ies\n")
    lamps = load_lamps(tmp_path / "lamps.csv", np.zeros(2), "isotropic")
    prof = lamps.profiles[0]
    assert lamps.flux[0] == pytest.approx(prof.meta["integrated_lm"])  # empty: the file's own output
    assert lamps.flux[1] == 5000.0                                      # given: the luminaire's output
    # the lamp's intensity integrates to its flux
    t, p = np.meshgrid((np.arange(900) + 0.5) * math.pi / 900, (np.arange(8) + 0.5) * math.pi / 4, indexing="ij")
    d = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), -np.cos(t)], -1)
    total = (lamps.intensity(1, d) * np.sin(t)).sum() * (math.pi / 900) * (math.pi / 4)
    assert total == pytest.approx(5000.0, rel=1e-3)


def test_real_asymmetric_optic_turns_with_azimuth():
    prof = resolve_profile("aec-italo1-s05.ies", shared("ies"))
    grid = Grid(-35.0, -35.0, 0.5, 140, 140)

    def bake(az):
        lamps = Lamps(("L",), np.array([[0.0, 0.0, 8.0]]), np.array([8000.0]), np.zeros(1, np.int32), (prof,),
                      np.array([az]), np.zeros(1))
        return aerial_map(lamps, grid, 30.0)

    l0, l90 = bake(0.0), bake(90.0)
    assert not np.allclose(l0, np.rot90(l0, 2), rtol=0.05)  # the pattern is asymmetric...
    np.testing.assert_allclose(np.rot90(l0, -1), l90, rtol=1e-4, atol=1e-6 * l0.max())  # ...and turns with it


def test_profile_command(tmp_path):
    f = shared("ies/outdoor-roadway-60w-4000k.ies")
    r = subprocess.run([sys.executable, "-m", "nightbake", "profile", str(f), "--json", "--plot",
                        str(tmp_path / "polar.png")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    for key in ("declared_lm", "integrated_lm", "lor", "downward_fraction", "ulor"):
        assert key in info
    assert info["declared_lm"] == 9155.7 and abs(info["ulor"] + info["downward_fraction"] * info["lor"] - info["lor"]) < 1e-9
    assert (tmp_path / "polar.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = tmp_path / "bad.ies"
    bad.write_text("IESNA:LM-63-2002\nTILT=NONE\n1 2 3\n")
    r = subprocess.run([sys.executable, "-m", "nightbake", "profile", str(bad)], capture_output=True, text=True)
    assert r.returncode == 2 and "bad.ies:3" in r.stderr and "Traceback" not in r.stderr
