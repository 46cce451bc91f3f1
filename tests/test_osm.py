"""OpenStreetMap import: the real Neukölln extract, the tag rules on a synthetic file, bad input."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from nightbake.sources import osm

from nightbake import pipeline
from nightbake.config import load_scene
from nightbake.errors import NightbakeError
from nightbake.core.geometry import INTERIOR, load_buildings
from nightbake.core.lamps import load_lamps

from conftest import shared

LAT0, LON0 = 52.48, 13.43
M_PER_DEG_LAT = 111_320.0


def ll(x, y):
    """Local metres → (lat, lon) near Neukölln (a flat-earth step is plenty for a test file)."""
    return LAT0 + y / M_PER_DEG_LAT, LON0 + x / (M_PER_DEG_LAT * math.cos(math.radians(LAT0)))


class OsmWriter:
    def __init__(self):
        self.nodes, self.ways, self.rels, self.next = [], [], [], 1

    def node(self, x, y, **tags):
        lat, lon = ll(x, y)
        nid = self.next
        self.next += 1
        self.nodes.append((nid, lat, lon, tags))
        return nid

    def way(self, pts, closed=True, **tags):
        ids = [self.node(x, y) for x, y in pts]
        wid = self.next
        self.next += 1
        self.ways.append((wid, ids + ([ids[0]] if closed else []), tags))
        return wid

    def rect(self, x0, y0, x1, y1, **tags):
        return self.way([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], **tags)

    def relation(self, members, **tags):
        rid = self.next
        self.next += 1
        self.rels.append((rid, members, tags))
        return rid

    def write(self, path):
        def tagxml(tags):
            return "".join(f'<tag k="{k}" v="{v}"/>' for k, v in tags.items())
        out = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6" generator="test">']
        out += [f'<node id="{i}" lat="{la:.9f}" lon="{lo:.9f}">{tagxml(t)}</node>' for i, la, lo, t in self.nodes]
        out += [f'<way id="{i}">' + "".join(f'<nd ref="{n}"/>' for n in nds) + tagxml(t) + "</way>"
                for i, nds, t in self.ways]
        out += [f'<relation id="{i}">' + "".join(f'<member type="way" ref="{r}" role="{role}"/>' for r, role in m)
                + tagxml(t) + "</relation>" for i, m, t in self.rels]
        path.write_text("\n".join(out + ["</osm>"]))
        return path


def tags(**kw):
    """OSM keys with colons: building_levels → building:levels."""
    return {k.replace("__", ":"): v for k, v in kw.items()}


def synthetic(path, lamps=True, buildings=True, broken=False):
    w = OsmWriter()
    w.way([(-100, 0), (100, 0)], closed=False, highway="residential")
    if buildings:
        w.rect(10, 10, 30, 25, **tags(building="yes", building__levels="4"))                    # 12 m
        w.rect(30, 10, 45, 25, **tags(building="yes", height="15 m"))                            # 15 m, touches
        w.rect(-40, 10, -25, 22, building="yes")                                                 # default 9 m
        w.rect(-60, 10, -45, 22, **tags(building="yes", building__levels="3", roof__levels="1",
                                        building__min_level="1"))                                # 3..12 m
        # an outline with two parts of its own heights
        w.rect(60, 10, 90, 30, **tags(building="yes", building__levels="2"))
        w.rect(60, 10, 75, 30, **tags(building__part="yes", height="20"))
        w.rect(75, 10, 90, 30, **tags(building__part="yes", building__levels="2", min_height="3"))
        # a courtyard block: a multipolygon with a hole
        outer = w.rect(-30, 40, 30, 80)
        inner = w.rect(-15, 52, 15, 68)
        w.relation([(outer, "outer"), (inner, "inner")], type="multipolygon", building="apartments",
                   **{"building:levels": "5"})
        if broken:
            w.relation([(outer, "outer"), (999999, "inner")], type="multipolygon", building="yes")
    if lamps:
        w.node(0, 4, highway="street_lamp", height="9")
        w.node(40, -4, highway="street_lamp", lamp_mount="bent_mast")
        w.node(-20, 4, highway="street_lamp", lamp_type="gas")
        w.node(-70, -4, highway="street_lamp", **{"light:method": "LED", "light:count": "2"})
        if buildings:
            w.node(20, 18, highway="street_lamp")  # inside the first building: dropped
    return w.write(path)


def test_tag_rules_on_a_synthetic_extract(tmp_path):
    scene = osm.import_osm(synthetic(tmp_path / "t.osm"), tmp_path / "scene", warn=(warnings := []).append)
    info = json.loads((tmp_path / "scene" / "import.json").read_text())
    assert info["epsg"] == 32633
    assert (info["buildings"], info["parts"], info["outlines_replaced_by_parts"], info["solids"]) == (6, 2, 1, 7)
    assert any("inside buildings" in w for w in warnings)
    s = load_scene(scene)
    b = load_buildings(s.buildings.mesh, s.origin)
    mesh = trimesh.load(str(s.buildings.mesh), force="scene")
    assert all(g.is_watertight and g.volume > 0 for g in mesh.geometry.values())  # closed, outward normals
    # heights by footprint centre (local = world - origin)
    centre = b.triangles.mean(axis=1)
    x0, y0 = s.origin

    def top_near(xm, ym):
        lat, lon = ll(xm, ym)
        from pyproj import Transformer
        ex, ey = Transformer.from_crs("EPSG:4326", "EPSG:32633", always_xy=True).transform(lon, lat)
        near = np.hypot(centre[:, 0] - (ex - x0), centre[:, 1] - (ey - y0)) < 6
        return b.triangles[near][..., 2].max(), b.triangles[near][..., 2].min()

    assert top_near(20, 17.5)[0] == pytest.approx(12.0)       # 4 levels × 3 m
    assert top_near(37.5, 17.5)[0] == pytest.approx(15.0)     # height = "15 m"
    assert top_near(-32.5, 16)[0] == pytest.approx(osm.DEFAULT_HEIGHT_M)
    assert top_near(-52.5, 16) == pytest.approx((12.0, 3.0))  # (3 + 1 roof) levels, from level 1
    assert top_near(67.5, 20)[0] == pytest.approx(20.0)       # the parts, not the 6 m outline
    assert top_near(82.5, 20) == pytest.approx((6.0, 3.0))
    assert (b.side == INTERIOR).any()                          # the hole is a courtyard
    # the parts and the outline touch nothing else; the first two buildings touch: one block
    lamps = load_lamps(s.lamps.file, s.origin, s.lamps.default_profile)
    assert len(lamps) == 4
    z = dict(zip(lamps.ids, lamps.position[:, 2]))
    fl = dict(zip(lamps.ids, lamps.flux))
    ids = sorted(lamps.ids, key=lambda i: int(i[1:]))
    assert [z[i] for i in ids] == [9.0, 8.0, osm.DEFAULT_LAMP_M, osm.DEFAULT_LAMP_M]
    assert [fl[i] for i in ids] == [8000.0, 8000.0, 1500.0, 14000.0]
    assert lamps.profiles[lamps.profile_index[lamps.index_of(ids[2])]].name == "isotropic"  # a gas lantern
    # every lamp beside the road faces it: its C90 direction points at the road
    from pyproj import Transformer
    tf = Transformer.from_crs("EPSG:4326", "EPSG:32633", always_xy=True)
    (ax, ay), (bx, by) = [tf.transform(ll(x, 0)[1], ll(x, 0)[0]) for x in (-100, 100)]
    a = np.array([ax - x0, ay - y0])
    t = np.array([bx - ax, by - ay]) / np.hypot(bx - ax, by - ay)
    for i in ids:
        k = lamps.index_of(i)
        p = lamps.position[k, :2]
        foot = a + ((p - a) @ t) * t
        c90 = math.radians(lamps.azimuth_deg[k] + 90)
        assert np.array([math.cos(c90), math.sin(c90)]) @ (foot - p) > 0.9 * np.hypot(*(foot - p))


def test_bad_and_thin_extracts(tmp_path):
    (tmp_path / "notosm.osm").write_text("this is not xml at all\n")
    with pytest.raises(NightbakeError) as e:
        osm.import_osm(tmp_path / "notosm.osm", tmp_path / "x")
    assert "notosm.osm" in str(e.value)
    warnings = []
    s = osm.import_osm(synthetic(tmp_path / "nob.osm", buildings=False), tmp_path / "nob", warn=warnings.append)
    assert any("no buildings" in w for w in warnings) and load_scene(s).buildings is None
    warnings = []
    s = osm.import_osm(synthetic(tmp_path / "nol.osm", lamps=False), tmp_path / "nol", warn=warnings.append)
    assert any("no street lamps" in w for w in warnings)
    ws = pipeline.Workspace(load_scene(s), tmp_path / "out")
    result = pipeline.run_all(ws)                           # a lamp-free scene still runs: a dark result
    assert [v.name for v in result.views] == ["aerial.png"]
    warnings = []
    osm.import_osm(synthetic(tmp_path / "br.osm", broken=True), tmp_path / "br", warn=warnings.append)
    assert any("1 building multipolygon" in w for w in warnings)
    r = subprocess.run([sys.executable, "-m", "nightbake", "import-osm", str(tmp_path / "notosm.osm"), "--out",
                        str(tmp_path / "y")], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_neukolln(tmp_path):
    src = shared("osm/neukolln.osm")
    warnings = []
    scene = osm.import_osm(src, tmp_path / "nk", warn=warnings.append)
    info = json.loads((tmp_path / "nk" / "import.json").read_text())
    # 126 building outlines + 83 building:part ways = the 209 buildings of the extract; 24 outlines are
    # drawn by their parts instead (not doubled), and the one building multipolygon has a member missing
    assert info["buildings"] + info["parts"] == 209
    assert info["solids"] == info["buildings"] + info["parts"] - info["outlines_replaced_by_parts"] == 185
    assert info["broken_multipolygons"] == 1 and info["lamps"] == 52
    mesh = trimesh.load(str(tmp_path / "nk" / "buildings.glb"), force="scene")
    assert len(mesh.geometry) == 185 and all(g.is_watertight for g in mesh.geometry.values())
    ws = pipeline.Workspace(load_scene(scene, {"photons": {"per_lamp": 20000}}), tmp_path / "out")
    result = pipeline.run_all(ws)
    assert sorted(v.name for v in result.views) == ["aerial.png", "street.png"]
    m = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert len(m["views"]["street"]["sources"]["cached"]) > 0
    # the roads the lamps light, for the EN 13201 report: Karl-Marx-Straße among them, all near a lamp
    import shapely

    from nightbake.core.roads import load_roads
    from nightbake.sources.osm import LIT_MARGIN_M

    roads = load_roads(ws.scene.roads.file, ws.scene.origin)
    assert len(roads) > 100 and "Karl-Marx-Straße" in {r.name for r in roads}
    assert {r.kind for r in roads} == {"carriageway", "footway"} and all(r.cls is None for r in roads)
    assert all(r.width > 0 and (r.lanes or 1) >= 1 for r in roads if not r.is_area)
    hull = shapely.convex_hull(shapely.multipoints(ws.lamps.position[:, :2])).buffer(LIT_MARGIN_M + 0.01)
    assert all(shapely.contains_xy(hull, r.coords[:, 0], r.coords[:, 1]).all() for r in roads)


@pytest.mark.parametrize("tags, spectrum", [
    ({"light:method": "high_pressure_sodium"}, "hps"), ({"light:method": "LED"}, "led-4000k"),
    ({"light:method": "LED", "light:colour": "warm white"}, "led-3000k"), ({"lamp_type": "gas"}, "incandescent"),
    ({"light:method": "low_pressure_sodium"}, "lps"), ({"light:colour": "orange"}, "hps"),
    ({"light:method": "metal-halide", "light:colour": "white"}, "metal-halide"), ({}, ""), ({"light:method": "?"}, ""),
])
def test_lamp_tags_name_a_spectrum(tags, spectrum):
    from nightbake.photometry.spectra import PRESETS
    from nightbake.sources.osm import lamp_spectrum

    assert lamp_spectrum(tags) == spectrum and (spectrum == "" or spectrum in PRESETS)
