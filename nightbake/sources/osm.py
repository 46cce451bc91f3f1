"""Import an OpenStreetMap extract (.osm, .osm.gz, .osm.pbf) as a nightbake scene.

Buildings come from ``building=*`` ways and multipolygon relations (courtyards
kept as holes) and from ``building:part=*``: an outline whose parts describe it
is replaced by them, so nothing is doubled. Heights: ``height``, else
``building:levels`` × STOREY_M (+ ``roof:levels``), else DEFAULT_HEIGHT_M; the
base from ``min_height`` or ``building:min_level`` × STOREY_M. Lamps come from
``highway=street_lamp`` nodes (see ``lamp_height``, ``lamp_light`` and
``lamp_spectrum`` for the tag rules; a lamp whose tags say nothing of its light
is drawn in the scene's default spectrum, neutral grey); each is turned so that its street side (C90) faces the nearest road.
The floor reflectance is drawn from the map (roads, pavements, grass, water,
roofs). Everything is projected to the UTM zone of the data.
"""

from __future__ import annotations

import json
import math
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nightbake.config import scene_toml
from nightbake.errors import NightbakeError
from nightbake.core.imageio import atomic_path, write_png, write_text
from nightbake.tolerances import TOUCH_M

STOREY_M = 3.0
DEFAULT_HEIGHT_M = 9.0     # a building with no height and no levels: three storeys
DEFAULT_LAMP_M = 6.0       # a lamp with no height and no mount type
MOUNT_HEIGHT_M = {"straight_mast": 8.0, "bent_mast": 8.0, "cast_steel_mast": 6.0, "mast": 8.0, "pole": 6.0,
                  "wall": 5.0, "wall_mounted": 5.0, "suspended": 7.0, "suspension_wire": 7.0, "wire": 7.0,
                  "post_top": 4.5}
FLOOR_PIXEL_M = 0.25
MIN_AREA_M2 = 0.05  # smaller polygons (slivers) are dropped
ROAD_WIDTH_M = {"motorway": 14, "trunk": 12, "primary": 12, "secondary": 10, "tertiary": 9, "residential": 7,
                "unclassified": 6, "living_street": 5, "service": 4, "pedestrian": 6, "footway": 2,
                "cycleway": 2, "path": 1.5, "steps": 2}
CARRIAGEWAYS = {"motorway", "trunk", "primary", "secondary", "tertiary", "residential", "unclassified",
                "living_street", "service"}


@dataclass
class OsmData:
    """The extract's features, projected (metres, UTM) and filtered to the bbox."""

    epsg: int
    buildings: list = field(default_factory=list)  # (id, tags, polygon)
    parts: list = field(default_factory=list)      # (id, tags, polygon)
    lamps: list = field(default_factory=list)      # (id, tags, x, y)
    roads: list = field(default_factory=list)      # (tags, LineString)
    areas: list = field(default_factory=list)      # (tags, Polygon) landuse, water, squares
    broken: int = 0                                # building multipolygons that do not assemble


# ----------------------------------------------------------------------------- tags

def parse_length(value: str | None) -> float | None:
    """'12', '12.5 m', '40 ft', "40'" → metres; None if it is not a length."""
    if not value:
        return None
    m = re.match(r"^\s*([0-9]+(?:[.,][0-9]+)?)\s*(m|ft|'|)\s*$", value)
    if not m:
        return None
    v = float(m.group(1).replace(",", "."))
    return v * 0.3048 if m.group(2) in ("ft", "'") else v


def parse_levels(value: str | None) -> float | None:
    if not value:
        return None
    m = re.match(r"^\s*([0-9]+(?:[.,][0-9]+)?)", value)
    return float(m.group(1).replace(",", ".")) if m else None


def building_heights(tags: dict) -> tuple[float, float]:
    """(base, top) in metres above the floor from a building's tags (rules in the module docstring)."""
    top = parse_length(tags.get("height"))
    if top is None:
        levels = parse_levels(tags.get("building:levels"))
        roof = parse_levels(tags.get("roof:levels")) or 0.0
        top = (levels + roof) * STOREY_M if levels is not None else DEFAULT_HEIGHT_M
    base = parse_length(tags.get("min_height"))
    if base is None:
        min_level = parse_levels(tags.get("building:min_level"))
        base = min_level * STOREY_M if min_level is not None else 0.0
    return base, top


def lamp_height(tags: dict) -> float:
    """Mounting height: ``height``, else by ``lamp_mount`` (MOUNT_HEIGHT_M), else DEFAULT_LAMP_M."""
    h = parse_length(tags.get("height"))
    if h is not None and h > 0:
        return h
    return MOUNT_HEIGHT_M.get(tags.get("lamp_mount", ""), DEFAULT_LAMP_M)


def lamp_light(tags: dict) -> tuple[float, str]:
    """(flux per lamp in lm, profile) from ``lamp_type`` / ``light:method`` and ``light:count``.

    Gas lanterns (lamp_type=gas or light:method=gas) glow all round: 1,500 lm, isotropic.
    Electric lamps get the street optic at 10,000 lm for sodium, 7,000 for LED, 6,000 for
    mercury or fluorescent, 8,000 when unknown.
    """
    method = (tags.get("light:method") or "").lower()
    count = parse_levels(tags.get("light:count")) or 1.0
    if tags.get("lamp_type") == "gas" or method == "gas":
        return 1500.0 * count, "isotropic"
    flux = {"led": 7000.0, "high_pressure_sodium": 10000.0, "sodium": 10000.0, "low_pressure_sodium": 9000.0,
            "mercury": 6000.0, "fluorescent": 6000.0, "metal-halide": 9000.0}.get(method, 8000.0)
    return flux * count, "profiles/street.ies"


# light:method (or lamp_type) → spectrum preset; light:colour where the method is not tagged
METHOD_SPECTRUM = {"high_pressure_sodium": "hps", "sodium": "hps", "high_pressure": "hps", "son": "hps",
                   "low_pressure_sodium": "lps", "low_pressure": "lps", "sox": "lps", "led": "led-4000k",
                   "metal-halide": "metal-halide", "metal_halide": "metal-halide", "mercury": "mercury",
                   "fluorescent": "fluorescent", "incandescent": "incandescent", "gas": "incandescent",
                   "gaslight": "incandescent"}
COLOUR_SPECTRUM = {"orange": "hps", "yellow": "lps", "white": "led-4000k", "warm_white": "led-3000k",
                   "cold_white": "led-5000k"}


def lamp_spectrum(tags: dict) -> str:
    """The spectrum preset of a lamp from ``light:method``/``lamp_type`` (an LED's ``light:colour`` warm or
    cold white picks its colour temperature), else from ``light:colour``; "" (the scene's default) when
    the tags say nothing."""
    method = (tags.get("light:method") or tags.get("lamp_type") or "").strip().lower()
    colour = (tags.get("light:colour") or "").strip().lower().replace(" ", "_")
    spec = METHOD_SPECTRUM.get(method, "")
    if spec == "led-4000k" and colour in ("warm_white", "cold_white"):
        return COLOUR_SPECTRUM[colour]
    return spec or COLOUR_SPECTRUM.get(colour, "")


# ----------------------------------------------------------------------------- reading

def read_osm(path: Path, bbox: tuple[float, float, float, float] | None = None) -> OsmData:
    """Read an extract with pyosmium; geometries projected to the data's UTM zone."""
    import osmium
    import shapely
    from pyproj import Transformer

    if not path.is_file():
        raise NightbakeError("no such OSM file", path)
    raw_buildings, raw_parts, lamps, roads, areas = [], [], [], [], []
    building_relations: set[int] = set()
    assembled: set[int] = set()
    lon_sum = lat_sum = 0.0
    n_loc = 0

    def inside(lon: float, lat: float) -> bool:
        return bbox is None or (bbox[0] <= lon <= bbox[2] and bbox[1] <= lat <= bbox[3])

    try:
        for o in osmium.FileProcessor(str(path)).with_areas():
            tags = dict(o.tags)
            if o.is_node():
                if tags.get("highway") == "street_lamp" and o.location.valid() and inside(o.lon, o.lat):
                    lamps.append((o.id, tags, o.lon, o.lat))
                    lon_sum, lat_sum, n_loc = lon_sum + o.lon, lat_sum + o.lat, n_loc + 1
            elif o.is_relation():
                if tags.get("type") == "multipolygon" and ("building" in tags or "building:part" in tags):
                    building_relations.add(o.id)
            elif o.is_way():
                if "highway" in tags and tags.get("area") != "yes":
                    try:
                        pts = [(n.lon, n.lat) for n in o.nodes]
                    except osmium.InvalidLocationError:
                        continue
                    if len(pts) >= 2:
                        roads.append((tags, pts))
            elif o.is_area():
                try:
                    rings = [([(n.lon, n.lat) for n in outer], [[(n.lon, n.lat) for n in inner]
                                                                for inner in o.inner_rings(outer)])
                             for outer in o.outer_rings()]
                except osmium.InvalidLocationError:
                    continue
                if not o.from_way():
                    assembled.add(o.orig_id())
                if not rings:
                    continue
                oid = ("w" if o.from_way() else "r") + str(o.orig_id())
                if tags.get("building", "no") != "no":
                    raw_buildings.append((oid, tags, rings))
                elif tags.get("building:part", "no") != "no":
                    raw_parts.append((oid, tags, rings))
                elif any(k in tags for k in ("landuse", "leisure", "natural", "area:highway", "amenity", "water")):
                    areas.append((tags, rings))
                else:
                    continue
                lon_sum, lat_sum, n_loc = lon_sum + rings[0][0][0][0], lat_sum + rings[0][0][0][1], n_loc + 1
    except RuntimeError as e:
        raise NightbakeError(f"cannot read as OpenStreetMap data: {e}", path) from None
    if n_loc == 0 and not roads:
        raise NightbakeError("no buildings, street lamps or roads found: not an OSM extract, or an empty one "
                             "(or --bbox misses it)", path)
    if n_loc == 0:
        lon_sum, lat_sum, n_loc = roads[0][1][0][0], roads[0][1][0][1], 1
    lon0, lat0 = lon_sum / n_loc, lat_sum / n_loc
    zone = int((lon0 + 180.0) // 6.0) + 1
    epsg = (32600 if lat0 >= 0 else 32700) + zone
    tf = Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True)

    def proj(pts):
        a = np.asarray(pts, np.float64)
        x, y = tf.transform(a[:, 0], a[:, 1])
        return np.stack([x, y], 1)

    def polygon(rings):
        polys = [shapely.Polygon(proj(outer), [proj(i) for i in inners if len(i) >= 4])
                 for outer, inners in rings if len(outer) >= 4]
        geom = shapely.make_valid(shapely.MultiPolygon(polys) if len(polys) > 1 else polys[0]) if polys else None
        if geom is None:
            return None
        geom = shapely.union_all([g for g in getattr(geom, "geoms", [geom]) if isinstance(g, shapely.Polygon)])
        return geom if geom.area > MIN_AREA_M2 else None

    data = OsmData(epsg=epsg, broken=len(building_relations - assembled))
    for store, raw in ((data.buildings, raw_buildings), (data.parts, raw_parts)):
        for oid, tags, rings in raw:
            rep = rings[0][0][0]
            if not inside(*rep):
                continue
            poly = polygon(rings)
            if poly is not None:
                store.append((oid, tags, poly))
    for tags, rings in areas:
        poly = polygon(rings)
        if poly is not None:
            data.areas.append((tags, poly))
    for tags, pts in roads:
        line = shapely.LineString(proj(pts))
        data.roads.append((tags, line))
    for oid, tags, lon, lat in lamps:
        x, y = tf.transform(lon, lat)
        data.lamps.append((oid, tags, float(x), float(y)))
    return data


# ----------------------------------------------------------------------------- scene parts

def building_solids(data: OsmData) -> tuple[list, int]:
    """(id, tags, polygon, base, top) of every solid to extrude, and the outlines their parts replace."""
    import shapely

    parts_tree = shapely.STRtree([p for _, _, p in data.parts]) if data.parts else None
    solids, replaced = [], 0
    for oid, tags, poly in data.buildings:
        if parts_tree is not None:
            hits = parts_tree.query(poly, predicate="intersects")
            inside = [k for k in hits if shapely.area(shapely.intersection(data.parts[k][2], poly))
                      > 0.5 * data.parts[k][2].area]
            if inside:  # the parts describe this building: the outline would double them
                replaced += 1
                continue
        solids.append((oid, tags, poly, *building_heights(tags)))
    for oid, tags, poly in data.parts:
        solids.append((oid, tags, poly, *building_heights(tags)))
    return [s for s in solids if s[4] > s[3]], replaced


def block_groups(polys: list) -> np.ndarray:
    """Block index of each footprint: footprints that touch (within TOUCH_M) form a block."""
    import shapely
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if not polys:
        return np.zeros(0, np.int64)
    tree = shapely.STRtree(polys)
    a, b = tree.query(polys, predicate="dwithin", distance=TOUCH_M)
    return connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(len(polys),) * 2), directed=False)[1]


def extrude(solids: list, origin: np.ndarray, path: Path) -> int:
    """Write the solids as a GLB with nodes BLOCK/ID; vertices local, the world offset in the nodes."""
    import trimesh

    groups = block_groups([s[2] for s in solids])
    scene = trimesh.Scene()
    to_world = np.eye(4)
    to_world[:2, 3] = origin
    n = 0
    for (oid, _, poly, base, top), g in zip(solids, groups):
        for k, piece in enumerate(getattr(poly, "geoms", [poly])):
            local = _translate(piece, -origin)
            mesh = trimesh.creation.extrude_polygon(local, top - base)
            mesh.apply_translation((0.0, 0.0, base))
            name = f"block_{g:04d}/{oid}" + (f"_{k}" if k else "")
            scene.add_geometry(mesh, node_name=name, geom_name=name, transform=to_world)
            n += 1
    with atomic_path(path) as tmp:
        scene.export(str(tmp))
    return n


def _translate(poly, offset):
    import shapely

    return shapely.transform(poly, lambda c: c + offset)


def lamp_azimuths(xy: np.ndarray, roads: list) -> np.ndarray:
    """Azimuth (deg) of each lamp's C0 plane: along its nearest carriageway, C90 toward it."""
    import shapely

    lines = [ln for tags, ln in roads if tags.get("highway") in CARRIAGEWAYS] or [ln for _, ln in roads]
    out = np.zeros(len(xy))
    if not lines or not len(xy):
        return out
    tree = shapely.STRtree(lines)
    pts = shapely.points(xy)
    nearest = tree.nearest(pts)
    for i, (p, k) in enumerate(zip(pts, nearest)):
        line = lines[k]
        s = line.project(p)
        q = line.interpolate(s)
        to_road = np.array([q.x - p.x, q.y - p.y])
        if np.hypot(*to_road) < 0.5:  # on the road: C0 along it
            a, b = line.interpolate(max(s - 1, 0)), line.interpolate(min(s + 1, line.length))
            out[i] = math.degrees(math.atan2(b.y - a.y, b.x - a.x))
        else:  # C90 toward the road, so C0 is 90° clockwise of that
            out[i] = math.degrees(math.atan2(to_road[1], to_road[0])) - 90.0
    return np.mod(out, 360.0)


def floor_image(data: OsmData, solids: list, bounds: tuple, seed: int) -> np.ndarray:
    """A day 'orthophoto' drawn from the map: (H, W, 3) uint8, row 0 north."""
    import shapely

    xmin, ymin, xmax, ymax = bounds
    w, h = math.ceil((xmax - xmin) / FLOOR_PIXEL_M), math.ceil((ymax - ymin) / FLOOR_PIXEL_M)
    xs = xmin + (np.arange(w) + 0.5) * FLOOR_PIXEL_M
    ys = ymax - (np.arange(h) + 0.5) * FLOOR_PIXEL_M
    X, Y = np.meshgrid(xs, ys)
    img = np.empty((h, w, 3))
    img[:] = (0.55, 0.53, 0.50)  # paved ground

    def paint(geoms, colour):
        geoms = [g for g in geoms if g is not None and not g.is_empty]
        if not geoms:
            return
        u = shapely.union_all(geoms)
        shapely.prepare(u)
        img[shapely.contains_xy(u, X, Y)] = colour

    green = {"grass", "park", "garden", "forest", "meadow", "flowerbed", "cemetery", "playground", "scrub",
             "village_green", "recreation_ground"}
    paint([p for t, p in data.areas if green & {t.get("landuse"), t.get("leisure"), t.get("natural")}],
          (0.30, 0.42, 0.22))
    paint([p for t, p in data.areas if t.get("natural") == "water" or "water" in t], (0.10, 0.16, 0.20))
    paint([ln.buffer(ROAD_WIDTH_M.get(t.get("highway"), 3) / 2 + 3.0) for t, ln in data.roads
           if t.get("highway") in CARRIAGEWAYS], (0.62, 0.60, 0.57))  # pavements along carriageways
    paint([p for t, p in data.areas if "area:highway" in t and t["area:highway"] not in ("footway",)],
          (0.21, 0.21, 0.22))
    paint([ln.buffer(ROAD_WIDTH_M.get(t.get("highway"), 3) / 2) for t, ln in data.roads
           if t.get("highway") in CARRIAGEWAYS], (0.21, 0.21, 0.22))
    paint([ln.buffer(ROAD_WIDTH_M.get(t.get("highway"), 2) / 2) for t, ln in data.roads
           if t.get("highway") not in CARRIAGEWAYS], (0.66, 0.62, 0.55))
    rng = np.random.default_rng(seed)
    palette = np.array([(0.58, 0.32, 0.24), (0.52, 0.50, 0.48), (0.32, 0.32, 0.34), (0.66, 0.44, 0.34)])
    for s in solids:  # each roof in its own colour, painted within its box only
        x0, y0, x1, y1 = s[2].bounds
        c0, c1 = max(0, int((x0 - xmin) / FLOOR_PIXEL_M)), min(w, int((x1 - xmin) / FLOOR_PIXEL_M) + 1)
        r0, r1 = max(0, int((ymax - y1) / FLOOR_PIXEL_M)), min(h, int((ymax - y0) / FLOOR_PIXEL_M) + 1)
        colour = palette[rng.integers(len(palette))]
        if c1 > c0 and r1 > r0:
            sub = shapely.contains_xy(s[2], X[r0:r1, c0:c1], Y[r0:r1, c0:c1])
            img[r0:r1, c0:c1][sub] = colour
    img *= 1.0 + rng.normal(0.0, 0.05, (h, w))[..., None]
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- the importer

def import_osm(path: Path, out: Path, bbox: tuple | None = None, warn=print) -> Path:
    """Write a scene folder for an extract; returns its scene.toml."""
    import shapely

    from nightbake.photometry.write import street_luminaire_ies
    from nightbake.sources.samplecity import night_photo

    data = read_osm(Path(path), bbox)
    solids, replaced = building_solids(data)
    if data.broken:
        warn(f"{data.broken} building multipolygon(s) do not assemble (members missing from the extract): skipped")
    out.mkdir(parents=True, exist_ok=True)
    (out / "profiles").mkdir(exist_ok=True)
    (out / "cameras").mkdir(exist_ok=True)

    footprints = shapely.union_all([s[2] for s in solids]) if solids else None
    lamps = data.lamps
    if footprints is not None and lamps:
        shapely.prepare(footprints)
        inside = shapely.contains_xy(footprints, np.array([l[2] for l in lamps]), np.array([l[3] for l in lamps]))
        if inside.any():
            warn(f"{int(inside.sum())} street lamp(s) inside buildings dropped: "
                 + ", ".join(str(lamps[k][0]) for k in np.flatnonzero(inside)[:5]))
        lamps = [lp for lp, ins in zip(lamps, inside) if not ins]
    if not solids:
        warn("no buildings in the extract: the scene is an empty floor")
    if not lamps:
        warn("no street lamps in the extract: the scene is dark (an aerial-only, lamp-free result)")

    pts = [np.array([[l[2], l[3]] for l in lamps])] if lamps else []
    if solids:
        b = shapely.bounds(footprints)
        pts.append(np.array([[b[0], b[1]], [b[2], b[3]]]))
    if not pts:
        pts.append(np.array([ln.coords[0] for _, ln in data.roads]))
    allpts = np.concatenate(pts)
    margin = 40.0  # beyond every lamp's reach
    lo, hi = allpts.min(axis=0) - margin, allpts.max(axis=0) + margin
    origin = np.round((lo + hi) / 2 / 100.0) * 100.0
    bounds = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))

    n_meshes = extrude(solids, origin, out / "buildings.glb") if solids else 0
    rows = ["id,x,y,z,flux_lm,profile,azimuth_deg,spectrum"]
    az = lamp_azimuths(np.array([[l[2], l[3]] for l in lamps]).reshape(-1, 2), data.roads)
    for (oid, tags, x, y), a in zip(lamps, az):
        flux, profile = lamp_light(tags)
        rows.append(f"n{oid},{x:.2f},{y:.2f},{lamp_height(tags):.2f},{flux:.0f},{profile},{a:.1f},"
                    f"{lamp_spectrum(tags)}")
    write_text(out / "lamps.csv", "\n".join(rows) + "\n")
    write_text(out / "profiles" / "street.ies", street_luminaire_ies("OSM-STREET", 8000.0, 0.85))
    write_png(out / "floor.png", floor_image(data, solids, bounds, seed=zlib.crc32(Path(path).name.encode())))
    write_png(out / "night.png", night_photo(np.random.default_rng(2013)))
    write_text(out / "roads.geojson", json.dumps(roads_geojson(data, np.array([l[2:4] for l in lamps]).reshape(-1, 2)))
               + "\n")
    cams = cameras(lamps, bounds, data.roads)
    for name, cam in cams.items():
        write_text(out / "cameras" / f"{name}.json", json.dumps(cam, indent=2) + "\n")
    name = re.sub(r"[^A-Za-z0-9_-]+", "_", Path(path).name.split(".")[0]) or "osm"
    tables = {"scene": {"name": name, "origin": [round(float(v), 1) for v in origin], "crs": f"EPSG:{data.epsg}"}}
    if solids:
        tables["buildings"] = {"mesh": "buildings.glb", "facade_albedo": 0.35}
    tables.update(lamps={"file": "lamps.csv", "default_profile": "profiles/street.ies"},
                  floor={"orthophoto": "floor.png", "bounds": [round(float(v), 2) for v in bounds]},
                  night={"photo": "night.png"}, compose={"cameras": [f"cameras/{n}.json" for n in cams]},
                  roads={"file": "roads.geojson"})
    note = (f"Imported from {Path(path).name} by `nightbake import-osm` (OSM data © OpenStreetMap contributors, "
            f"ODbL). UTM EPSG:{data.epsg}.")
    write_text(out / "scene.toml", scene_toml(tables, note))
    info = {"epsg": data.epsg, "buildings": len(data.buildings), "parts": len(data.parts),
            "outlines_replaced_by_parts": replaced, "solids": len(solids), "meshes": n_meshes,
            "lamps": len(lamps), "broken_multipolygons": data.broken}
    write_text(out / "import.json", json.dumps(info, indent=1) + "\n")
    return out / "scene.toml"


FOOTWAYS = {"footway", "pedestrian", "path", "cycleway", "steps"}
LANE_M = 3.25


LIT_MARGIN_M = 10.0  # roads are kept this far beyond the hull of the extract's lamps


def roads_geojson(data: OsmData, lamp_xy: np.ndarray) -> dict:
    """The carriageways and footways the extract's lamps light, as the report's roads (core/roads.py):
    centre lines with ``width`` (the ``width`` tag, else ``lanes`` × 3.25 m, else ROAD_WIDTH_M by
    ``highway``) and ``lanes``, and pedestrian areas (``area:highway``) as polygons; world coordinates,
    cut to the convex hull of the lamps (``lamp_xy`` (n, 2)) grown by LIT_MARGIN_M: beyond it the extract
    holds the roads but not their lamps."""
    import shapely

    if len(lamp_xy) == 0:
        return {"type": "FeatureCollection", "features": []}
    box = shapely.convex_hull(shapely.multipoints(lamp_xy)).buffer(LIT_MARGIN_M)
    features = []

    def add(geom, props):
        for part in getattr(geom, "geoms", [geom]):
            if not part.is_empty and part.length > 1.0:
                features.append({"type": "Feature", "properties": props, "geometry": shapely.geometry.mapping(part)})

    for k, (tags, line) in enumerate(data.roads):
        hw = tags.get("highway")
        if hw not in CARRIAGEWAYS and hw not in FOOTWAYS:
            continue
        lanes = parse_levels(tags.get("lanes"))
        width = parse_length(tags.get("width")) or (lanes * LANE_M if lanes else ROAD_WIDTH_M.get(hw, 3.0))
        props = {"name": tags.get("name") or f"{hw} {k}", "kind": "carriageway" if hw in CARRIAGEWAYS else "footway",
                 "width": round(float(width), 2), "highway": hw}
        if hw in CARRIAGEWAYS:
            props["lanes"] = int(lanes) if lanes else max(1, round(width / LANE_M))
        add(line.intersection(box), props)
    for tags, poly in data.areas:
        if tags.get("area:highway") in FOOTWAYS:
            add(poly.intersection(box), {"name": tags.get("name") or f"{tags['area:highway']} area",
                                         "kind": "footway", "highway": tags["area:highway"]})
    return {"type": "FeatureCollection", "features": features}


def cameras(lamps: list, bounds: tuple, roads: list) -> dict:
    """An aerial camera over the extract, and one at street level among the densest lamps."""
    xmin, ymin, xmax, ymax = bounds
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    size = max(xmax - xmin, ymax - ymin)
    cams = {"aerial": dict(position=[cx - 0.45 * size, cy - 0.65 * size, 0.6 * size], look_at=[cx, cy, 0.0],
                           up=[0, 0, 1], fov_deg=50, width=1280, height=720, exposure=0.8)}
    if lamps:
        xy = np.array([[l[2], l[3]] for l in lamps])
        d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
        k = int(np.argmax((d < 40.0).sum(axis=1)))
        p = xy[k]
        az = math.radians(lamp_azimuths(p[None], roads)[0]) if roads else 0.0
        along = np.array([math.cos(az), math.sin(az)])
        toward_road = np.array([-along[1], along[0]])  # C90
        eye = p + toward_road * 3.0 - along * 20.0
        cams["street"] = dict(position=[float(eye[0]), float(eye[1]), 1.7],
                              look_at=[float(eye[0] + along[0] * 50), float(eye[1] + along[1] * 50), 3.0],
                              up=[0, 0, 1], fov_deg=65, width=1280, height=720, exposure=0.25)
    return cams
