"""Floor illuminance over any window, from any source: how users (and tests) read results.

``aerial``: the exact unoccluded direct illuminance (the closed form L is made
of), evaluated at the window's texel centres. ``photons``: the lamps' floor
photon maps (traced on demand). ``total``: E_total, exactly what compose uses
on the floor. Texels whose centre lies inside a building are NaN. Rows run
from ymin (row 0) to ymax, columns from xmin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nightbake.core import budget
from nightbake.errors import NightbakeError
from nightbake.core.raster import Grid
from nightbake.tolerances import SNAP_EPS

SOURCES = ("aerial", "photons", "total")


@dataclass(frozen=True)
class Measurement:
    grid: Grid                 # local frame
    lux: np.ndarray            # (H, W) float32, NaN inside buildings
    source: str
    lamps: tuple[str, ...]

    def summary(self) -> dict:
        """Street metrics over the non-NaN texels: average, minimum, maximum, U0 and flux."""
        ok = np.isfinite(self.lux)
        v = self.lux[ok].astype(np.float64)
        if not len(v):
            return {"source": self.source, "texels": 0, "e_avg": None, "e_min": None, "e_max": None, "u0": None,
                    "flux_lm": 0.0}
        avg = float(v.mean())
        return {"source": self.source, "texels": int(ok.sum()), "texel_m": self.grid.texel,
                "e_avg": avg, "e_min": float(v.min()), "e_max": float(v.max()),
                "u0": float(v.min() / avg) if avg > 0 else None,
                "flux_lm": float(v.sum() * self.grid.texel_area), "lamps": len(self.lamps)}


def window_grid(window: tuple[float, float, float, float], texel: float, origin: np.ndarray) -> Grid:
    """The texels of a world window [xmin, ymin, xmax, ymax] at ``texel`` metres (local frame)."""
    xmin, ymin, xmax, ymax = window
    if not all(abs(v) <= budget.MAX_COORD_M for v in window) or not (xmax > xmin and ymax > ymin):
        raise NightbakeError(f"--window {window}: need xmin < xmax and ymin < ymax, within ±{budget.MAX_COORD_M:g} m")
    if not (math.isfinite(texel) and texel > 0):
        raise NightbakeError(f"--texel {texel}: must be a positive number of metres")
    w, h = (xmax - xmin) / texel, (ymax - ymin) / texel  # floats: the check comes before any integer
    budget.require(w * h, "texels", f"--window {' '.join(f'{v:g}' for v in window)} at --texel {texel:g}",
                   budget.BYTES_PER_WINDOW_TEXEL, "choose a coarser --texel or a smaller --window")
    return Grid(xmin - origin[0], ymin - origin[1], texel, math.ceil(w - SNAP_EPS), math.ceil(h - SNAP_EPS))


def sample_floor_map(image: np.ndarray, map_grid: Grid, grid: Grid) -> np.ndarray:
    """A floor photon map read at a window's texel centres: texel copies where the grids coincide,
    bilinear elsewhere, 0 outside the map."""
    off = grid.lattice_offset(map_grid)
    if off is not None:
        out = np.zeros(grid.shape, np.float64)
        c0, r0 = off
        rs = slice(max(r0, 0), min(r0 + grid.height, map_grid.height))
        cs = slice(max(c0, 0), min(c0 + grid.width, map_grid.width))
        if rs.stop > rs.start and cs.stop > cs.start:
            out[rs.start - r0:rs.stop - r0, cs.start - c0:cs.stop - c0] = image[rs, cs]
        return out
    xs, ys = grid.centres()
    return map_grid.sample(image, xs[None, :], ys[:, None]).astype(np.float64)


def save(path: Path, m: Measurement, origin: np.ndarray) -> None:
    """Write the grid as .npy (float32), .exr (one channel, row 0 at ymin) or .csv (x, y, lux)."""
    from nightbake.core.imageio import atomic_path, write_exr

    suffix = path.suffix.lower()
    if suffix == ".npy":
        with atomic_path(path) as tmp:
            np.save(tmp, m.lux.astype(np.float32))
    elif suffix == ".exr":
        write_exr(path, m.lux, attributes={"units": "lux", **m.grid.exr_attributes(origin)}, allow_nan=True)
    elif suffix == ".csv":
        xs, ys = m.grid.centres()
        x, y = np.meshgrid(xs + origin[0], ys + origin[1])
        rows = np.stack([x.ravel(), y.ravel(), m.lux.ravel()], 1)
        with atomic_path(path) as tmp:
            np.savetxt(tmp, rows, delimiter=",", header="x,y,lux", comments="", fmt=["%.3f", "%.3f", "%.6g"])
    else:
        raise NightbakeError(f"--save {path}: use a .npy, .exr or .csv file")
