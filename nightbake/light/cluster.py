"""Tracing on a Dask cluster: lamps in batches, one workspace per worker, results back as they complete.

``--workers N`` starts a ``LocalCluster`` of N worker processes on this machine, each with one thread
and its share of the cores as OpenCL compute units; ``--scheduler ADDRESS`` joins a running cluster
(``dask scheduler``, ``dask worker ADDRESS``), whose workers must see the output folder at the same
path. With neither, tracing stays in-process and Dask is never imported (it is the optional
``cluster`` extra).

A worker opens the scene and the output folder once (a :class:`Workspace` kept per worker process,
so the OpenCL context, the kernels and the prepared geometry are built once) and traces the batches
it is given with the in-process tracer. A lamp's result depends on that lamp alone — its random
numbers are keyed by its id, its gather by its own texels — so the client keeps each lamp's share as
its batch completes and I is the ordered sum of the shares (:class:`LightState`): the maps are
bit-identical for any number of workers and any completion order. Dask runs a dead worker's
batches again; an interrupted client keeps what completed and resumes from it. A batch is a patch of
the city (:func:`batches`), so that the floor masks and triangles one worker makes serve its batch.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from nightbake.core import budget
from nightbake.core.atlas import morton_order
from nightbake.errors import NightbakeError

_WORKSPACES: dict = {}  # on a worker: (scene, overrides, out) → its Workspace


def trace_batch(scene_path: str, overrides: dict, out: str, expected: dict[str, str], device: str) -> list:
    """On a worker: trace the lamps ``expected`` names (id → the photon-map key the client computed)
    with this worker's workspace, each with its share of I, whose file it writes with the lamp's facade
    map (the client's serial work shrinks); refuses a batch whose keys it does not compute the same: a
    worker on another OpenCL device than the client's ``device``, or one that sees other inputs."""
    from nightbake.config import load_scene
    from nightbake.workspace import Workspace

    cache_key = (scene_path, repr(sorted(overrides.items())), out)
    ws = _WORKSPACES.get(cache_key)
    if ws is None or any(ws.light.keys.get(i) != k for i, k in expected.items()):
        ws = _WORKSPACES[cache_key] = Workspace(load_scene(scene_path, overrides), Path(out))
        if ws.kernel_device != device:  # a map's low bits are its device's: mixed devices, mixed bits
            raise NightbakeError(f"this worker's OpenCL device is {ws.kernel_device}, the client's is {device}: "
                                 "the client and every worker must run the kernels on the same device "
                                 "(NIGHTBAKE_CL_DEVICE picks one)")
        if any(ws.light.keys.get(i) != k for i, k in expected.items()):
            raise NightbakeError("this worker sees other inputs than the client: the output folder and the "
                                 "scene must be on storage every worker sees, at the same path", out)
    light = ws.light
    return [(r, light.write_traced(expected[r.lamp_id], r)) for r in light.tracer.trace(ws.lamps.select(expected))]


class Cluster:
    """A Dask client that traces lamps (``client``: a ``distributed.Client``)."""

    def __init__(self, client, workers: int):
        self.client, self.workers = client, workers

    def describe(self) -> str:
        return f"{self.workers} Dask worker{'s' if self.workers != 1 else ''}"

    def trace(self, ws, lamp_ids: list[str], per_batch: int) -> Iterator[tuple[int, object, object]]:
        """(position in ``lamp_ids``, LampPhotons, its Share of I) of every lamp, in the order batches complete."""
        from distributed import as_completed

        keys = ws.light.keys
        overrides = ws.scene.overrides
        futures = {self.client.submit(trace_batch, str(ws.scene.path), overrides, str(ws.out.resolve()),
                                      {lamp_ids[k]: keys[lamp_ids[k]] for k in b}, ws.kernel_device, pure=False): b
                   for b in batches(ws.lamps.position[ws.lamps.rows_of(lamp_ids), :2], self.workers, per_batch)}
        try:
            for future in as_completed(futures):
                for k, (result, share) in zip(futures[future], future.result()):
                    yield k, result, share
        finally:
            self.client.cancel(list(futures))


def batches(xy: np.ndarray, workers: int, per_batch: int) -> list[list[int]]:
    """The positions 0 … k-1 of k lamps at ``xy`` (k, 2) in batches of at most ``per_batch``, a few a
    worker, each a run of neighbours along a Morton curve (ascending within it): batches of lamps in the
    order asked (nearest a place first) would give every worker lamps all over, and every worker would
    make the floor masks and find the triangles of all of them. The curve runs within windows of a few
    batches a worker, in the order asked, since a lamp completed waits for those asked before it (the
    cache takes them in order)."""
    n = max(1, min(per_batch, math.ceil(len(xy) / (4 * workers))))
    window = 4 * workers * n
    out = []
    for w0 in range(0, len(xy), window):
        order = w0 + morton_order(xy[w0:w0 + window])
        out += [sorted(order[k:k + n].tolist()) for k in range(0, len(order), n)]
    return out


@contextlib.contextmanager
def connect(workers: int | None, scheduler: str | None, cores_per_worker: int | None = None
            ) -> Iterator[Cluster | None]:
    """A Cluster for ``--workers N`` or ``--scheduler ADDRESS``; None (in-process) with neither. A local
    cluster's workers share this machine's cores (``cores_per_worker`` each, if given)."""
    if workers is None and scheduler is None:
        yield None
        return
    if workers is not None and scheduler is not None:
        raise NightbakeError("give --workers N (a cluster on this machine) or --scheduler ADDRESS, not both")
    try:
        import distributed
    except ImportError:
        raise NightbakeError("--workers and --scheduler need Dask: pip install 'nightbake[cluster]'") from None
    if scheduler is not None:
        try:
            client = distributed.Client(scheduler, timeout="20s")
        except OSError as e:
            raise NightbakeError(f"no Dask scheduler at {scheduler} ({e})") from None
        with client:
            yield Cluster(client, max(1, len(client.scheduler_info()["workers"])))
        return
    if workers < 1:
        raise NightbakeError(f"--workers {workers}: give at least 1")
    # each worker's OpenCL device gets its share of the cores: N workers, not N × cores threads
    env = cores_env(cores_per_worker or max(1, budget.cores() // workers))
    with distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                                  env=env, silence_logs=40) as cluster, distributed.Client(cluster) as client:
        yield Cluster(client, workers)


def cores_env(cores: int) -> dict[str, str]:
    """The environment that gives a process's OpenCL CPU device ``cores`` threads (set before its context
    is made): PoCL 3, PoCL ≥ 4, Intel's CPU runtime."""
    return {name: str(cores) for name in ("POCL_MAX_PTHREAD_COUNT", "POCL_CPU_MAX_CU_COUNT", "DPCPP_CPU_NUM_CUS")}
