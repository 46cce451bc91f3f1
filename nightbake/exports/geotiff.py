"""Floor maps as a Cloud-Optimized GeoTIFF (rasterio): float32 lux bands with names, the scene's CRS
and the exact texel transform, written a tile at a time. GeoTIFF rows run north to south, the floor
grid's south to north: the rows are flipped and the transform starts at the grid's north-west corner."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from nightbake.core.imageio import atomic_path
from nightbake.core.raster import Grid
from nightbake.store.tiles import Tiling
from nightbake.errors import NightbakeError, NightbakeWarning


def write_geotiff(path: Path, names: tuple[str, ...], tiling: Tiling, bands: Callable[[Grid], dict[str, np.ndarray]],
                  origin: tuple[float, float], crs: str | None, where: Path | None = None) -> Path:
    """Bands ``names`` of lux on ``tiling``'s grid (local frame; ``origin`` its world offset), computed a
    tile at a time by ``bands(tile grid)`` (name → (h, w)) and written to that window: memory holds one
    tile, whatever the city's size. The tiled GeoTIFF is then copied block by block into a COG."""
    import rasterio
    import rasterio.shutil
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
    grid = tiling.grid
    transform = Affine(grid.texel, 0.0, origin[0] + grid.x0, 0.0, -grid.texel_y, origin[1] + grid.y1)
    profile = dict(driver="GTiff", width=grid.width, height=grid.height, count=len(names), dtype="float32",
                   crs=ref, transform=transform, tiled=True, blockxsize=256, blockysize=256, BIGTIFF="IF_SAFER")
    with atomic_path(path) as tmp:
        staging = tmp.with_name(tmp.stem + "-tiles.tif")  # a partial's name: a killed run's is cleaned up
        try:
            _write_tiles(staging, profile, names, tiling, bands)
            rasterio.shutil.copy(staging, tmp, driver="COG", compress="DEFLATE", predictor=3, BLOCKSIZE=256)
        finally:
            staging.unlink(missing_ok=True)
    return path


def _write_tiles(staging: Path, profile: dict, names: tuple[str, ...], tiling: Tiling,
                 bands: Callable[[Grid], dict[str, np.ndarray]]) -> None:
    """The bands into a tiled GeoTIFF, one tile of ``tiling`` at a time."""
    import rasterio
    from rasterio.windows import Window

    grid = tiling.grid
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
        with rasterio.open(staging, "w", **profile) as dst:
            for t in tiling:
                rows, cols = tiling.window(t)
                got = bands(tiling.tile_grid(t))
                data = np.stack([np.asarray(got[n], np.float32)[::-1] for n in names])  # north row first
                dst.write(data, window=Window(cols.start, grid.height - rows.stop, cols.stop - cols.start,
                                              rows.stop - rows.start))
            for k, name in enumerate(names, 1):
                dst.set_band_description(k, name)
                dst.update_tags(k, units="lux")
