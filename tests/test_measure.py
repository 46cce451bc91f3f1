"""nightbake measure: the grid convention, NaN inside buildings, the street metrics, saving."""

import json
import subprocess
import sys

import numpy as np
import pytest

from nightbake import pipeline
from nightbake.stages.bake import lamp_illuminance
from nightbake.config import load_scene
from nightbake.errors import NightbakeError

from conftest import write_scene


@pytest.fixture
def ws(tmp_path):
    scene = write_scene(tmp_path / "s", [dict(id="A", x=1000.0, y=500.0, z=8.0, flux_lm=9000.0, profile="cosine:2"),
                                         dict(id="B", x=1015.0, y=500.0, z=8.0, flux_lm=9000.0, profile="cosine:2")],
                        boxes=[(1004, 495, 1008, 505, 9)], names=["b/0"], origin=(1000.0, 500.0),
                        extra="[photons]\nper_lamp = 60000\n")
    w = pipeline.Workspace(load_scene(scene), tmp_path / "out")
    pipeline.run_preprocess(w)
    return w


def test_aerial_window_is_the_closed_form(ws):
    m = pipeline.run_measure(ws, (990.0, 490.0, 1030.0, 510.0), 0.5, "aerial")
    assert m.lux.shape == (40, 80)                               # rows: y from ymin, columns: x from xmin
    xs, ys = m.grid.centres()
    assert xs[0] == pytest.approx(-9.75) and ys[0] == pytest.approx(-9.75)
    expect = sum(lamp_illuminance(ws.lamps, i, xs[None, :], ys[:, None], 30.0) for i in range(2))
    inside = np.isnan(m.lux)
    assert inside.sum() == 8 * 20                                # the 4 × 10 m building at 0.5 m texels
    np.testing.assert_allclose(m.lux[~inside], expect[~inside], rtol=1e-4)
    s = m.summary()
    assert s["e_min"] <= s["e_avg"] <= s["e_max"] and s["u0"] == pytest.approx(s["e_min"] / s["e_avg"])
    assert s["flux_lm"] == pytest.approx(np.nansum(m.lux) * 0.25, rel=1e-6)


def test_photons_agree_with_aerial_away_from_the_building(ws):
    win = (985.0, 485.0, 1000.0, 515.0)  # west of lamp A, with the building behind it
    assert pipeline.run_measure(ws, win, 0.25, "aerial").lamps == ("A", "B")  # both reach the window
    a = pipeline.run_measure(ws, win, 0.25, "photons", ["A"])
    b = pipeline.run_measure(ws, win, 0.25, "aerial", ["A"])
    assert abs(a.summary()["flux_lm"] / b.summary()["flux_lm"] - 1) < 0.01
    # east of the building, lamp A is in its shadow: photons see less than the unoccluded aerial
    win = (1008.5, 497.0, 1010.0, 503.0)
    a = pipeline.run_measure(ws, win, 0.25, "photons", ["A"])
    b = pipeline.run_measure(ws, win, 0.25, "aerial", ["A"])
    assert a.summary()["e_avg"] < 0.2 * b.summary()["e_avg"]


def test_bad_windows(ws):
    with pytest.raises(NightbakeError, match="xmin < xmax"):
        pipeline.run_measure(ws, (10.0, 0.0, 5.0, 1.0), 0.5, "aerial")
    with pytest.raises(NightbakeError, match="--source"):
        pipeline.run_measure(ws, (0.0, 0.0, 5.0, 1.0), 0.5, "moon")
    with pytest.raises(NightbakeError, match="no lamp"):
        pipeline.run_measure(ws, (0.0, 0.0, 5.0, 1.0), 0.5, "aerial", ["Z"])


def test_measure_command_saves_npy_exr_csv(ws, tmp_path):
    for ext in ("npy", "exr", "csv"):
        f = tmp_path / f"grid.{ext}"
        r = subprocess.run([sys.executable, "-m", "nightbake", "measure", str(tmp_path / "s"), "--out",
                            str(tmp_path / "out"), "--window", "990", "490", "1030", "510", "--texel", "1",
                            "--source", "aerial", "--save", str(f)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        info = json.loads(r.stdout)
        assert set(info) >= {"e_avg", "e_min", "e_max", "u0", "flux_lm"} and f.is_file()
    grid = np.load(tmp_path / "grid.npy")
    assert grid.shape == (20, 40) and grid.dtype == np.float32 and np.isnan(grid).sum() == 4 * 10
    rows = np.loadtxt(tmp_path / "grid.csv", delimiter=",", skiprows=1)
    assert rows.shape == (800, 3) and rows[0, 0] == pytest.approx(990.5) and rows[0, 1] == pytest.approx(490.5)
