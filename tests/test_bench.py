"""The benchmarks' generated scenes: deterministic, and the sizes they promise."""

import math

import numpy as np
import pytest

from nightbake.config import load_scene
from nightbake.core.geometry import load_buildings
from nightbake.core.lamps import load_lamps
from nightbake.studies.bench import _compose_growth, big_city, lookup_error, machine_scaling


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


def test_the_direct_light_benchmark_counts_the_points_it_times():
    from nightbake.studies.bench import bench_direct

    lines = []
    rows = bench_direct(say=lines.append, quick=True)
    assert [r["estimator"] for r in rows] == ["gather (cold)", "gather (warm)", "photons"]
    assert all(r["seconds"] > 0 and r["points"] > 0 for r in rows)
    # the gather's points: 40 lamps' floor discs at 0.25 m, 4 samples each, and facade texels within reach
    floor = 40 * math.pi * 30.0**2 / 0.25**2 * 4
    assert rows[0]["points"] > floor and rows[0]["points"] == rows[1]["points"]
    assert any(line.startswith("points: floor") for line in lines)


def test_the_aerial_benchmark_times_every_size_against_numpy():
    from nightbake.studies.bench import bench_bake

    lines = []
    rows = bench_bake(say=lines.append, quick=True)
    assert [(r["lamps"], r["size"]) for r in rows] == [(1000, 1024)] * 4 + [(100, 1024)]
    assert rows[0]["seconds"] > 0 and rows[0]["numpy_seconds_scaled"] > 0
    assert [r.get("profile") for r in rows] == [None, "resampled 64", "resampled 256", "no table", "map alone"]
    coarse, fine = rows[1]["error"], rows[2]["error"]
    assert 0 < fine["p99"] < coarse["p99"] < 0.05 and 0 < fine["of_peak"] < coarse["of_peak"]
    assert any("numpy (baseline)" in line for line in lines)


def test_a_lookups_error_is_relative_where_the_street_is_lit():
    exact = np.array([[0.5, 2.0], [4.0, 10.0]], np.float32)  # 0.5 lux is below LIT_LUX: not counted
    got = np.array([[0.9, 2.2], [4.0, 9.0]], np.float32)
    err = lookup_error(got, exact)
    assert err["median"] == pytest.approx(0.1, rel=1e-6) and err["max"] == pytest.approx(0.1, rel=1e-6)
    assert err["of_peak"] == pytest.approx(0.1, rel=1e-6)
    assert exact[0, 0] == 0.5 and got[0, 0] == np.float32(0.9)  # its inputs are left as they were
    assert lookup_error(exact * 0, exact * 0)["of_peak"] == 0.0


def test_machine_scaling_times_one_process_then_two_at_once():
    probes = machine_scaling(runs=2, work={"cpu": 300_000, "memory": 4})
    assert set(probes) == {"cpu", "memory"}
    for one, two in probes.values():
        # seconds of the probe alone and of two at once; how they compare is the machine's (the benchmark
        # prints it), so a test holds them to no ratio: CI drew 0.17 s alone and 0.12 s for two at once
        assert 0 < one < 10 and 0 < two < 10, (one, two)


def test_the_compose_growth_point_renders_a_view_of_the_untraced_sample_city():
    # a view of lamps no one traced shows L_remaining: the point bakes it before the clock starts
    assert 0 < _compose_growth(57_600) < 60


def test_the_work_split_over_two_processes_writes_what_one_process_writes(tmp_path):
    # work_scaling's halves must do the same work as its single pass, or its speed-up means nothing
    from nightbake.studies.bench import _city_stage, work_scaling

    big_city(tmp_path / "scene", 300)
    for stage in ("preprocess", "bake L", "bake facades"):
        _city_stage(stage, str(tmp_path))
    scene, out = str(tmp_path / "scene" / "scene.toml"), str(tmp_path / "out")
    s = load_scene(scene)
    lamps = load_lamps(s.lamps.file, s.origin, s.lamps.default_profile).ids[100:106]
    one, two = work_scaling(scene, out, list(lamps))
    assert 0 < one < 60 and 0 < two < 60, (one, two)

    def written(folder: str) -> dict:
        root = tmp_path / folder
        return {p.relative_to(root).as_posix(): p.read_bytes() for sub in ("improved", "cache")
                for p in (root / sub).rglob("*") if p.is_file()}

    alone = written("out-work-one")
    assert sum(name.startswith("improved/lamps/") for name in alone) == len(lamps)
    assert {**written("out-work-half0"), **written("out-work-half1")} == alone


def _warn_and_return(x):
    import warnings

    from nightbake.errors import NightbakeWarning

    warnings.warn(f"xatlas hung {x} times", NightbakeWarning, stacklevel=1)
    return x + 1


def test_a_benchmark_process_says_its_warnings_as_the_command_line_does(capfd):
    """A stage run in a fresh process, or a task in a pool of them, prints "warning: …", not Python's
    file, line and source."""
    from nightbake.studies.bench import fresh_processes, in_fresh_process

    assert in_fresh_process(_warn_and_return, 1) == 2
    with fresh_processes(2) as pool:
        assert list(pool.map(_warn_and_return, [3, 4, 5])) == [4, 5, 6]
    err = capfd.readouterr().err
    assert all(f"warning: xatlas hung {x} times" in err for x in (1, 3, 4, 5))
    assert "NightbakeWarning" not in err and "warnings.warn" not in err
