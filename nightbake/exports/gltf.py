"""The scene as baked, as one binary glTF 2.0: buildings, floor, lamps, lightmaps on TEXCOORD_1.

Frames: glTF is y-up, nightbake z-up, so a local point (x, y, z) is stored as (x, z, −y) — east is +x,
north is −z — and the root node's translation carries the world origin in double precision (glTF
keeps node transforms as JSON numbers). Every building block is a node with one primitive per facade
atlas and material; TEXCOORD_0 holds metric coordinates for a diffuse material (metres along the
chart), TEXCOORD_1 the facade atlas UVs. The floor is tiled quads; each tile's TEXCOORD_0 reads the
orthophoto reflectance and TEXCOORD_1 the floor light map (both the same grid). Lightmaps (E_total,
lux: no lamp counted twice; linear Rec.709 RGB, each lamp tinted by its spectrum, whose luminance
0.2126 R + 0.7152 G + 0.0722 B is the photopic illuminance) are 8-bit PNG inside the file, encoded as
:mod:`lightmaps` says and stated in each material's ``extras.lightmap``, and float EXR files beside it
(``extras.lightmap.hdr``).
Lamps are nodes with ``KHR_lights_punctual`` (candela; ``color`` the lamp's tint scaled to a largest
component of 1, the intensity scaled back so that the luminous intensity stays the candela of the profile)
and, for IES profiles, ``EXT_lights_ies``.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nightbake.core.geometry import GLASS, ROOF, WALL, index_groups
from nightbake.core.imageio import atomic_path, linear_to_srgb, write_exr, write_png
from nightbake.core.raster import Grid
from nightbake.exports.lightmaps import dilate, encode

FLOOR_TILE = 512  # texels along a floor tile (one quad, one lightmap)
TO_GLTF = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # z-up local → y-up glTF
DOWN = [-math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)]  # rotation taking a spot light's −Z to glTF −Y (down)
ENCODING = "png = 255 * sRGB(E / scale_lux) per channel: load as sRGB colour, multiply by scale_lux for lux"
QUANTITY = ("illuminance E_total in lux, linear Rec.709 RGB; luminance 0.2126 R + 0.7152 G + 0.0722 B "
            "is the photopic illuminance")


@dataclass
class Baked:
    """What the export needs from an output folder, in the local frame."""

    triangles: np.ndarray     # (n, 3, 3) building triangles, m
    normals: np.ndarray       # (n, 3)
    material: np.ndarray      # (n,) WALL/ROOF/GLASS/UNDERSIDE
    block: np.ndarray         # (n,) block index
    block_names: Sequence[str]  # (B,) a name per block (Strings)
    atlases: object           # AtlasSet
    facade_rgb: np.ndarray    # (T, 3) E_total per facade texel, linear Rec.709 lux (0 outside charts)
    floor_rgb: np.ndarray     # (H, W, 3) E_total on the floor grid, linear Rec.709 lux
    floor_albedo: np.ndarray  # (H, W, 3) linear reflectance on the same grid
    grid: Grid
    albedo: dict              # material → linear grey reflectance
    lamps: list               # [dict(id, position (3,), peak_cd, cutoff_rad or None, mean_cd, tint (3,), ies,
                              #       multiplier)]
    origin: tuple             # world x, y of the local origin
    r_max: float
    crs: str | None
    ambient_lux: float        # what views add everywhere (moonlight, sky glow); not in the lightmaps


class _Writer:
    """Accumulates buffer views, accessors, images, textures and materials of one glb."""

    def __init__(self):
        import pygltflib as g

        self.g = g
        self.blob = bytearray()
        self.doc = g.GLTF2(asset=g.Asset(generator="nightbake", version="2.0"), scene=0)

    def view(self, data: bytes, target: int | None = None) -> int:
        while len(self.blob) % 4:
            self.blob.append(0)
        self.doc.bufferViews.append(self.g.BufferView(buffer=0, byteOffset=len(self.blob), byteLength=len(data),
                                                      target=target))
        self.blob += data
        return len(self.doc.bufferViews) - 1

    def accessor(self, a: np.ndarray, kind: str, indices: bool = False) -> int:
        g = self.g
        a = np.ascontiguousarray(a, np.uint32 if indices else np.float32)
        view = self.view(a.tobytes(), g.ELEMENT_ARRAY_BUFFER if indices else g.ARRAY_BUFFER)
        flat = a.reshape(len(a), -1)
        mm = {} if indices or kind != "VEC3" else dict(min=flat.min(0).tolist(), max=flat.max(0).tolist())
        self.doc.accessors.append(g.Accessor(bufferView=view, componentType=g.UNSIGNED_INT if indices else g.FLOAT,
                                             count=len(a), type=kind, **mm))
        return len(self.doc.accessors) - 1

    def texture(self, rgb8: np.ndarray, name: str) -> int:
        g = self.g
        self.doc.images.append(g.Image(bufferView=self.view(_png_bytes(rgb8)), mimeType="image/png", name=name))
        if not self.doc.samplers:
            self.doc.samplers.append(g.Sampler(magFilter=g.LINEAR, minFilter=g.LINEAR, wrapS=g.CLAMP_TO_EDGE,
                                               wrapT=g.CLAMP_TO_EDGE))
        self.doc.textures.append(g.Texture(source=len(self.doc.images) - 1, sampler=0, name=name))
        return len(self.doc.textures) - 1

    def material(self, name: str, grey: float, lightmap: int, scale: float, hdr: str, base: int | None = None,
                 glass: bool = False) -> int:
        g = self.g
        pbr = g.PbrMetallicRoughness(baseColorFactor=[grey, grey, grey, 1.0], metallicFactor=0.0,
                                     roughnessFactor=0.1 if glass else 0.9,
                                     baseColorTexture=None if base is None else g.TextureInfo(index=base, texCoord=0))
        self.doc.materials.append(g.Material(name=name, pbrMetallicRoughness=pbr, extras={"lightmap": {
            "index": lightmap, "texCoord": 1, "encoding": ENCODING, "scale_lux": scale, "hdr": hdr,
            "quantity": QUANTITY}}))
        return len(self.doc.materials) - 1

    def mesh(self, name: str, prims: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]]) -> int:
        """``prims``: (positions (k, 3) glTF frame, normals, uv0, uv1, material) per primitive."""
        g = self.g
        out = []
        for pos, nrm, uv0, uv1, mat in prims:
            attrs = g.Attributes(POSITION=self.accessor(pos, "VEC3"), NORMAL=self.accessor(nrm, "VEC3"),
                                 TEXCOORD_0=self.accessor(uv0, "VEC2"), TEXCOORD_1=self.accessor(uv1, "VEC2"))
            out.append(g.Primitive(attributes=attrs, material=mat, mode=g.TRIANGLES,
                                   indices=self.accessor(np.arange(len(pos), dtype=np.uint32), "SCALAR", True)))
        self.doc.meshes.append(g.Mesh(name=name, primitives=out))
        return len(self.doc.meshes) - 1

    def node(self, **kw) -> int:
        self.doc.nodes.append(self.g.Node(**kw))
        return len(self.doc.nodes) - 1

    def save(self, path: Path) -> None:
        """One .glb, or (``path`` ending in .gltf) the JSON and its buffer as a .bin file beside it."""
        if path.suffix == ".gltf":
            bin_path = path.with_suffix(".bin")
            with atomic_path(bin_path) as tmp:
                tmp.write_bytes(bytes(self.blob))
            self.doc.buffers.append(self.g.Buffer(byteLength=len(self.blob), uri=bin_path.name))
            with atomic_path(path) as tmp:
                self.doc.save_json(str(tmp))
            return
        self.doc.buffers.append(self.g.Buffer(byteLength=len(self.blob)))
        self.doc.set_binary_blob(bytes(self.blob))
        with atomic_path(path) as tmp:
            self.doc.save_binary(str(tmp))


def _png_bytes(rgb8: np.ndarray) -> bytes:
    with tempfile.TemporaryDirectory() as d:
        write_png(Path(d) / "t.png", rgb8)
        return (Path(d) / "t.png").read_bytes()


def write_glb(b: Baked, folder: Path, name: str = "city", suffix: str = ".glb") -> Path:
    """``folder/NAME.glb`` (or ``.gltf`` with ``NAME.bin``), its HDR lightmaps ``folder/lightmaps/*.exr``
    and profiles ``folder/profiles``."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "lightmaps").mkdir(exist_ok=True)
    w = _Writer()
    scale = float(max(b.facade_rgb.max(initial=0.0), b.floor_rgb.max(initial=0.0), 1e-6))
    children = _buildings(w, b, folder, scale) + _floor(w, b, folder, scale) + _lamps(w, b, folder)
    root = w.node(name=name, children=children, translation=[b.origin[0], 0.0, -b.origin[1]],
                  extras={"origin_world_m": list(b.origin), "crs": b.crs, "ambient_lux": b.ambient_lux,
                          "frame": "glTF y-up metres: world east = +x, north = -z, up = +y"})
    w.doc.scenes.append(w.g.Scene(nodes=[root]))
    used = ["KHR_lights_punctual"] + (["EXT_lights_ies"] if any(lp["ies"] for lp in b.lamps) else [])
    w.doc.extensionsUsed = used
    path = folder / f"{name}{suffix}"
    w.save(path)
    return path


def _buildings(w: _Writer, b: Baked, folder: Path, scale: float) -> list[int]:
    at = b.atlases
    textures, hdrs = {}, {}
    for a in range(at.n_atlases):
        lux = dilate(at.image(b.facade_rgb, a), at.atlas_texels("chart", a) >= 0)
        hdrs[a] = f"lightmaps/facade_{a}.exr"
        write_exr(folder / hdrs[a], lux, attributes={"units": "lux, linear Rec.709", "atlas": a})
        textures[a] = w.texture(encode(lux, scale), f"facade_{a}")
    nodes = []
    materials: dict[tuple[int, int], int] = {}
    for block_name, members in zip(b.block_names, index_groups(b.block, len(b.block_names))):
        prims = []
        for a in np.unique(at.tri_atlas[members][at.tri_atlas[members] >= 0]):
            for mat in (WALL, ROOF, GLASS):
                sel = members[(at.tri_atlas[members] == a) & (b.material[members] == mat)]
                if not len(sel):
                    continue
                if (a, mat) not in materials:
                    kind = {WALL: "wall", ROOF: "roof", GLASS: "glass"}[mat]
                    materials[(a, mat)] = w.material(f"{kind}_{a}", b.albedo[mat], textures[a], scale, hdrs[a],
                                                     glass=mat == GLASS)
                pos = b.triangles[sel].reshape(-1, 3) @ TO_GLTF.T
                nrm = np.repeat(b.normals[sel], 3, axis=0) @ TO_GLTF.T
                uv = at.tri_uv[sel].reshape(-1, 2).astype(np.float64)
                uv1 = uv / np.array([at.width[a], at.height[a]], np.float64)
                prims.append((pos, nrm, uv * at.texel_m, uv1, materials[(a, mat)]))
        if prims:
            nodes.append(w.node(name=str(block_name), mesh=w.mesh(str(block_name), prims)))
    return nodes


def _floor(w: _Writer, b: Baked, folder: Path, scale: float) -> list[int]:
    g, nodes = b.grid, []
    for i0 in range(0, g.height, FLOOR_TILE):
        for j0 in range(0, g.width, FLOOR_TILE):
            i1, j1 = min(i0 + FLOOR_TILE, g.height), min(j0 + FLOOR_TILE, g.width)
            lux = b.floor_rgb[i0:i1, j0:j1]
            name = f"floor_{i0 // FLOOR_TILE}_{j0 // FLOOR_TILE}"
            hdr = f"lightmaps/{name}.exr"
            write_exr(folder / hdr, lux, attributes={"units": "lux, linear Rec.709"})
            light = w.texture(encode(lux, scale), name)
            albedo = np.rint(255 * linear_to_srgb(np.clip(b.floor_albedo[i0:i1, j0:j1], 0, 1))).astype(np.uint8)
            base = w.texture(albedo, f"{name}_albedo")
            mat = w.material(name, 1.0, light, scale, hdr, base=base)
            x0, x1 = g.x0 + j0 * g.texel, g.x0 + j1 * g.texel
            y0, y1 = g.y0 + i0 * g.texel_y, g.y0 + i1 * g.texel_y
            corners = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y0, 0], [x1, y1, 0], [x0, y1, 0]])
            # texel row 0 lies at y0 and is the image's first row: v = 0 there
            uv = np.array([[0, 0], [1, 0], [1, 1], [0, 0], [1, 1], [0, 1]], np.float64)
            nrm = np.tile([0.0, 1.0, 0.0], (6, 1))
            nodes.append(w.node(name=name, mesh=w.mesh(name, [(corners @ TO_GLTF.T, nrm, uv, uv, mat)])))
    return nodes


def _lamps(w: _Writer, b: Baked, folder: Path) -> list[int]:
    lights, ies, ies_index, nodes = [], [], {}, []
    for lp in b.lamps:
        top = float(lp["tint"].max())  # KHR colours lie in [0, 1]: the intensity carries the rest
        light = {"name": lp["id"], "color": (lp["tint"] / top).tolist(), "range": b.r_max}
        if lp["cutoff_rad"] is not None:
            light.update(type="spot", intensity=lp["peak_cd"] * top,
                         spot={"innerConeAngle": 0.0, "outerConeAngle": lp["cutoff_rad"]})
        else:
            light.update(type="point", intensity=lp["mean_cd"] * top)
        lights.append(light)
        ext = {"KHR_lights_punctual": {"light": len(lights) - 1}}
        if lp["ies"]:
            src = Path(lp["ies"])
            if src not in ies_index:
                (folder / "profiles").mkdir(exist_ok=True)
                dst = f"profiles/{len(ies_index)}_{src.name}"
                shutil.copyfile(src, folder / dst)
                ies_index[src] = len(ies)
                ies.append({"uri": dst})
            ext["EXT_lights_ies"] = {"light": ies_index[src], "multiplier": lp["multiplier"]}
        nodes.append(w.node(name=lp["id"], translation=(np.asarray(lp["position"]) @ TO_GLTF.T).tolist(),
                            rotation=DOWN, extensions=ext))
    w.doc.extensions = {"KHR_lights_punctual": {"lights": lights}}
    if ies:
        w.doc.extensions["EXT_lights_ies"] = {"lights": ies}
    return nodes


def validator_report(path: Path) -> dict | None:
    """The Khronos glTF-Validator's report of ``path`` (node and the npm package ``gltf-validator``
    installed under NIGHTBAKE_NODE_MODULES or .venv/node), or None where they are absent."""
    import os
    import subprocess

    node = shutil.which("node")
    modules = Path(os.environ.get("NIGHTBAKE_NODE_MODULES", Path(__file__).resolve().parents[2] / ".venv" / "node"))
    if node is None or not (modules / "node_modules" / "gltf-validator").is_dir():
        return None
    script = ("const v = require('gltf-validator'); const fs = require('fs');"
              "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1])),"
              "{externalResourceFunction: (u) => Promise.resolve(new Uint8Array(fs.readFileSync("
              "require('path').join(require('path').dirname(process.argv[1]), decodeURIComponent(u)))))})"
              ".then(r => console.log(JSON.stringify(r))).catch(e => { console.error(e); process.exit(1); });")
    r = subprocess.run([node, "-e", script, str(path)], capture_output=True, text=True,
                       env={**os.environ, "NODE_PATH": str(modules / "node_modules")}, timeout=300)
    if r.returncode:
        raise RuntimeError(r.stderr)
    return json.loads(r.stdout)
