"""One typed configuration: the scene file, resolved once.

Precedence is CLI overrides > ``scene.toml`` > defaults. Every table is a
frozen dataclass whose fields carry their documentation, unit and valid range
(``param``); one generic loader checks types, ranges and unknown keys for all
of them, so a new parameter is one line here and one row in the README.

Coordinates in files are world coordinates (often UTM, ~5e5 / 6.7e6 m); the
pipeline works in a local frame ``world - origin`` so float32 stays exact to
well below a millimetre over a city.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nightbake.core import budget
from nightbake.core.budget import MAX_COORD_M
from nightbake.core.files import check_file, read_text, resolve
from nightbake.errors import NightbakeError

Vec2 = tuple[float, float]
Bounds = tuple[float, float, float, float]


def param(default: Any = dataclasses.MISSING, doc: str = "", *, unit: str = "", ge: float | None = None,
          gt: float | None = None, le: float | None = None, lt: float | None = None,
          choices: tuple[str, ...] | None = None) -> Any:
    """A documented, range-checked configuration field (``choices``: the values a string may take)."""
    meta = {"doc": doc, "unit": unit, "ge": ge, "gt": gt, "le": le, "lt": lt, "choices": choices}
    if default is dataclasses.MISSING:
        return field(metadata=meta)
    if isinstance(default, (list, tuple)):
        return field(default_factory=lambda d=default: type(default)(d), metadata=meta)
    return field(default=default, metadata=meta)


# --------------------------------------------------------------------------- tables

@dataclass(frozen=True)
class SceneTable:
    name: str = param(doc="Name of the scene, used in output names and reports")
    origin: Vec2 | None = param(None, "World coordinates of the local origin; all files hold world coordinates. "
                                      "Absent, or farther than 100 km from the data: the centre of the lamps "
                                      "(else of [floor] bounds, else of the buildings), rounded to 100 m",
                                unit="m", ge=-MAX_COORD_M, le=MAX_COORD_M)
    crs: str | None = param(None, "Coordinate reference system of the world coordinates, e.g. `\"EPSG:32633\"` "
                                  "(GeoTIFF exports carry it)")


@dataclass(frozen=True)
class BuildingsTable:
    mesh: Path = param(doc="Buildings mesh (OBJ, PLY, GLB/glTF, anything trimesh reads); metres, z up, "
                           "no floor. Object/node names `BLOCK` or `BLOCK/PART` give the blocks; parts whose "
                           "node or material name contains `glass` are glass")
    facade_albedo: float = param(0.35, "Diffuse reflectance of walls", ge=0.0, le=1.0)
    roof_albedo: float = param(-1.0, "Diffuse reflectance of roofs; -1 takes it from the floor reflectance "
                                     "(the orthophoto sees the roofs)", ge=-1.0, le=1.0)
    glass_ior: float = param(1.5, "Refractive index of window glass (Fresnel reflection)", gt=1.0, le=4.0)
    tile_m: float = param(500.0, "Side of the square tiles preprocess prepares the buildings in, from their "
                                 "south-west corner: it holds one tile's work at a time. Blocks and courtyards are "
                                 "found within a tile, so a block crossing a tile edge is cut there", unit="m",
                          ge=50.0, le=MAX_COORD_M)


@dataclass(frozen=True)
class LampsTable:
    file: Path = param(doc="Lamps CSV: header `id,x,y,z,flux_lm`, optional `profile`, `azimuth_deg`, "
                           "`tilt_deg`, `dimming`, `spectrum`")
    default_profile: str = param("isotropic", "Profile of lamps whose `profile` cell is empty: "
                                              "`isotropic`, `cosine:N` or an .ies/.ldt path")
    default_spectrum: str = param("neutral", "Spectrum of lamps whose `spectrum` cell is empty: `neutral` (grey), "
                                             "a preset (`hps`, `lps`, `metal-halide`, `led-3000k`, ...) or an SPD "
                                             ".csv path")
    white_point: str = param("led-4000k", "The spectrum views and exported lightmaps are white-balanced to "
                                          "(its light looks white); `D65` for none")


@dataclass(frozen=True)
class FloorTable:
    orthophoto: Path | None = param(None, "Day orthophoto of the floor (any image OpenImageIO reads)")
    bounds: Bounds | None = param(None, "World rectangle `[xmin, ymin, xmax, ymax]` the orthophoto covers",
                                  unit="m", ge=-MAX_COORD_M, le=MAX_COORD_M)
    albedo: float = param(0.2, "Floor reflectance where there is no orthophoto", ge=0.0, le=1.0)


@dataclass(frozen=True)
class NightTable:
    photo: Path | None = param(None, "Night photo whose histogram the orthophoto is matched to")
    dark_threshold: float = param(0.02, "Target pixels with linear luminance below this are ignored "
                                        "by histogram matching", ge=0.0, lt=1.0)


@dataclass(frozen=True)
class AerialTable:
    texel_m: float = param(0.5, "Texel size of the aerial light map L", unit="m", gt=0.0)
    r_max_m: float = param(30.0, "Influence radius of a lamp (horizontal), in L and photon maps alike",
                           unit="m", gt=0.0)
    facade_model: str = param("unoccluded", "Facade light of the lamps never traced: `unoccluded` (exact "
                                            "E = I cos θ / d² on every facade texel within reach, no shadows) or "
                                            "`paper` (L below the point, dimmed with height)",
                              choices=("unoccluded", "paper"))
    lookup: str = param("exact", "How L and its facade twin read a measured (table) profile: `exact` (bilinear "
                                 "in the file's (θ, φ) grid at every texel) or `resampled` (bilinear on the profile "
                                 "resampled once on an octahedral map of `lookup_cells`² cells: no angles, faster; "
                                 "the bake says how far it strays)", choices=("exact", "resampled"))
    lookup_cells: int = param(256, "Cells on a side of the octahedral map of `lookup = \"resampled\"` (256: "
                                   "about 0.7° at the nadir)", ge=8, le=1024)

    @property
    def octahedral(self) -> int:
        """The resampled lookup's cells on a side, 0 for the exact one (what the aerial kernel takes)."""
        return self.lookup_cells if self.lookup == "resampled" else 0

    @property
    def lookup_key(self) -> dict:
        """What the lookup adds to the aerial maps' keys: nothing for the exact one, whose keys predate it."""
        return {"octahedral": self.octahedral} if self.octahedral else {}


@dataclass(frozen=True)
class PhotonsTable:
    per_lamp: int = param(75000, "Photons emitted per lamp", ge=1, le=10**9)
    floor_texel_m: float = param(0.25, "Texel size of per-lamp floor photon maps", unit="m", gt=0.0)
    facade_texel_m: float = param(0.25, "Texel size of per-block facade photon maps", unit="m", gt=0.0)
    splat_radius_m: float = param(0.5, "Radius of the constant-size photon splat", unit="m", gt=0.0)
    diffuse_bounces: int = param(0, "Diffuse bounces after the first hit (paper: 0)", ge=0, le=16)
    specular_depth: int = param(4, "Most glass reflections one photon may take", ge=0, le=32)
    seed: int = param(1, "Seed of the counter-based random numbers", ge=0, lt=2**32)
    direct: str = param("gather", "Estimator of a traced lamp's direct light: `gather` (each texel asks the lamp: "
                                  "exact shadows, no noise) or `photons` (the paper's photon splat)",
                        choices=("gather", "photons"))
    gather_samples: int = param(4, "Sub-texel points per texel of the gather (a square number: 1, 4, 9, 16, ...)",
                                ge=1, le=256)
    gather_edge_samples: int = param(16, "Points of a texel a shadow edge crosses (some of its points lit, some "
                                         "not), instead of `gather_samples` (a square number; 0: none)",
                                     ge=0, le=256)


@dataclass(frozen=True)
class CacheTable:
    capacity_lamps: int = param(64, "Lamps whose photon maps the LRU atlas cache holds", ge=1)


@dataclass(frozen=True)
class GridTable:
    cell_m: float = param(40.0, "Cell size of the lamp grid that close cameras query", unit="m", gt=0.0)


@dataclass(frozen=True)
class ImproveTable:
    texel_m: float = param(1.0, "Texel size of the improved floor map I; a power-of-two multiple of "
                                "`[photons] floor_texel_m`", unit="m", gt=0.0)


@dataclass(frozen=True)
class ComposeTable:
    close_height_m: float = param(30.0, "Cameras below this height trace the lamps near them", unit="m", gt=0.0)
    cameras: tuple[Path, ...] = param((), "Camera files that `nightbake run` composes")
    ambient_lux: float = param(0.0, "Constant illuminance added everywhere (moonlight, sky glow)", unit="lx",
                               ge=0.0)
    sky_cd_m2: float = param(0.002, "Luminance of the night sky where rays escape", unit="cd/m2", ge=0.0)


@dataclass(frozen=True)
class RoadsTable:
    file: Path = param(doc="Roads GeoJSON (world coordinates): centre lines with `width`/`lanes` or areas, "
                           "optional `name`, `class` (EN 13201: P1–P6, C0–C5, M1–M6), `kind`")


@dataclass(frozen=True)
class ReportTable:
    maintenance_factor: float = param(0.8, "Maintained over new illuminance (EN 13201 criteria are maintained "
                                           "values)", gt=0.0, le=1.0)


@dataclass(frozen=True)
class TilesTable:
    texels: int = param(1024, "Side of the square tiles city-wide floor maps (L, I, the floor reflectance) are "
                              "stored and read in, texels; a multiple of 16. A stage holds a few tiles, never a "
                              "whole map", ge=16, le=16384)


TABLES: dict[str, type] = {
    "scene": SceneTable, "buildings": BuildingsTable, "lamps": LampsTable, "floor": FloorTable,
    "night": NightTable, "aerial": AerialTable, "photons": PhotonsTable, "cache": CacheTable,
    "grid": GridTable, "improve": ImproveTable, "compose": ComposeTable, "roads": RoadsTable,
    "report": ReportTable, "tiles": TilesTable,
}
REQUIRED_TABLES = ("scene", "lamps")


@dataclass(frozen=True)
class Scene:
    """A validated scene: every table resolved, every path absolute and existing."""

    path: Path
    scene: SceneTable
    lamps: LampsTable
    buildings: BuildingsTable | None
    floor: FloorTable
    night: NightTable | None
    aerial: AerialTable
    photons: PhotonsTable
    cache: CacheTable
    grid: GridTable
    improve: ImproveTable
    compose: ComposeTable
    roads: RoadsTable | None = None
    report: ReportTable = ReportTable()
    tiles: TilesTable = TilesTable()
    notices: tuple[str, ...] = ()  # what loading decided for the user (an origin chosen), to be told
    overrides: dict = field(default_factory=dict, compare=False, hash=False)  # what load_scene was given

    @property
    def root(self) -> Path:
        return self.path.parent

    def line_of(self, table: str, key: str) -> int | None:
        """The line of ``key`` in ``[table]`` of the scene file (for messages), None if not there."""
        return _line_of(read_text(self.path), table, key)

    @property
    def origin(self) -> np.ndarray:
        """(2,) float64 world coordinates of the local origin, m."""
        return np.asarray(self.scene.origin, dtype=np.float64)

    def parameters(self) -> dict[str, Any]:
        """The resolved configuration as plain JSON-able data (for the manifest)."""
        out: dict[str, Any] = {}
        for name in TABLES:
            table = getattr(self, name)
            if table is not None:
                out[name] = {k: _jsonable(v, self.root) for k, v in dataclasses.asdict(table).items()}
        return out


def _jsonable(value: Any, root: Path) -> Any:
    if isinstance(value, Path):
        try:
            return str(value.relative_to(root))
        except ValueError:
            return str(value)
    if isinstance(value, tuple):
        return [_jsonable(v, root) for v in value]
    return value


# --------------------------------------------------------------------------- loading

def find_scene_file(path: str | Path) -> Path:
    """SCENE may be a scene.toml or the folder that holds one."""
    p = resolve(Path(path))
    if p.is_dir():
        p = resolve(p / "scene.toml")
    if not p.exists():
        raise NightbakeError("no such scene file (give a scene.toml or the folder that holds it)", p)
    return check_file(p, what="scene file")


def load_scene(path: str | Path, overrides: dict[str, dict[str, Any]] | None = None) -> Scene:
    """Read, validate and resolve a scene file. ``overrides[table][key]`` win over the file."""
    budget.map_large_arrays()  # before the lamps are read: the allocator's policy for the whole process
    file = find_scene_file(path)
    text = read_text(file)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise NightbakeError(f"not valid TOML: {e}", file) from None
    for name in raw:
        if name not in TABLES:
            raise NightbakeError(f"unknown table [{name}] (known: {', '.join(TABLES)})", file,
                                 _line_of(text, name, None))
        if not isinstance(raw[name], dict):
            raise NightbakeError(f"[{name}] must be a table", file, _line_of(text, None, name))
    for name in REQUIRED_TABLES:
        if name not in raw:
            raise NightbakeError(f"missing table [{name}]", file)
    for table, values in (overrides or {}).items():
        raw.setdefault(table, {}).update({k: v for k, v in values.items() if v is not None})

    tables: dict[str, Any] = {}
    for name, cls in TABLES.items():
        if name not in raw and name in ("buildings", "night", "roads"):
            tables[name] = None
            continue
        tables[name] = _build_table(cls, name, raw.get(name, {}), file, text)
    scene = Scene(path=file, **tables, overrides=json.loads(json.dumps(overrides or {})))
    _cross_checks(scene, file, text)
    return _with_origin(scene, _line_of(text, "scene", "origin"))


FAR_M = 1e5  # beyond this from the origin, float32 local coordinates are coarser than a centimetre


def _with_origin(scene: Scene, line: int | None) -> Scene:
    """The scene with its origin set: the user's, unless absent or far from the data (then the data's
    centre, rounded to 100 m, and a notice saying so). Reading the lamps here also checks them."""
    from nightbake.core.geometry import read_mesh
    from nightbake.core.lamps import load_lamps

    given = scene.scene.origin
    p = load_lamps(scene.lamps.file, np.zeros(2), scene.lamps.default_profile, scene.lamps.default_spectrum).position
    if len(p):
        what, box = "lamps", np.r_[p[:, :2].min(axis=0), p[:, :2].max(axis=0)]
    elif scene.floor.bounds is not None:
        what, box = "[floor] bounds", np.asarray(scene.floor.bounds)
    elif scene.buildings is not None:  # read_mesh finds triangles or says why not
        what, box = "buildings", read_mesh(scene.buildings.mesh).bounds_xy()
    else:
        return dataclasses.replace(scene, scene=dataclasses.replace(scene.scene, origin=given or (0.0, 0.0)))
    far = 0.0
    if given is not None:
        far = float(np.max(np.maximum(np.maximum(box[:2] - given, np.asarray(given) - box[2:]), 0.0)))
        if far <= FAR_M:
            return scene
    origin = tuple(float(v) for v in np.round((box[:2] + box[2:]) / 2 / 100.0) * 100.0)
    shown = f"[{origin[0]:.0f}, {origin[1]:.0f}]"
    note = (f"{scene.path}: [scene] origin not given: using {shown}, the centre of the {what}" if given is None else
            f"{scene.path}:{line}: [scene] origin = {list(given)} lies {far:.3g} m from the {what}: using {shown}, "
            f"their centre, instead")
    return dataclasses.replace(scene, scene=dataclasses.replace(scene.scene, origin=origin),
                               notices=scene.notices + (note,))


def _build_table(cls: type, table: str, values: dict[str, Any], file: Path, text: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in values:
        if key not in fields:
            raise NightbakeError(f"unknown key [{table}] {key} (known: {', '.join(fields)})", file,
                                 _line_of(text, table, key))
    kwargs = {}
    for name, f in fields.items():
        where = f"[{table}] {name}"
        line = _line_of(text, table, name)
        if name not in values:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise NightbakeError(f"missing key {where}", file)
            continue
        kwargs[name] = _coerce(values[name], hints[name], f.metadata, where, file, line)
    return cls(**kwargs)


def _coerce(value: Any, hint: Any, meta: dict, where: str, file: Path, line: int | None) -> Any:
    def fail(msg: str) -> typing.NoReturn:
        raise NightbakeError(f"{where} = {value!r}: {msg}", file, line)

    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType) and type(None) in args:
        hint = next(a for a in args if a is not type(None))
        origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Path:
        if not isinstance(value, str) or not value:
            fail("expected a file path (a string)")
        try:
            return check_file(file.parent / value, file, line)
        except NightbakeError as e:
            fail(e.message)
    if origin is tuple:
        if not isinstance(value, list):
            fail("expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], meta, where, file, line) for v in value)
        if len(value) != len(args):
            fail(f"expected {len(args)} numbers")
        return tuple(_coerce(v, a, meta, where, file, line) for v, a in zip(value, args))
    if hint is str:
        if not isinstance(value, str):
            fail("expected a string")
        if meta.get("choices") and value not in meta["choices"]:
            fail(f"choose one of {', '.join(repr(c) for c in meta['choices'])}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            fail("expected an integer")
    elif hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail("expected a number")
        value = float(value)
        if not math.isfinite(value):
            fail("must be finite")
    checks = (("ge", lambda a, b: a >= b, "≥"), ("gt", lambda a, b: a > b, ">"),
              ("le", lambda a, b: a <= b, "≤"), ("lt", lambda a, b: a < b, "<"))
    for key, ok, sym in checks:
        bound = meta.get(key)
        if bound is not None and not ok(value, bound):
            fail(f"must be {sym} {bound}")
    return value


def _cross_checks(scene: Scene, file: Path, text: str) -> None:
    fl = scene.floor
    if fl.orthophoto is not None and fl.bounds is None:
        raise NightbakeError("[floor] orthophoto needs [floor] bounds = [xmin, ymin, xmax, ymax]", file,
                             _line_of(text, "floor", "orthophoto"))
    if fl.bounds is not None:
        xmin, ymin, xmax, ymax = fl.bounds
        if not (xmax > xmin and ymax > ymin):
            raise NightbakeError("[floor] bounds must satisfy xmin < xmax and ymin < ymax", file,
                                 _line_of(text, "floor", "bounds"))
    ratio = scene.improve.texel_m / scene.photons.floor_texel_m
    k = round(math.log2(ratio)) if ratio > 0 else -1
    if k < 0 or abs(ratio - 2.0**k) > 1e-9 * ratio:
        raise NightbakeError(
            f"[improve] texel_m ({scene.improve.texel_m}) must be a power-of-two multiple of "
            f"[photons] floor_texel_m ({scene.photons.floor_texel_m}) so that photon maps mip down onto it",
            file, _line_of(text, "improve", "texel_m"))
    for key in ("gather_samples", "gather_edge_samples"):
        n = getattr(scene.photons, key)
        if math.isqrt(n) ** 2 != n:
            raise NightbakeError(f"[photons] {key} = {n} must be a square number (1, 4, 9, 16, ...)", file,
                                 _line_of(text, "photons", key))
    if scene.tiles.texels % 16:  # the aerial kernel's work-groups are 16 × 16 texels
        raise NightbakeError(f"[tiles] texels = {scene.tiles.texels} must be a multiple of 16", file,
                             _line_of(text, "tiles", "texels"))
    if scene.photons.splat_radius_m >= scene.aerial.r_max_m:
        raise NightbakeError("[photons] splat_radius_m must be smaller than [aerial] r_max_m", file,
                             _line_of(text, "photons", "splat_radius_m"))
    from nightbake.photometry import resolve_profile

    try:  # lamps with an empty profile cell use it: a bad one is this file's error, not the CSV's
        resolve_profile(scene.lamps.default_profile, scene.lamps.file.parent)
    except NightbakeError as e:
        raise NightbakeError(f"[lamps] default_profile: {e.message}", file,
                             _line_of(text, "lamps", "default_profile")) from None
    from nightbake.photometry.spectra import check_spectrum

    for key in ("default_spectrum", "white_point"):
        try:
            check_spectrum(getattr(scene.lamps, key), scene.lamps.file.parent)
        except NightbakeError as e:
            raise NightbakeError(f"[lamps] {key}: {e.message}", file, _line_of(text, "lamps", key)) from None


def _line_of(text: str, table: str | None, key: str | None) -> int | None:
    """1-based line of ``[table]`` (key None) or of ``key =`` inside ``[table]``; None if not found."""
    current = None
    for no, raw_line in enumerate(text.splitlines(), start=1):
        s = raw_line.strip()
        if s.startswith("[") and not s.startswith("[["):
            current = s.strip("[]").strip()
            if key is None and current == table:
                return no
            continue
        if key is not None and current == table and s.split("=", 1)[0].strip() == key and "=" in s:
            return no
    return None


# --------------------------------------------------------------------------- camera

@dataclass(frozen=True)
class Camera:
    """A perspective camera; positions are local (world - origin), m."""

    name: str
    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float]
    fov_deg: float
    width: int
    height: int
    exposure: float

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Right, true-up and forward unit vectors, each (3,) float64."""
        fwd = np.subtract(self.look_at, self.position)
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, self.up)
        right /= np.linalg.norm(right)
        return right, np.cross(right, fwd), fwd


CAMERA_KEYS = {
    "position": "world position of the eye, [x, y, z] in m",
    "look_at": "world point the camera looks at, [x, y, z] in m",
    "up": "up direction, [x, y, z] (usually [0, 0, 1])",
    "fov_deg": "vertical field of view in degrees, 0 < fov < 180",
    "width": "image width in pixels",
    "height": "image height in pixels",
    "exposure": "tone-mapping scale: display = 1 - exp(-exposure * luminance[cd/m2])",
}


def load_camera(path: str | Path, origin: np.ndarray | None = None) -> Camera:
    """Read and validate a camera JSON file; world positions become local via ``origin``."""
    file = check_file(Path(path), what="camera file")
    try:
        raw = json.loads(read_text(file))
    except json.JSONDecodeError as e:
        raise NightbakeError(f"not valid JSON: {e.msg}", file, e.lineno) from None
    if not isinstance(raw, dict):
        raise NightbakeError("a camera file holds one JSON object", file)
    unknown = sorted(set(raw) - set(CAMERA_KEYS))
    if unknown:
        raise NightbakeError(f"unknown key {unknown[0]!r} (known: {', '.join(CAMERA_KEYS)})", file)
    missing = [k for k in CAMERA_KEYS if k not in raw]
    if missing:
        raise NightbakeError(f"missing key {missing[0]!r}: {CAMERA_KEYS[missing[0]]}", file)

    def vec(key: str) -> np.ndarray:
        v = raw[key]
        if (not isinstance(v, list) or len(v) != 3
                or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in v)
                or not all(math.isfinite(c) and abs(c) <= MAX_COORD_M for c in v)):
            raise NightbakeError(f"{key!r} must be three finite numbers within ±{MAX_COORD_M:g} m, got {v!r}", file)
        return np.asarray(v, dtype=np.float64)

    def number(key: str, lo: float, hi: float, integer: bool = False) -> float:
        v = raw[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
            raise NightbakeError(f"{key!r} must be {'an integer' if integer else 'a number'}, got {v!r}", file)
        if not math.isfinite(v) or not lo < v <= hi:
            raise NightbakeError(f"{key!r} = {v!r} out of range ({lo}, {hi}]", file)
        return v

    off = np.zeros(3) if origin is None else np.array([origin[0], origin[1], 0.0])
    pos, at, up = vec("position") - off, vec("look_at") - off, vec("up")
    fwd = at - pos
    if np.linalg.norm(fwd) < 1e-9:
        raise NightbakeError("'look_at' equals 'position'", file)
    if np.linalg.norm(np.cross(fwd / np.linalg.norm(fwd), up)) < 1e-6:
        raise NightbakeError("'up' is parallel to the viewing direction (or zero)", file)
    width, height = int(number("width", 0, 16384, True)), int(number("height", 0, 16384, True))
    budget.require(width * height, "pixels", f"'width' × 'height' = {width} × {height}", budget.BYTES_PER_PIXEL,
                   "make the picture smaller", file)
    return Camera(name=file.stem, position=tuple(pos), look_at=tuple(at), up=tuple(up),
                  fov_deg=number("fov_deg", 0.0, 179.0), width=width, height=height,
                  exposure=number("exposure", 0.0, 1e9))


def scene_toml(tables: dict[str, dict[str, Any]], comment: str = "") -> str:
    """A scene file's text from its tables (keys whose value is None are left out)."""
    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v, ensure_ascii=False)  # a JSON string is a TOML basic string
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines = [f"# {comment}"] if comment else []
    for table, values in tables.items():
        lines.append(f"[{table}]")
        lines += [f"{key} = {value(v)}" for key, v in values.items() if v is not None]
        lines.append("")
    return "\n".join(lines)


def parse_overrides(items: list[str] | None) -> dict[str, dict[str, Any]]:
    """``TABLE.KEY=VALUE`` strings (the CLI's ``--set``) as overrides; VALUE is read as a TOML value
    (``16``, ``0.5``, ``"gather"``, ``[1, 2]``) or, failing that, as a plain string."""
    out: dict[str, dict[str, Any]] = {}
    for item in items or ():
        name, eq, raw = item.partition("=")
        table, dot, key = name.strip().partition(".")
        if not eq or not dot or not key:
            raise NightbakeError(f"--set {item!r}: write TABLE.KEY=VALUE, e.g. --set photons.gather_samples=16")
        if table not in TABLES:
            raise NightbakeError(f"--set {item!r}: unknown table [{table}] (known: {', '.join(TABLES)})")
        keys = [f.name for f in dataclasses.fields(TABLES[table])]
        if key not in keys:
            raise NightbakeError(f"--set {item!r}: unknown key [{table}] {key} (known: {', '.join(keys)})")
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw.strip()
        out.setdefault(table, {})[key] = value
    return out


def documented_keys() -> list[str]:
    """Every ``[table] key`` the scene format knows (the README must document each)."""
    return [f"[{t}] {f.name}" for t, cls in TABLES.items() for f in dataclasses.fields(cls)]
