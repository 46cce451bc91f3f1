"""Exports: seamless lightmaps, the glTF scene, the GeoTIFF lux maps."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from nightbake.core.atlas import build_atlases
from nightbake.core.geometry import load_buildings
from nightbake.exports.lightmaps import GUTTER, decode, dilate, encode

from conftest import write_boxes


def bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """What an engine reads: bilinear with clamp-to-edge, texel centres at half-integers."""
    h, w = image.shape
    fx, fy = x - 0.5, y - 0.5
    x0, y0 = np.floor(fx).astype(int), np.floor(fy).astype(int)
    ax, ay = fx - x0, fy - y0
    out = 0.0
    for dx, dy, wt in ((0, 0, (1 - ax) * (1 - ay)), (1, 0, ax * (1 - ay)), (0, 1, (1 - ax) * ay), (1, 1, ax * ay)):
        out = out + wt * image[np.clip(y0 + dy, 0, h - 1), np.clip(x0 + dx, 0, w - 1)]
    return out


def test_bilinear_lookups_just_outside_every_chart_read_that_chart(tmp_path):
    # an L-shaped block and a courtyard ring: many charts of many shapes
    boxes = [(0, 0, 30, 8, 12), (0, 8, 8, 30, 9), (40, 0, 70, 4, 15), (40, 26, 70, 30, 15), (40, 4, 44, 26, 15),
             (66, 4, 70, 26, 15)]
    b = load_buildings(write_boxes(tmp_path / "b.glb", boxes), np.zeros(2))
    at = build_atlases(b, 0.5)
    value = (at.chart + 1).astype(np.float64)  # each chart its own constant
    value[at.chart < 0] = 0.0
    checked = 0
    for a in range(at.n_atlases):
        chart = at.image(at.chart, a)
        # every chart owns its gutter: grown by GUTTER texels, no two charts meet
        grown = sum(ndimage.binary_dilation(chart == c, np.ones((3, 3)), GUTTER).astype(int)
                    for c in np.unique(chart[chart >= 0]))
        assert grown.max() == 1
        img = dilate(at.image(value, a), chart >= 0)
        for t in np.flatnonzero(at.tri_atlas == a):
            uv = at.tri_uv[t].astype(np.float64)
            for k in range(3):
                p, q, r = uv[k], uv[(k + 1) % 3], uv[(k + 2) % 3]
                d = q - p
                n = np.array([d[1], -d[0]]) / max(np.hypot(*d), 1e-12)
                if np.dot(n, r - p) > 0:
                    n = -n  # outward, away from the third corner
                s = np.linspace(0.05, 0.95, 7)[:, None]
                pts = p + s * d + 0.5 * n
                got = bilinear(img, pts[:, 0], pts[:, 1])
                np.testing.assert_allclose(got, at.tri_chart[t] + 1.0, rtol=1e-12)  # the weights sum to 1 ± ulp
                checked += len(pts)
    assert checked > 1000


def test_lightmap_encoding_round_trips_to_8_bits():
    lux = np.array([[0.0, 0.01, 0.5], [3.0, 40.0, 100.0]])
    rgb = np.stack([lux, lux[::-1, ::-1], 0.5 * lux], axis=-1)
    for e in (rgb, lux):
        back = decode(encode(e, 100.0), 100.0)
        # sRGB's steepest step is at the top: 1/255 of the range, relatively finer in the dark
        want = e if e.ndim == 3 else np.repeat(e[..., None], 3, -1)
        np.testing.assert_allclose(back, want, atol=100.0 * (1 - (254 / 255) ** 2.4), rtol=0.02)
    assert encode(lux, 100.0)[1, 2, 0] == 255 and encode(lux, 100.0)[0, 0, 0] == 0


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """The staleness scene (three buildings, one glass; four lamps, two IES files, A and C sodium), run and
    exported."""
    from test_staleness import lamps, make_scene, nightbake

    tmp = tmp_path_factory.mktemp("export")
    rows = [{**lp, "spectrum": "hps" if lp["id"] in "AC" else "led-4000k"} for lp in lamps()]
    scene = make_scene(tmp / "scene", rows)
    scene.write_text(scene.read_text().replace('name = "test"', 'name = "test"\ncrs = "EPSG:32633"'))
    out = tmp / "out"
    nightbake("run", scene, "--out", out)
    nightbake("export", scene, "--out", out, "--format", "glb", "--format", "gltf", "--format", "geotiff",
              "--format", "html")
    return scene, out


def test_glb_lightmaps_read_back_through_texcoord_1(exported, tmp_path):
    import pygltflib

    from nightbake.config import load_scene
    from nightbake.core.imageio import read_exr
    from nightbake.exports.lightmaps import decode
    from nightbake.exports.readback import glb_accessor, glb_image
    from nightbake.light.lighting import view_colour
    from nightbake.workspace import Workspace

    scene, out = exported
    doc = pygltflib.GLTF2().load(str(out / "export" / "city.glb"))
    blob = doc.binary_blob()
    ws = Workspace(load_scene(scene), out)
    at, b = ws.prepared.atlases, ws.prepared.buildings
    light = view_colour(ws.light, close=True)
    root = doc.nodes[doc.scenes[0].nodes[0]]
    assert root.translation == [ws.scene.origin[0], 0.0, -ws.scene.origin[1]]
    checked = coloured = 0
    for mesh in doc.meshes:
        if mesh.name.startswith("floor"):
            continue
        for prim in mesh.primitives:
            lm = doc.materials[prim.material].extras["lightmap"]
            image = np.rint(255 * glb_image(doc, blob, doc.textures[lm["index"]].source, tmp_path)).astype(np.uint8)
            hdr = read_exr(out / "export" / lm["hdr"])
            pos = glb_accessor(doc, blob, prim.attributes.POSITION).reshape(-1, 3, 3)
            uv1 = glb_accessor(doc, blob, prim.attributes.TEXCOORD_1).reshape(-1, 3, 2)
            for t in range(0, len(pos), max(1, len(pos) // 5)):
                c = uv1[t].mean(axis=0) * [hdr.shape[1], hdr.shape[0]]
                x, y = int(c[0]), int(c[1])
                # the barycentre in the local frame, and the triangle there: E_total at that texel
                p_local = np.array([pos[t, :, 0].mean(), -pos[t, :, 2].mean(), pos[t, :, 1].mean()])
                k = np.argmin(np.abs(b.triangles.mean(axis=1) - p_local).sum(axis=1))
                a = at.tri_atlas[k]
                flat = at.offset[a] + y * at.width[a] + x
                if at.owner[flat] < 0:
                    continue  # a thin triangle whose barycentre lies in another's texel
                tri, uv, p = at.texel_points(np.array([flat]), b.triangles)
                want = light.surface(tri, uv[:, 0], uv[:, 1], p)[0]
                np.testing.assert_allclose(hdr[y, x], want, rtol=1e-6, atol=1e-9)
                np.testing.assert_allclose(decode(image[y, x], lm["scale_lux"]), want, rtol=0.03,
                                           atol=lm["scale_lux"] * 0.01)
                coloured += float(np.ptp(want) > 0.1 * want.max())
                checked += 1
    assert checked >= 10 and coloured >= 3  # sodium and LED light differ in colour


@pytest.mark.parametrize("name", ["city.glb", "city.gltf"])
def test_glb_passes_the_khronos_validator(exported, name):
    from nightbake.exports.gltf import validator_report

    report = validator_report(exported[1] / "export" / name)
    if report is None:
        pytest.skip("node or the gltf-validator package is absent (make test installs it where npm exists)")
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
    assert report["issues"]["numWarnings"] == 0, report["issues"]["messages"][:5]
    info = report["info"]
    assert info["totalVertexCount"] > 0 and info["hasTextures"]


def test_glb_lamps_are_punctual_lights_in_candela(exported):
    import pygltflib

    doc = pygltflib.GLTF2().load(str(exported[1] / "export" / "city.glb"))
    lights = doc.extensions["KHR_lights_punctual"]["lights"]
    by = {li["name"]: li for li in lights}
    assert sorted(by) == ["A", "B", "C", "D"]
    assert by["D"]["type"] == "point"  # isotropic: 5000 lm / 4π sr, LED light: white at the 4000 K white point
    np.testing.assert_allclose(by["D"]["color"], 1.0, rtol=1e-9)
    assert by["D"]["intensity"] == pytest.approx(5000 / (4 * np.pi), rel=1e-9)
    # sodium: orange, its largest component 1, the candela kept in the luminance of intensity × colour
    from nightbake.core.imageio import LUMA

    c = np.array(by["A"]["color"])
    assert c.max() == 1.0 and c[0] > c[1] > c[2]
    assert by["A"]["intensity"] * LUMA @ c == pytest.approx(by["C"]["intensity"] * LUMA @ np.array(by["C"]["color"])
                                                            * by["A"]["intensity"] / by["C"]["intensity"])
    assert by["B"]["type"] == "spot" and 0 < by["B"]["spot"]["outerConeAngle"] <= np.pi / 2
    ies = doc.extensions["EXT_lights_ies"]["lights"]
    assert all((exported[1] / "export" / x["uri"]).is_file() for x in ies)


def test_geotiff_has_the_crs_the_transform_and_the_floor_lux(exported):
    rasterio = pytest.importorskip("rasterio")

    from nightbake.config import load_scene
    from nightbake.core.imageio import read_exr
    from nightbake.workspace import Workspace

    scene, out = exported
    ws = Workspace(load_scene(scene), out)
    g = ws.aerial_lighting(remaining=False).grid
    with rasterio.open(out / "export" / "city_floor_lux.tif") as src:
        assert src.crs.to_epsg() == 32633
        ox, oy = ws.scene.origin
        assert src.transform.a == g.texel and src.transform.e == -g.texel_y
        assert (src.transform.c, src.transform.f) == (ox + g.x0, oy + g.y1)
        assert src.descriptions == ("E_total", "L", "I")
        e, lmap, imap = src.read(1)[::-1], src.read(2)[::-1], src.read(3)[::-1]
    # I holds the traced lamps A, B, C, though all three sit in the cache
    assert imap.max() > 0.1 * lmap.max()
    np.testing.assert_array_equal(lmap, ws.load("L"))
    tile = read_exr(out / "export" / "lightmaps" / "floor_0_0.exr")  # linear Rec.709, luminance = E_total
    from nightbake.core.imageio import LUMA

    np.testing.assert_allclose(e[:tile.shape[0], :tile.shape[1]], tile @ LUMA, rtol=1e-5, atol=1e-6)


def test_html_page_shows_the_glb_beside_it_with_nothing_from_the_network(exported):
    import re
    import shutil
    import subprocess

    folder = exported[1] / "export"
    page = (folder / "city.html").read_text()
    scripts = re.findall(r'<script src="([^"]+)"', page)
    assert scripts == ["nightbake-viewer.js"] and (folder / scripts[0]).stat().st_size > 100_000
    assert 'nightbakeViewer.start("city.glb")' in page and (folder / "city.glb").is_file()
    assert 'id="exposure" type="range"' in page
    assert not re.search(r"(src|href)=\"(https?:)?//", page)  # nothing loaded from elsewhere
    bundle = (folder / scripts[0]).read_text()
    assert "OrbitControls" in bundle or "orbit" in bundle.lower()
    assert not re.search(r"import\(|fetch\([\"']https?:", bundle)
    if shutil.which("node"):  # the bundle parses as a classic script
        r = subprocess.run(["node", "--check", str(folder / scripts[0])], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr


def test_the_glb_read_back_renders_the_composed_view(exported, tmp_path):
    """An engine's view of the glb (lightmaps on TEXCOORD_1, unlit) against compose's view of the output
    folder, from the street camera, on the diffuse surfaces both see."""
    from conftest import cli
    from nightbake.config import load_scene
    from nightbake.core.imageio import LUMA, read_exr
    from nightbake.exports.readback import load_glb

    scene, out = exported
    png = tmp_path / "street.png"
    r = cli("render-glb", out / "export" / "city.glb", "--camera", scene.parent / "street.json", "--out", png)
    assert r.exit_code == 0, r.output
    glb = read_exr(png.with_suffix(".exr")) @ LUMA
    view = read_exr(out / "views" / "street.exr") @ LUMA
    g = load_glb(out / "export" / "city.glb")
    assert g.lamps.shape == (4, 3)
    np.testing.assert_array_equal(g.origin, load_scene(scene).origin)
    lit = (view > 0.05 * np.percentile(view, 99)) & (view < 1e3) & (glb < 1e3)
    rel = np.abs(glb[lit] - view[lit]) / view[lit]
    assert lit.sum() > 200
    print(f"{lit.sum()} pixels; glb/view relative difference median {np.median(rel):.4f}, "
          f"75th percentile {np.percentile(rel, 75):.4f}")
    assert np.median(rel) < 0.03 and np.percentile(rel, 75) < 0.1
