"""The LRU atlas cache: capacity, eviction order, persistence, and its record in the manifest."""

import json

import numpy as np

from nightbake import pipeline
from nightbake.config import load_scene
from nightbake.core.imageio import read_exr

from conftest import write_scene

LAMPS = [dict(id=f"L{i}", x=float(10 * i), y=0.0, z=8.0, flux_lm=8000.0, profile="cosine:2") for i in range(5)]


def ws_for(tmp_path, capacity, photons=20000):
    scene = write_scene(tmp_path / "s", LAMPS, boxes=[(12, 4, 30, 12, 10)], names=["b/0"],
                        extra=f"[cache]\ncapacity_lamps = {capacity}\n[photons]\nper_lamp = {photons}\n")
    ws = pipeline.Workspace(load_scene(scene), tmp_path / "out")
    pipeline.run_preprocess(ws)
    return ws


def test_lru_eviction_and_state(tmp_path):
    ws = ws_for(tmp_path, capacity=3)
    ws.ensure_traced(["L0", "L1", "L2"])
    ws.ensure_traced(["L0"])          # a hit: L0 becomes the most recently used
    ws.ensure_traced(["L3"])          # full: the least recently used (L1) leaves
    c = json.loads((tmp_path / "out" / "manifest.json").read_text())["cache"]
    assert c["lru"] == ["L2", "L0", "L3"] and sorted(c["lamps"]) == ["L0", "L2", "L3"]
    assert (c["hits"], c["misses"], c["evictions"], c["capacity"]) == (1, 4, 1, 3)
    states = json.loads((tmp_path / "out" / "manifest.json").read_text())["lamps"]
    assert states["L1"]["state"] != "cached" and states["L3"]["state"] == "cached"
    slots = [rec["slot"] for rec in c["lamps"].values()]
    assert len(set(slots)) == 3 and max(slots) < 3   # the freed slot was reused


def test_cache_persists_between_runs(tmp_path):
    ws = ws_for(tmp_path, capacity=4)
    ws.ensure_traced(["L0", "L1"])
    fl, grid = ws.cache.floor("L1")
    fl = fl.copy()
    ws2 = pipeline.Workspace(load_scene(tmp_path / "s"), tmp_path / "out")
    summary = ws2.ensure_traced(["L1", "L0"])
    assert (summary["requested"], summary["hits"], summary["traced"]) == (2, 2, 0)
    fl2, grid2 = ws2.cache.floor("L1")
    assert np.array_equal(fl, fl2) and grid == grid2
    page = read_exr(tmp_path / "out" / "cache" / "floor_page_0.exr")
    assert page.dtype == np.float32 and page.shape == (8 * ws.trace_settings.slot_side,) * 2


def test_facade_pages_hold_the_sum_of_cached_lamps(tmp_path):
    ws = ws_for(tmp_path, capacity=2)
    ws.ensure_traced(["L1", "L2"])
    flat = ws.cache.facade_flat()
    expect = np.zeros_like(flat, dtype=np.float64)
    for i in ("L1", "L2"):
        idx, val = ws.cache.facade(i)
        expect[idx] += val
    np.testing.assert_allclose(flat, expect, rtol=1e-6, atol=1e-9)
    assert flat.max() > 0
    ws.ensure_traced(["L3"])  # evicts L1: its light leaves the pages exactly
    idx3, val3 = ws.cache.facade("L3")
    idx2, val2 = ws.cache.facade("L2")
    expect = np.zeros_like(expect)
    expect[idx2] += val2
    expect[idx3] += val3
    np.testing.assert_allclose(ws.cache.facade_flat(), expect, rtol=1e-6, atol=1e-9)


def test_new_photon_settings_start_a_new_cache(tmp_path):
    ws = ws_for(tmp_path, capacity=3)
    ws.ensure_traced(["L0"])
    ws2 = pipeline.Workspace(load_scene(tmp_path / "s", {"photons": {"per_lamp": 1000}}), tmp_path / "out")
    assert ws2.ensure_traced(["L0"])["traced"] == 1
