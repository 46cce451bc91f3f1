"""An exported glb read back and rendered as an engine shows it: unlit surfaces lit by their lightmaps.

Only the file is read — not the output folder that made it — so the picture shows what a user's engine
gets. Every triangle of the glb (buildings and floor tiles) is taken to the local z-up frame; a camera
ray's hit reads its material's lightmap through TEXCOORD_1 (bilinear, clamped, the 8-bit PNG decoded as
``extras.lightmap`` states) and its reflectance (``baseColorFactor`` × ``baseColorTexture`` through
TEXCOORD_0), and shows luminance ρ (E + ambient) / π in cd/m² (the ambient illuminance the root's
extras state, as the views add it). Floor tiles lie in the plane z = 0, which the ray
kernels hit as the floor: a floor hit reads the tile under it.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nightbake.core.imageio import read_image, srgb_to_linear
from nightbake.errors import NightbakeError
from nightbake.exports.gltf import TO_GLTF
from nightbake.exports.lightmaps import decode

FLOOR_EPS_M = 1e-4  # a horizontal triangle this close to z = 0 is a floor tile


@dataclass
class GlbScene:
    """The triangles of a glb in the local frame (z up), with what shading them needs."""

    triangles: np.ndarray   # (n, 3, 3) m
    uv0: np.ndarray         # (n, 3, 2)
    uv1: np.ndarray         # (n, 3, 2)
    material: np.ndarray    # (n,) index into the lists below
    lightmap: list          # per material: (H, W, 3) linear RGB lux, or None
    base: list              # per material: (H, W, 3) linear reflectance texture, or None
    factor: np.ndarray      # (m, 3) baseColorFactor
    lamps: np.ndarray       # (k, 3) lamp positions, local
    lamp_tints: np.ndarray  # (k, 3) their colours, luminance 1
    origin: np.ndarray      # (2,) world x, y of the local origin
    ambient_lux: float      # illuminance added everywhere, as the views that made it


def glb_image(doc, blob: bytes, index: int, tmp: Path) -> np.ndarray:
    """(H, W, 3) float64 in [0, 1]: image ``index`` of a glb, a PNG in its binary chunk."""
    bv = doc.bufferViews[doc.images[index].bufferView]
    path = tmp / f"{index}.png"
    path.write_bytes(blob[bv.byteOffset or 0:(bv.byteOffset or 0) + bv.byteLength])
    return np.asarray(read_image(path), np.float64)[..., :3]


def glb_accessor(doc, blob: bytes, index: int) -> np.ndarray:
    """(count, components) float64: accessor ``index`` of a glb."""
    a = doc.accessors[index]
    bv = doc.bufferViews[a.bufferView]
    n = {"SCALAR": 1, "VEC2": 2, "VEC3": 3}[a.type]
    dtype = np.uint32 if a.componentType == 5125 else np.float32
    start = (bv.byteOffset or 0) + (a.byteOffset or 0)
    return np.frombuffer(blob, dtype, a.count * n, start).reshape(a.count, n).astype(np.float64)


def load_glb(path: Path) -> GlbScene:
    """Read a glb that ``nightbake export`` wrote (self-contained, one scene under one root node)."""
    import pygltflib

    from nightbake.core.imageio import LUMA

    path = Path(path)
    try:
        doc = pygltflib.GLTF2().load(str(path))
    except Exception as e:  # pygltflib raises whatever its parser meets
        raise NightbakeError(f"not a readable glb ({e})", path) from None
    blob = doc.binary_blob()
    if blob is None or not doc.scenes:
        raise NightbakeError("a self-contained .glb with a scene is needed", path)
    root = doc.nodes[doc.scenes[0].nodes[0]]
    extras = root.extras or {}
    origin = np.array(extras.get("origin_world_m", [0.0, 0.0]), np.float64)
    to_local = np.linalg.inv(TO_GLTF)
    tris, uv0, uv1, mats = [], [], [], []
    lamps, tints = [], []
    lights = (doc.extensions or {}).get("KHR_lights_punctual", {}).get("lights", [])
    for k in root.children or []:
        node = doc.nodes[k]
        if node.mesh is None:
            ext = (node.extensions or {}).get("KHR_lights_punctual")
            if ext is not None:
                lamps.append(np.asarray(node.translation) @ to_local.T)
                c = np.asarray(lights[ext["light"]].get("color", [1.0, 1.0, 1.0]), np.float64)
                tints.append(c / max(LUMA @ c, 1e-12))
            continue
        t = np.asarray(node.translation or [0.0, 0.0, 0.0])
        for prim in doc.meshes[node.mesh].primitives:
            idx = glb_accessor(doc, blob, prim.indices).ravel().astype(np.int64)
            pos = (glb_accessor(doc, blob, prim.attributes.POSITION) + t) @ to_local.T
            tris.append(pos[idx].reshape(-1, 3, 3))
            uv0.append(glb_accessor(doc, blob, prim.attributes.TEXCOORD_0)[idx].reshape(-1, 3, 2))
            uv1.append(glb_accessor(doc, blob, prim.attributes.TEXCOORD_1)[idx].reshape(-1, 3, 2))
            mats.append(np.full(len(idx) // 3, prim.material, np.int64))
    if not tris:
        raise NightbakeError("the glb holds no meshes", path)
    lightmap, base, factor = [], [], []
    with tempfile.TemporaryDirectory() as d:
        for m in doc.materials:
            lm = (m.extras or {}).get("lightmap")
            lightmap.append(None if lm is None else
                            decode(np.rint(255 * glb_image(doc, blob, doc.textures[lm["index"]].source, Path(d))),
                                   lm["scale_lux"]))
            pbr = m.pbrMetallicRoughness
            tex = pbr.baseColorTexture
            base.append(None if tex is None else
                        srgb_to_linear(glb_image(doc, blob, doc.textures[tex.index].source, Path(d))))
            factor.append((pbr.baseColorFactor or [1.0, 1.0, 1.0, 1.0])[:3])
    return GlbScene(np.concatenate(tris), np.concatenate(uv0), np.concatenate(uv1), np.concatenate(mats),
                    lightmap, base, np.array(factor, np.float64), np.array(lamps).reshape(-1, 3),
                    np.array(tints).reshape(-1, 3), origin, float(extras.get("ambient_lux", 0.0)))


def bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(k, C) bilinear lookup of (H, W, C) at (k, 2) texture coordinates, clamped to the edge (glTF: v down
    the image, texel centres at (i + 0.5) / size)."""
    h, w = image.shape[:2]
    x = np.clip(uv[:, 0] * w - 0.5, 0, w - 1)
    y = np.clip(uv[:, 1] * h - 0.5, 0, h - 1)
    x0, y0 = np.minimum(x.astype(np.int64), max(w - 2, 0)), np.minimum(y.astype(np.int64), max(h - 2, 0))
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return ((1 - fy) * ((1 - fx) * image[y0, x0] + fx * image[y0, x1])
            + fy * ((1 - fx) * image[y1, x0] + fx * image[y1, x1]))


def render(scene: GlbScene, cam) -> np.ndarray:
    """(H, W, 3) float32 luminance in cd/m² of the glb seen by ``cam`` (a Camera in the local frame)."""
    from nightbake.core import bvh
    from nightbake.device.rays import PRIM_FLOOR, DeviceScene
    from nightbake.stages.compose import draw_lamp_heads, primary_rays, tile_order

    tri = scene.triangles
    flat = np.all(np.abs(tri[:, :, 2]) < FLOOR_EPS_M, axis=1)
    solid = np.flatnonzero(~flat)
    floor = np.flatnonzero(flat)
    device = DeviceScene(bvh.build(tri[solid]) if len(solid) else None, tri[solid])
    eye, dirs = primary_rays(cam)
    order = tile_order(cam.height, cam.width)
    d = dirs[order]
    t, prim, u, v = device.closest_hits(np.broadcast_to(eye, d.shape), d, np.float32(1e7), coherent=True)
    t = t.astype(np.float64)
    which = np.full(len(t), -1, np.int64)          # the glb triangle each ray sees
    bary = np.stack([1 - u - v, u, v], axis=1).astype(np.float64)
    hit = prim >= 0
    which[hit] = solid[prim[hit]]
    on_floor = np.flatnonzero(prim == PRIM_FLOOR)
    if len(on_floor) and len(floor):
        p = eye[:2] + t[on_floor, None] * d[on_floor, :2]
        a, b, c = (tri[floor, k, :2] for k in range(3))  # each floor triangle's barycentrics of each point
        e1, e2 = b - a, c - a
        det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        q = p[:, None, :] - a[None]
        bu = (q[..., 0] * e2[:, 1] - q[..., 1] * e2[:, 0]) / det
        bv = (e1[:, 0] * q[..., 1] - e1[:, 1] * q[..., 0]) / det
        inside = (bu >= -1e-9) & (bv >= -1e-9) & (bu + bv <= 1 + 1e-9)
        first = np.argmax(inside, axis=1)
        ok = inside[np.arange(len(p)), first]
        rows = np.arange(len(p))[ok]
        which[on_floor[ok]] = floor[first[ok]]
        bary[on_floor[ok]] = np.stack([1 - bu[rows, first[ok]] - bv[rows, first[ok]], bu[rows, first[ok]],
                                       bv[rows, first[ok]]], axis=1)
    lum = np.zeros((len(t), 3))
    seen = np.flatnonzero(which >= 0)
    for m in np.unique(scene.material[which[seen]]):
        sel = seen[scene.material[which[seen]] == m]
        w = bary[sel][:, :, None]
        k = which[sel]
        rho = np.broadcast_to(scene.factor[m], (len(sel), 3)).copy()
        if scene.base[m] is not None:
            rho *= bilinear(scene.base[m], np.sum(w * scene.uv0[k], axis=1))
        e = bilinear(scene.lightmap[m], np.sum(w * scene.uv1[k], axis=1)) if scene.lightmap[m] is not None else 0.0
        lum[sel] = rho * (e + scene.ambient_lux) / math.pi
    image = np.empty_like(lum)
    image[order] = lum
    depth = np.empty(len(t))
    depth[order] = np.where(which >= 0, t, np.inf)
    image = image.reshape(cam.height, cam.width, 3)
    draw_lamp_heads(image, depth.reshape(cam.height, cam.width), cam, scene.lamps, scene.lamp_tints)
    return image.astype(np.float32)
