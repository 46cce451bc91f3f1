"""The export stage: what the baked light is, gathered for the exporters (nightbake/exports).

E_total everywhere — L of the lamps never computed, I of the computed ones, the cache's maps of the
cached ones — on every facade texel centre and on the floor grid, in linear Rec.709 RGB (each lamp
tinted by its spectrum, luminance = the photopic lux), and each lamp as a punctual light.
"""

from __future__ import annotations

import numpy as np

from nightbake.core import budget
from nightbake.core.geometry import GLASS, ROOF, WALL
from nightbake.exports.gltf import Baked


def baked(ws, light, grid) -> Baked:
    """What the glTF export reads (``ws``: the Workspace; ``light``: its ColourLighting; ``grid``: the floor
    grid): geometry, E_total per facade texel and floor texel, floor reflectance, lamps."""
    b, at, s = ws.prepared.buildings, ws.prepared.atlases, ws.scene
    # one glTF holds every facade texel at once (the stages before it hold a page at a time)
    budget.require(at.n_texels, "facade texels in one glTF", f"[photons] facade_texel_m = "
                   f"{s.photons.facade_texel_m:g}", budget.BYTES_PER_EXPORTED_TEXEL,
                   "raise [photons] facade_texel_m, or export the floor only (--format geotiff)", s.path,
                   s.line_of("photons", "facade_texel_m"))
    facade = np.zeros((at.n_texels, 3), np.float32)
    owned = np.flatnonzero(at.owner >= 0)
    if len(owned):
        tri, uv, p = at.texel_points(owned, b.triangles)
        facade[owned] = light.surface(tri, uv[:, 0], uv[:, 1], p)
    xs, ys = grid.centres()
    X, Y = (a.ravel() for a in np.meshgrid(xs, ys))
    mats = ws.materials()
    albedo = mats.floor(X, Y).reshape(*grid.shape, 3)
    roof = mats.roof_albedo if mats.roof_albedo >= 0 else mats.floor_albedo
    floor = light.floor_grid(grid).astype(np.float32)
    return Baked(b.triangles, b.normals, b.material, b.block, b.block_names, at, facade, floor, albedo, grid,
                 {WALL: mats.facade_albedo, ROOF: roof, GLASS: 0.04}, lamp_lights(ws.lamps, ws.lamp_tints()),
                 tuple(float(v) for v in s.origin), s.aerial.r_max_m, s.scene.crs, s.compose.ambient_lux)


def lamp_lights(lamps, tints: np.ndarray) -> list[dict]:
    """Each lamp as a punctual light: a spot (peak candela, cone to where it falls below 1 % of the peak)
    when it sends nothing upward, else a point of its mean intensity Φ/4π; ``tints``: (n, 3) each lamp's
    colour of luminance 1."""
    theta, phi = np.meshgrid(np.radians(np.arange(0.0, 180.1, 1.0)), np.radians(np.arange(0.0, 360.0, 5.0)))
    d = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), -np.cos(theta)], -1).reshape(-1, 3)
    nadir = theta.ravel()  # angle from straight down
    out = []
    for i, lamp_id in enumerate(lamps.ids):
        cd = lamps.intensity(i, d)
        peak = float(cd.max())
        lit = cd >= 0.01 * peak
        up = lit & (nadir > np.radians(92.0))
        prof = lamps.profiles[lamps.profile_index[i]]
        path = prof.meta.get("path", "")
        ies = path if str(path).lower().endswith(".ies") else None
        out.append(dict(id=lamp_id, position=lamps.position[i], peak_cd=peak, mean_cd=float(lamps.flux[i] / (4 * np.pi)),
                        tint=np.asarray(tints[i], np.float64),
                        cutoff_rad=None if up.any() or peak <= 0 else float(min(nadir[lit].max(), np.pi / 2)),
                        ies=ies, multiplier=float(lamps.flux[i] / prof.meta["integrated_lm"]) if ies else 1.0))
    return out
