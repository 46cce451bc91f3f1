"""EN 13201: calculation grids, classes, the roads file, exact point illuminance, and the report files."""

import csv
import json
import math

import numpy as np
import pytest

from nightbake.core import en13201
from nightbake.core.roads import load_roads
from nightbake.errors import NightbakeError

from conftest import cli, write_scene

FLUX, H = 12000.0, 8.0


def roads_file(folder, features) -> None:
    (folder / "roads.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": features}))


def road_line(coords, **props):
    return {"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords}, "properties": props}


def scene_with_roads(folder, lamps, features, boxes=None, mf=0.8):
    scene = write_scene(folder, lamps, boxes=boxes, names=None if boxes is None else [f"b/{k}" for k in range(len(boxes))],
                        extra=f'[roads]\nfile = "roads.geojson"\n[report]\nmaintenance_factor = {mf}\n')
    roads_file(folder, features)
    return scene


def test_points_along_and_across_follow_en_13201_3():
    np.testing.assert_allclose(en13201.points_along(30.0), 1.5 + 3.0 * np.arange(10))  # N = 10 for S ≤ 30 m
    d = 31.0 / 11  # S > 30 m: the smallest N with D ≤ 3 m
    np.testing.assert_allclose(en13201.points_along(31.0), d / 2 + d * np.arange(11))
    np.testing.assert_allclose(en13201.points_along(12.0), 0.6 + 1.2 * np.arange(10))
    np.testing.assert_allclose(en13201.points_across(7.0, 2), 3.5 * np.array([1 / 6, 1 / 2, 5 / 6, 7 / 6, 3 / 2, 11 / 6]))
    np.testing.assert_allclose(en13201.points_across(4.0, None), 4 / 3 * np.array([0.5, 1.5, 2.5]))  # n ≥ 3
    np.testing.assert_allclose(en13201.points_across(6.1, None), 6.1 / 5 * (0.5 + np.arange(5)))  # d ≤ 1.5 m


def test_classes_p_cap_c_uniformity_and_best_class():
    p3 = en13201.P_CLASSES["P3"]
    assert en13201.meets(p3, 7.5, 1.5) and en13201.meets(p3, 11.25, 1.5)
    assert not en13201.meets(p3, 11.3, 1.5)  # more than 1.5 × the class's Ē
    assert not en13201.meets(p3, 8.0, 1.4)
    c2 = en13201.C_CLASSES["C2"]
    assert en13201.meets(c2, 20.0, 8.0) and not en13201.meets(c2, 25.0, 9.9)  # U0 0.396 < 0.40
    assert en13201.best_class(en13201.P_CLASSES, 40.0, 5.0) == "P1"  # the cap limits a declared class only
    assert en13201.best_class(en13201.P_CLASSES, 2.5, 0.5) == "P6"
    assert en13201.best_class(en13201.C_CLASSES, 16.0, 7.0) == "C3"
    assert en13201.best_class(en13201.C_CLASSES, 60.0, 10.0) is None


def test_a_single_lamp_straight_road_has_its_closed_form_at_every_grid_point(tmp_path):
    """An isotropic lamp 1.5 m beyond the edge of a 60 m, 7 m, two-lane road along x: two 30 m fields,
    10 × 6 points each, E = MF Φ/(4π) h / r³ at every one."""
    from nightbake.config import load_scene
    from nightbake.stages.report import evaluate
    from nightbake.workspace import Workspace

    lamp = dict(id="A", x=30.0, y=5.0, z=H, flux_lm=FLUX, profile="isotropic")
    scene = scene_with_roads(tmp_path, [lamp], [road_line([[0, 0], [60, 0]], name="test road", width=7.0, lanes=2,
                                                          **{"class": "P2"})])
    ws = Workspace(load_scene(scene), tmp_path / "out")
    (road,) = load_roads(ws.scene.roads.file, ws.scene.origin)
    from nightbake import pipeline

    pipeline.run_preprocess(ws)
    r = evaluate(road, ws.lamps, ws.device, ws.scene.aerial.r_max_m, 0.8)
    s = np.r_[1.5 + 3.0 * np.arange(10), 31.5 + 3.0 * np.arange(10)]
    t = np.array([-35, -21, -7, 7, 21, 35]) / 12.0
    want_xy = np.stack(np.meshgrid(s, t, indexing="ij"), -1).reshape(-1, 2)
    np.testing.assert_allclose(r.grid.points, want_xy, atol=1e-9)
    np.testing.assert_allclose(r.grid.spacings, [30.0, 30.0])
    r3 = ((want_xy[:, 0] - 30.0) ** 2 + (want_xy[:, 1] - 5.0) ** 2 + H**2) ** 1.5
    want = 0.8 * FLUX / (4 * math.pi) * H / r3
    np.testing.assert_allclose(r.e, want, rtol=1e-4)
    np.testing.assert_allclose(r.e_free, want, rtol=1e-4)
    avg, low, u0 = r.figures()
    assert avg == pytest.approx(want.mean(), rel=1e-4) and low == pytest.approx(want.min(), rel=1e-4)
    assert u0 == pytest.approx(want.min() / want.mean(), rel=1e-4)
    assert r.lamps == ["A"]
    assert r.verdict()[0] is en13201.meets(en13201.P_CLASSES["P2"], float(want.mean()), float(want.min()))


def test_a_building_shadow_fails_a_road_the_unoccluded_light_passes(tmp_path):
    """A tall block between the lamp and half the road: E drops there, L (unoccluded) does not see it."""
    from nightbake.config import load_scene
    from nightbake.stages.report import evaluate
    from nightbake.workspace import Workspace
    from nightbake import pipeline

    lamps = [dict(id="A", x=10.0, y=9.0, z=H, flux_lm=FLUX, profile="isotropic")]
    scene = scene_with_roads(tmp_path, lamps, [road_line([[0, 0], [20, 0]], width=4.0, kind="footway",
                                                         **{"class": "P5"})],
                             boxes=[(2.0, 4.0, 8.0, 6.0, 30.0)])
    ws = Workspace(load_scene(scene), tmp_path / "out")
    pipeline.run_preprocess(ws)
    (road,) = load_roads(ws.scene.roads.file, ws.scene.origin)
    r = evaluate(road, ws.lamps, ws.device, ws.scene.aerial.r_max_m, 1.0)
    dark = r.e < 0.5 * r.e_free
    assert dark.any() and (r.grid.points[dark, 0] < 8.5).all()  # the shadow falls behind the block only
    np.testing.assert_allclose(r.e[~dark], r.e_free[~dark], rtol=1e-12)
    assert r.verdict(free=True)[0] is True and r.verdict()[0] is False and r.shadowed_failure


def test_roads_file_errors_name_the_feature(tmp_path):
    path = tmp_path / "r.geojson"
    cases = [("{", "not JSON"), ('{"type": "Feature"}', "FeatureCollection"),
             (json.dumps({"type": "FeatureCollection", "features": [road_line([[0, 0], [5, 0]], name="x")]}),
              "feature 0 \\(x\\): a road line needs a width"),
             (json.dumps({"type": "FeatureCollection", "features": [road_line([[0, 0], [5, 0]], width=3,
                                                                               **{"class": "Q9"})]}), "Q9"),
             (json.dumps({"type": "FeatureCollection", "features": [road_line([[0, 0], [0, 0]], width=3)]}),
              "too few distinct points"),
             (json.dumps({"type": "FeatureCollection", "features": [road_line([[0, 0], [5, 0]], width=-2)]}),
              "width = -2"),
             (json.dumps({"type": "FeatureCollection", "features": [
                 {"type": "Feature", "geometry": {"type": "Point", "coordinates": [0, 0]}, "properties": {}}]}),
              "'Point'")]
    for text, message in cases:
        path.write_text(text)
        with pytest.raises(NightbakeError, match=message) as e:
            load_roads(path, np.zeros(2))
        assert e.value.where == str(path)


def test_report_writes_markdown_html_and_csv_of_every_road(tmp_path):
    lamps = [dict(id=f"L{k}", x=12.0 + 24 * k, y=5.0, z=H, flux_lm=FLUX, profile="cosine:2") for k in range(3)]
    area = {"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [[[0, 8], [20, 8], [20, 20], [0, 20],
                                                                                 [0, 8]]]},
            "properties": {"name": "square"}}
    scene = scene_with_roads(tmp_path, lamps, [road_line([[0, 0], [72, 0]], name="main", width=7.0, lanes=2,
                                                         **{"class": "C5"}),
                                               road_line([[0, -6], [72, -6]], name="walk", width=2.5, kind="footway",
                                                         **{"class": "M3"}), area])
    r = cli("report", scene, "--out", tmp_path / "out", "--quiet")
    assert r.exit_code == 0, r.output
    folder = tmp_path / "out" / "report"
    rows = list(csv.DictReader((folder / "roads.csv").open()))
    assert [row["name"] for row in rows] == ["main", "walk", "square"]
    for row in rows:
        assert float(row["E_avg"]) > 0 and 0 < float(row["U0"]) <= 1 and float(row["E_min"]) <= float(row["E_avg"])
    assert rows[1]["verdict"] == "M3: luminance class, not computed"
    assert rows[2]["verdict"].startswith("no class given; meets")
    md = (folder / "report.md").read_text()
    assert md.count("\n## ") == 3 and "![road 0](roads/0.png)" in md and (folder / "roads" / "2.png").is_file()
    page = (folder / "report.html").read_text()
    assert page.count("<section") == 3 and page.count("data:image/png;base64,") == 3 and "src='http" not in page
    r = cli("report", write_scene(tmp_path / "none", lamps), "--out", tmp_path / "o2")
    assert r.exit_code == 2 and "no [roads] file" in r.output
