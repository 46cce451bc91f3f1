"""The sample city: deterministic, and it holds what the demo needs."""

import hashlib

import numpy as np

from nightbake.config import load_camera, load_scene
from nightbake.core.geometry import GLASS, INTERIOR, load_buildings
from nightbake.core.lamps import load_lamps
from nightbake.photometry import TABLE
from nightbake.sources.samplecity import generate


def digest(folder):
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_sample_city_is_deterministic_and_complete(tmp_path):
    a = generate(tmp_path / "a")
    generate(tmp_path / "b")
    assert digest(tmp_path / "a") == digest(tmp_path / "b")
    scene = load_scene(a)
    lamps = load_lamps(scene.lamps.file, scene.origin, scene.lamps.default_profile)
    assert 40 <= len(lamps) <= 80
    assert lamps.position[:, 2].min() >= 6 and lamps.position[:, 2].max() <= 10
    assert any(p.kind == TABLE for p in lamps.profiles)  # a real-looking street optic
    b = load_buildings(scene.buildings.mesh, scene.origin)
    assert len(b.block_names) == 8                  # nine blocks, one of them a park
    assert (b.side == INTERIOR).any()               # courtyards
    assert (b.material == GLASS).sum() > 1000       # windows
    heights = b.triangles[..., 2].max(axis=1)
    assert heights.max() >= 27 and np.percentile(heights, 5) <= 12
    assert scene.floor.orthophoto is not None and scene.night.photo is not None
    cams = [load_camera(c, scene.origin) for c in scene.compose.cameras]
    assert [c.position[2] > scene.compose.close_height_m for c in cams] == [True, False, False]  # aerial, street, crossing


def test_sample_city_has_a_sodium_and_an_led_quarter_and_classed_roads(tmp_path):
    from nightbake.core.roads import load_roads
    from nightbake.sources.samplecity import EXTENT, ORIGIN

    scene = load_scene(generate(tmp_path / "c"))
    lamps = load_lamps(scene.lamps.file, scene.origin, scene.lamps.default_profile, scene.lamps.default_spectrum)
    west = lamps.position[:, 0] + scene.origin[0] - ORIGIN[0] < EXTENT / 2
    assert set(np.array(lamps.spectra)[west]) == {"hps"} and set(np.array(lamps.spectra)[~west]) == {"led-4000k"}
    roads = load_roads(scene.roads.file, scene.origin)
    assert len(roads) == 25 and {r.cls for r in roads} == {"C4", "P2", "P3", "P4"}
    assert sum(r.is_area for r in roads) == 1
