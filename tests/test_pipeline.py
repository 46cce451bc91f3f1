"""End to end on tiny scenes: outputs, manifest, skipping, atomic writes, and compose in cd/m²."""

import json
import math
import os
import time

import numpy as np
import pytest

from nightbake import pipeline
from nightbake.stages.bake import aerial_map
from nightbake.config import load_scene
from nightbake.core.imageio import read_exr, write_png
from nightbake.store import manifest as M
from nightbake.store.manifest import SCHEMA, sha256_file, stored_parts
from nightbake.core.raster import Grid

from conftest import write_camera, write_scene

LAMPS = [dict(id="a", x=1000.0, y=2000.0, z=8.0, flux_lm=10000.0, profile="cosine:2"),
         dict(id="b", x=1020.0, y=2005.0, z=6.0, flux_lm=5000.0, profile="isotropic")]


@pytest.fixture
def scene(tmp_path):
    folder = tmp_path / "city"
    folder.mkdir()
    rng = np.random.default_rng(0)
    write_png(folder / "ortho.png", rng.integers(0, 255, (40, 60, 3), dtype=np.uint8))
    night = np.zeros((32, 32, 3), np.uint8)
    night[16:] = rng.integers(60, 255, (16, 32, 3))
    write_png(folder / "night.png", night)
    write_camera(folder / "down.json", position=[1000.0, 2000.0, 50.0], look_at=[1000.0, 2000.0, 0.0],
                 up=[0, 1, 0], fov_deg=20, width=33, height=33)
    extra = ('[floor]\northophoto = "ortho.png"\nbounds = [970.0, 1980.0, 1060.0, 2040.0]\n'
             '[night]\nphoto = "night.png"\n[compose]\ncameras = ["down.json"]\n')
    return write_scene(folder, LAMPS, boxes=[(1030, 1990, 1040, 2000, 12)], names=["blk/a"], extra=extra,
                       origin=(1000.0, 2000.0))


def test_run_writes_outputs_and_manifest(scene, tmp_path):
    out = tmp_path / "out"
    ws = pipeline.Workspace(load_scene(scene), out)
    result = pipeline.run_all(ws)
    m = json.loads((out / "manifest.json").read_text())
    assert m["schema"] == SCHEMA and m["versions"]["numpy"]
    roles = {r: (rel, rec) for rel, rec in m["inputs"].items() for r in rec["roles"]}
    assert roles["scene"][0] == "scene.toml" and roles["lamps"][0] == "lamps.csv"
    for role in ("scene", "lamps", "mesh", "orthophoto", "night_photo"):
        rel, rec = roles[role]
        assert rec["sha256"] == sha256_file(scene.parent / rel) and rec["size"] == (scene.parent / rel).stat().st_size
    assert m["parameters"]["aerial"]["r_max_m"] == 30.0
    for name, rec in m["outputs"].items():
        stored = stored_parts(rec)
        if stored is not None:  # a map in tiles or pages: each part with a file holds its hash, the others none
            parts, file_of = stored
            assert parts and all(sha256_file(out / rec["path"] / file_of(t)) == sha if sha is not None else
                                 not (out / rec["path"] / file_of(t)).exists() for t, (_, sha) in parts.items()), name
        else:
            assert sha256_file(out / rec["path"]) == rec["sha256"], name
    L = m["outputs"]["L"]
    assert L["units"] == "lux" and L["channels"] == ["Y"] and L["transform"]["row0"] == "ymin"
    assert set(m["stages"]) >= {"preprocess", "bake", "compose:down"}
    assert all(s["seconds"] >= 0 for s in m["stages"].values())
    assert [p.name for p in result.views] == ["down.png"] and result.views[0].is_file()
    assert not list(out.rglob("*.partial-*"))
    # L on disk is the map of the grid its transform describes
    grid = Grid.from_transform(L["transform"])
    np.testing.assert_array_equal(ws.load("L"), aerial_map(ws.lamps, grid, 30.0))
    assert L["transform"]["min_world"][0] == grid.x0 + 1000.0


def test_the_floor_domain_is_read_from_the_manifest_not_the_lamp_grid(scene, tmp_path):
    out = tmp_path / "out"
    pipeline.run_preprocess(pipeline.Workspace(load_scene(scene), out))
    grid = json.loads((out / "lamp_grid.json").read_text())
    m = json.loads((out / "manifest.json").read_text())
    assert m["outputs"]["lamp_grid"]["domain_local"] == grid["domain_local"]
    (out / "lamp_grid.json").write_text(json.dumps({**grid, "domain_local": [0, 0, 1, 1]}))
    assert pipeline.Workspace(load_scene(scene), out).domain == tuple(grid["domain_local"])
    del m["outputs"]["lamp_grid"]["domain_local"]  # a folder of an earlier version: the grid's
    (out / "manifest.json").write_text(json.dumps(m))
    assert pipeline.Workspace(load_scene(scene), out).domain == (0, 0, 1, 1)


def test_unchanged_stages_are_skipped(scene, tmp_path):
    out = tmp_path / "out"
    pipeline.run_all(pipeline.Workspace(load_scene(scene), out))
    first = json.loads((out / "manifest.json").read_text())
    pipeline.run_all(pipeline.Workspace(load_scene(scene), out))
    again = json.loads((out / "manifest.json").read_text())
    assert {k: v["status"] for k, v in again["stages"].items()} == {k: "skipped" for k in first["stages"]}
    # a new aerial texel re-bakes L (and recomposes) but keeps the preprocessed scene
    pipeline.run_all(pipeline.Workspace(load_scene(scene, {"aerial": {"texel_m": 0.25}}), out))
    third = json.loads((out / "manifest.json").read_text())
    assert third["stages"]["preprocess"]["status"] == "skipped"
    assert third["stages"]["bake"]["status"] == "done" and third["stages"]["compose:down"]["status"] == "done"
    assert third["outputs"]["L"]["transform"]["texel_m"] == 0.25


def test_a_run_with_nothing_to_do_reads_no_output_to_check_it(scene, tmp_path, monkeypatch):
    """Every output's hash is checked by a stat of its file (FileHashes), not by reading it again, once a
    command has hashed it after it was written."""
    def run_later(seconds: float) -> None:  # a command run that much later
        monkeypatch.setattr(M.FileHashes, "clock", staticmethod(lambda: time.time_ns() + int(seconds * 1e9)))
        pipeline.run_all(pipeline.Workspace(load_scene(scene), out))

    out = tmp_path / "out"
    pipeline.run_all(pipeline.Workspace(load_scene(scene), out))
    read, real = [], M.sha256_file
    monkeypatch.setattr(M, "sha256_file", lambda p: read.append(p) or real(p))
    run_later(10)  # the files hashed as they were written are hashed again, once
    read.clear()
    run_later(20)
    again = json.loads((out / "manifest.json").read_text())
    assert set(v["status"] for v in again["stages"].values()) == {"skipped"} and read == []
    tile = next((out / "aerial_L").glob("r*_c*.exr"))
    links = {p for p in out.rglob("*.exr") if p.stat().st_ino == tile.stat().st_ino}  # L_remaining's tile too
    (out / "copy").write_bytes(tile.read_bytes())
    os.replace(out / "copy", tile)  # another file of the same bytes in its place (the links' ctime moves)
    run_later(30)
    assert len(links) == 2 and sorted(read) == sorted(links)  # each read once to learn it is unchanged


def test_interrupted_write_leaves_previous_file(scene, tmp_path, monkeypatch):
    out = tmp_path / "out"
    ws = pipeline.Workspace(load_scene(scene), out)
    pipeline.run_all(ws)
    before = {p.name: p.read_bytes() for p in (out / "aerial_L").iterdir()}
    def crash(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr("nightbake.workspace.write_exr", lambda path, *a, **k: _partial_then(path, crash))
    ws2 = pipeline.Workspace(load_scene(scene, {"aerial": {"texel_m": 0.25}}), out)
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_bake(ws2)
    assert {p.name: p.read_bytes() for p in (out / "aerial_L").iterdir()} == before
    assert pipeline.Workspace(load_scene(scene), out).manifest.outputs_intact(["L"])
    assert not list(out.rglob("*.partial-*"))


def _partial_then(path, fail):
    from nightbake.core.imageio import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_bytes(b"half an EXR")
        fail()


def test_compose_floor_luminance_is_rho_e_over_pi(tmp_path):
    """Camera straight down at a lone lamp's foot over a constant floor: L = ρ E / π exactly."""
    folder = tmp_path / "flat"
    scene = write_scene(folder, [dict(id="a", x=0.0, y=0.0, z=8.0, flux_lm=12000.0, profile="cosine:3")],
                        extra="[floor]\nalbedo = 0.25\n[compose]\nsky_cd_m2 = 0.0\n")
    cam = write_camera(folder / "down.json", position=[0.0, 0.0, 5.0], look_at=[0.0, 0.0, 0.0], up=[0, 1, 0],
                       fov_deg=30, width=31, height=31)
    ws = pipeline.Workspace(load_scene(scene), tmp_path / "out")
    pipeline.run_preprocess(ws)
    pipeline.run_bake(ws)
    pipeline.run_compose(ws, cam, trace=False)  # the aerial path: E from L
    img = read_exr(tmp_path / "out" / "views" / "down.exr")
    assert img.shape == (31, 31, 3) and np.isfinite(img).all() and img.min() >= 0
    # the centre pixel sees the floor right below the lamp, a corner of four L texels whose
    # centres lie 0.25·√2 m away: bilinear lookup gives E there, E = I0 cos^(N+3)θ / h²
    cos_t = 8.0 / math.hypot(8.0, 0.25 * math.sqrt(2))
    e = 12000.0 * 4 / (2 * math.pi) * cos_t**6 / 8.0**2
    assert img[15, 15, 0] == pytest.approx(0.25 * e / math.pi, rel=1e-5)
    # lamp head hidden (it is behind the camera): the image falls off away from the centre
    assert img[15, 0, 0] < img[15, 15, 0]
