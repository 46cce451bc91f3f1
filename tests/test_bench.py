"""The benchmarks' generated scenes: deterministic, and the sizes they promise."""

from nightbake.config import load_scene
from nightbake.core.geometry import load_buildings
from nightbake.core.lamps import load_lamps
from nightbake.studies.bench import big_city


def test_big_city_has_n_lamps_and_about_n_over_1_2_buildings(tmp_path):
    for n in (100, 1000):
        scene = load_scene(big_city(tmp_path / f"c{n}", n))
        lamps = load_lamps(scene.lamps.file, scene.origin, scene.lamps.default_profile)
        blocks = load_buildings(scene.buildings.mesh, scene.origin).block_names
        assert 0.9 * n <= len(lamps) <= n and 0.7 <= len(blocks) / (n / 1.2) <= 1.3
        assert (lamps.position[:, 2] >= 6).all() and (lamps.position[:, 2] <= 10).all()
    big_city(tmp_path / "again", 1000)
    for name in ("lamps.csv", "city.ply", "scene.toml"):
        assert (tmp_path / "again" / name).read_bytes() == (tmp_path / "c1000" / name).read_bytes()
