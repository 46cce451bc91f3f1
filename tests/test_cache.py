"""The LRU atlas cache: capacity, eviction order, persistence, keys, and its record in the manifest."""

import json

import numpy as np

from nightbake import pipeline
from nightbake.config import load_scene
from nightbake.core.imageio import read_exr
from nightbake.store.manifest import SCHEMA, LampState, Manifest

from conftest import write_scene

LAMPS = [dict(id=f"L{i}", x=float(10 * i), y=0.0, z=8.0, flux_lm=8000.0, profile="cosine:2") for i in range(5)]


def ws_for(tmp_path, capacity, photons=20000, extra=""):
    scene = write_scene(tmp_path / "s", LAMPS, boxes=[(12, 4, 30, 12, 10)], names=["b/0"],
                        extra=f"[cache]\ncapacity_lamps = {capacity}\n[photons]\nper_lamp = {photons}\n{extra}")
    ws = pipeline.Workspace(load_scene(scene), tmp_path / "out")
    pipeline.run_preprocess(ws)
    pipeline.run_bake(ws)
    return ws


def manifest(tmp_path):
    return json.loads((tmp_path / "out" / "manifest.json").read_text())


def test_lru_eviction_and_state(tmp_path):
    ws = ws_for(tmp_path, capacity=3)
    ws.light.ensure_traced(["L0", "L1", "L2"])
    ws.light.ensure_traced(["L0"])          # a hit: L0 becomes the most recently used
    ws.light.ensure_traced(["L3"])          # full: the least recently used (L1) leaves
    c = manifest(tmp_path)["cache"]
    assert [c["entries"][k]["lamp"] for k in c["lru"]] == ["L2", "L0", "L3"]
    assert c["lru"] == [ws.light.keys[i] for i in ("L2", "L0", "L3")] and sorted(c["entries"]) == sorted(c["lru"])
    assert (c["hits"], c["misses"], c["evictions"], c["capacity"]) == (1, 4, 1, 3)
    states = manifest(tmp_path)["lamps"]
    assert states["improved"]["L1"] == ws.light.keys["L1"] and states["cached"]["L3"] == ws.light.keys["L3"]
    lamps_file = manifest(tmp_path)["inputs"]["lamps.csv"]
    assert states["lamps_sha256"] == lamps_file["sha256"] and "lamps" in lamps_file["roles"]
    assert (states["count"], states["aerial"], len(states["improved"]), len(states["cached"])) == (5, 1, 1, 3)
    assert ws.manifest.lamps["L4"].state == "aerial" and ws.manifest.lamps["L0"].state == "cached"
    slots = [rec["slot"] for rec in c["entries"].values()]
    assert len(set(slots)) == 3 and max(slots) < 3   # the freed slot was reused


def test_cache_persists_between_runs(tmp_path):
    ws = ws_for(tmp_path, capacity=4)
    ws.light.ensure_traced(["L0", "L1"])
    fl, grid = ws.light.floor_map("L1")
    fl = fl.copy()
    ws2 = pipeline.Workspace(load_scene(tmp_path / "s"), tmp_path / "out")
    summary = ws2.light.ensure_traced(["L1", "L0"])
    assert (summary["requested"], summary["hits"], summary["traced"]) == (2, 2, 0)
    fl2, grid2 = ws2.light.floor_map("L1")
    assert np.array_equal(fl, fl2) and grid == grid2
    page = read_exr(tmp_path / "out" / "cache" / "floor_page_0.exr")
    assert page.dtype == np.float32 and page.shape == (8 * ws.light.settings.slot_side,) * 2


def test_facade_pages_hold_the_sum_of_cached_lamps(tmp_path):
    ws = ws_for(tmp_path, capacity=2)
    ws.light.ensure_traced(["L1", "L2"])
    st = ws.light

    def expect(ids):
        out = np.zeros(ws.prepared.atlases.n_texels)
        for i in ids:
            idx, val = st.cache.facade(st.keys[i])
            out[idx] += val
        return out

    flat = st.facade_flat(st.cached_lamps())
    np.testing.assert_allclose(flat, expect(["L1", "L2"]), rtol=1e-6, atol=1e-9)
    assert flat.max() > 0
    page = np.concatenate([read_exr(tmp_path / "out" / "cache" / f"facade_{a}.exr").ravel()
                           for a in range(ws.prepared.atlases.n_atlases)])
    np.testing.assert_array_equal(page, flat)
    st.ensure_traced(["L3"])  # evicts L1: its light leaves the pages exactly
    np.testing.assert_allclose(st.facade_flat(st.cached_lamps()), expect(["L2", "L3"]), rtol=1e-6, atol=1e-9)


def test_other_photon_settings_keep_the_first_entries(tmp_path):
    """A trace under other settings adds entries under other keys; back to the first settings, the
    first entries are hits again (one override does not wipe the cache)."""
    ws = ws_for(tmp_path, capacity=4)
    ws.light.ensure_traced(["L0"])
    glassless = pipeline.Workspace(load_scene(tmp_path / "s", {"photons": {"per_lamp": 1000}}), tmp_path / "out")
    # photon count does not matter to a scene without glass or bounces: same key, a hit
    assert glassless.light.keys["L0"] == ws.light.keys["L0"]
    assert glassless.light.ensure_traced(["L0"])["traced"] == 0
    fine = pipeline.Workspace(load_scene(tmp_path / "s", {"photons": {"gather_samples": 9}}), tmp_path / "out")
    assert fine.light.ensure_traced(["L0"])["traced"] == 1
    again = pipeline.Workspace(load_scene(tmp_path / "s"), tmp_path / "out")
    assert again.light.ensure_traced(["L0"])["traced"] == 0
    assert len(manifest(tmp_path)["cache"]["entries"]) == 2


def test_a_torn_page_drops_its_entries(tmp_path):
    """A page rewritten by a run that never recorded it (killed): its entries are misses, not wrong maps."""
    ws = ws_for(tmp_path, capacity=4)
    ws.light.ensure_traced(["L0", "L1"])
    page = tmp_path / "out" / "cache" / "floor_page_0.exr"
    page.write_bytes(page.read_bytes()[:-7] + b"garbage")
    again = pipeline.Workspace(load_scene(tmp_path / "s"), tmp_path / "out")
    assert again.light.ensure_traced(["L0", "L1"])["traced"] == 2
    np.testing.assert_array_equal(again.light.floor_map("L1")[0], ws.light.floor_map("L1")[0])


def test_folders_of_schemas_2_and_3_keep_their_lamp_states_and_are_rewritten_in_the_present_schema(tmp_path):
    ws = ws_for(tmp_path, capacity=1)
    ws.light.ensure_traced(["L0", "L1"])  # L0 improved, L1 cached, the others aerial
    path = tmp_path / "out" / "manifest.json"
    now = json.loads(path.read_text())
    assert {k: now["lamps"][k] for k in ("count", "aerial")} == {"count": 5, "aerial": 3}
    per_lamp = {i: {"state": "aerial", "key": None} for i in ws.lamps.ids}
    per_lamp.update({i: {"state": st, "key": k} for st in ("improved", "cached") for i, k in now["lamps"][st].items()})
    assert per_lamp["L0"]["state"] == "improved" and per_lamp["L1"]["state"] == "cached"
    aerial_ids = [i for i, v in per_lamp.items() if v["state"] == "aerial"]
    for schema, lamps in (("nightbake-manifest/2", per_lamp),
                          ("nightbake-manifest/3", {"aerial": aerial_ids, "improved": now["lamps"]["improved"],
                                                    "cached": now["lamps"]["cached"]})):
        path.write_text(json.dumps({**now, "schema": schema, "lamps": lamps}))
        m = Manifest(tmp_path / "out")
        assert [m.lamps[i] for i in per_lamp] == [LampState(v["state"], v["key"]) for v in per_lamp.values()]
        assert len(m.lamps) == 5 and sorted(v.state for v in m.lamps.values()) == ["aerial"] * 3 + ["cached", "improved"]
        m.save()
        again = json.loads(path.read_text())
        assert again["schema"] == SCHEMA and again["lamps"] == {**now["lamps"], "lamps_sha256": None}
        pipeline.run_improve(pipeline.Workspace(load_scene(tmp_path / "s"), tmp_path / "out"))
        assert json.loads(path.read_text())["lamps"] == now["lamps"]  # the next stage records the lamps file again


def test_the_lamp_states_do_not_grow_with_the_aerial_lamps(tmp_path):
    """A city's aerial lamps are a count: the manifest's lamp states hold only the computed lamps."""
    ws = ws_for(tmp_path, capacity=1)
    ws.light.ensure_traced(["L0"])
    few = (tmp_path / "out" / "manifest.json").read_text()
    many = write_scene(tmp_path / "s", LAMPS + [dict(LAMPS[4], id=f"M{i:05d}", x=60.0 + 0.01 * i) for i in range(2000)],
                       boxes=[(12, 4, 30, 12, 10)], names=["b/0"],
                       extra="[cache]\ncapacity_lamps = 1\n[photons]\nper_lamp = 20000\n")
    ws = pipeline.Workspace(load_scene(many), tmp_path / "out")
    pipeline.run_preprocess(ws)
    pipeline.run_bake(ws)
    ws.light.ensure_traced(["L0"])
    states = json.loads((tmp_path / "out" / "manifest.json").read_text())["lamps"]
    assert (states["count"], states["aerial"], list(states["cached"])) == (2005, 2004, ["L0"])
    assert len(json.dumps(states)) - len(json.dumps(json.loads(few)["lamps"])) == 6  # "5" → "2005", "4" → "2004"
