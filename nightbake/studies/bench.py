"""Benchmarks: figures printed, never asserted (timed tests are flaky; tests check correctness).

Each suite prints one row per configuration and its ratio to a baseline run
in the same process, so numbers from different machines compare.
"""

from __future__ import annotations

import dataclasses
import math
import os
import resource
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from nightbake.core.lamps import Lamps
from nightbake.core.raster import Grid
from nightbake.errors import NightbakeError
from nightbake.tolerances import LAMP_GAP, TINY


def _print(reporter: Callable[[str], None], row: list, widths: list[int]) -> None:
    reporter("  ".join(str(c).rjust(w) for c, w in zip(row, widths)))


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def rss_mb() -> float:
    """Resident memory of this process now, MB."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        return pages * resource.getpagesize() / 2**20
    except OSError:  # not Linux
        return peak_rss_mb()


def street_profile():
    from nightbake.photometry.ies import read_ies
    from nightbake.photometry.write import street_luminaire_ies

    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "street.ies"
        f.write_text(street_luminaire_ies("BENCH-STREET", 10000.0, 0.85))
        return read_ies(f)


def random_lamps(n: int, extent: float, seed: int = 0) -> Lamps:
    """n street lamps spread over an extent × extent city, 6–10 m high, random orientation."""
    rng = np.random.default_rng(seed)
    pos = np.c_[rng.uniform(0, extent, n), rng.uniform(0, extent, n), rng.uniform(6, 10, n)]
    return Lamps(tuple(f"L{i}" for i in range(n)), pos, rng.uniform(5000, 15000, n), np.zeros(n, np.int32),
                 (street_profile(),), rng.choice([0.0, 90.0, 180.0, 270.0], n), np.zeros(n))


FEW_LAMPS = 100  # the aerial benchmark's "map alone": writing the map, not evaluating lamps
RESAMPLED = (64, 256)  # the octahedral maps the aerial benchmark times against the exact lookup
LIT_LUX = 1.0  # where a street is lit: the errors of a lookup are relative to E at texels of at least this


def lookup_error(got: np.ndarray, exact: np.ndarray) -> dict[str, float]:
    """How far a map ``got`` is from the ``exact`` one (same shape, lux): the median, 99th percentile and
    largest relative error over texels the exact map lights with at least LIT_LUX, and the largest
    difference over the largest value."""
    lit = exact >= LIT_LUX
    ref, rel = exact[lit], got[lit]
    rel -= ref  # in place: a city map is a gigabyte
    np.abs(rel, out=rel)
    rel /= ref
    del ref
    median, p99 = np.quantile(rel, [0.5, 0.99]) if len(rel) else (0.0, 0.0)
    worst = max((float(np.abs(got[r:r + 1024] - exact[r:r + 1024]).max()) for r in range(0, len(got), 1024)),
                default=0.0)
    peak = float(exact.max(initial=0.0))
    return dict(median=float(median), p99=float(p99), max=float(rel.max(initial=0.0)),
                of_peak=worst / peak if peak > 0 else 0.0 if worst == 0 else math.inf)


def bench_bake(say: Callable[[str], None] = print, quick: bool = False, sizes=(4096, 16384),
               counts=(10_000, 100_000), extent: float = 4096.0, r_max: float = 30.0) -> list[dict]:
    """Aerial map L: lamps × map sizes over a fixed city; baseline = vectorised numpy on the smallest.
    Then the largest case with the resampled lookup (``[aerial] lookup``) of each of RESAMPLED cells, and
    its error against the exact map; with an isotropic lamp (no table to read) and with only FEW_LAMPS of
    them (the map's own cost): how much of its time the photometric lookup takes."""
    from nightbake.oracles.bakes import aerial_reference
    from nightbake.stages.bake import aerial_map

    rows = []
    if quick:
        sizes, counts = (1024,), (1000,)
    say(f"aerial bake over a {extent:.0f} m city, r_max {r_max:g} m, asymmetric IES street optic")
    lamps_small = random_lamps(counts[0], extent)
    grid0 = Grid(0.0, 0.0, extent / sizes[0], sizes[0], sizes[0])
    aerial_map(lamps_small.subset(np.arange(10)), Grid(0, 0, 1, 32, 32), r_max)  # build the kernels first
    # numpy baseline on a sample of the lamps, scaled to all of them (per-lamp cost is uniform)
    sample = lamps_small.subset(np.arange(min(1000, counts[0])))
    t0 = time.perf_counter()
    aerial_reference(sample, grid0, r_max)
    t_np = (time.perf_counter() - t0) * counts[0] / len(sample)
    widths = [8, 7, 8, 10, 12, 14]
    _print(say, ["lamps", "map", "texel_m", "seconds", "Mtexel·lamp/s", "× numpy"], widths)
    _print(say, [counts[0], sizes[0], f"{grid0.texel:g}", f"{t_np:.2f}", "", "numpy (baseline)"], widths)
    for n in counts:
        lamps = lamps_small if n == counts[0] else random_lamps(n, extent)
        for size in sizes:
            grid = Grid(0.0, 0.0, extent / size, size, size)
            t0 = time.perf_counter()
            exact = aerial_map(lamps, grid, r_max)
            dt = time.perf_counter() - t0
            evals = n * math.pi * r_max**2 / grid.texel**2
            ratio = t_np * (evals / (counts[0] * math.pi * r_max**2 / grid0.texel**2)) / dt
            _print(say, [n, size, f"{grid.texel:g}", f"{dt:.2f}", f"{evals / dt / 1e6:.0f}", f"{ratio:.1f}"],
                   widths)
            rows.append(dict(lamps=n, size=size, seconds=dt, numpy_seconds_scaled=ratio * dt))
            if (n, size) != (counts[-1], sizes[-1]):
                del exact
    say(f"the last case with the resampled lookup, its error against the exact map where E ≥ {LIT_LUX:g} lx "
        "(median, 99th percentile and largest), and the largest difference over the peak:")
    for cells in RESAMPLED:
        t0 = time.perf_counter()
        got = aerial_map(lamps, grid, r_max, octahedral=cells)
        dt = time.perf_counter() - t0
        err = lookup_error(got, exact)
        del got
        _print(say, [n, size, f"{grid.texel:g}", f"{dt:.2f}", f"{evals / dt / 1e6:.0f}",
                     f"resampled {cells}²: {100 * err['median']:.2g} / {100 * err['p99']:.2g} / "
                     f"{100 * err['max']:.2g} %, {100 * err['of_peak']:.2g} % of the peak"], widths)
        rows.append(dict(lamps=n, size=size, seconds=dt, profile=f"resampled {cells}", error=err))
    del exact
    # what the largest case costs without its photometric table: the floor under any per-texel lookup
    from nightbake.photometry.profile import isotropic

    flat = dataclasses.replace(lamps, profiles=(isotropic(),))
    say(f"the last case without the table (an isotropic lamp), and the map alone ({FEW_LAMPS} such lamps):")
    for label, subset in (("no table", flat), ("map alone", flat.subset(np.arange(FEW_LAMPS)))):
        t0 = time.perf_counter()
        aerial_map(subset, grid, r_max)
        dt = time.perf_counter() - t0
        _print(say, [len(subset), size, f"{grid.texel:g}", f"{dt:.2f}", "", label], widths)
        rows.append(dict(lamps=len(subset), size=size, seconds=dt, profile=label))
    say(f"peak memory {peak_rss_mb():.0f} MB")
    return rows


def box_city(folder: Path, n_side: int = 20, seed: int = 7, profile: str = "cosine:3") -> Path:
    """A procedural city of n_side² box buildings (30 m blocks, 12 m streets) and ~460 street lamps
    (``profile``: their photometry; ``street`` writes the sample city's asymmetric street optic)."""
    import trimesh

    rng = np.random.default_rng(seed)
    block, street = 30.0, 12.0
    pitch = block + street
    boxes = []
    for i in range(n_side):
        for j in range(n_side):
            x0, y0 = street + i * pitch, street + j * pitch
            m = trimesh.creation.box(extents=(block, block, h := float(rng.uniform(9, 30))))
            m.apply_translation((x0 + block / 2, y0 + block / 2, h / 2))
            boxes.append(m)
    folder.mkdir(parents=True, exist_ok=True)
    trimesh.util.concatenate(boxes).export(str(folder / "city.ply"))
    if profile == "street":
        from nightbake.photometry.write import street_luminaire_ies

        (folder / "street.ies").write_text(street_luminaire_ies("BENCH-STREET", 10000.0, 0.85))
        profile = "street.ies"
    rows = ["id,x,y,z,flux_lm,profile,azimuth_deg"]
    k = 0
    for s in range(n_side + 1):
        c = street / 2 + s * pitch
        for a in np.linspace(street, n_side * pitch, 11):  # C90 (the street side) toward the street's axis
            rows.append(f"X{k},{a:.2f},{c + 4.0:.2f},8,10000,{profile},180")
            rows.append(f"Y{k},{c - 4.0:.2f},{a:.2f},8,10000,{profile},270")
            k += 1
    (folder / "lamps.csv").write_text("\n".join(rows) + "\n")
    (folder / "scene.toml").write_text('[scene]\nname = "box_city"\n[buildings]\nmesh = "city.ply"\n'
                                       '[lamps]\nfile = "lamps.csv"\n')
    return folder / "scene.toml"


def embree_floor_bins(triangles: np.ndarray, o: np.ndarray, d: np.ndarray, w: np.ndarray,
                      texel: float, r_max: float) -> tuple[float, int]:
    """Baseline: Embree 4 (embreex) closest hits, direct floor hits within reach binned with numpy;
    seconds, hits. The photons start at their lamps (o)."""
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh

    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, triangles.astype(np.float32))
    t0 = time.perf_counter()
    res = scene.run(o.astype(np.float32), d.astype(np.float32), output=1)
    t_floor = np.where(d[:, 2] < 0, -o[:, 2] / np.minimum(d[:, 2], -TINY), np.inf)
    floor = (res["geomID"] < 0) | (res["tfar"] > t_floor)
    floor &= np.isfinite(t_floor) & (t_floor * np.hypot(d[:, 0], d[:, 1]) <= r_max)
    p = o[floor, :2] + t_floor[floor, None] * d[floor, :2]
    ij = np.floor(p / texel).astype(np.int64)
    ij -= ij.min(axis=0) if len(ij) else 0
    if len(ij):
        np.bincount(ij[:, 1] * (ij[:, 0].max() + 1) + ij[:, 0], weights=w[floor])
    return time.perf_counter() - t0, int(floor.sum())


def bench_trace(say: Callable[[str], None] = print, quick: bool = False) -> list[dict]:
    """Photons per second on the sample city and a 400-building city; BVH build of 1M triangles."""
    from nightbake.core import bvh
    from nightbake import pipeline
    from nightbake.config import load_scene
    from nightbake.progress import Reporter
    from nightbake.sources.samplecity import generate

    rows = []
    rng = np.random.default_rng(0)
    n = 100_000 if quick else 1_000_000
    soup = rng.uniform(0, 4000, (n, 1, 3)) * np.array([1, 1, 0.01]) + rng.normal(0, 1.5, (n, 3, 3))
    t0 = time.perf_counter()
    tree = bvh.build(soup)
    say(f"BVH build: {n:,} triangles in {time.perf_counter() - t0:.2f} s (depth {tree.depth}, "
        f"{len(bvh.widen(tree)):,} 4-wide nodes)")
    try:
        import embreex  # noqa: F401
        have_embree = True
    except ImportError:
        have_embree = False
        say("embreex is not installed (pip install embreex): no Embree baseline in this run")
    with tempfile.TemporaryDirectory() as tmp:
        scenes = [("sample city", generate(Path(tmp) / "sample")), ("400-building city", box_city(Path(tmp) / "box"))]
        widths = [18, 7, 10, 11, 12, 12, 10]
        _print(say, ["scene", "lamps", "triangles", "trace s", "M photons/s", "end-to-end", "× Embree"], widths)
        for name, scene_file in scenes:
            overrides = {"photons": {"per_lamp": 20000 if quick else 75000, "direct": "photons"}}
            ws = pipeline.Workspace(load_scene(scene_file, overrides), Path(tmp) / f"out-{name[:3]}",
                                    Reporter(quiet=True))
            pipeline.run_preprocess(ws)
            lamps = ws.lamps if not quick else ws.lamps.subset(np.arange(min(60, len(ws.lamps))))
            tracer = ws.light.tracer
            photons = len(lamps) * ws.light.settings.photons
            # end to end (masks, splats, cache pages), a cache-full at a time: memory stays flat as lamps pass
            memory = []
            t0 = time.perf_counter()
            for part in np.array_split(np.arange(len(lamps)), math.ceil(len(lamps) / ws.scene.cache.capacity_lamps)):
                ws.light.ensure_traced([lamps.ids[k] for k in part])
                memory.append(rss_mb())
            t_total = time.perf_counter() - t0
            t0 = time.perf_counter()
            for _ in tracer.trace(lamps):  # tracing and splatting alone, warm
                pass
            t_trace = time.perf_counter() - t0
            peak = peak_rss_mb()
            ratio = ""
            if have_embree:  # the same photons, 40 lamps at a time
                t_emb = 0.0
                for k0 in range(0, len(lamps), 40):
                    o, d, w = zip(*(tracer.emitted_rays(lamps, k) for k in range(k0, min(k0 + 40, len(lamps)))))
                    t_emb += embree_floor_bins(ws.prepared.buildings.triangles, np.concatenate(o), np.concatenate(d),
                                               np.concatenate(w), ws.light.settings.floor_texel_m,
                                               ws.light.settings.r_max_m)[0]
                ratio = f"{t_emb / t_trace:.2f}"
                emb_rate = photons / t_emb / 1e6
            _print(say, [name, len(lamps), len(ws.prepared.buildings), f"{t_trace:.2f}",
                         f"{photons / t_trace / 1e6:.2f}", f"{photons / t_total / 1e6:.2f}", ratio], widths)
            if have_embree:
                say(f"{'':>18}  Embree + numpy floor binning: {emb_rate:.2f} M photons/s on the same photons")
            say(f"{'':>18}  memory after each cache-full of lamps: "
                f"{', '.join(f'{m:.0f}' for m in memory)} MB (cache capacity {ws.scene.cache.capacity_lamps} lamps)")
            rows.append(dict(scene=name, lamps=len(lamps), seconds=t_trace, photons_per_s=photons / t_trace,
                             memory_mb=memory, peak_mb=peak))
    return rows


def embree_scene(triangles: np.ndarray):
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh

    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, np.asarray(triangles, np.float32))
    return scene


def embree_run(scene, o: np.ndarray, d: np.ndarray, dist: np.ndarray | float, query: str, threads: int = 2
               ) -> np.ndarray:
    """Embree 4 queries (embreex) on ``threads`` threads (embreex releases the GIL)."""
    from concurrent.futures import ThreadPoolExecutor

    n = len(o)
    dist = np.broadcast_to(np.asarray(dist, np.float32), (n,))
    parts = np.array_split(np.arange(n), threads)
    with ThreadPoolExecutor(threads) as ex:
        out = list(ex.map(lambda idx: scene.run(np.ascontiguousarray(o[idx], np.float32),
                                                np.ascontiguousarray(d[idx], np.float32),
                                                dists=np.ascontiguousarray(dist[idx]), query=query), parts))
    return np.concatenate(out)


def embree_floor_gather(triangles: np.ndarray, lamps: Lamps, r_max: float, texel: float, threads: int = 2
                        ) -> tuple[float, int, np.ndarray]:
    """The baseline of direct light: every floor texel centre within a lamp's reach asks it by one Embree 4
    occlusion ray, E = I cos θ / d² in numpy (``threads`` lamps at a time). Seconds, rays, and the
    lamps' floor flux (lm)."""
    from concurrent.futures import ThreadPoolExecutor

    from nightbake.stages.bake import lamp_illuminance

    scene = embree_scene(triangles)

    def one(i: int) -> tuple[int, float]:
        q = lamps.position[i]
        n = int(math.ceil(2 * r_max / texel)) + 1
        a0, b0 = math.floor((q[0] - r_max) / texel), math.floor((q[1] - r_max) / texel)
        xs, ys = (a0 + np.arange(n) + 0.5) * texel, (b0 + np.arange(n) + 0.5) * texel
        X, Y = np.meshgrid(xs, ys)
        ok = (X - q[0]) ** 2 + (Y - q[1]) ** 2 <= r_max * r_max
        px, py = X[ok], Y[ok]
        e = lamp_illuminance(lamps, i, px, py, r_max)
        o = np.stack([px, py, np.zeros_like(px)], axis=1)
        d = q - o
        length = np.linalg.norm(d, axis=1)
        d /= length[:, None]
        hit = scene.run(o.astype(np.float32), d.astype(np.float32), dists=(length * (1 - LAMP_GAP)).astype(np.float32),
                        query="OCCLUDED")
        return len(px), float((e * (hit < 0)).sum() * texel * texel)

    t0 = time.perf_counter()
    with ThreadPoolExecutor(threads) as ex:
        res = list(ex.map(one, range(len(lamps))))
    return time.perf_counter() - t0, sum(r[0] for r in res), np.array([r[1] for r in res])


def bench_direct(say: Callable[[str], None] = print, quick: bool = False) -> list[dict]:
    """Whole-city direct light on ~400 box buildings and ~460 lamps (the sample city's street optic) at
    0.25 m floor texels: the gather (floor and facades) against the photon estimator (75,000 photons a
    lamp) and against an Embree 4 gather of the floor alone (one occlusion ray per texel, 2 threads)."""
    from nightbake import pipeline
    from nightbake.config import load_scene
    from nightbake.device.facades import FacadeTexels
    from nightbake.progress import Reporter

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        scene_file = box_city(Path(tmp) / "box", n_side=8 if quick else 20, profile="street")
        base = load_scene(scene_file)
        probe = pipeline.Workspace(base, Path(tmp) / "probe", Reporter(quiet=True))
        pipeline.run_preprocess(probe)
        lamps = probe.lamps if not quick else probe.lamps.subset(np.arange(40))
        s = probe.light.settings
        say(f"whole-city direct light: {len(probe.prepared.buildings) // 12} buildings, {len(lamps)} lamps, "
            f"{len(probe.prepared.buildings):,} triangles, floor texel {s.floor_texel_m:g} m, r_max {s.r_max_m:g} m, "
            f"gather_samples {s.gather_samples}")
        have_embree = _have_embree(say)
        widths = [44, 9, 13, 13]
        _print(say, ["estimator", "seconds", "M points/s", "× Embree"], widths)
        t_emb = None
        if have_embree:
            t_emb, n_emb, _ = embree_floor_gather(probe.prepared.buildings.triangles, lamps, s.r_max_m, s.floor_texel_m)
            _print(say, ["Embree 4 gather, floor only, 1 ray/texel", f"{t_emb:.2f}", f"{n_emb / t_emb / 1e6:.1f}",
                         "1.00 (baseline)"], widths)
        # the points the gather evaluates: floor texels in reach and facade texels lit, N each
        tr = probe.light.tracer
        n_floor = len(lamps) * math.pi * s.r_max_m**2 / s.floor_texel_m**2 * s.gather_samples
        texels = FacadeTexels(tr.b, tr.atlases)  # the tracer makes them per group of lamps; here all at once
        n_facade = len(texels.lit_pairs(lamps, s.r_max_m)[0]) * 16 * s.gather_samples
        for label in ("cold: its floor masks made on the way", "warm"):
            t0 = time.perf_counter()
            for _ in tr.trace(lamps):
                pass
            dt = time.perf_counter() - t0
            ratio = f"{t_emb / dt:.2f}" if t_emb else ""
            _print(say, [f"nightbake gather, floor + facades ({label})", f"{dt:.2f}",
                         f"{(n_floor + n_facade) / dt / 1e6:.1f}", ratio], widths)
            rows.append(dict(estimator=f"gather ({label.split(':')[0]})", seconds=dt, points=n_floor + n_facade,
                             ratio_embree=t_emb / dt if t_emb else None))
        ph = pipeline.Workspace(load_scene(scene_file, {"photons": {"direct": "photons",
                                                                    "per_lamp": 20000 if quick else 75000}}),
                                Path(tmp) / "probe", Reporter(quiet=True))  # the same geometry: preprocess skips
        pipeline.run_preprocess(ph)
        list(ph.light.tracer.trace(lamps.subset([0])))
        t0 = time.perf_counter()
        for _ in ph.light.tracer.trace(lamps):
            pass
        dt = time.perf_counter() - t0
        n_ph = len(lamps) * ph.light.settings.photons
        _print(say, [f"nightbake photons, {ph.light.settings.photons:,} a lamp", f"{dt:.2f}",
                     f"{n_ph / dt / 1e6:.1f}", f"{t_emb / dt:.2f}" if t_emb else ""], widths)
        rows.append(dict(estimator="photons", seconds=dt, points=n_ph, ratio_embree=t_emb / dt if t_emb else None))
        say(f"points: floor {n_floor / 1e6:.1f} M and facades {n_facade / 1e6:.1f} M texel points for the gather "
            f"(each a direct-light evaluation and a shadow test); photons for the photon estimator")
    return rows


def _have_embree(say) -> bool:
    try:
        import embreex  # noqa: F401
    except ImportError:
        say("embreex is not installed (pip install embreex): no Embree baseline in this run")
        return False
    return True


def bench_rays(say: Callable[[str], None] = print, quick: bool = False) -> list[dict]:
    """The ray kernels on the 400-building city against Embree 4 (embreex, 2 threads), the same rays:
    photon rays from the lamps (closest hit, one ray at a time), a street camera's primary rays
    (closest hit, packets of 16) and the gather's shadow rays to a lamp (any hit, packets of 16)."""
    from nightbake.core import bvh
    from nightbake.core.geometry import load_mesh_triangles
    from nightbake.device.rays import DeviceScene

    rng = np.random.default_rng(3)
    with tempfile.TemporaryDirectory() as tmp:
        scene_file = box_city(Path(tmp) / "box")
        tri = load_mesh_triangles(scene_file.parent / "city.ply")[0]
    t0 = time.perf_counter()
    tree = bvh.build(tri)
    say(f"{len(tri):,} triangles; SAH BVH built in {time.perf_counter() - t0:.3f} s")
    dev = DeviceScene(tree, tri)
    n = 200_000 if quick else 2_000_000
    cases = {}
    # photons: from lamps on the streets, isotropic, within 60 m
    o = np.c_[rng.uniform(12, 840, n), 10.0 + 42.0 * rng.integers(0, 21, n), np.full(n, 8.0)]
    d = rng.normal(size=(n, 3))
    cases["photon rays (closest hit)"] = (o, d / np.linalg.norm(d, axis=1, keepdims=True), 60.0, "closest", False)
    # a street camera, 1280 × 720, pixels in 4 × 4 tiles
    from nightbake.stages.compose import tile_order

    w, h = (640, 360) if quick else (1280, 720)
    px = (2 * (np.arange(w) + 0.5) / w - 1) * math.tan(math.radians(30)) * w / h
    py = (1 - 2 * (np.arange(h) + 0.5) / h) * math.tan(math.radians(30))
    dd = (np.array([0, 1.0, 0])[None, None] + px[None, :, None] * np.array([1.0, 0, 0]) + py[:, None, None]
          * np.array([0, 0, 1.0])).reshape(-1, 3)[tile_order(h, w)]
    dd /= np.linalg.norm(dd, axis=1, keepdims=True)
    cases["primary rays (closest hit, packets)"] = (np.broadcast_to([200.0, 10.0, 1.7], dd.shape), dd, 1e7,
                                                    "closest", True)
    # shadow rays: floor texels in 4 × 4 blocks around a lamp, toward it
    lamp = np.array([400.0, 10.0, 8.0])
    g = np.arange(-30.0, 30.0, 0.25) + 0.125
    X, Y = np.meshgrid(g, g)
    k = len(g) // 4
    X = X.reshape(k, 4, k, 4).transpose(0, 2, 1, 3).ravel()
    Y = Y.reshape(k, 4, k, 4).transpose(0, 2, 1, 3).ravel()
    pts = np.c_[lamp[0] + X, lamp[1] + Y, np.zeros(len(X))]
    reps = max(1, n // len(pts))
    pts = np.tile(pts, (reps, 1))
    wv = lamp - pts
    length = np.linalg.norm(wv, axis=1)
    cases["shadow rays (any hit, packets)"] = (pts, wv / length[:, None], length * (1 - LAMP_GAP), "any", True)
    have_embree = _have_embree(say)
    scene = embree_scene(tri) if have_embree else None
    widths = [38, 10, 16, 16, 10]
    _print(say, ["rays", "count", "nightbake M/s", "Embree 4 M/s", "ratio"], widths)
    rows = []
    for name, (o, d, tmax, kind, coherent) in cases.items():
        run = (lambda: dev.closest_hits(o, d, np.float32(tmax) if np.isscalar(tmax) else tmax, coherent=coherent)) \
            if kind == "closest" else (lambda: dev.occluded(o, d, tmax))
        run()
        t_nb = min(_timed(run) for _ in range(2))
        t_emb = None
        if scene is not None:
            query = "INTERSECT" if kind == "closest" else "OCCLUDED"
            t_emb = min(_timed(lambda: embree_run(scene, o, d, tmax, query)) for _ in range(2))
        _print(say, [name, f"{len(o):,}", f"{len(o) / t_nb / 1e6:.2f}",
                     f"{len(o) / t_emb / 1e6:.2f}" if t_emb else "", f"{t_emb / t_nb:.2f}" if t_emb else ""], widths)
        rows.append(dict(rays=name, count=len(o), nightbake_per_s=len(o) / t_nb,
                         embree_per_s=len(o) / t_emb if t_emb else None))
    say("(each with the host's transfers and packing; the best of two runs)")
    return rows


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def bench_compose(say: Callable[[str], None] = print, quick: bool = False) -> list[dict]:
    """The sample city's views at 1280×720: aerial, street with a warm cache, street tracing cold."""
    from nightbake import pipeline
    from nightbake.config import load_scene
    from nightbake.progress import Reporter
    from nightbake.sources.samplecity import generate

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        scene = load_scene(generate(Path(tmp) / "city"))
        cams = {c.stem: c for c in scene.compose.cameras}
        cold = pipeline.Workspace(scene, Path(tmp) / "cold", Reporter(quiet=True))
        pipeline.run_preprocess(cold)
        pipeline.run_bake(cold)
        pipeline.run_compose(cold, cams["aerial"])  # kernels built, L and I on disk
        widths = [26, 9, 14]
        _print(say, ["view (1280×720)", "seconds", "lamps traced"], widths)
        for label, ws, cam in (("aerial (far: L + I)", cold, "aerial"), ("street, cold cache", cold, "street"),
                               ("street, warm cache", cold, "street")):
            before = len(ws.manifest.photons)
            ws.manifest.products.pop(f"view:{cam}", None)  # compose again, do not skip
            t0 = time.perf_counter()
            pipeline.run_compose(ws, cams[cam])
            dt = time.perf_counter() - t0
            traced = len(ws.manifest.photons) - before
            _print(say, [label, f"{dt:.2f}", traced], widths)
            rows.append(dict(view=label, seconds=dt, traced=traced))
    return rows


# ----------------------------------------------------------------------------- cost growth

def fresh_processes(n: int = 1):
    """A pool of ``n`` fresh (spawned, not daemonic: they may start processes of their own) processes,
    each saying its warnings as the command line does."""
    import concurrent.futures
    import multiprocessing

    return concurrent.futures.ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("spawn"),
                                                  initializer=_say_warnings)


def _say_warnings() -> None:
    from nightbake.progress import Reporter, say_warnings

    say_warnings(Reporter().console)


def in_fresh_process(fn: Callable, *args):
    """``fn(*args)`` in a fresh process (:func:`fresh_processes`), so that its peak memory is its own."""
    with fresh_processes() as pool:
        return pool.submit(fn, *args).result()


def _growth_point(task: str, arg) -> tuple[float, float]:
    from nightbake.stages.bake import aerial_map
    from nightbake.core.bvh import build
    from nightbake.device.rays import DeviceScene

    def timed(fn):
        fn()  # once to build the kernels
        t0 = time.perf_counter()
        fn()
        return time.perf_counter() - t0

    if task == "bake_lamps":
        lamps = random_lamps(arg, 2048.0)
        grid = Grid(0.0, 0.0, 1.0, 2048, 2048)
        seconds = timed(lambda: aerial_map(lamps, grid, 30.0))
    elif task == "bake_texels":
        side = round(math.sqrt(arg))
        lamps = random_lamps(10_000, 2048.0)
        grid = Grid(0.0, 0.0, 2048.0 / side, side, side)
        seconds = timed(lambda: aerial_map(lamps, grid, 30.0))
    elif task in ("trace_lamps", "trace_photons"):  # the gather against lamps; the photon estimator, photons
        seconds = _trace_growth(*((arg, 75_000, "gather") if task == "trace_lamps" else (4, arg, "photons")))
    elif task == "trace_triangles":
        tri, o, d = _tessellated_city(arg)
        t0 = time.perf_counter()
        tree = build(tri)
        build_s = time.perf_counter() - t0
        dev = DeviceScene(tree, tri)
        seconds = timed(lambda: dev.closest_hits(o, d, np.float32(60.0)))
        return seconds, build_s, len(tri), peak_rss_mb()
    elif task == "compose_pixels":
        seconds = _compose_growth(arg)
    else:
        raise ValueError(task)
    return seconds, peak_rss_mb()


def _trace_growth(n_lamps: int, photons: int, direct: str) -> float:
    from nightbake import pipeline
    from nightbake.config import load_scene
    from nightbake.progress import Reporter

    with tempfile.TemporaryDirectory() as tmp:
        over = {"photons": {"per_lamp": photons, "direct": direct}}
        ws = pipeline.Workspace(load_scene(box_city(Path(tmp) / "c", 10, profile="street"), over), Path(tmp) / "o",
                                Reporter(quiet=True))
        pipeline.run_preprocess(ws)
        lamps = ws.lamps.subset(np.arange(n_lamps))
        list(ws.light.tracer.trace(ws.lamps.subset(np.arange(n_lamps, n_lamps + 2))))
        t0 = time.perf_counter()
        for _ in ws.light.tracer.trace(lamps):
            pass
        return time.perf_counter() - t0


def _tessellated_city(n_tri: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """About n_tri triangles: 400 box buildings (4,800 triangles) subdivided 4× per level;
    and 300k photon-like rays from 8 m lamps on its streets."""
    import trimesh

    levels = max(0, round(math.log(n_tri / 4800, 4)))  # each subdivision splits a triangle in four
    rng = np.random.default_rng(1)
    tris = []
    for i in range(20):
        for j in range(20):
            box = trimesh.creation.box(extents=(30, 30, float(rng.uniform(9, 30))))
            for _ in range(levels):
                box = box.subdivide()
            box.apply_translation((12 + 42 * i + 15, 12 + 42 * j + 15, box.extents[2] / 2))
            tris.append(box.triangles)
    tri = np.concatenate(tris)
    n = 300_000
    o = np.c_[rng.uniform(0, 852, n), 6.0 + 42.0 * rng.integers(0, 21, n), np.full(n, 8.0)]
    d = rng.normal(size=(n, 3))
    d[:, 2] = -np.abs(d[:, 2])
    return tri, o, d / np.linalg.norm(d, axis=1, keepdims=True)


def _compose_growth(pixels: int) -> float:
    from dataclasses import replace

    from nightbake import pipeline
    from nightbake.config import load_camera, load_scene
    from nightbake.light.lighting import view_colour
    from nightbake.progress import Reporter
    from nightbake.sources.samplecity import generate

    with tempfile.TemporaryDirectory() as tmp:
        scene = load_scene(generate(Path(tmp) / "c"))
        ws = pipeline.Workspace(scene, Path(tmp) / "o", Reporter(quiet=True))
        pipeline.run_preprocess(ws)
        pipeline.run_bake(ws)
        pipeline.run_improve(ws)  # L_remaining, which a view of untraced lamps shows
        cam = load_camera(scene.compose.cameras[0], scene.origin)
        w = int(round(math.sqrt(pixels * 16 / 9)))
        cam = replace(cam, width=w, height=max(1, pixels // w))
        light = view_colour(ws.light, close=False)
        pipeline.render_view(ws, replace(cam, width=64, height=36), light)
        t0 = time.perf_counter()
        pipeline.render_view(ws, cam, light)
        return time.perf_counter() - t0


GROWTH = [  # (stage, task, axis name, values, quick values)
    ("aerial bake", "bake_lamps", "lamps", [10, 100, 1000, 10_000, 100_000], [100, 1000, 10_000]),
    ("aerial bake", "bake_texels", "map texels", [512**2, 1024**2, 2048**2, 4096**2], [256**2, 512**2, 1024**2]),
    ("trace, gather", "trace_lamps", "lamps", [1, 4, 16, 64], [1, 4]),
    ("trace, photon estimator", "trace_photons", "photons per lamp", [1000, 10_000, 100_000, 1_000_000],
     [1000, 10_000, 100_000]),
    ("closest hits", "trace_triangles", "triangles", [4_800, 19_200, 76_800, 307_200, 1_228_800],
     [4_800, 19_200, 76_800]),
    ("compose", "compose_pixels", "pixels", [57_600, 230_400, 921_600, 3_686_400], [57_600, 230_400]),
]


def bench_growth(say: Callable[[str], None] = print, quick: bool = False) -> list[dict]:
    """Time and memory of each stage against its size; the fitted growth exponents (log-log slope)."""
    rows = []
    say("| stage | grows with | sizes | seconds | time ∝ size^a (fit; largest two) | peak MB | memory ∝ size^b |")
    say("|---|---|---|---|---|---|---|")
    for stage, task, axis, values, quick_values in GROWTH:
        sizes = quick_values if quick else values
        points = [in_fresh_process(_growth_point, task, v) for v in sizes]  # (seconds, peak MB)
        secs = np.array([p[0] for p in points])
        mem = np.array([p[-1] for p in points])
        xs = np.array([p[2] for p in points] if task == "trace_triangles" else sizes, np.float64)
        a = float(np.polyfit(np.log(xs), np.log(np.maximum(secs, 1e-6)), 1)[0])
        # fixed costs flatten the small end; the slope between the two largest sizes is the asymptote
        a_end = float(np.log(secs[-1] / secs[-2]) / np.log(xs[-1] / xs[-2]))
        b = float(np.polyfit(np.log(xs), np.log(mem), 1)[0])
        extra = ""
        if task == "trace_triangles":
            builds = np.array([p[1] for p in points])
            extra = f" (BVH build ∝ n^{np.polyfit(np.log(xs), np.log(builds), 1)[0]:.2f}, {builds[-1]:.2f} s at the largest)"
        say(f"| {stage} | {axis} | {int(xs[0]):,} … {int(xs[-1]):,} | {secs[0]:.3g} … {secs[-1]:.3g} | "
            f"a = {a:.2f}; {a_end:.2f}{extra} | {mem[0]:.0f} … {mem[-1]:.0f} | b = {b:.2f} |")
        rows.append(dict(stage=stage, axis=axis, sizes=sizes, seconds=secs.tolist(), peak_mb=mem.tolist(),
                         time_exponent=a, time_exponent_end=a_end, memory_exponent=b))
    return rows


# ----------------------------------------------------------------------------- a whole city

CITY_BLOCK_M, CITY_STREET_M = 30.0, 12.0
CITY_TRACE_SAMPLE = 32  # lamps traced per city: the trace rate, not a whole-city trace
CLUSTER_SAMPLE = 128    # lamps traced on Dask workers: enough for the rate, not the start, to count
CITY_FACADE_TEXEL_M = 2.0  # the 100,000-lamp city's atlases: 0.14 G texels (at 1 m, 0.56 G: more than 23 GiB)
CLUSTER_RUNS = 5        # the trace on 1 and 2 workers is short: its median over this many runs


def big_city(folder: Path, n_lamps: int, seed: int = 11) -> Path:
    """A deterministic city of about n_lamps / 1.2 box buildings on a square grid of 30 m blocks and
    12 m streets, with n_lamps street lamps (the street optic, 6–10 m) spaced evenly along the streets."""
    import trimesh

    rng = np.random.default_rng(seed)
    n_side = max(1, round(math.sqrt(n_lamps / 1.2)))
    pitch = CITY_BLOCK_M + CITY_STREET_M
    corners = CITY_STREET_M + pitch * np.stack(np.meshgrid(np.arange(n_side), np.arange(n_side)), -1).reshape(-1, 2)
    heights = rng.uniform(9, 30, len(corners))
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    v0, f0 = np.asarray(box.vertices) + 0.5, np.asarray(box.faces)
    verts = (v0[None] * np.c_[np.full((len(corners), 2), CITY_BLOCK_M), heights][:, None]
             + np.c_[corners, np.zeros(len(corners))][:, None]).reshape(-1, 3)
    faces = (f0[None] + 8 * np.arange(len(corners))[:, None, None]).reshape(-1, 3)
    folder.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(verts, faces, process=False).export(str(folder / "city.ply"))
    from nightbake.photometry.write import street_luminaire_ies

    (folder / "street.ies").write_text(street_luminaire_ies("BENCH-STREET", 10000.0, 0.85))
    per_street = max(1, n_lamps // (2 * (n_side + 1)))
    along = np.linspace(CITY_STREET_M, n_side * pitch, per_street)
    rows, k = ["id,x,y,z,flux_lm,profile,azimuth_deg"], 0
    for street in range(n_side + 1):
        c = CITY_STREET_M / 2 + street * pitch
        for a in along:  # one lamp each way, on alternate sides; the street side (C90) toward the axis
            if k < n_lamps:
                rows.append(f"X{k},{a:.2f},{c + 4.0:.2f},{rng.uniform(6, 10):.1f},10000,street.ies,180")
            if k + 1 < n_lamps:
                rows.append(f"Y{k},{c - 4.0:.2f},{a:.2f},{rng.uniform(6, 10):.1f},10000,street.ies,270")
            k += 2
    (folder / "lamps.csv").write_text("\n".join(rows) + "\n")
    (folder / "scene.toml").write_text('[scene]\nname = "big_city"\norigin = [0.0, 0.0]\n[buildings]\n'
                                       'mesh = "city.ply"\n[lamps]\nfile = "lamps.csv"\n'
                                       f'[photons]\nfacade_texel_m = {CITY_FACADE_TEXEL_M}\n')
    return folder / "scene.toml"


CITY_STAGES = ("preprocess", "bake L", "bake facades", "trace", "improve")


def _city_stage(stage: str, folder: str) -> dict:
    """In a fresh process, one stage of the big city in ``folder`` (after the stages before it): its
    seconds and the process's peak memory — each stage's own, since nothing is left from the others."""
    from nightbake import pipeline
    from nightbake.config import load_scene
    from nightbake.progress import Reporter

    ws = pipeline.Workspace(load_scene(Path(folder) / "scene" / "scene.toml"), Path(folder) / "out",
                            Reporter(quiet=True))
    out: dict = {}
    t0 = time.perf_counter()
    if stage == "preprocess":
        pipeline.run_preprocess(ws)
        b, g = ws.prepared.buildings, ws.aerial_grid()
        out.update(blocks=len(b.block_names), triangles=len(b), texels=int(g.width * g.height),
                   tiles=len(ws.tiling(g)), atlas_texels=int(ws.prepared.atlases.n_texels))
    elif stage == "bake L":
        ws.update_aerial("L", ws.lamps)
    elif stage == "bake facades":
        ws.update_aerial("L_facade", ws.lamps, facade=True)
    elif stage == "trace":
        centre = ws.lamps.position[:, :2].mean(axis=0)
        near = np.argsort(np.linalg.norm(ws.lamps.position[:, :2] - centre, axis=1))
        out["sample"] = [ws.lamps.ids[i] for i in near[:CITY_TRACE_SAMPLE]]
        out["cluster_sample"] = [ws.lamps.ids[i] for i in near[:CLUSTER_SAMPLE]]
        ws.light.tracer  # noqa: B018 — the device buffers, facade texels and floor masks, once per city
        out["set-up"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        ws.light._trace(out["sample"])  # the lamps' maps and shares
        out["tracing"] = time.perf_counter() - t1
        p = ws.scene.photons  # the gather's points: sub-texel samples of every floor-slot texel
        out["samples"] = len(out["sample"]) * ws.light.settings.slot_side ** 2 * p.gather_samples
    else:
        pipeline.run_improve(ws)  # I, L_remaining and its facade twin after the traced lamps
    out.update(seconds=time.perf_counter() - t0, peak_mb=peak_rss_mb())
    return out


def _city_stages(n_lamps: int, folder: str) -> dict:
    """Generate a big city and run each stage in a fresh process: seconds and peak memory per stage."""
    rows: dict = {"seconds": {}, "peak_mb": {}}
    in_fresh_process(big_city, Path(folder) / "scene", n_lamps)  # the generator's memory is not preprocess's
    for stage in CITY_STAGES:
        r = in_fresh_process(_city_stage, stage, folder)
        rows["seconds"][stage], rows["peak_mb"][stage] = r.pop("seconds"), r.pop("peak_mb")
        rows.update(r)
    rows.update(lamps=n_lamps, out=str(Path(folder) / "out"), scene=str(Path(folder) / "scene" / "scene.toml"))
    return rows


def _fresh_workspace(scene: str, out: str, name: str):
    """A workspace on a fresh copy of the prepared output folder ``out`` (no cache, shares or masks), beside it."""
    import shutil

    from nightbake import pipeline
    from nightbake.config import load_scene
    from nightbake.progress import Reporter

    work = Path(out).with_name(name)
    shutil.rmtree(work, ignore_errors=True)
    shutil.copytree(out, work, ignore=shutil.ignore_patterns("cache", "improved", "masks"))
    (work / "manifest.json").unlink()
    ws = pipeline.Workspace(load_scene(scene), work, Reporter(quiet=True))
    pipeline.run_preprocess(ws)
    return ws


def _cluster_trace_seconds(scene: str, out: str, lamps: list[str], workers: int, cores: int) -> float:
    """Seconds to trace ``lamps`` on a LocalCluster of ``workers`` of ``cores`` OpenCL threads each
    (started, and warmed with a first lamp, beforehand), from a prepared output folder copied fresh."""
    from nightbake.light.cluster import connect, trace_batch

    ws = _fresh_workspace(scene, out, f"out-{workers}w{cores}c")
    with connect(workers, None, cores) as ws.cluster:
        # every worker opens the workspace and builds its tracer (one lamp) before the clock starts
        first = ws.lamps.ids[0]
        ws.cluster.client.run(trace_batch, scene, {}, str(ws.out.resolve()), {first: ws.light.keys[first]},
                              ws.kernel_device)
        t0 = time.perf_counter()
        ws.light._trace(lamps)  # the lamps' maps and shares, without the update of I and L after it
        return time.perf_counter() - t0


def _worker_pass(scene: str, out: str, lamps: list[str], tag: str, start, part: tuple[int, int] = (0, 1)) -> float:
    """In a one-core process: what worker k of n (``part``) does for ``lamps`` on a cluster, taking every
    n-th of its batches (trace, write each share and facade map), timed from when every process of the
    run has warmed its tracer (``start``: a barrier)."""
    from nightbake.light.cluster import batches, cores_env

    os.environ.update(cores_env(1))  # before the context is made
    ws = _fresh_workspace(scene, out, f"out-work-{tag}")
    light = ws.light
    k, n = part
    mine = batches(ws.lamps.position[ws.lamps.rows_of(lamps), :2], n, light.settings.lamps_per_group(ws.has_glass))
    lamps = [lamps[i] for b in mine[k::n] for i in b]
    list(light.tracer.trace(ws.lamps.select(lamps[:1])))
    start.wait()
    t0 = time.perf_counter()
    for r in light.tracer.trace(ws.lamps.select(lamps)):
        light.write_traced(light.keys[r.lamp_id], r)
    return time.perf_counter() - t0


def work_scaling(scene: str, out: str, lamps: list[str]) -> tuple[float, float]:
    """The tracing work's own speed-up, without Dask or a client: (seconds for one process to do a
    worker's work for ``lamps``, seconds for two processes at once, each taking alternate batches of
    two workers' as a cluster makes them)."""
    import multiprocessing

    with multiprocessing.get_context("spawn").Manager() as manager, fresh_processes(2) as pool:
        one = pool.submit(_worker_pass, scene, out, lamps, "one", manager.Barrier(1)).result()
        both = manager.Barrier(2)
        halves = [pool.submit(_worker_pass, scene, out, lamps, f"half{k}", both, (k, 2)) for k in (0, 1)]
        return one, max(f.result() for f in halves)


PROBE_WORK = {"cpu": 20_000_000, "memory": 100}  # per probe run: loop iterations, passes over 64 MB (1–2 s)


def _probe(kind: str, n: int) -> float:
    """Seconds of work two processes share nothing of: a pure-Python integer loop ("cpu"), or passes
    that read and write 64 MB arrays ("memory": the bandwidth both processes draw on)."""
    t = time.perf_counter()
    if kind == "cpu":
        s = 0
        for i in range(n):
            s += i * i
    else:
        a, b = np.ones(1 << 23), np.empty(1 << 23)
        for _ in range(n):
            np.multiply(a, 1.0000001, out=b)
            a, b = b, a
    return time.perf_counter() - t


def machine_scaling(runs: int = CLUSTER_RUNS, work: dict[str, int] = PROBE_WORK) -> dict[str, tuple[float, float]]:
    """This machine's own speed-up of 2 processes over 1, per probe: (median seconds of one run alone,
    median of two at once, one in each process), ``runs`` times each — the ceiling of any 2-worker
    speed-up measured in the same hour is 2 × the first over the second."""
    out = {}
    with fresh_processes(2) as pool:
        list(pool.map(_probe, ["cpu", "cpu"], [1, 1]))  # both processes started
        for kind, n in work.items():
            one, two = [], []
            for _ in range(runs):
                one.append(pool.submit(_probe, kind, n).result())
                t = time.perf_counter()
                list(pool.map(_probe, [kind, kind], [n, n]))
                two.append(time.perf_counter() - t)
            out[kind] = (float(np.median(one)), float(np.median(two)))
    return out


def bench_city(say: Callable[[str], None] = print, quick: bool = False, lamps: list[int] | None = None) -> list[dict]:
    """A generated city of N lamps and about N/1.2 buildings per size: seconds and peak memory per stage
    (each stage in a fresh process), the growth exponent of each in lamps, and the speed-up of tracing on
    2 Dask workers over 1."""
    sizes = lamps or ([300, 1000] if quick else [1000, 10_000, 100_000])
    rows = []
    say(f"a generated city per size, each stage in a fresh process; trace: the {CITY_TRACE_SAMPLE} lamps nearest its "
        "centre, direct light gathered (set-up: device buffers, facade texels, floor masks); improve: I, "
        "L_remaining and its facade twin brought up to date after them")
    head = ["lamps", "blocks", "L texels", "tiles", "atlas texels"]
    widths = [8, 8, 10, 6, 12] + [28 if st == "trace" else 13 for st in CITY_STAGES] + [9]
    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            try:
                r = _city_stages(n, str(Path(tmp) / f"city{n}"))
            except NightbakeError as e:  # what this machine cannot hold: say so, measure the others
                say(f"{n:>8} lamps: refused: {e}")
                continue
            rows.append(r)
            t, mb = r["seconds"], r["peak_mb"]
            lines.append(([r["lamps"], r["blocks"], f"{r['texels'] / 1e6:.1f} M", r["tiles"],
                           f"{r['atlas_texels'] / 1e6:.1f} M"], t, mb, r))
        say("seconds per stage (trace: set-up + tracing, lamps/s and gathered floor points/s):")
        _print(say, head + list(CITY_STAGES) + ["total s"], widths)
        for first, t, mb, r in lines:
            cells = [f"{t[st]:.1f}" if st != "trace" else
                     f"{r['set-up']:.1f}+{r['tracing']:.1f} ({CITY_TRACE_SAMPLE / r['tracing']:.0f}/s, "
                     f"{r['samples'] / r['tracing'] / 1e6:.1f} M pt/s)"
                     for st in CITY_STAGES]
            _print(say, first + cells + [f"{sum(t.values()):.1f}"], widths)
        say("peak memory per stage, MB (a whole L in float32 would be the last column):")
        _print(say, head + list(CITY_STAGES) + ["whole L MB"], widths)
        for first, t, mb, r in lines:
            _print(say, first + [f"{mb[st]:.0f}" for st in CITY_STAGES] + [f"{r['texels'] * 4 / 1e6:.0f}"], widths)
        if len(rows) > 1:
            xs = np.log([r["lamps"] for r in rows])

            def slope(key: str, st: str) -> float:
                return float(np.polyfit(xs, np.log([max(r[key][st], 1e-3) for r in rows]), 1)[0])
            say("growth exponents in lamps (∝ lamps^a; area grows as lamps): seconds " +
                ", ".join(f"{st} {slope('seconds', st):.2f}" for st in CITY_STAGES) + "; peak memory " +
                ", ".join(f"{st} {slope('peak_mb', st):.2f}" for st in CITY_STAGES))
        import importlib.util

        if importlib.util.find_spec("distributed") is None:
            say("tracing on Dask workers: not measured (pip install 'nightbake[cluster]')")
            return rows
        r = rows[0]
        # (workers, cores each): the scaling of one-core workers, and one worker on every core (--workers 1)
        setups = ((1, 1), (2, 1), (1, 2))
        runs = {w: sorted(_cluster_trace_seconds(r["scene"], r["out"], r["cluster_sample"], *w)
                          for _ in range(CLUSTER_RUNS)) for w in setups}
        secs = {w: float(np.median(v)) for w, v in runs.items()}
        parts = [f"{w} worker{'s' * (w > 1)} of {c} core{'s' * (c > 1)} {secs[w, c]:.2f} s "
                 f"({runs[w, c][0]:.2f}–{runs[w, c][-1]:.2f})" for w, c in setups]
        say(f"trace of {len(r['cluster_sample'])} lamps of the {r['lamps']}-lamp city on Dask workers, median of "
            f"{CLUSTER_RUNS} runs (range): {', '.join(parts)}; 2 one-core workers over 1: "
            f"{secs[1, 1] / secs[2, 1]:.2f}×, over 1 two-core worker: {secs[1, 2] / secs[2, 1]:.2f}×")
        work = [work_scaling(r["scene"], r["out"], r["cluster_sample"]) for _ in range(CLUSTER_RUNS)]
        alone, both = (float(np.median(v)) for v in zip(*work))
        say(f"the workers' own work for those lamps (trace, write each share), without Dask or a client, medians of "
            f"{CLUSTER_RUNS} runs: {alone:.2f} s in one process, {both:.2f} s in two at once (alternate batches): "
            f"{alone / both:.2f}×")
        machine = machine_scaling(CLUSTER_RUNS, {k: max(1, n // 10) for k, n in PROBE_WORK.items()} if quick
                                  else PROBE_WORK)
        say("this machine's own speed-up of 2 processes over 1 on work that shares nothing, medians of "
            f"{CLUSTER_RUNS} runs: " + ", ".join(f"{kind} {2 * one / two:.2f}× ({one:.2f} s alone, {two:.2f} s for "
                                                  "two at once)" for kind, (one, two) in machine.items()))
        rows.append(dict(workers={f"{w}x{c}": v for (w, c), v in runs.items()}, machine=machine, work=work))
    return rows


SUITES: dict[str, Callable] = {"bake": bench_bake, "trace": bench_trace, "direct": bench_direct, "rays": bench_rays,
                                "compose": bench_compose, "growth": bench_growth, "city": bench_city}
