"""Reference bakes in numpy, lamp by lamp: the oracles the OpenCL bakes are tested against."""

from __future__ import annotations

import numpy as np

from nightbake.core.lamps import Lamps
from nightbake.core.raster import Grid
from nightbake.stages.bake import lamp_illuminance


def aerial_reference(lamps: Lamps, grid: Grid, r_max: float, octahedral: int = 0) -> np.ndarray:
    """(H, W) float64 L by numpy, lamp by lamp over the texels each one reaches (``octahedral``: as
    :func:`~nightbake.stages.bake.aerial_map`'s)."""
    out = np.zeros(grid.shape)
    xs, ys = grid.centres()
    for i in range(len(lamps)):
        q = lamps.position[i]
        rows, cols = grid.window(q[0] - r_max, q[1] - r_max, q[0] + r_max + grid.texel, q[1] + r_max + grid.texel)
        if rows.stop <= rows.start or cols.stop <= cols.start:
            continue
        out[rows, cols] += lamp_illuminance(lamps, i, xs[cols][None, :], ys[rows][:, None], r_max,
                                                    octahedral)
    return out
