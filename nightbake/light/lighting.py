"""Where illuminance comes from when a view or a measurement asks for it.

:class:`AerialLighting` answers from the aerial light map L (floor) and its
facade twin (or the paper's facade approximation: L below the point, dimmed
with height); :class:`TotalLighting` adds the improved maps I and the cache,
and :func:`view_lighting` puts them together for a view. All of them answer
photopic illuminance Y; :class:`ColourLighting` tints each spectrum's share.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nightbake.core.atlas import AtlasMaps
from nightbake.core.raster import Grid
from nightbake.stages.bake import facade_factor
from nightbake.store.tiles import TiledMap


@dataclass(frozen=True)
class AerialLighting:
    """The light of the lamps never computed: L on the floor; on facades its twin (the lamps'
    unoccluded illuminance per facade texel, ``facades``) or, without it, the paper's approximation."""

    L: TiledMap            # (H, W) float32 lux, read per tile
    lamp_height: float     # typical mounting height, m (facade dimming)
    triangles: np.ndarray  # (n, 3, 3) building triangles
    normals: np.ndarray    # (n, 3)
    facades: AtlasMaps | None = None  # the twin, read atlas by atlas

    @property
    def grid(self) -> Grid:
        return self.L.grid

    def floor(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self.L.sample(x, y).astype(np.float64)

    def surface(self, tri: np.ndarray, u: np.ndarray, v: np.ndarray, p: np.ndarray) -> np.ndarray:
        if self.facades is not None:
            return self.facades.lookup(tri, u, v)
        # the paper: L read a step in front of the wall, on the lit side, dimmed with height
        q = p[:, :2] + 0.1 * self.normals[tri, :2]
        return self.floor(q[:, 0], q[:, 1]) * facade_factor(p[:, 2], self.lamp_height)


@dataclass(frozen=True)
class TotalLighting:
    """E_total = Σ lamps only in L (aerial) + Σ lamps in I but not in C (improved) + Σ lamps in C (cached).

    ``aerial`` holds L of the lamps never computed; ``improved`` the sum of the shares of the
    computed lamps that are not among ``cached_floor`` (all computed lamps for a far view, whose
    ``cached_floor`` is empty); ``cached_floor`` and ``C_facade`` the full-resolution maps of the
    cached ones. Each lamp is in exactly one of the three.
    """

    aerial: AerialLighting
    improved: object               # ImprovedMaps: the computed lamps not in the cache
    cached_floor: list             # [(image (n, n) lux, Grid)] of the cached lamps, at their present flux
    C_facade: AtlasMaps            # lux of the cached lamps, atlas by atlas

    def floor(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        e = self.aerial.floor(x, y) + self.improved.floor_lux(x, y)
        for image, g in self.cached_floor:
            near = (x >= g.x0) & (x <= g.x1) & (y >= g.y0) & (y <= g.y1)
            if near.any():
                e[near] += g.sample(image, x[near], y[near])
        return e

    def floor_grid(self, grid: Grid) -> np.ndarray:
        """E_total at a grid's texel centres (what measure --source total reads)."""
        xs, ys = grid.centres()
        X, Y = np.meshgrid(xs, ys)
        return self.floor(X.ravel(), Y.ravel()).reshape(grid.shape)

    def surface(self, tri: np.ndarray, u: np.ndarray, v: np.ndarray, p: np.ndarray) -> np.ndarray:
        return (self.aerial.surface(tri, u, v, p) + self.C_facade.lookup(tri, u, v)
                + self.improved.facade_lux(tri, u, v))


@dataclass(frozen=True)
class ColourLighting:
    """Illuminance in linear Rec.709 RGB (k, 3) lux, whose luminance is E_total: Σ over the spectra of the
    lamps of tint × the (Y) lighting of that spectrum's lamps (``parts``: (tint (3,), lighting))."""

    parts: tuple

    def floor(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return sum(t * light.floor(x, y)[:, None] for t, light in self.parts)

    def surface(self, tri: np.ndarray, u: np.ndarray, v: np.ndarray, p: np.ndarray) -> np.ndarray:
        return sum(t * light.surface(tri, u, v, p)[:, None] for t, light in self.parts)

    def floor_grid(self, grid: Grid) -> np.ndarray:
        """(H, W, 3) at a grid's texel centres."""
        xs, ys = grid.centres()
        X, Y = np.meshgrid(xs, ys)
        return self.floor(X.ravel(), Y.ravel()).reshape(*grid.shape, 3)


def tinted(tints: dict[str, np.ndarray], lighting) -> ColourLighting:
    """Colour from ``lighting(spectrum)``, the Y lighting of one spectrum's lamps (None: of every lamp,
    asked for when all lamps share one spectrum); ``tints``: spectrum → (3,) tint."""
    if len(tints) <= 1:
        return ColourLighting(((next(iter(tints.values()), np.ones(3)), lighting(None)),))
    return ColourLighting(tuple((t, lighting(sp)) for sp, t in tints.items()))


def view_lighting(state, close: bool, spectrum: str | None = None) -> TotalLighting:
    """The lighting a view or a measurement uses (``state``: the :class:`LightState`): L of the lamps never
    computed, I of the computed ones and — for a close view — the cache's maps of those it holds; of
    the lamps of one ``spectrum`` (None: every lamp)."""
    ws = state.ws
    mine = ws.lamps.ids if spectrum is None else {i for i, sp in zip(ws.lamps.ids, ws.lamps.spectra)
                                                   if sp == spectrum}
    cached = [i for i in (state.cached_lamps() if close else []) if i in mine]
    computed = [i for i in state.computed() if i in mine]
    cached_set = set(cached)
    improved = state.improved_maps([i for i in computed if i not in cached_set])
    floors = [state.floor_map(i) for i in cached]
    return TotalLighting(ws.aerial_lighting(remaining=True, spectrum=spectrum), improved, floors,
                         state.facade_atlases(cached))


def view_colour(state, close: bool) -> ColourLighting:
    """:func:`view_lighting` in colour: each spectrum's lamps tinted."""
    return tinted(state.ws.tints, lambda sp: view_lighting(state, close, sp))
