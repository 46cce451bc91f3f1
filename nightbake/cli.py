"""The ``nightbake`` command line: thin typer commands over :mod:`nightbake.pipeline`.

:class:`NightbakeError` is caught here, and only here: its message is printed
and the exit code is 2, without a traceback. So are the operating system's
refusals (OSError: a full disk, a file that vanished) and a MemoryError the
stages' estimates did not foresee. :class:`NightbakeWarning` prints as a
warning line. A command that opens an output folder holds its lock throughout.
"""

from __future__ import annotations

import contextlib
import functools
import signal
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.markup import escape

from nightbake.errors import NightbakeError

app = typer.Typer(
    name="nightbake",
    help="Bake night-time city lighting (NightLighting): aerial light map L, per-lamp photon maps in an "
         "LRU atlas cache, improved maps I, and composed views, all in physical units.",
    no_args_is_help=True, pretty_exceptions_show_locals=False, add_completion=False,
)
err = Console(stderr=True, highlight=False)


_held: list[contextlib.ExitStack] = []  # the running command's locks (released when it returns)


def command(name: str | None = None) -> Callable:
    """Register a CLI command whose NightbakeError becomes a message and exit code 2."""

    def register(fn: Callable) -> Callable:
        @functools.wraps(fn)
        def run_command(*args, **kwargs):
            from nightbake.core.files import os_error
            from nightbake.progress import warnings_said

            with warnings_said(err), contextlib.ExitStack() as held:
                _held.append(held)
                try:
                    return fn(*args, **kwargs)
                except (NightbakeError, OSError, MemoryError) as e:
                    if isinstance(e, OSError):
                        e = os_error(e)
                    elif isinstance(e, MemoryError):
                        e = NightbakeError("out of memory: choose coarser texels, fewer photons or a smaller "
                                           "picture")
                    err.print(f"[bold red]error:[/bold red] {escape(str(e))}", soft_wrap=True)
                    raise typer.Exit(e.exit_code) from None
                except KeyboardInterrupt:  # every file is written under a temporary name: nothing is torn
                    err.print("[bold red]interrupted:[/bold red] what was finished is kept; run the command "
                              "again to go on", soft_wrap=True)
                    raise typer.Exit(130) from None
                finally:
                    _held.pop()

        app.command(name)(run_command)
        return fn

    return register


def _lock(out: Path, say: Callable[[str], None]) -> None:
    """Hold the output folder's lock until the command returns."""
    from nightbake.store.lock import locked

    _held[-1].enter_context(locked(out, say))


SceneArg = Annotated[Path, typer.Argument(help="scene.toml, or the folder that holds it")]
OutOpt = Annotated[Optional[Path], typer.Option("--out", "-o", help="Output folder [default: out/<scene name>]")]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress or messages (errors still print)")]
WorkersOpt = Annotated[Optional[int], typer.Option("--workers", help="Trace on a Dask cluster of N worker processes "
                                                  "on this machine (pip install 'nightbake[cluster]')")]
SchedulerOpt = Annotated[Optional[str], typer.Option("--scheduler", help="Trace on the Dask cluster at this address "
                                                     "(its workers must see the scene and --out at the same paths)")]
SetOpt = Annotated[Optional[list[str]], typer.Option(
    "--set", help="Override a scene key for this run: TABLE.KEY=VALUE, e.g. photons.gather_samples=16 (repeatable)")]


def _ids(text: str) -> list[str]:
    """Lamp ids from a comma-separated option."""
    return [i.strip() for i in text.split(",") if i.strip()]


def _workspace(scene_path: Path, out: Path | None, quiet: bool, overrides: dict | None = None,
               sets: list[str] | None = None):
    from nightbake.config import load_scene, parse_overrides
    from nightbake.pipeline import Workspace
    from nightbake.progress import Reporter

    merged = parse_overrides(sets)
    for table, values in (overrides or {}).items():  # the commands' own options win over --set
        merged.setdefault(table, {}).update({k: v for k, v in values.items() if v is not None})
    scene = load_scene(scene_path, merged)
    report = Reporter(quiet)
    for note in scene.notices:
        report.info(note)
    folder = out if out is not None else Path("out") / scene.scene.name
    _lock(folder, report.info)
    return Workspace(scene, folder, report)


@command()
def preprocess(scene: SceneArg, out: OutOpt = None, quiet: QuietOpt = False, sets: SetOpt = None) -> None:
    """Histogram-match the orthophoto to the night photo; prepare blocks, facades, atlases, BVH, lamp grid."""
    from nightbake import pipeline

    pipeline.run_preprocess(_workspace(scene, out, quiet, sets=sets))


@command()
def bake(scene: SceneArg, out: OutOpt = None, quiet: QuietOpt = False, sets: SetOpt = None) -> None:
    """Bake the aerial light map L (lux): every lamp's exact unoccluded floor illuminance, summed."""
    from nightbake import pipeline

    ws = _workspace(scene, out, quiet, sets=sets)
    pipeline.run_preprocess(ws)  # (skipped when up to date)
    pipeline.run_bake(ws)


@command()
def export(scene: SceneArg, out: OutOpt = None,
           fmt: Annotated[list[str], typer.Option("--format", "-f", help="glb (the scene with lightmaps on "
                                                  "TEXCOORD_1), gltf (the same as .gltf + .bin), geotiff (floor "
                                                  "lux maps) or html (the glb and a page showing it in a "
                                                  "browser); repeat for several")] = ["glb"],
           quiet: QuietOpt = False, sets: SetOpt = None) -> None:
    """Export the baked light to OUT/export: a glb with lightmaps, a GeoTIFF of the floor lux maps, a web page."""
    from nightbake import pipeline

    ws = _workspace(scene, out, quiet, sets=sets)
    for f in dict.fromkeys(fmt):
        if f == "glb" and "html" in fmt:
            continue  # the page's export writes the glb
        pipeline.run_export(ws, f)


@command()
def report(scene: SceneArg, out: OutOpt = None, quiet: QuietOpt = False, sets: SetOpt = None) -> None:
    """EN 13201 street lighting report of the scene's roads: OUT/report/report.md, report.html, roads.csv."""
    from nightbake import pipeline

    pipeline.run_report(_workspace(scene, out, quiet, sets=sets))


@command("render-glb")
def render_glb(glb: Annotated[Path, typer.Argument(help="A .glb that `nightbake export` wrote")],
               camera: Annotated[Path, typer.Option("--camera", help="Camera file (world coordinates)")],
               out: Annotated[Optional[Path], typer.Option("--out", help="PNG to write (an EXR of cd/m² "
                                                           "beside it); default GLB-CAMERA.png beside the glb")] = None,
               quiet: QuietOpt = False) -> None:
    """Render an exported glb as an engine shows it (unlit surfaces lit by their lightmaps): a check of the export."""
    from nightbake.config import load_camera
    from nightbake.core.files import check_file
    from nightbake.core.imageio import write_exr, write_png
    from nightbake.exports.readback import load_glb, render
    from nightbake.stages.compose import tone_map

    scene = load_glb(check_file(glb))
    cam = load_camera(camera, scene.origin)
    png = out or glb.with_name(f"{glb.stem}-{camera.stem}.png")
    image = render(scene, cam)
    write_exr(png.with_suffix(".exr"), image, attributes={"units": "cd/m2"})
    write_png(png, tone_map(image, cam.exposure))
    if not quiet:
        err.print(f"rendered from the glb: {png}")


@command()
def trace(scene: SceneArg, out: OutOpt = None,
          lamps: Annotated[Optional[str], typer.Option("--lamps", help="Lamp ids, comma-separated")] = None,
          camera: Annotated[Optional[Path], typer.Option("--camera", help="Trace the lamps in the grid cells "
                                                         "around this camera")] = None,
          all_lamps: Annotated[bool, typer.Option("--all", help="Trace every lamp")] = False,
          photons: Annotated[Optional[int], typer.Option("--photons", help="Photons per lamp")] = None,
          floor_texel: Annotated[Optional[float], typer.Option("--floor-texel", help="Floor map texel, m")] = None,
          facade_texel: Annotated[Optional[float], typer.Option("--facade-texel", help="Facade texel, m")] = None,
          splat_radius: Annotated[Optional[float], typer.Option("--splat-radius", help="Splat radius, m")] = None,
          bounces: Annotated[Optional[int], typer.Option("--bounces", help="Diffuse bounces")] = None,
          seed: Annotated[Optional[int], typer.Option("--seed", help="Random seed")] = None,
          workers: WorkersOpt = None, scheduler: SchedulerOpt = None,
          quiet: QuietOpt = False, sets: SetOpt = None) -> None:
    """Trace photons per lamp into floor and facade photon maps (the LRU atlas cache)."""
    from nightbake import pipeline
    from nightbake.config import load_camera
    from nightbake.light.cluster import connect

    overrides = {"photons": {"per_lamp": photons, "floor_texel_m": floor_texel, "facade_texel_m": facade_texel,
                             "splat_radius_m": splat_radius, "diffuse_bounces": bounces, "seed": seed}}
    ws = _workspace(scene, out, quiet, overrides, sets)
    if sum([lamps is not None, camera is not None, all_lamps]) != 1:
        raise NightbakeError("say which lamps to trace: one of --lamps ID,ID,..., --camera FILE or --all")
    pipeline.run_preprocess(ws)
    if all_lamps:
        ids = list(ws.lamps.ids)
    elif camera is not None:
        ids = pipeline.lamps_near_camera(ws, load_camera(camera, ws.scene.origin))
    else:
        ids = _ids(lamps)
    with connect(workers, scheduler) as ws.cluster:
        summary = pipeline.run_trace(ws, ids)
    rescaled = f" ({summary['rescaled']} rescaled to a new flux)" if summary["rescaled"] else ""
    kept = f", {summary['kept_from_before']} kept from before" if summary["kept_from_before"] else ""
    ws.report.info(f"trace: {summary['requested']} lamps, {summary['hits']} in the cache{rescaled}{kept}, "
                   f"{summary['traced']} traced")


@command()
def improve(scene: SceneArg, out: OutOpt = None, quiet: QuietOpt = False, sets: SetOpt = None) -> None:
    """Fold the computed lamps into the improved maps I and take them out of L (push-pull)."""
    from nightbake import pipeline

    ws = _workspace(scene, out, quiet, sets=sets)
    pipeline.run_preprocess(ws)
    pipeline.run_bake(ws)
    pipeline.run_improve(ws)
    ws.report.info(f"improve: {len(ws.light.computed())} lamps in I, {len(ws.light.cached_lamps())} in the cache")


@command()
def compose(scene: SceneArg,
            camera: Annotated[Optional[list[Path]], typer.Option("--camera", "-c",
                              help="Camera JSON file (repeatable) [default: the scene's cameras]")] = None,
            no_trace: Annotated[bool, typer.Option("--no-trace", help="Render from what is there: trace nothing, "
                                                   "even for a close camera")] = False,
            aerial_only: Annotated[bool, typer.Option("--aerial-only", help="Render from L of every lamp alone "
                                                      "(view NAME-L)")] = False,
            out: OutOpt = None, quiet: QuietOpt = False, sets: SetOpt = None) -> None:
    """Render views (EXR in cd/m², tone-mapped PNG) from camera files, with E_total from L, I and the cache."""
    from nightbake import pipeline

    ws = _workspace(scene, out, quiet, sets=sets)
    cams = camera or list(ws.scene.compose.cameras)
    if not cams:
        raise NightbakeError("no camera: pass --camera FILE or list cameras in [compose] cameras", ws.scene.path)
    pipeline.run_preprocess(ws)
    pipeline.run_bake(ws)
    for c in cams:
        png = pipeline.run_compose(ws, c, trace=not no_trace, aerial_only=aerial_only)
        ws.report.info(f"view written: {png}")


@command()
def run(scene: SceneArg, out: OutOpt = None, workers: WorkersOpt = None, scheduler: SchedulerOpt = None,
        quiet: QuietOpt = False, sets: SetOpt = None) -> None:
    """Run every stage in order and compose the scene's cameras."""
    from nightbake import pipeline
    from nightbake.light.cluster import connect

    ws = _workspace(scene, out, quiet, sets=sets)
    with connect(workers, scheduler) as ws.cluster:
        result = pipeline.run_all(ws)
    for v in result.views:
        ws.report.info(f"view written: {v}")


@command()
def measure(scene: SceneArg,
            window: Annotated[tuple[float, float, float, float], typer.Option(
                "--window", help="World rectangle XMIN YMIN XMAX YMAX, m")],
            texel: Annotated[float, typer.Option("--texel", help="Texel size of the grid, m")] = 0.5,
            source: Annotated[str, typer.Option("--source", help="aerial | photons | total")] = "total",
            lamps: Annotated[Optional[str], typer.Option("--lamps", help="Only these lamp ids, comma-separated "
                                                         "[default: every lamp that reaches the window]")] = None,
            save: Annotated[Optional[Path], typer.Option("--save", help="Write the grid: .npy, .exr or .csv")]
            = None, out: OutOpt = None, quiet: QuietOpt = False, sets: SetOpt = None) -> None:
    """Floor illuminance (lux) over a window: prints e_avg, e_min, e_max, u0 and flux_lm as JSON."""
    import json

    from nightbake import pipeline
    from nightbake.stages.measure import save as save_grid

    ws = _workspace(scene, out, quiet, sets=sets)
    pipeline.run_preprocess(ws)
    if source == "total":
        pipeline.run_bake(ws)
    ids = None if lamps is None else _ids(lamps)
    m = pipeline.run_measure(ws, window, texel, source, ids)
    if save is not None:
        save_grid(save, m, ws.scene.origin)
    print(json.dumps(m.summary()))


@command()
def profile(file: Annotated[str, typer.Argument(help="An .ies or .ldt file (file.ldt#2: its second lamp set), "
                                                     "or isotropic / cosine:N")],
            json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object")] = False,
            plot: Annotated[Optional[Path], typer.Option("--plot", help="Write a polar intensity diagram (PNG)")]
            = None) -> None:
    """A luminaire's figures: declared and integrated lumens, LOR, downward fraction, upward light."""
    import json

    from nightbake.photometry import resolve_profile, summary

    prof = resolve_profile(file, Path.cwd(), "profile")
    info = summary(prof)
    if plot is not None:
        from nightbake.photometry.plot import polar_plot

        polar_plot(prof, plot)
    if json_out:
        print(json.dumps(info, indent=1, default=str))
        return

    def lm(v):
        return "none (absolute photometry)" if v is None else f"{v:,.1f} lm"

    print(f"{info['name']}: {info.get('luminaire', '')} {info.get('manufacturer', '')}".rstrip())
    for key, label in (("format", "format"), ("angles", "angles"), ("input_watts", "input watts")):
        if key in info:
            print(f"  {label:<22} {info[key]}")
    print(f"  {'declared lamp flux':<22} {lm(info['declared_lm'])}")
    print(f"  {'integrated output':<22} {lm(info['integrated_lm'])}  (the luminaire's lumens)")
    note = (f"  (file says {info['declared_lorl']:g} %)" if "declared_lorl" in info
            else "  (absolute photometry: the luminaire is the source)" if info["declared_lm"] is None else "")
    print(f"  {'LOR':<22} {info['lor']:.4f}{note}")
    print(f"  {'downward fraction':<22} {info['downward_fraction']:.4f}")
    print(f"  {'ULR (up / output)':<22} {info['ulr']:.4f}")
    print(f"  {'ULOR (up / lamp flux)':<22} {info['ulor']:.4f}")
    if plot is not None:
        print(f"  polar diagram written: {plot}")


@command()
def device(quiet: QuietOpt = False) -> None:
    """The OpenCL device kernels run on here, and why any device tried before it was passed over
    (exit code 2 when no device here builds a kernel)."""
    from nightbake.device.runtime import runtime

    rt = runtime()
    if not quiet:
        for name, said in rt.passed_over.items():
            print(f"passed over: {name}: {said}")
        print(f"device: {rt.identity}")


@command()
def bench(what: Annotated[str, typer.Argument(help="A suite (bake, trace, compose, growth, city, ...), or a SCENE: the "
                                                  "speed–accuracy trade measured on it")],
          out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Where the trade study writes "
                                                      "trade.csv, trade.md, trade.png, aerial_error.png "
                                                      "[default: out/<scene name>/bench]")] = None,
          quick: Annotated[bool, typer.Option("--quick", help="Fewer, smaller settings (for tests)")] = False,
          lamps: Annotated[Optional[list[int]], typer.Option("--lamps", help="bench city: the city sizes, in "
                                                             "lamps (repeat) [default: 1000, 10000, 100000]")] = None,
          quiet: QuietOpt = False) -> None:
    """Benchmarks that print their figures (seconds, throughput, ratios to a baseline), and the
    speed–accuracy trade of a scene (error against a converged reference for every knob)."""
    from nightbake.studies.bench import SUITES

    say = (lambda s: None) if quiet else print
    if what in SUITES:
        SUITES[what](say=say, quick=quick, **({"lamps": lamps} if lamps else {}))
        return
    from nightbake.config import find_scene_file, load_scene
    from nightbake.studies.trade import run_trade

    scene_file = find_scene_file(what) if Path(what).exists() else None
    if scene_file is None:
        raise NightbakeError(f"{what!r} is neither a benchmark ({', '.join(SUITES)}) nor a scene")
    folder = out if out is not None else Path("out") / load_scene(scene_file).scene.name / "bench"
    _lock(folder, say)
    run_trade(scene_file, folder, quick=quick, say=say)
    say(f"trade written: {folder / 'trade.md'}, {folder / 'trade.png'}, {folder / 'aerial_error.png'}")


@command("import-osm")
def import_osm(file: Annotated[Path, typer.Argument(help="OpenStreetMap extract: .osm, .osm.gz or .osm.pbf")],
               out: Annotated[Path, typer.Option("--out", "-o", help="Scene folder to write")],
               bbox: Annotated[Optional[tuple[float, float, float, float]], typer.Option(
                   "--bbox", help="Only MINLON MINLAT MAXLON MAXLAT")] = None,
               quiet: QuietOpt = False) -> None:
    """Turn an OSM extract (buildings, street lamps, roads, land use) into a scene folder."""
    import json

    from nightbake.sources.osm import import_osm as run_import
    from nightbake.progress import Reporter

    report = Reporter(quiet)
    if bbox is not None and not (bbox[0] < bbox[2] and bbox[1] < bbox[3]):
        raise NightbakeError(f"--bbox {bbox}: need MINLON < MAXLON and MINLAT < MAXLAT")
    scene = run_import(file, out, bbox, warn=report.warn)
    info = json.loads((out / "import.json").read_text())
    report.info(f"scene written: {scene} ({info['solids']} buildings from {info['buildings']} outlines and "
                f"{info['parts']} parts, {info['lamps']} lamps, UTM EPSG:{info['epsg']})")


@command("sample-city")
def sample_city(folder: Annotated[Path, typer.Argument(help="Where to write the scene")] = Path("sample_city"),
                quiet: QuietOpt = False) -> None:
    """Generate the procedural sample city (deterministic) into FOLDER."""
    from nightbake.sources.samplecity import generate

    scene = generate(folder)
    if not quiet:
        err.print(f"sample city written: {scene}")


class Interrupted(KeyboardInterrupt):
    """Ctrl-C. CPython ends a process by SIGINT, whatever caught it, once a plain KeyboardInterrupt
    has left code run by eval() of a string (pyopencl's import does that); a subclass keeps exit 130."""


def _interrupt(signum: int, frame) -> None:
    """Raise Interrupted, or, inside an import, ask again shortly: a native module's initialisation
    (pyopencl's, OpenImageIO's) aborts the process on any exception raised within it."""
    while frame is not None and not frame.f_code.co_filename.startswith("<frozen importlib"):
        frame = frame.f_back
    if frame is None:
        raise Interrupted
    again = threading.Timer(0.05, signal.raise_signal, (signum,))
    again.daemon = True
    again.start()


def main() -> None:
    """Console-script entry point."""
    signal.signal(signal.SIGINT, _interrupt)
    app(prog_name="nightbake")
