"""Staleness: after each edit of a scene the outputs equal a fresh run's into an empty folder, and only
the work that depends on the edit is redone (the manifest's stage records say which).

The scene: lamps A (its own IES file), B and C (one shared IES file) among three buildings, one of them
glass (so photons are traced besides the gathered direct light), and a far lamp D that no close camera
needs; a close street camera and a high one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nightbake.core.geometry import load_building_tiles
from nightbake.core.imageio import read_exr, read_image
from nightbake.photometry.write import street_luminaire_ies
from nightbake.store.manifest import Manifest

from conftest import cli, ies_text, write_camera, write_scene

BOXES = [(4.0, 4.0, 10.0, 10.0, 12.0), (-10.0, 4.0, -4.0, 10.0, 9.0), (4.0, -14.0, 10.0, -8.0, 15.0)]
NAMES = ["b/0", "b/1", "b/glass"]
EXTRA = """[aerial]
r_max_m = 20.0

[photons]
per_lamp = 20000

[cache]
capacity_lamps = 16

[compose]
cameras = ["street.json", "high.json"]
"""


def lamps(**a) -> list[dict]:
    """A, B, C near the street camera, D far away; ``a`` overrides A's columns."""
    rows = [dict(id="A", x=0.0, y=0.0, z=8.0, flux_lm=6000.0, profile="a.ies", dimming=1.0),
            dict(id="B", x=12.0, y=0.0, z=8.0, flux_lm=5000.0, profile="shared.ies", dimming=1.0),
            dict(id="C", x=-12.0, y=0.0, z=8.0, flux_lm=5000.0, profile="shared.ies", dimming=1.0),
            dict(id="D", x=60.0, y=0.0, z=8.0, flux_lm=5000.0, profile="isotropic", dimming=1.0)]
    rows[0].update(a)
    return rows


# A's profile, and the file that replaces it: another distribution (a change of lumens alone is a flux)
A_IES = street_luminaire_ies("A", 6000.0, 0.85)
A_IES_NEW = ies_text([0.0, 30.0, 60.0, 90.0], [0.0], [[900.0, 800.0, 300.0, 0.0]], lumens=3000.0)


def make_scene(folder: Path, rows: list[dict], boxes=BOXES, names=NAMES, a_ies: str = A_IES) -> Path:
    scene = write_scene(folder, rows, boxes=boxes, names=names, extra=EXTRA)
    (folder / "a.ies").write_text(a_ies)
    (folder / "shared.ies").write_text(street_luminaire_ies("SHARED", 5000.0, 0.8))
    write_camera(folder / "street.json", position=[0, -15, 1.7], look_at=[0, 0, 2], width=48, height=32)
    write_camera(folder / "high.json", position=[0, -60, 80], look_at=[0, 0, 0], width=48, height=32)
    return scene


def nightbake(*args) -> None:
    r = cli(*args, "--quiet")
    assert r.exit_code == 0, r.output


def products(out: Path) -> dict[str, tuple[Path, str]]:
    """Every output the manifest records: name → (path, sha256)."""
    m = Manifest(out)
    return {name: (m.output_path(name), rec.sha256) for name, rec in m.outputs.items()}


def assert_same_outputs(out: Path, fresh: Path, rtol: float = 0.0) -> None:
    """The outputs of ``out`` equal those of ``fresh``: byte for byte, or within ``rtol`` of the largest
    value of each map (PNG views within one level)."""
    a, b = products(out), products(fresh)
    assert sorted(a) == sorted(b)
    for name, (path, sha) in a.items():
        if sha == b[name][1]:
            continue
        assert rtol > 0, f"{name}: {path.name} differs from a fresh run's"
        if path.is_dir():  # a tiled map: tile by tile, a tile without a file is zeros
            pairs = {}
            for tile in sorted({p.name for p in path.glob("*.exr")} | {p.name for p in b[name][0].glob("*.exr")}):
                x, y = (read_exr(q / tile) if (q / tile).is_file() else None for q in (path, b[name][0]))
                pairs[tile] = (np.zeros_like(y) if x is None else x), (np.zeros_like(x) if y is None else y)
            scale = max([float(np.abs(y).max()) for _, y in pairs.values()] + [1e-30])
            for tile, (x, y) in pairs.items():
                np.testing.assert_allclose(x, y, rtol=0, atol=rtol * scale, err_msg=f"{name} {tile}")
        elif path.suffix == ".exr":
            x, y = read_exr(path), read_exr(b[name][0])
            scale = max(float(np.nanmax(np.abs(y))), 1e-30)
            np.testing.assert_allclose(x, y, rtol=0, atol=rtol * scale, err_msg=name)
        elif path.suffix == ".png":
            d = np.rint(255 * np.abs(read_image(path) - read_image(b[name][0])))
            assert d.max() <= 1, f"{name}: differs by {d.max()} levels"
        else:
            pytest.fail(f"{name}: {path.name} differs from a fresh run's")


def fresh_run(scene: Path, tmp: Path, tag: str) -> Path:
    out = tmp / f"fresh-{tag}"
    nightbake("run", scene, "--out", out)
    return out


def stage(out: Path, name: str):
    return Manifest(out).stages[name]


def test_every_edit_gives_a_fresh_runs_outputs_and_redoes_only_its_work(tmp_path):
    folder = tmp_path / "scene"
    scene = make_scene(folder, lamps())
    out = tmp_path / "out"
    nightbake("run", scene, "--out", out)
    assert sorted(stage(out, "trace").detail["traced_lamps"]) == ["A", "B", "C"]  # D is far from the street

    # one lamp's flux ×2: nothing preprocessed, nothing traced, A's cached maps rescaled
    make_scene(folder, lamps(flux_lm=12000.0))
    nightbake("run", scene, "--out", out)
    assert stage(out, "preprocess").status == "skipped"
    t = stage(out, "trace").detail
    assert t["traced_lamps"] == [] and t["rescaled"] == 1
    assert_same_outputs(out, fresh_run(scene, tmp_path, "flux"))

    # one lamp moved 5 m: the lamp grid is remade (not the geometry), only A is traced
    make_scene(folder, lamps(flux_lm=12000.0, x=5.0))
    nightbake("run", scene, "--out", out)
    made = stage(out, "preprocess").detail["made"]
    assert made == {"prepared": False, "lamp_grid": True}
    assert stage(out, "trace").detail["traced_lamps"] == ["A"]
    assert_same_outputs(out, fresh_run(scene, tmp_path, "moved"))

    # A's profile file replaced in place: only A is traced
    make_scene(folder, lamps(flux_lm=12000.0, x=5.0), a_ies=A_IES_NEW)
    nightbake("run", scene, "--out", out)
    assert stage(out, "preprocess").status == "skipped"
    assert stage(out, "trace").detail["traced_lamps"] == ["A"]
    assert_same_outputs(out, fresh_run(scene, tmp_path, "profile"))

    # one building removed from the mesh: the geometry is remade and every close lamp traced again
    make_scene(folder, lamps(flux_lm=12000.0, x=5.0), boxes=BOXES[::2], names=NAMES[::2], a_ies=A_IES_NEW)
    nightbake("run", scene, "--out", out)
    assert stage(out, "preprocess").detail["made"]["prepared"] is True
    assert sorted(stage(out, "trace").detail["traced_lamps"]) == ["A", "B", "C"]
    assert_same_outputs(out, fresh_run(scene, tmp_path, "building"))

    # a [photons] setting changed: every close lamp traced again, the geometry kept
    scene.write_text(scene.read_text().replace("per_lamp = 20000", "per_lamp = 20000\ngather_samples = 9"))
    nightbake("run", scene, "--out", out)
    assert stage(out, "preprocess").status == "skipped"
    assert sorted(stage(out, "trace").detail["traced_lamps"]) == ["A", "B", "C"]
    fresh = fresh_run(scene, tmp_path, "setting")
    assert_same_outputs(out, fresh)

    # a one-off override keeps the cache: the default compose after it traces nothing
    nightbake("trace", scene, "--out", out, "--photons", "5000", "--lamps", "A,B,C")
    assert sorted(stage(out, "trace").detail["traced_lamps"]) == ["A", "B", "C"]
    nightbake("compose", scene, "--out", out, "--camera", folder / "street.json")
    nightbake("compose", scene, "--out", out, "--camera", folder / "high.json")
    assert stage(out, "compose:street").detail["traced_lamps"] == []
    assert_same_outputs(out, fresh)


def test_a_lamp_colour_edit_recolours_the_views_and_traces_nothing(tmp_path):
    folder = tmp_path / "scene"
    scene = make_scene(folder, lamps())
    out = tmp_path / "out"
    nightbake("run", scene, "--out", out)
    before = products(out)

    # A becomes a sodium lamp: its light is tinted, the maps (lux) stay, nothing is traced again
    make_scene(folder, lamps(spectrum="hps"))
    nightbake("run", scene, "--out", out)
    assert stage(out, "preprocess").status == "skipped"
    assert stage(out, "trace").detail["traced_lamps"] == []
    now = products(out)
    assert now["view:street:png"][1] != before["view:street:png"][1]
    assert now["I_floor"][1] == before["I_floor"][1] and now["L"][1] == before["L"][1]
    assert "L_remaining:hps" in now and "L_remaining:neutral" in now
    assert_same_outputs(out, fresh_run(scene, tmp_path, "hps"))

    # A's colour from an SPD file, then the file edited in place
    spd = folder / "a.csv"
    wl = np.arange(380.0, 781.0, 5.0)
    spd.write_text("wavelength_nm,power\n" + "".join(f"{w:g},{1.0 + (w > 600)}\n" for w in wl))
    make_scene(folder, lamps(spectrum="a.csv"))
    nightbake("run", scene, "--out", out)
    reddish = products(out)["view:street:png"][1]
    spd.write_text("wavelength_nm,power\n" + "".join(f"{w:g},{1.0 + (w < 480)}\n" for w in wl))
    nightbake("run", scene, "--out", out)
    assert stage(out, "trace").detail["traced_lamps"] == []
    assert products(out)["view:street:png"][1] != reddish
    assert_same_outputs(out, fresh_run(scene, tmp_path, "spd"))

    # one spectrum again: the per-spectrum maps go, the outputs are a fresh run's
    make_scene(folder, lamps())
    nightbake("run", scene, "--out", out)
    assert not any(":" in name for name in products(out) if name.startswith("L"))
    assert_same_outputs(out, fresh_run(scene, tmp_path, "grey"))


def test_dimming_rescales_the_cache_to_a_fresh_trace(tmp_path):
    folder = tmp_path / "scene"
    scene = make_scene(folder, lamps())
    out = tmp_path / "out"
    nightbake("run", scene, "--out", out)
    make_scene(folder, lamps(dimming=0.37))
    nightbake("run", scene, "--out", out)
    t = stage(out, "trace").detail
    assert t["traced_lamps"] == [] and t["rescaled"] == 1
    # maps are linear in flux: rescaled maps equal traced ones to float32 precision
    assert_same_outputs(out, fresh_run(scene, tmp_path, "dimmed"), rtol=1e-6)


def test_improved_maps_do_not_depend_on_the_order_lamps_were_traced(tmp_path):
    folder = tmp_path / "scene"
    scene = make_scene(folder, lamps())
    one, two = tmp_path / "one", tmp_path / "two"
    nightbake("trace", scene, "--out", one, "--lamps", "A,B,C,D")
    nightbake("trace", scene, "--out", two, "--lamps", "D")
    nightbake("trace", scene, "--out", two, "--lamps", "C,A")
    nightbake("trace", scene, "--out", two, "--lamps", "B")
    a, b = products(one), products(two)
    improved = [n for n in a if n.startswith(("I_", "L_remaining"))]
    assert "I_floor" in improved and any(n.startswith("I_facade") for n in improved)
    for name in improved:
        assert a[name][1] == b[name][1], name


def test_an_interrupted_cache_page_is_traced_again(tmp_path):
    """A floor page torn by a kill (its hash no longer the manifest's) is dropped and its lamps traced."""
    folder = tmp_path / "scene"
    scene = make_scene(folder, lamps())
    out = tmp_path / "out"
    nightbake("run", scene, "--out", out)
    page = next((out / "cache").glob("floor_page_*.exr"))
    page.write_bytes(page.read_bytes()[:100])
    nightbake("run", scene, "--out", out)
    assert sorted(stage(out, "trace").detail["traced_lamps"]) == ["A", "B", "C"]
    assert_same_outputs(out, fresh_run(scene, tmp_path, "torn"))


def test_a_share_deleted_by_hand_is_made_again(tmp_path):
    """Its lamp is kept from the cache (which holds A, B, C) without tracing: the outputs are a fresh run's."""
    folder = tmp_path / "scene"
    scene = make_scene(folder, lamps())
    out = tmp_path / "out"
    nightbake("run", scene, "--out", out)
    shares = sorted((out / "improved" / "lamps").glob("*.npz"))
    assert len(shares) == 3
    shares[0].unlink()
    nightbake("run", scene, "--out", out)
    assert stage(out, "trace").detail["traced"] == 0 and shares[0].is_file()
    assert_same_outputs(out, fresh_run(scene, tmp_path, "share"))


def test_removing_every_building_leaves_no_stale_facade_maps(tmp_path):
    folder = tmp_path / "scene"
    scene = make_scene(folder, lamps())
    out = tmp_path / "out"
    nightbake("run", scene, "--out", out)
    assert any(n.startswith("I_facade") for n in products(out))
    scene.write_text(scene.read_text().replace('[buildings]\nmesh = "buildings.glb"\n', ""))
    nightbake("run", scene, "--out", out)
    assert not any("facade" in n for n in products(out))
    assert not list(out.rglob("facade_*.exr")) and not list(out.rglob("page_*.exr"))
    assert_same_outputs(out, fresh_run(scene, tmp_path, "bare"))


def test_another_opencl_device_remakes_every_kernel_made_map(tmp_path, monkeypatch):
    """A kernel's low bits are its compiler's: after a change of OpenCL platform, device or driver, L, its
    facade twin and every traced lamp are made again (the prepared geometry is kept), as a fresh run."""
    from nightbake.device import runtime

    def part_keys(out: Path) -> dict[str, str]:
        """The key of every tile of L and every page of its facade twin."""
        info = {n: Manifest(out).outputs[n].info for n in ("L", "L_facade")}
        return {f"{n} {part}": key for n, i in info.items() for part, (key, _) in i[i["kind"]].items()}

    scene = make_scene(tmp_path / "scene", lamps())
    out = tmp_path / "out"
    nightbake("run", scene, "--out", out)
    before = part_keys(out)
    was = runtime.identity
    monkeypatch.setattr(runtime, "identity", lambda device: was(device) + " (driver update)")
    nightbake("run", scene, "--out", out)
    assert stage(out, "preprocess").status == "skipped"
    after = part_keys(out)
    assert sorted(after) == sorted(before) == ["L 0_0", "L_facade 0_1"]
    assert all(after[p] != before[p] for p in before)  # every tile and page baked again
    assert sorted(stage(out, "trace").detail["traced_lamps"]) == ["A", "B", "C"]
    assert_same_outputs(out, fresh_run(scene, tmp_path, "device"))


def test_the_stored_floor_masks_follow_the_floor_texel_and_the_geometry(tmp_path):
    folder, out = tmp_path / "scene", tmp_path / "out"
    finer = "per_lamp = 20000\nfloor_texel_m = 0.125"
    seen = []
    for tag, edit in (("first", None), ("texel", {}), ("building", dict(boxes=BOXES[::2], names=NAMES[::2]))):
        scene = make_scene(folder, lamps(), **(edit or {}))
        if edit is not None:  # a finer floor texel, then also a building removed
            scene.write_text(scene.read_text().replace("per_lamp = 20000", finer))
        nightbake("run", scene, "--out", out)
        folders = list((out / "masks").iterdir())
        # one folder of masks, of a key not seen before (the old ones removed), and a fresh run's outputs
        assert len(folders) == 1 and any(folders[0].glob("*.npz")) and folders[0].name not in seen
        seen.append(folders[0].name)
        if edit is not None:
            assert_same_outputs(out, fresh_run(scene, tmp_path, tag))


def test_the_aerial_lookup_rebakes_the_aerial_maps_alone(tmp_path):
    folder = tmp_path / "scene"
    scene = make_scene(folder, lamps())
    out = tmp_path / "out"
    nightbake("run", scene, "--out", out)
    exact = {name: sha for name, (_, sha) in products(out).items()}
    text = scene.read_text()
    for cells in (32, 64):
        resampled = f'r_max_m = 20.0\nlookup = "resampled"\nlookup_cells = {cells}'
        scene.write_text(text.replace("r_max_m = 20.0", resampled))
        nightbake("run", scene, "--out", out)
        assert stage(out, "preprocess").status == "skipped"
        assert stage(out, "trace").detail["traced_lamps"] == []
        assert products(out)["L"][1] != exact["L"]
        errors = stage(out, "bake").detail["lookup_error"]  # said, and recorded, per measured profile
        assert sorted(errors) == ["a.ies", "shared.ies"] and all(0 < e < 0.2 for e in errors.values()), errors
        assert_same_outputs(out, fresh_run(scene, tmp_path, f"cells{cells}"))
    scene.write_text(text)  # back to the exact lookup: the very outputs of the first run
    nightbake("run", scene, "--out", out)
    assert {name: sha for name, (_, sha) in products(out).items()} == exact


def test_the_geometry_tile_remakes_the_geometry_and_its_light(tmp_path):
    # a fourth block 60 m east, by lamp D: 50 m tiles put it in a tile of its own
    boxes, names = BOXES + [(56.0, 4.0, 62.0, 10.0, 10.0)], NAMES + ["far/0"]
    folder, out = tmp_path / "scene", tmp_path / "out"
    scene = make_scene(folder, lamps(), boxes=boxes, names=names)
    assert len(list(load_building_tiles(folder / "buildings.glb", np.zeros(2), 50.0))) == 2
    nightbake("run", scene, "--out", out)
    whole = products(out)
    views = {name: read_exr(whole[name][0]) for name in ("view:street:exr", "view:high:exr")}
    text = scene.read_text()
    scene.write_text(text.replace('mesh = "buildings.glb"', 'mesh = "buildings.glb"\ntile_m = 50.0'))
    nightbake("run", scene, "--out", out)
    assert stage(out, "preprocess").detail["made"]["prepared"] is True
    assert sorted(stage(out, "trace").detail["traced_lamps"]) == ["A", "B", "C"]
    assert products(out)["prepared"][1] != whole["prepared"][1]
    assert_same_outputs(out, fresh_run(scene, tmp_path, "tiles"))
    # no block crosses the tile edge: the same light as the city prepared whole
    for name, view in views.items():
        np.testing.assert_allclose(read_exr(products(out)[name][0]), view, rtol=1e-5, atol=1e-6, err_msg=name)
