"""Stage 5, compose: a view from a camera file, in luminance (cd/m²) and as a PNG.

Primary rays are cast in OpenCL against the buildings BVH and the floor. A
diffuse surface point P with reflectance ρ and illuminance E (lux, linear
Rec.709 RGB whose luminance is the photopic E) has luminance ρ E / π; glass reflects the scene with its Fresnel factor. Where E
comes from (L, I or the cache) is the business of the ``Lighting`` object,
so that compose never counts a lamp twice.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from nightbake.config import Camera
from nightbake.core.geometry import GLASS, ROOF
from nightbake.core.imageio import linear_to_srgb
from nightbake.store.tiles import TiledMap
from nightbake.device.rays import PRIM_FLOOR, PRIM_SKY, DeviceScene

GLASS_DEPTH = 2          # reflections followed from a window
LAMP_HEAD_RADIUS_M = 0.3
LAMP_HEAD_CD_M2 = 2.0e4  # luminance of a luminaire's lit face, order of magnitude


class Lighting(Protocol):
    """Illuminance (k, 3) linear Rec.709 RGB lux at floor points and at points on building triangles."""

    def floor(self, x: np.ndarray, y: np.ndarray) -> np.ndarray: ...

    def surface(self, tri: np.ndarray, u: np.ndarray, v: np.ndarray, p: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class Materials:
    """Reflectances: floor (image or constant), walls, roofs; glass index of refraction."""

    floor_image: TiledMap | None     # (H, W, 3) linear reflectance, read per tile
    floor_albedo: float
    facade_albedo: float
    roof_albedo: float               # < 0: read the floor image at the roof's xy
    glass_ior: float

    def floor(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(k, 3) reflectance of the floor at local points."""
        base = np.full((len(x), 3), self.floor_albedo)
        if self.floor_image is None:
            return base
        g = self.floor_image.grid
        inside = (x >= g.x0) & (x <= g.x1) & (y >= g.y0) & (y <= g.y1)
        return np.where(inside[:, None], self.floor_image.sample(x, y), base)


def fresnel_dielectric(cos_i: np.ndarray, ior: float) -> np.ndarray:
    """Unpolarised Fresnel reflectance from air onto a dielectric of index ``ior``."""
    c = np.clip(np.abs(cos_i), 0.0, 1.0)
    s2 = 1.0 - c * c
    ct = np.sqrt(np.maximum(1.0 - s2 / (ior * ior), 0.0))
    rs = (c - ior * ct) / (c + ior * ct)
    rp = (ior * c - ct) / (ior * c + ct)
    return 0.5 * (rs * rs + rp * rp)


def primary_rays(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Eye point (3,) and (H*W, 3) unit directions, row-major from the top-left pixel."""
    right, up, fwd = cam.basis()
    th = math.tan(math.radians(cam.fov_deg) / 2)
    aspect = cam.width / cam.height
    px = (2 * (np.arange(cam.width) + 0.5) / cam.width - 1) * th * aspect
    py = (1 - 2 * (np.arange(cam.height) + 0.5) / cam.height) * th
    d = fwd[None, None] + px[None, :, None] * right[None, None] + py[:, None, None] * up[None, None]
    d = d.reshape(-1, 3)
    return np.asarray(cam.position, np.float64), d / np.linalg.norm(d, axis=1, keepdims=True)


def shade(device: DeviceScene, normals: np.ndarray, material: np.ndarray, mats: Materials, light: Lighting,
          origin: np.ndarray, direction: np.ndarray, sky: float, ambient: float, depth: int = 0,
          coherent: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Luminance (k, 3) cd/m² seen along rays, and the hit distance (k,) (inf for sky); ``coherent``:
    neighbouring rays travel alike (a camera's pixels in tiles)."""
    t, prim, u, v = device.closest_hits(origin, direction, np.float32(1e7), coherent=coherent)
    t = t.astype(np.float64)
    p = origin + t[:, None] * direction
    out = np.zeros((len(t), 3))
    out[prim == PRIM_SKY] = sky
    fl = np.flatnonzero(prim == PRIM_FLOOR)
    if len(fl):
        e = light.floor(p[fl, 0], p[fl, 1]) + ambient
        out[fl] = mats.floor(p[fl, 0], p[fl, 1]) * e / math.pi
    hit = np.flatnonzero(prim >= 0)
    if len(hit):
        tri = prim[hit]
        mat = material[tri]
        diffuse = hit[mat != GLASS]
        if len(diffuse):
            td = prim[diffuse]
            e = light.surface(td, u[diffuse], v[diffuse], p[diffuse]) + ambient
            rho = np.full((len(diffuse), 3), mats.facade_albedo)
            roof = material[td] == ROOF
            if mats.roof_albedo >= 0:
                rho[roof] = mats.roof_albedo
            elif roof.any():
                rho[roof] = mats.floor(p[diffuse[roof], 0], p[diffuse[roof], 1])
            out[diffuse] = rho * e / math.pi
        glass = hit[mat == GLASS]
        if len(glass) and depth < GLASS_DEPTH:
            n = normals[prim[glass]].astype(np.float64)
            d = direction[glass]
            cos_i = np.sum(d * n, axis=1)
            refl = d - 2 * cos_i[:, None] * n
            f = fresnel_dielectric(cos_i, mats.glass_ior)
            # start just off the pane so the reflected ray does not hit it again
            o2 = p[glass] + 1e-3 * np.sign(-cos_i)[:, None] * n
            seen, _ = shade(device, normals, material, mats, light, o2, refl, sky, ambient, depth + 1)
            out[glass] = f[:, None] * seen
    return out, np.where(prim == PRIM_SKY, np.inf, t)


def tile_order(height: int, width: int, tile: int = 4) -> np.ndarray:
    """(H·W,) the row-major pixel indices in tile order: tile × tile blocks, row by row."""
    r, c = np.divmod(np.arange(height * width), width)
    key = ((r // tile) * -(-width // tile) + c // tile) * tile * tile + (r % tile) * tile + c % tile
    return np.argsort(key, kind="stable")


def draw_lamp_heads(image: np.ndarray, depth: np.ndarray, cam: Camera, lamp_pos: np.ndarray,
                    tints: np.ndarray) -> None:
    """Paint visible luminaires as small emissive discs of their colour (in place; image (H, W, 3) cd/m²;
    ``tints`` (n, 3) each lamp's colour, luminance 1)."""
    if len(lamp_pos) == 0:
        return
    right, up, fwd = cam.basis()
    rel = lamp_pos - np.asarray(cam.position)
    z = rel @ fwd
    ok = z > 0.5
    th = math.tan(math.radians(cam.fov_deg) / 2)
    sx = (rel[ok] @ right) / (z[ok] * th * cam.width / cam.height)
    sy = (rel[ok] @ up) / (z[ok] * th)
    col = (sx + 1) * 0.5 * cam.width
    row = (1 - sy) * 0.5 * cam.height
    rad = np.maximum(LAMP_HEAD_RADIUS_M / (z[ok] * th) * 0.5 * cam.height, 0.7)
    for c, r, rr, dist, tint in zip(col, row, rad, np.linalg.norm(rel[ok], axis=1), tints[ok]):
        c0, c1 = int(max(0, math.floor(c - rr))), int(min(cam.width, math.ceil(c + rr + 1)))
        r0, r1 = int(max(0, math.floor(r - rr))), int(min(cam.height, math.ceil(r + rr + 1)))
        if c0 >= c1 or r0 >= r1:
            continue
        yy, xx = np.mgrid[r0:r1, c0:c1]
        disc = ((xx + 0.5 - c) ** 2 + (yy + 0.5 - r) ** 2 <= rr * rr) & (depth[r0:r1, c0:c1] > dist - 0.5)
        image[r0:r1, c0:c1][disc] = LAMP_HEAD_CD_M2 * tint


def render(cam: Camera, device: DeviceScene, normals: np.ndarray, material: np.ndarray, mats: Materials,
           light: Lighting, lamp_pos: np.ndarray, lamp_tints: np.ndarray, sky: float, ambient: float) -> np.ndarray:
    """(H, W, 3) float32 luminance in cd/m² (linear Rec.709), row 0 at the top of the picture; ``lamp_pos``
    (n, 3) and ``lamp_tints`` (n, 3) the luminaires drawn."""
    eye, dirs = primary_rays(cam)
    order = tile_order(cam.height, cam.width)  # 4 × 4 pixel tiles: the rays of a packet travel alike
    origin = np.broadcast_to(eye, dirs.shape)
    lum, depth = np.empty((len(dirs), 3)), np.empty(len(dirs))
    lum[order], depth[order] = shade(device, normals, material, mats, light, origin, dirs[order], sky, ambient,
                                     coherent=True)
    image = lum.reshape(cam.height, cam.width, 3)
    draw_lamp_heads(image, depth.reshape(cam.height, cam.width), cam, lamp_pos, lamp_tints)
    return image.astype(np.float32)


def tone_map(luminance: np.ndarray, exposure: float) -> np.ndarray:
    """(H, W, 3) cd/m² → uint8 sRGB: display = 1 - exp(-exposure · L)."""
    v = 1.0 - np.exp(-exposure * np.maximum(luminance, 0.0))
    return np.round(linear_to_srgb(v) * 255).astype(np.uint8)
