"""Floor maps as a Cloud-Optimized GeoTIFF (rasterio): float32 lux bands with names, the scene's CRS
and the exact texel transform. GeoTIFF rows run north to south, the floor grid's south to north: the
rows are flipped and the transform starts at the grid's north-west corner."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from nightbake.core.imageio import atomic_path
from nightbake.core.raster import Grid
from nightbake.errors import NightbakeError, NightbakeWarning


def write_geotiff(path: Path, bands: dict[str, np.ndarray], grid: Grid, origin: tuple[float, float],
                  crs: str | None, where: Path | None = None) -> Path:
    """``bands``: name → (H, W) lux on ``grid`` (local frame; ``origin`` its world offset)."""
    import rasterio
    from rasterio.crs import CRS
    from rasterio.errors import CRSError
    from rasterio.transform import Affine

    try:
        ref = CRS.from_user_input(crs) if crs else None
    except CRSError as e:
        raise NightbakeError(f"[scene] crs = {crs!r} is not a coordinate reference system ({e})", where) from None
    if ref is None:
        warnings.warn(f"{path.name}: the scene declares no [scene] crs; the GeoTIFF has none (a GIS will not "
                      "place it)", NightbakeWarning, stacklevel=2)
    transform = Affine(grid.texel, 0.0, origin[0] + grid.x0, 0.0, -grid.texel_y, origin[1] + grid.y1)
    data = np.stack([np.asarray(b, np.float32)[::-1] for b in bands.values()])
    profile = dict(driver="COG", width=grid.width, height=grid.height, count=len(bands), dtype="float32",
                   crs=ref, transform=transform, compress="DEFLATE", predictor=3, BLOCKSIZE=256)
    with atomic_path(path) as tmp:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
            with rasterio.open(tmp, "w", **profile) as dst:
                dst.write(data)
                for k, name in enumerate(bands, 1):
                    dst.set_band_description(k, name)
                    dst.update_tags(k, units="lux")
    return path
