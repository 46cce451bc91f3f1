"""The speed–accuracy study on a small scene (--quick): its outputs and their consistency."""

import csv

import numpy as np

from nightbake.sources.samplecity import generate
from nightbake.studies.trade import GATHER, PHOTONS, cells, pareto, run_trade


def test_quick_trade_study(tmp_path):
    scene = generate(tmp_path / "city")
    # the studied lamp (the heart of the city's best-lit street) gets a measured profile, which the
    # resampled lookup of L reads
    lamps = scene.parent / "lamps.csv"
    lamps.write_text(lamps.read_text().replace("6.0,3500,isotropic", "6.0,3500,profiles/street-8m.ies"))
    lines = []
    rows = run_trade(scene, tmp_path / "bench", quick=True, say=lines.append)
    for name in ("trade.csv", "trade.md", "trade.png", "aerial_error.png"):
        assert (tmp_path / "bench" / name).stat().st_size > 100
    with open(tmp_path / "bench" / "trade.csv") as f:
        table = list(csv.DictReader(f))
    assert len(table) == len(rows) and {"seconds", "rmse_lux", "nrmse", "nrmse_cell", "e_avg", "e_min", "u0",
                                        "facade_nrmse", "peak_mb"} <= set(table[0])
    by = {(r.knob, r.value): r for r in rows}
    # more photons, less error; the gather far better than both; every number finite
    photons = [by[(PHOTONS, "photons 2,000")], by[(PHOTONS, "photons 20,000")]]
    gather = [by[(GATHER, "gather 1")], by[(GATHER, "gather 4")]]
    assert photons[1].rmse_lux < photons[0].rmse_lux
    assert gather[1].nrmse < 0.01 and gather[1].nrmse < 0.2 * photons[1].nrmse
    assert gather[1].facade_nrmse < 0.2 * photons[1].facade_nrmse
    assert all(np.isfinite([r.seconds, r.rmse_lux, r.e_avg, r.u0]).all() for r in rows)
    # the facade twin of L is closer to the gathered facades than the paper's dimming of L
    twin, paper = by[("aerial only", "L, facades unoccluded")], by[("aerial only", "L, facades paper")]
    assert twin.facade_nrmse < paper.facade_nrmse
    # L read through the coarse resampled table: the exact L's error and the lookup's, about 1 % of E
    resampled = by[("aerial only", "L resampled 64²")]
    assert twin.nrmse < resampled.nrmse < 0.05
    front = pareto(rows)
    others = [r for r in rows if r.knob != "reference"]
    assert front and all(not (o.seconds < f.seconds and o.rmse_lux < f.rmse_lux) for f in front for o in others)
    assert rows[0].knob == "reference" and rows[0].rmse_lux == 0.0
    md = (tmp_path / "bench" / "trade.md").read_text()
    assert "Recommended" in md and "preview" in md and "facades" in md and "resampled table" in md
    assert "the None reference" not in md  # the scene's own reference, presets swept or not
    assert any(line.startswith("reference (direct)") for line in lines)


def test_cells_ignore_buildings():
    a = np.ones((8, 8))
    a[:4, :4] = np.nan
    c = cells(a, 4)
    assert np.isnan(c[0, 0]) and (c[1] == 1).all()


def test_study_scene_keeps_the_lamps_of_any_valid_csv(tmp_path):
    """Columns in any order, quoted cells, profile files outside the CSV's folder."""
    from nightbake.config import load_scene
    from nightbake.core.lamps import load_lamps
    from nightbake.photometry.write import street_luminaire_ies
    from nightbake.studies.trade import study_scene

    (tmp_path / "profiles").mkdir()
    (tmp_path / "profiles" / "s.ies").write_text(street_luminaire_ies("S", 5000.0, 0.8))
    scene_dir = tmp_path / "scene"
    scene_dir.mkdir()
    (scene_dir / "lamps.csv").write_text('flux_lm,"id",x,y,z,profile\n'
                                         '5000,"A",0,0,8,../profiles/s.ies\n'
                                         '"4000",B,10,0,8,isotropic\n'
                                         '3000,"C, the corner",20,0,8,"../profiles/s.ies"\n')
    (scene_dir / "scene.toml").write_text('[scene]\nname = "t"\norigin = [0.0, 0.0]\n[lamps]\nfile = "lamps.csv"\n')
    user = load_scene(scene_dir)
    study = load_scene(study_scene(user, ["A", "C, the corner"], tmp_path / "study"))
    want = load_lamps(user.lamps.file, user.origin, user.lamps.default_profile)
    got = load_lamps(study.lamps.file, study.origin, study.lamps.default_profile)
    assert got.ids == ("A", "C, the corner")
    keep = [want.index_of(i) for i in got.ids]
    np.testing.assert_array_equal(got.position, want.position[keep])
    np.testing.assert_array_equal(got.flux, want.flux[keep])
    for a, b in zip(got.profile_index, want.profile_index[keep]):
        assert got.profiles[a].meta.get("path") == want.profiles[b].meta.get("path") is not None
