"""Tracing on a Dask LocalCluster: the same maps, bit for bit, as in-process — with 1 or 2 workers, and
with a worker that dies mid-run; an interrupted trace resumes from what completed."""

import os
import re
from pathlib import Path

import numpy as np
import pytest

from test_staleness import make_scene, nightbake, products

distributed = pytest.importorskip("distributed")

LAMPS = [dict(id=f"L{k}", x=-24.0 + 8.0 * k, y=(-1) ** k * 7.0, z=8.0, flux_lm=5000.0 + 300 * k,
              profile="shared.ies" if k % 3 else "a.ies") for k in range(7)]


def traced(scene: Path, out: Path, *args) -> dict:
    nightbake("trace", scene, "--out", out, "--all", *args)
    return {name: sha for name, (_, sha) in products(out).items()}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("cluster") / "scene", LAMPS)


@pytest.fixture(scope="module")
def in_process(scene, tmp_path_factory):
    return traced(scene, tmp_path_factory.mktemp("local") / "out")


@pytest.mark.parametrize("workers", [1, 2])
def test_a_local_cluster_gives_the_in_process_maps_bit_for_bit(scene, in_process, tmp_path, workers):
    assert traced(scene, tmp_path / "out", "--workers", str(workers)) == in_process


def test_batches_are_patches_of_neighbours_within_windows_of_the_order_asked_each_lamp_in_one():
    from nightbake.light.cluster import batches

    grid = np.stack(np.meshgrid(np.arange(16), np.arange(16)), -1).reshape(-1, 2) * 40.0
    xy = grid[np.random.default_rng(3).permutation(len(grid))]  # lamps asked in no order of place
    got = batches(xy, workers=2, per_batch=8)
    assert sorted(k for b in got for k in b) == list(range(len(xy)))
    assert all(b == sorted(b) and 0 < len(b) <= 8 for b in got)
    window = 4 * 2 * 8  # a few batches a worker
    assert all(len({k // window for k in b}) == 1 for b in got)
    assert [min(b) // window for b in got] == sorted(min(b) // window for b in got)

    def box(b: list[int]) -> float:  # m² of a batch's patch
        return float(np.prod(np.ptp(xy[b], axis=0) + 40.0))
    runs = [list(range(k, k + 8)) for k in range(0, len(xy), 8)]  # batches in the order asked
    assert np.mean([box(b) for b in got]) < 0.4 * np.mean([box(b) for b in runs])  # 0.28 here, 1 for runs


class DieOnce(distributed.WorkerPlugin):
    """Kill this worker's process the first time any worker starts a task (a marker file says it happened)."""

    def __init__(self, marker: str):
        self.marker = marker

    def transition(self, key, start, finish, **kwargs):
        if finish == "executing" and not os.path.exists(self.marker):
            Path(self.marker).touch()
            os._exit(1)


def test_a_worker_killed_mid_run_loses_nothing(scene, in_process, tmp_path):
    from nightbake.config import load_scene
    from nightbake.light.cluster import connect
    from nightbake.workspace import Workspace
    from nightbake import pipeline

    ws = Workspace(load_scene(scene), tmp_path / "out")
    pipeline.run_preprocess(ws)
    marker = tmp_path / "died"
    with connect(2, None) as ws.cluster:
        ws.cluster.client.register_plugin(DieOnce(str(marker)))
        pipeline.run_trace(ws, list(ws.lamps.ids))
    assert marker.exists()  # a worker did die, and its batch ran again elsewhere
    assert {name: sha for name, (_, sha) in products(tmp_path / "out").items()} == in_process


def test_an_interrupted_trace_resumes_from_the_lamps_it_completed(scene, in_process, tmp_path):
    """Four lamps computed by an earlier run that stopped; with a cache of two, the rerun traces only the
    lamps it still needs and ends with the maps of one uninterrupted run."""
    scene2 = scene.parent.parent / "small-cache" / "scene"
    make_scene(scene2, LAMPS)
    scene_file = scene2 / "scene.toml"
    scene_file.write_text(re.sub(r"capacity_lamps = \d+", "capacity_lamps = 2", scene_file.read_text()))
    whole = traced(scene_file, tmp_path / "whole")
    out = tmp_path / "out"
    nightbake("trace", scene_file, "--out", out, "--lamps", "L0,L1,L2,L3")  # what the interrupted run kept
    nightbake("trace", scene_file, "--out", out, "--all")
    from test_staleness import stage

    detail = stage(out, "trace").detail
    assert detail["kept_from_before"] == 2 and detail["hits"] == 2 and detail["traced_lamps"] == ["L4", "L5", "L6"]
    assert {name: sha for name, (_, sha) in products(out).items()} == whole


def test_a_worker_on_another_opencl_device_refuses_its_batch(scene, tmp_path, monkeypatch):
    """Maps are bit-identical only on one device: a worker whose device is not the client's says so."""
    from nightbake.device import runtime
    from nightbake.light import cluster

    out = tmp_path / "out"
    nightbake("preprocess", scene, "--out", out)
    monkeypatch.setattr(cluster, "_WORKSPACES", {})
    client_device = runtime.runtime().identity
    monkeypatch.setattr(runtime, "identity", lambda device: "Another Platform; another CPU; 1.0")
    with pytest.raises(cluster.NightbakeError, match=r"this worker's OpenCL device is Another Platform; another CPU; "
                                                     r"1\.0, the client's is " + re.escape(client_device)):
        cluster.trace_batch(str(scene), {}, str(out), {"L0": "any key"}, client_device)
