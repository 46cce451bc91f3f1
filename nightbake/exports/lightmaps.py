"""Lightmaps as engines read them: seamless (gutters dilated from inside the charts) and encoded.

An engine samples a lightmap bilinearly, so a point near a chart's edge also reads the texels just
outside it, whose centres no triangle covers. :func:`dilate` gives every such gutter texel (up to
``GUTTER`` texels out) the value of the nearest texel inside a chart; the atlases keep ``PADDING``
(core/atlas.py) texels between charts, so each chart owns its gutter and no light bleeds across.

The 8-bit encoding: ``png = 255 · sRGB(E / scale_lux)`` (sRGB's transfer curve keeps the dark
streets' precision), decoded by ``E = scale_lux · sRGB⁻¹(png / 255)`` — what an engine does when it
loads the texture as sRGB colour and multiplies by ``scale_lux``.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from nightbake.core.imageio import linear_to_srgb, srgb_to_linear

GUTTER = 2  # texels of every chart's gutter that are filled


def dilate(image: np.ndarray, inside: np.ndarray, gutter: int = GUTTER) -> np.ndarray:
    """(H, W[, C]) copy of ``image`` whose texels outside ``inside`` (H, W) bool, within ``gutter``
    texels (Chebyshev distance) of it, hold the value of their nearest inside texel."""
    if not inside.any():
        return image.copy()
    dist, (iy, ix) = ndimage.distance_transform_cdt(~inside, metric="chessboard", return_indices=True)
    out = image.copy()
    fill = ~inside & (dist <= gutter)
    out[fill] = image[iy[fill], ix[fill]]
    return out


def encode(lux: np.ndarray, scale_lux: float) -> np.ndarray:
    """(H, W, 3) linear RGB lux (or (H, W): grey) → (H, W, 3) uint8, sRGB-encoded fraction of ``scale_lux``."""
    lux = np.asarray(lux, np.float64)
    if lux.ndim == 2:
        lux = np.repeat(lux[..., None], 3, axis=-1)
    return np.rint(255.0 * linear_to_srgb(np.clip(lux / scale_lux, 0.0, 1.0))).astype(np.uint8)


def decode(png: np.ndarray, scale_lux: float) -> np.ndarray:
    """Inverse of :func:`encode`: (H, W, 3) linear RGB lux, to 8-bit precision."""
    return scale_lux * srgb_to_linear(np.asarray(png, np.float64) / 255.0)
