"""The one place that knows the stage order.

Each stage is a short function: it asks the workspace for typed inputs, calls the
stage modules, and records what it did in the manifest. Products are remade only
when their keys (:mod:`nightbake.store.keys`) changed: a stage whose products are
all up to date is reported as skipped.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.markup import escape

from nightbake.config import Camera, load_camera
from nightbake.core.imageio import atomic_path, write_png
from nightbake.core.raster import Grid
from nightbake.errors import NightbakeError
from nightbake.light.lighting import tinted, view_colour, view_lighting
from nightbake.stages import bake, compose, preprocess
from nightbake.store import keys as K
from nightbake.store.manifest import StageRecord, ViewRecord
from nightbake.workspace import Workspace

__all__ = ["Workspace", "run_preprocess", "run_bake", "run_trace", "run_improve", "run_compose", "run_measure",
           "run_all"]


def _record(ws: Workspace, stage: str, done: bool, t0: float, **detail) -> None:
    seconds = time.perf_counter() - t0
    ws.manifest.stages[stage] = StageRecord("done" if done else "skipped", round(seconds, 4), detail)
    ws.manifest.save()
    if done:
        ws.report.info(f"[green]{stage:<10}[/green] done in {seconds:.2f} s")
    else:
        ws.report.info(f"[dim]{stage:<10} skipped: inputs and parameters unchanged[/dim]")


# ----------------------------------------------------------------------------- stages

def run_preprocess(ws: Workspace) -> None:
    """Prepared geometry, floor albedo and the lamp grid, each made only when its own key changed."""
    s, t0 = ws.scene, time.perf_counter()
    ws.record_inputs()

    def geometry() -> None:
        path = ws.out / "prepared.npz"
        with atomic_path(path) as tmp, ws.report.bar("buildings, tile by tile", 1) as up:
            made = preprocess.write_prepared(s, tmp, ws.out, up)  # through files beside it
        if dropped := made.pop("dropped"):
            ws.report.warn(f"{dropped} degenerate (zero-area) or repeated triangles dropped from {s.buildings.mesh}")
        ws.manifest.record_output("prepared", path, kind="npz", **made)
        ws.invalidate("prepared")

    def albedo() -> None:
        image, grid = preprocess.floor_reflectance(s)
        tiling = ws.tiling(grid)
        ws.save_tiles("floor_albedo", "floor_albedo", tiling, {t: K.digest([ws.albedo_key, t]) for t in tiling},
                      lambda t: image[tiling.window(t)], "reflectance (linear)", ("R", "G", "B"))
        ws.invalidate("floor_albedo")

    def lamp_grid() -> None:
        domain = preprocess.floor_domain(s, ws.lamps, ws.prepared.buildings)
        preprocess.check_floor(s, ws.lamps, ws.prepared.buildings, domain, ws.out)
        ws.save_json("lamp_grid", "lamp_grid.json", preprocess.lamp_grid(ws.lamps, s.grid.cell_m, domain),
                     domain_local=list(domain))
        ws.invalidate("lamp_grid")

    made = {"prepared": ws.run_product("prepared", ws.geometry_key, ["prepared"], geometry)}
    if s.floor.orthophoto is not None:
        made["floor_albedo"] = ws.run_product("floor_albedo", K.digest([ws.albedo_key, s.tiles.texels]),
                                              ["floor_albedo"], albedo)
    made["lamp_grid"] = ws.run_product("lamp_grid", ws.domain_key, ["lamp_grid"], lamp_grid)
    _record(ws, "preprocess", any(made.values()), t0, made=made)


def run_bake(ws: Workspace) -> None:
    """L (and its facade twin), re-baked only around the lamps that changed."""
    t0 = time.perf_counter()
    # and every lamp's unoccluded light on every facade texel in its reach
    made = {"L": ws.update_aerial("L", ws.lamps), "L_facade": ws.update_aerial("L_facade", ws.lamps, facade=True)}
    _record(ws, "bake", any(made.values()), t0, made=made, **lookup_error(ws))


def lookup_error(ws: Workspace) -> dict:
    """With ``[aerial] lookup = "resampled"``: each measured profile's resampling error, said (with a hint
    where it passes 1 %), for the bake's record."""
    cells = ws.scene.aerial.octahedral
    errors = bake.resampling_errors(ws.lamps, cells) if cells else {}
    if errors:
        name = max(errors, key=errors.get)
        hint = ", raise [aerial] lookup_cells for less" if errors[name] > 0.01 else ""
        said = (f"L reads {len(errors)} measured profile{'s' * (len(errors) > 1)} resampled on {cells}² cells: at "
                f"most {errors[name]:.2%} of a peak off the table ({name}){hint}")
        ws.report.info(f"[dim]{'':<10} {escape(said)}[/dim]")
    return {"lookup_error": errors} if errors else {}


def run_trace(ws: Workspace, lamp_ids: list[str]) -> dict:
    """Trace (or find in the cache) the given lamps; the trace stage of `nightbake trace`."""
    unknown = [i for i in lamp_ids if i not in ws.lamps.ids]
    if unknown:
        raise NightbakeError(f"no lamp with id {unknown[0]!r}", ws.scene.lamps.file)
    t0 = time.perf_counter()
    summary = ws.light.ensure_traced(lamp_ids)
    if not summary["traced"]:
        rescaled = f", {summary['rescaled']} rescaled to their new flux" if summary["rescaled"] else ""
        ws.report.info(f"[dim]{'':<10} the {summary['requested']} lamps needed are in the cache{rescaled}[/dim]")
    _record(ws, "trace", bool(summary["traced"] or summary["improved"]), t0, **summary)
    return summary


def run_improve(ws: Workspace) -> None:
    """Bring I, L of the remaining lamps and the lamp states up to date (also done by trace and compose)."""
    t0 = time.perf_counter()
    wrote = ws.light.update()
    _record(ws, "improve", wrote, t0, lamps_in_I=len(ws.light.computed()))


def run_compose(ws: Workspace, camera_file: Path, trace: bool = True, aerial_only: bool = False) -> Path:
    """Render one camera; returns the PNG path. A close camera traces the lamps it needs first
    (unless ``trace`` is off); ``aerial_only`` renders from L of every lamp (the far solution)."""
    s, m, t0 = ws.scene, ws.manifest, time.perf_counter()
    cam = load_camera(camera_file, s.origin)
    camera_sha = ws.files.sha256(Path(camera_file), "camera")
    close = cam.position[2] < s.compose.close_height_m and not aerial_only
    traced: list[str] = []
    if not aerial_only:
        if close and trace:
            traced = ws.light.ensure_traced(close_lamps(ws, cam))["traced_lamps"]
        else:
            ws.light.update()
    name = view_name(ws, cam, Path(camera_file), aerial_only)
    light_names = ws.aerial_names(remaining=not aerial_only)
    if not aerial_only:
        light_names += ["I_floor", "I_coverage", "I_facade"]
    state = None
    if close:
        st = ws.light
        state = [(i, st.keys[i], st.scale(i, st.cache.entry(st.keys[i]).flux_lm)) for i in sorted(st.cached_lamps())]
    key = K.digest({"camera": camera_sha, "compose": m.parameters["compose"],
                    "materials": [m.parameters.get(t) for t in ("floor", "buildings")],
                    "maps": m.output_hashes(["prepared", "floor_albedo"] + light_names), "cached": state,
                    "aerial_only": aerial_only, "tints": {sp: t.tolist() for sp, t in ws.tints.items()}})
    names = [f"view:{name}:exr", f"view:{name}:png"]
    png = ws.out / "views" / f"{name}.png"

    def render() -> None:
        if aerial_only:
            light = tinted(ws.tints, lambda sp: ws.aerial_lighting(remaining=False, spectrum=sp))
            sources = {"aerial": list(ws.lamps.ids), "improved": [], "cached": []}
        else:
            light = view_colour(ws.light, close)
            cached = set(ws.light.cached_lamps()) if close else set()
            computed = ws.light.computed()
            sources = {"aerial": [i for i in ws.lamps.ids if i not in computed],
                       "improved": [i for i in computed if i not in cached], "cached": sorted(cached)}
        image = render_view(ws, cam, light)
        ws.save_exr(names[0], f"views/{name}.exr", image, "cd/m2", camera=str(camera_file))
        write_png(png, compose.tone_map(image, cam.exposure))
        m.record_output(names[1], png, shape=[cam.height, cam.width], channels=["R", "G", "B"], dtype="uint8",
                        units="display sRGB", exposure=cam.exposure)
        m.views[name] = ViewRecord(ws.files.rel(Path(camera_file)), bool(close), sources, f"views/{name}.png")

    made = ws.run_product(f"view:{name}", key, names, render)
    _record(ws, f"compose:{name}", made or bool(traced), t0, traced_lamps=traced)
    return png


def view_name(ws: Workspace, cam: Camera, camera_file: Path, aerial_only: bool) -> str:
    """The camera's name — with a digest of its path when another camera file of that name made a view."""
    name = f"{cam.name}-L" if aerial_only else cam.name
    rel = ws.files.rel(camera_file)
    other = ws.manifest.views.get(name)
    if other is not None and other.camera != rel:
        name = f"{name}-{hashlib.sha256(rel.encode()).hexdigest()[:8]}"
    return name


def close_lamps(ws: Workspace, cam: Camera, coarse: tuple[int, int] = (80, 45)) -> list[str]:
    """The lamps that light what a close camera sees near it: the lamp grid is queried around
    the camera, and a lamp is kept when its reach holds a point the camera sees within two grid
    cells. Farthest first: when they outnumber the cache, the nearest are the ones it keeps."""
    from dataclasses import replace

    c = ws.scene.grid.cell_m
    r_max = ws.scene.aerial.r_max_m
    near_ids = lamps_near_camera(ws, cam, 2 * c + r_max)
    if not near_ids:
        return []
    small = replace(cam, width=coarse[0], height=coarse[1])
    eye, dirs = compose.primary_rays(small)
    t, prim, _, _ = ws.device.closest_hits(np.broadcast_to(eye, dirs.shape), dirs, np.float32(2 * c))
    seen = (eye + t.astype(np.float64)[:, None] * dirs)[prim != -1][:, :2]
    idx = ws.lamps.rows_of(near_ids)
    xy = ws.lamps.position[idx, :2]
    lit = np.zeros(len(idx), bool)
    for k0 in range(0, len(seen), 512):
        d2 = ((seen[None, k0:k0 + 512] - xy[:, None]) ** 2).sum(-1)
        lit |= (d2 <= r_max**2).any(axis=1)
    order = np.argsort(np.hypot(*(xy - eye[:2]).T))
    # traced farthest first, so the nearest stay in the cache when it is too small for all
    return [near_ids[k] for k in order[::-1] if lit[k]]


def lamps_near_camera(ws: Workspace, cam: Camera, radius: float | None = None) -> list[str]:
    """The lamps of the grid cells a disc around the camera touches (default: one cell —
    the camera's cell and the eight around it; paper: 40 m cells)."""
    r = ws.scene.grid.cell_m if radius is None else radius
    return preprocess.lamps_near(ws.lamp_grid, cam.position[0], cam.position[1], r)


def lamps_reaching(ws: Workspace, grid: Grid) -> list[str]:
    """Ids of the lamps whose reach (r_max) touches a grid's rectangle."""
    p = ws.lamps.position
    dx = np.maximum(np.maximum(grid.x0 - p[:, 0], p[:, 0] - grid.x1), 0.0)
    dy = np.maximum(np.maximum(grid.y0 - p[:, 1], p[:, 1] - grid.y1), 0.0)
    return [ws.lamps.ids[i] for i in np.flatnonzero(dx * dx + dy * dy <= ws.scene.aerial.r_max_m**2)]


def run_measure(ws: Workspace, window: tuple[float, float, float, float], texel: float, source: str,
                lamp_ids: list[str] | None = None):
    """Floor illuminance over a world window from one source (see nightbake.stages.measure)."""
    from nightbake.stages.measure import SOURCES, Measurement, sample_floor_map, window_grid

    if source not in SOURCES:
        raise NightbakeError(f"--source {source!r}: choose one of {', '.join(SOURCES)}")
    if source == "total" and lamp_ids is not None:
        raise NightbakeError("--lamps picks the lamps of --source aerial or photons; --source total is the "
                             "light of every lamp, as a view composes it")
    grid = window_grid(window, texel, ws.scene.origin)
    if lamp_ids is None:
        lamp_ids = lamps_reaching(ws, grid)
    unknown = [i for i in lamp_ids if i not in ws.lamps.ids]
    if unknown:
        raise NightbakeError(f"--lamps: no lamp with id {unknown[0]!r}", ws.scene.lamps.file)
    if source == "aerial":
        sub = ws.lamps.select(lamp_ids)
        lux = bake.aerial_map(sub, grid, ws.scene.aerial.r_max_m, octahedral=ws.scene.aerial.octahedral
                              ).astype(np.float64)
    elif source == "photons":
        lux = np.zeros(grid.shape)
        cap = ws.scene.cache.capacity_lamps
        for k in range(0, len(lamp_ids), cap):  # no more at a time than the cache holds
            part = lamp_ids[k:k + cap]
            ws.light.ensure_traced(part)
            for i in part:
                lux += sample_floor_map(*ws.light.floor_map(i), grid)
    else:  # the very E_total a close view composes (all the scene's lamps)
        ws.light.update()
        lux = view_lighting(ws.light, close=True).floor_grid(grid)
    out = np.where(ws.floor_masks.under(grid) > 0, np.nan, lux).astype(np.float32)
    return Measurement(grid, out, source, tuple(lamp_ids))


def render_view(ws: Workspace, cam: Camera, light) -> np.ndarray:
    b = ws.prepared.buildings
    c = ws.scene.compose
    return compose.render(cam, ws.device, b.normals, b.material, ws.materials(), light, ws.lamps.position,
                          ws.lamp_tints(), c.sky_cd_m2, c.ambient_lux)


@dataclass(frozen=True)
class RunResult:
    views: list[Path]


def run_all(ws: Workspace, cameras: list[Path] | None = None) -> RunResult:
    """Every stage in order: preprocess, bake, trace (the lamps the close cameras need), improve,
    compose (the scene's cameras, or the given ones)."""
    cams = cameras if cameras is not None else list(ws.scene.compose.cameras)
    run_preprocess(ws)
    run_bake(ws)
    needed = []
    for c in cams:
        cam = load_camera(c, ws.scene.origin)
        if cam.position[2] < ws.scene.compose.close_height_m:
            needed += close_lamps(ws, cam)
    run_trace(ws, list(dict.fromkeys(needed)))
    run_improve(ws)
    views = [run_compose(ws, c) for c in cams]
    return RunResult(views)


# ----------------------------------------------------------------------------- report

def run_report(ws: Workspace) -> list[Path]:
    """The EN 13201 illuminance criteria of every road of ``[roads] file``, as ``OUT/report/report.md``,
    ``report.html`` and ``roads.csv``."""
    from nightbake.core.roads import load_roads
    from nightbake.exports.report import write_report
    from nightbake.stages.report import evaluate

    s = ws.scene
    if s.roads is None:
        raise NightbakeError("no [roads] file in the scene: give a GeoJSON of road lines or areas "
                             "(`import-osm` writes roads.geojson)", s.path)
    t0 = time.perf_counter()
    roads = load_roads(s.roads.file, s.origin)
    run_preprocess(ws)
    mf = s.report.maintenance_factor
    results = []
    with ws.report.bar(f"EN 13201 fields of {len(roads)} roads", len(roads)) as up:
        for k, road in enumerate(roads, 1):
            results.append(evaluate(road, ws.lamps, ws.device, s.aerial.r_max_m, mf))
            up(k)
    lamp_xy = dict(zip(ws.lamps.ids, ws.lamps.position[:, :2]))
    paths = write_report(results, ws.out / "report", s.scene.name, lamp_xy, mf)
    for path in paths:
        ws.manifest.record_output(f"report:{path.name}", path, kind=path.suffix[1:])
    met = sum(1 for r in results if r.verdict()[0])
    _record(ws, "report", True, t0, roads=len(roads), points=int(sum(len(r.e) for r in results)), meet=met)
    ws.report.info(f"report written: {paths[1]}")
    return paths


# ----------------------------------------------------------------------------- export

EXPORT_FORMATS = ("glb", "gltf", "geotiff", "html")


def run_export(ws: Workspace, fmt: str = "glb") -> Path:
    """The baked light where users use it (``OUT/export``): ``glb`` (buildings, floor, lamps and lightmaps
    on TEXCOORD_1; ``gltf``: the same as .gltf + .bin), ``geotiff`` (the floor maps E_total, L and I as
    float32 lux bands) or ``html`` (the glb and a page that shows it in a browser)."""
    from nightbake.exports.geotiff import write_geotiff
    from nightbake.exports.gltf import write_glb
    from nightbake.exports.html import write_page
    from nightbake.stages.export import baked

    if fmt not in EXPORT_FORMATS:
        raise NightbakeError(f"--format {fmt!r}: choose one of {', '.join(EXPORT_FORMATS)}")
    t0 = time.perf_counter()
    run_preprocess(ws)
    run_bake(ws)
    ws.light.update()
    folder, grid = ws.out / "export", ws.aerial_grid()
    if fmt == "geotiff":  # photopic lux; every computed lamp, the cached ones at full resolution
        total, L = view_lighting(ws.light, close=True), ws.aerial_lighting(remaining=False)
        improved = ws.light.improved_maps(list(ws.light.computed()))  # (the view's lighting keeps the cached apart)

        def bands(g: Grid) -> dict[str, np.ndarray]:
            X, Y = (a.ravel() for a in np.meshgrid(*g.centres()))
            return {"E_total": total.floor_grid(g), "L": L.floor(X, Y).reshape(g.shape),
                    "I": improved.floor_lux(X, Y).reshape(g.shape)}
        path = write_geotiff(folder / "city_floor_lux.tif", ("E_total", "L", "I"), ws.tiling(grid), bands,
                             ws.scene.origin, ws.scene.scene.crs, ws.scene.path)
    else:
        path = write_glb(baked(ws, view_colour(ws.light, close=True), grid), folder, "city",
                         ".gltf" if fmt == "gltf" else ".glb")
        if fmt == "html":
            cams = [load_camera(c, ws.scene.origin) for c in ws.scene.compose.cameras]
            exposure = float(np.median([c.exposure for c in cams])) if cams else 0.3
            path = write_page(folder, path.name, ws.scene.scene.name, exposure)
    _record(ws, f"export:{fmt}", True, t0)
    ws.report.info(f"export written: {path}")
    return path
