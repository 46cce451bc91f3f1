"""The procedural sample city: nine blocks, a park, courtyards, glass windows and ~50 street lamps.

Everything is drawn from a fixed seed, so two runs write identical files. The
city sits at UTM-sized world coordinates (origin ~ (431000, 4582000), the
paper's home, Barcelona) to exercise the local frame. Its western half is lit by
high-pressure sodium lamps, its eastern half by 4000 K LEDs. Files written:

    scene.toml, buildings.glb, lamps.csv, roads.geojson, orthophoto.png, night.png,
    cameras/aerial.json, cameras/street.json, cameras/crossing.json, profiles/*.ies
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nightbake.core.imageio import atomic_path, write_png, write_text

SEED = 2013
ORIGIN = (431000.0, 4582000.0)
BLOCK = 48.0      # block side, m
STREET = 16.0     # street width between blocks (9 m road, 3.5 m pavements)
PITCH = BLOCK + STREET
N = 3             # blocks per side
EXTENT = N * PITCH + STREET  # 208 m: streets all around
DEPTH = 14.0      # depth of perimeter buildings
STOREY = 3.0
ORTHO_M = 0.25    # orthophoto pixel, m
ORTHO_MARGIN = 40.0  # beyond every lamp's reach

# block kinds, by (row, col): perimeter blocks with courtyards, solid blocks, one park
KINDS = {(0, 0): "ring", (0, 1): "ring", (0, 2): "solid", (1, 0): "ring", (1, 1): "park", (1, 2): "ring",
         (2, 0): "solid", (2, 1): "ring", (2, 2): "ring"}


@dataclass
class Box:
    x0: float
    y0: float
    x1: float
    y1: float
    h: float
    exposed: tuple[str, ...]  # sides with windows: "S", "N", "W", "E"


def block_origin(row: int, col: int) -> tuple[float, float]:
    return STREET + col * PITCH, STREET + row * PITCH


def _split(length: float, rng: np.random.Generator, lo: float = 9.0, hi: float = 20.0) -> list[float]:
    """Cut ``length`` into pieces between lo and hi metres."""
    cuts = [0.0]
    while length - cuts[-1] > hi:
        cuts.append(cuts[-1] + rng.uniform(lo, min(hi, length - cuts[-1] - lo)))
    return cuts + [length]


def block_boxes(row: int, col: int, rng: np.random.Generator) -> list[Box]:
    bx, by = block_origin(row, col)
    kind = KINDS[(row, col)]
    boxes: list[Box] = []
    storeys = lambda: STOREY * int(rng.integers(3, 11))  # noqa: E731 - 9 to 30 m
    if kind == "ring":
        # south and north rows span the block; west and east rows fill between them
        for y0, y1, out in ((0.0, DEPTH, "S"), (BLOCK - DEPTH, BLOCK, "N")):
            cuts = _split(BLOCK, rng)
            inner = "N" if out == "S" else "S"
            for a, b in zip(cuts[:-1], cuts[1:]):
                exp = (out, inner) + (("W",) if a == 0 else ()) + (("E",) if b == BLOCK else ())
                boxes.append(Box(bx + a, by + y0, bx + b, by + y1, storeys(), exp))
        for x0, x1, out in ((0.0, DEPTH, "W"), (BLOCK - DEPTH, BLOCK, "E")):
            cuts = _split(BLOCK - 2 * DEPTH, rng, 8.0, 20.0)
            inner = "E" if out == "W" else "W"
            for a, b in zip(cuts[:-1], cuts[1:]):
                boxes.append(Box(bx + x0, by + DEPTH + a, bx + x1, by + DEPTH + b, storeys(), (out, inner)))
    elif kind == "solid":
        # a tower and a lower wing that touch
        split = rng.uniform(20.0, 28.0)
        boxes.append(Box(bx, by, bx + split, by + BLOCK, STOREY * int(rng.integers(9, 12)), ("S", "N", "W", "E")))
        boxes.append(Box(bx + split, by + 8, bx + BLOCK, by + BLOCK - 8, STOREY * int(rng.integers(3, 5)),
                         ("S", "N", "E")))
    return boxes


def box_mesh(b: Box):
    import trimesh

    m = trimesh.creation.box(extents=(b.x1 - b.x0, b.y1 - b.y0, b.h))
    m.apply_translation(((b.x0 + b.x1) / 2, (b.y0 + b.y1) / 2, b.h / 2))
    return m


def window_quads(b: Box) -> np.ndarray:
    """(k, 4, 3) window panes 2 cm in front of the exposed walls, one per 3 m bay and storey."""
    quads = []
    off = 0.02
    for side in b.exposed:
        if side in "SN":
            length, a0 = b.x1 - b.x0, b.x0
        else:
            length, a0 = b.y1 - b.y0, b.y0
        bays = int(length // 3.0)
        if bays < 1:
            continue
        margin = (length - bays * 3.0) / 2
        for k in range(bays):
            s0 = a0 + margin + 3.0 * k + 0.75
            s1 = s0 + 1.5
            for f in range(int(b.h // STOREY)):
                z0, z1 = f * STOREY + 0.9, f * STOREY + 2.5
                if side == "S":
                    q = [(s0, b.y0 - off, z0), (s1, b.y0 - off, z0), (s1, b.y0 - off, z1), (s0, b.y0 - off, z1)]
                elif side == "N":
                    q = [(s1, b.y1 + off, z0), (s0, b.y1 + off, z0), (s0, b.y1 + off, z1), (s1, b.y1 + off, z1)]
                elif side == "W":
                    q = [(b.x0 - off, s1, z0), (b.x0 - off, s0, z0), (b.x0 - off, s0, z1), (b.x0 - off, s1, z1)]
                else:
                    q = [(b.x1 + off, s0, z0), (b.x1 + off, s1, z0), (b.x1 + off, s1, z1), (b.x1 + off, s0, z1)]
                quads.append(q)
    return np.array(quads, np.float64).reshape(-1, 4, 3)


def quads_mesh(quads: np.ndarray):
    import trimesh

    v = quads.reshape(-1, 3)
    base = np.arange(len(quads))[:, None] * 4
    faces = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]])
    return trimesh.Trimesh(v, faces, process=False)


def street_lamps() -> list[dict]:
    """Two lamps per street segment on alternating sides, plus four in the park."""
    lamps = []
    centres = [STREET / 2 + k * PITCH for k in range(N + 1)]
    for s, c in enumerate(centres):
        main = s in (0, N)  # the outer ring roads are wider boulevards: taller, brighter
        for seg in range(N):
            start = STREET + seg * PITCH
            for k, along in enumerate((start + 12.0, start + 36.0)):
                side = 1 if (seg + k) % 2 == 0 else -1
                across = c + side * 6.0
                # horizontal street (along x) and vertical street (along y)
                lamps.append(dict(x=along, y=across, az=180.0 if side > 0 else 0.0, main=main))
                lamps.append(dict(x=across, y=along, az=90.0 if side > 0 else 270.0, main=main))
    px, py = block_origin(1, 1)
    for dx, dy in ((12, 12), (36, 12), (12, 36), (36, 36)):
        lamps.append(dict(x=px + dx, y=py + dy, az=0.0, park=True))
    rows = []
    for i, lp in enumerate(lamps):
        if lp.get("park"):
            z, flux, prof = 6.0, 3500.0, "isotropic"
        elif lp["main"]:
            z, flux, prof = 10.0, 14000.0, "profiles/street-10m.ies"
        else:
            z, flux, prof = 8.0, 9000.0, "profiles/street-8m.ies"
        # the western quarter keeps its sodium lamps, the eastern one has been refitted with LEDs
        spectrum = "hps" if lp["x"] < EXTENT / 2 else "led-4000k"
        rows.append(dict(id=f"L{i + 1:03d}", x=lp["x"] + ORIGIN[0], y=lp["y"] + ORIGIN[1], z=z, flux_lm=flux,
                         profile=prof, azimuth_deg=lp["az"], spectrum=spectrum))
    return rows


def roads() -> dict:
    """The streets as the report's roads (world coordinates): a 9 m carriageway of two lanes down the middle
    of each, a 3.5 m pavement on either side, the park as an area. The outer boulevards are class C4 and
    their pavements P2, the inner streets and their pavements P3, the park P4."""
    feats = []
    centres = [STREET / 2 + k * PITCH for k in range(N + 1)]

    def line(name, cls, kind, a, b, width, **extra):
        coords = [[a[0] + ORIGIN[0], a[1] + ORIGIN[1]], [b[0] + ORIGIN[0], b[1] + ORIGIN[1]]]
        feats.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords},
                      "properties": {"name": name, "class": cls, "kind": kind, "width": width, **extra}})

    for s, c in enumerate(centres):
        main = s in (0, N)
        for axis, label in ((0, "street"), (1, "avenue")):
            def at(u, v):
                return (u, v) if axis == 0 else (v, u)
            name = f"{'boulevard' if main else label} {s + 1}{'ew' if axis == 0 else 'ns'}"
            line(name, "C4" if main else "P3", "carriageway", at(0, c), at(EXTENT, c), 9.0, lanes=2)
            for side, off in (("north" if axis == 0 else "east", 6.25), ("south" if axis == 0 else "west", -6.25)):
                line(f"{name} {side} pavement", "P2" if main else "P3", "footway", at(0, c + off), at(EXTENT, c + off),
                     3.5)
    px, py = block_origin(1, 1)
    ring = [[px + ORIGIN[0] + x, py + ORIGIN[1] + y] for x, y in ((0, 0), (BLOCK, 0), (BLOCK, BLOCK), (0, BLOCK), (0, 0))]
    feats.append({"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring]},
                  "properties": {"name": "the park", "class": "P4", "kind": "footway"}})
    return {"type": "FeatureCollection", "features": feats}


# ----------------------------------------------------------------------------- pictures

def _noise(rng: np.random.Generator, shape: tuple[int, int], scale: float) -> np.ndarray:
    return rng.normal(0.0, scale, shape)


def orthophoto(boxes: list[tuple[int, int, Box]], rng: np.random.Generator) -> tuple[np.ndarray, tuple]:
    """Day orthophoto (H, W, 3) uint8, row 0 north; and its world bounds."""
    lo, hi = -ORTHO_MARGIN, EXTENT + ORTHO_MARGIN
    n = int(round((hi - lo) / ORTHO_M))
    c = lo + (np.arange(n) + 0.5) * ORTHO_M
    x, y = np.meshgrid(c, c[::-1])
    img = np.empty((n, n, 3))
    # pavement everywhere, then roads, blocks, grass, roofs painted on top
    img[:] = (0.62, 0.60, 0.57)
    tiles = ((np.floor(x / 0.5) + np.floor(y / 0.5)) % 2) * 0.03
    img += tiles[..., None]
    road_half = 4.5
    centres = [STREET / 2 + k * PITCH for k in range(N + 1)]
    road = np.zeros((n, n), bool)
    for cc in centres:
        road |= np.abs(y - cc) < road_half
        road |= np.abs(x - cc) < road_half
    img[road] = (0.20, 0.20, 0.21)
    marks = np.zeros((n, n), bool)
    for cc in centres:
        dash_x = (np.mod(x, 6.0) < 3.0) & (np.abs(y - cc) < 0.08)
        dash_y = (np.mod(y, 6.0) < 3.0) & (np.abs(x - cc) < 0.08)
        marks |= dash_x | dash_y
    inter = np.zeros((n, n), bool)
    for cx in centres:
        for cy in centres:
            inter |= (np.abs(x - cx) < road_half) & (np.abs(y - cy) < road_half)
            zebra = (np.mod(x, 1.0) < 0.5) & (np.abs(y - cy - road_half - 1.5) < 1.5) & (np.abs(x - cx) < road_half)
            marks |= zebra | (np.mod(y, 1.0) < 0.5) & (np.abs(x - cx - road_half - 1.5) < 1.5) & (
                np.abs(y - cy) < road_half)
    img[marks & ~inter] = (0.85, 0.85, 0.82)
    for (row, col), kind in KINDS.items():
        bx, by = block_origin(row, col)
        inside = (x > bx) & (x < bx + BLOCK) & (y > by) & (y < by + BLOCK)
        if kind == "park":
            img[inside] = (0.28, 0.42, 0.20)
            path = inside & ((np.abs(x - bx - 24) < 1.5) | (np.abs(y - by - 24) < 1.5)
                             | (np.abs(np.hypot(x - bx - 24, y - by - 24) - 12) < 1.2))
            img[path] = (0.70, 0.64, 0.52)
        elif kind == "ring":
            court = (x > bx + DEPTH) & (x < bx + BLOCK - DEPTH) & (y > by + DEPTH) & (y < by + BLOCK - DEPTH)
            img[court] = (0.34, 0.45, 0.26)
    palette = np.array([(0.62, 0.33, 0.24), (0.55, 0.52, 0.50), (0.30, 0.30, 0.32), (0.70, 0.45, 0.33)])
    for _, _, b in boxes:
        roof = (x >= b.x0) & (x <= b.x1) & (y >= b.y0) & (y <= b.y1)
        img[roof] = palette[rng.integers(len(palette))]
        edge = roof & ((x - b.x0 < 0.4) | (b.x1 - x < 0.4) | (y - b.y0 < 0.4) | (b.y1 - y < 0.4))
        img[edge] *= 0.8
    # grain shared by the channels (per-channel noise turns into rainbows under histogram matching)
    img *= 1.0 + _noise(rng, (n, n), 0.06)[..., None]
    img += _noise(rng, (n, n, 3), 0.004)
    bounds = (lo + ORIGIN[0], lo + ORIGIN[1], hi + ORIGIN[0], hi + ORIGIN[1])
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8), bounds


def night_photo(rng: np.random.Generator) -> np.ndarray:
    """A street under high-pressure sodium lamps: black sky, orange pools of light (H, W, 3) uint8."""
    h, w = 256, 384
    yy, xx = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    sky = yy < 0.38
    light = np.zeros((h, w))
    for cx in (0.12, 0.38, 0.64, 0.9):
        light += np.exp(-(((xx - cx) / 0.13) ** 2 + ((yy - 0.78) / 0.22) ** 2))
    light = np.clip(light, 0, 1.2) * (0.55 + 0.45 * yy)
    sodium = np.array([1.0, 0.60, 0.24])
    img = light[..., None] * sodium[None, None] * (0.85 + _noise(rng, (h, w), 0.08)[..., None])
    img[sky] = 0.015 + _noise(rng, (int(sky.sum()), 3), 0.004)
    for cx in (0.12, 0.38, 0.64, 0.9):  # the lamp heads themselves
        img[(np.abs(xx - cx) < 0.012) & (np.abs(yy - 0.4) < 0.01)] = (1.0, 0.85, 0.6)
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- scene

SCENE_TOML = """\
# The nightbake sample city (written by `nightbake sample-city`; deterministic).
[scene]
name = "sample_city"
origin = [{ox:.1f}, {oy:.1f}]
crs = "EPSG:32631"  # UTM zone 31 N: the coordinates are Barcelona-like

[buildings]
mesh = "buildings.glb"
facade_albedo = 0.35

[lamps]
file = "lamps.csv"
default_profile = "cosine:2"

[floor]
orthophoto = "orthophoto.png"
bounds = [{b0:.2f}, {b1:.2f}, {b2:.2f}, {b3:.2f}]
albedo = 0.2

[night]
photo = "night.png"
dark_threshold = 0.02

[aerial]
texel_m = 0.5
r_max_m = 30.0

[photons]
per_lamp = 75000

[roads]
file = "roads.geojson"

[compose]
close_height_m = 30.0
cameras = ["cameras/aerial.json", "cameras/street.json", "cameras/crossing.json"]
ambient_lux = 0.02
"""


def generate(folder: Path) -> Path:
    """Write the sample city into ``folder``; returns the scene.toml path."""
    import trimesh

    from nightbake.photometry.write import street_luminaire_ies

    folder = Path(folder)
    (folder / "cameras").mkdir(parents=True, exist_ok=True)
    (folder / "profiles").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(SEED)
    boxes = [(r, c, b) for (r, c) in sorted(KINDS) for b in block_boxes(r, c, rng)]

    # glTF vertices are float32 (0.5 m steps at UTM northings): keep them local and put the
    # world offset in each node's transform, which glTF stores in double precision
    to_world = np.eye(4)
    to_world[:2, 3] = ORIGIN
    scene = trimesh.Scene()
    windows: dict[str, list[np.ndarray]] = {}
    for k, (r, c, b) in enumerate(boxes):
        name = f"block_r{r}c{c}"
        scene.add_geometry(box_mesh(b), node_name=f"{name}/building_{k:02d}", geom_name=f"{name}/building_{k:02d}",
                           transform=to_world)
        windows.setdefault(name, []).append(window_quads(b))
    for name, quads in windows.items():
        q = np.concatenate(quads)
        if len(q):
            scene.add_geometry(quads_mesh(q), node_name=f"{name}/glass", geom_name=f"{name}/glass",
                               transform=to_world)
    with atomic_path(folder / "buildings.glb") as tmp:
        scene.export(str(tmp))

    image, bounds = orthophoto(boxes, rng)
    write_png(folder / "orthophoto.png", image)
    write_png(folder / "night.png", night_photo(rng))

    lamps = street_lamps()
    lines = ["id,x,y,z,flux_lm,profile,azimuth_deg,spectrum"]
    lines += [f"{lp['id']},{lp['x']:.2f},{lp['y']:.2f},{lp['z']:.1f},{lp['flux_lm']:.0f},{lp['profile']},"
              f"{lp['azimuth_deg']:.0f},{lp['spectrum']}" for lp in lamps]
    write_text(folder / "lamps.csv", "\n".join(lines) + "\n")
    write_text(folder / "roads.geojson", json.dumps(roads(), indent=1) + "\n")
    write_text(folder / "profiles" / "street-10m.ies", street_luminaire_ies("SAMPLE-STREET-10M", 14000.0, 0.85))
    write_text(folder / "profiles" / "street-8m.ies", street_luminaire_ies("SAMPLE-STREET-8M", 9000.0, 0.82))

    mid = EXTENT / 2
    cams = {
        "aerial": dict(position=[mid - 120, mid - 175, 160], look_at=[mid, mid, 0], up=[0, 0, 1], fov_deg=50,
                       width=1280, height=720, exposure=0.8),
        "street": dict(position=[22.0, STREET + PITCH - 8.0 - 2.5, 1.7],
                       look_at=[140.0, STREET + PITCH - 8.0 + 1.0, 4.0], up=[0, 0, 1], fov_deg=60,
                       width=1280, height=720, exposure=0.2),
        # over a crossing: the building corners' shadows on the street
        "crossing": dict(position=[STREET + PITCH - 8.0, STREET + PITCH - 24.0, 16.0],
                         look_at=[STREET + PITCH - 6.0, STREET + PITCH + 2.0, 0.0], up=[0, 0, 1], fov_deg=70,
                         width=1280, height=720, exposure=0.3),
    }
    for name, cam in cams.items():
        cam["position"] = [cam["position"][0] + ORIGIN[0], cam["position"][1] + ORIGIN[1], cam["position"][2]]
        cam["look_at"] = [cam["look_at"][0] + ORIGIN[0], cam["look_at"][1] + ORIGIN[1], cam["look_at"][2]]
        write_text(folder / "cameras" / f"{name}.json", json.dumps(cam, indent=2) + "\n")
    toml = SCENE_TOML.format(ox=ORIGIN[0], oy=ORIGIN[1], b0=bounds[0], b1=bounds[1], b2=bounds[2], b3=bounds[3])
    write_text(folder / "scene.toml", toml)
    return folder / "scene.toml"
