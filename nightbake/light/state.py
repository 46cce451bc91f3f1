"""The light state: who holds each lamp's light, kept consistent in one place (the push-pull).

A lamp is *computed* when a share of I exists under its present photon-map key
(:func:`nightbake.store.keys.lamp_keys`): then its light comes from I, or from the
photon cache C when C holds its maps; otherwise it comes from L of the remaining
lamps. :meth:`LightState.update` derives everything from the keys — which shares
still hold, I, L_remaining and its facade twin, the per-lamp states — so a lamp
moved, a profile replaced, a building removed or a photon setting changed can
never leave old light behind. Flux is not part of a key: maps are linear in flux,
so a lamp whose flux (or dimming) changed is rescaled, not traced again.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import cached_property

import numpy as np

from nightbake.core.atlas import AtlasMaps, atlas_sums
from nightbake.core.raster import Grid
from nightbake.core.recent import Recent
from nightbake.light.cache import PhotonCache
from nightbake.stages.improve import FACADE_LEVEL, ImprovedMaps, Share, coarse_shape
from nightbake.stages.trace import PhotonTracer, TraceSettings
from nightbake.store import keys as K
from nightbake.store.manifest import ImprovedEntry, LampStates
from nightbake.store.pages import page_key
from nightbake.store.tiles import TiledMap, TileId, Tiling

SHARES_KEPT = 4096  # computed lamps' shares kept in memory (each some tens of KB)


class LightState:
    """The photon cache, the computed lamps' shares and I, L of the remaining lamps, and lamp states."""

    def __init__(self, ws):
        self.ws = ws
        s = ws.scene
        self.settings = TraceSettings.from_tables(s.photons, s.aerial.r_max_m, s.improve.texel_m)
        self.cache = PhotonCache(ws.out, ws.manifest.cache, self.settings.slot_side, self.settings.floor_texel_m,
                                 s.cache.capacity_lamps, ws.prepared.atlases)
        ws.manifest.cache = self.cache.record
        self.record = ws.manifest.improved
        for key in [k for k, e in self.record.entries.items() if not (ws.out / e.file).is_file()]:
            del self.record.entries[key]  # a share deleted by hand: its lamp is traced again (or kept from C)
        self.dir = ws.out / "improved" / "lamps"
        self._shares = Recent(lambda k: Share.load(self.ws.out / self.record.entries[k].file), SHARES_KEPT)

    # ------------------------------------------------------------------ keys
    @cached_property
    def keys(self) -> K.LampDigests:
        """Each lamp's photon-map key (made as asked for)."""
        ws, st = self.ws, self.settings
        m = ws.materials()
        floor = ws.albedo_key if m.floor_image is not None else m.floor_albedo
        mats = st.materials_read(ws.has_glass, floor, m.facade_albedo, m.roof_albedo, m.glass_ior)
        return K.lamp_keys(ws.lamps, K.trace_context(st.relevant(ws.has_glass), ws.geometry_key, mats,
                                                        ws.kernel_device))

    def scale(self, lamp_id: str, computed_with: float) -> float:
        """Present flux over the flux a lamp's maps were computed with."""
        now = float(self.ws.lamps.flux[self.ws.lamps.index_of(lamp_id)])
        return now / computed_with if computed_with > 0 else 0.0

    def computed(self) -> dict[str, str]:
        """Lamp id → key of the lamps whose share holds, in lamp order."""
        lamps, keys, entries = self.ws.lamps, self.keys, self.record.entries
        rows = lamps.ids.rows_of([e.lamp for e in entries.values()])
        keys.make(rows[rows >= 0])  # at once: a city's record may hold every lamp
        held = [(r, e.lamp, k) for r, (k, e) in zip(rows.tolist(), entries.items()) if r >= 0 and keys.at(r) == k]
        return {i: k for _, i, k in sorted(held)}

    def cached_lamps(self) -> list[str]:
        """The computed lamps whose maps the cache holds, least recently used first."""
        current = {k: i for i, k in self.computed().items()}
        return [current[k] for k in self.cache.keys if k in current]

    # ------------------------------------------------------------------ tracing
    @cached_property
    def tracer(self) -> PhotonTracer:
        ws = self.ws
        m = ws.materials()
        return PhotonTracer(ws.prepared, self.settings, m.floor_image, m.floor_albedo, m.facade_albedo,
                            m.roof_albedo, m.glass_ior, ws.floor_masks)

    def ensure_traced(self, lamp_ids: list[str]) -> dict:
        """Make sure the lamps are computed and in the cache: trace the misses (each keeps its share of I,
        so eviction loses nothing), then bring I, L_remaining and the lamp states up to date."""
        ws, lamps = self.ws, self.ws.lamps
        ids = list(dict.fromkeys(lamp_ids))
        self.keys.make(lamps.rows_of(ids))  # at once, not one lamp at a time
        hits, misses = [], []
        for i in ids:
            e = self.cache.record.entries.get(self.keys[i])
            usable = e is not None and (e.flux_lm > 0 or lamps.flux[lamps.index_of(i)] == 0)
            (hits if usable else misses).append(i)
        cap = ws.scene.cache.capacity_lamps
        # a lamp whose share holds and that the cache would not keep anyway (not among the last `cap` to
        # trace) needs no tracing: what an interrupted run completed stays done
        computed, last = self.computed(), set(misses[-cap:])
        resumed = {i for i in misses
                   if i not in last and i in computed and self.record.entries[computed[i]].flux_lm > 0}
        misses = [i for i in misses if i not in resumed]
        self.cache.touch([self.keys[i] for i in hits], len(misses))
        if len(misses) > cap:
            ws.report.warn(f"{len(misses)} lamps to trace but the cache holds {cap}: the least recently used "
                           "leave it (for I) as they are traced")
        # before tracing: the misses may push hits out of a small cache
        rescaled = sum(1 for i in hits if self.cache.entry(self.keys[i]).flux_lm != lamps.flux[lamps.index_of(i)])
        if misses:
            self._trace(misses)
        wrote = self.update()
        return {"requested": len(ids), "hits": len(hits), "traced": len(misses), "rescaled": rescaled,
                "improved": wrote, "traced_lamps": misses, "kept_from_before": len(resumed)}

    def _trace(self, misses: list[str]) -> None:
        """Trace ``misses`` in-process or on the workspace's cluster. Each lamp's share is kept as it
        completes (an interrupted run resumes from them); the cache takes the lamps in their order, so
        which it holds does not depend on the order they completed."""
        ws, lamps = self.ws, self.ws.lamps
        sub = lamps.select(misses)
        st, glass, cluster = self.settings, ws.has_glass, ws.cluster  # (a cluster's client builds no tracer)
        n_ph = st.photons if st.traces_photons(glass) else 0
        where = f" on {cluster.describe()}" if cluster is not None else ""
        results = (cluster.trace(ws, misses, st.lamps_per_group(glass)) if cluster is not None else
                   ((k, r, None) for k, r in enumerate(self.tracer.trace(sub))))
        waiting: dict[int, object] = {}  # completed, not yet in the cache
        in_cache = 0
        with ws.report.bar(f"tracing {len(misses)} lamps{where}", len(misses)) as up:
            t0 = time.perf_counter()
            for done, (k, result, share) in enumerate(results, 1):
                key, flux = self.keys[result.lamp_id], float(sub.flux[k])
                if key not in self.record.entries or self.record.entries[key].flux_lm == 0:
                    self._keep_share(key, result.lamp_id, share or self.share_of(result), flux, result.stats,
                                     written=share is not None)
                waiting[k] = result
                while in_cache in waiting:
                    self._insert(waiting.pop(in_cache), float(sub.flux[in_cache]))
                    in_cache += 1
                up(done)
            seconds = time.perf_counter() - t0
        rate = f", {len(misses) * n_ph / max(seconds, 1e-9) / 1e6:.2f} M photons/s" if n_ph else ""
        ws.report.info(f"  {len(misses)} lamps computed in {seconds:.2f} s ({st.describe(glass)}{where}{rate})")
        self.cache.flush()
        ws.manifest.save()

    def share_of(self, result) -> Share:
        """A traced lamp's share of I (a worker computes it beside the lamp's maps)."""
        return Share.of(result.floor, result.floor_grid, self.settings.improve_texel_m, result.facade_index,
                        result.facade_value, self.ws.prepared.atlases)

    def write_traced(self, key: str, result) -> Share:
        """On a cluster's worker: a traced lamp's share and its sparse facade map written into the shared
        folder (the files the client would write, byte for byte), so the client only records them."""
        share = self.share_of(result)
        self._save_share(key, share)
        self.cache.dir.mkdir(parents=True, exist_ok=True)
        self.cache.write_facade(key, result)
        return share

    def _insert(self, result, flux: float) -> None:
        key = self.keys[result.lamp_id]
        if key in self.cache:  # computed with no flux: its maps cannot be rescaled
            self.cache.evict(key)
        self.cache.insert(key, result, flux)

    def evict(self, lamp_ids: list[str]) -> None:
        """Take lamps' maps out of the cache (their light stays in I)."""
        for i in lamp_ids:
            if self.keys[i] in self.cache:
                self.cache.evict(self.keys[i])

    def forget(self, lamp_ids: list[str]) -> None:
        """Drop lamps' maps and shares: they are aerial again until traced (studies start from nothing)."""
        self.evict(lamp_ids)
        for i in lamp_ids:
            entry = self.record.entries.pop(self.keys[i], None)
            if entry is not None:
                (self.ws.out / entry.file).unlink(missing_ok=True)
                self._shares.pop(self.keys[i])

    def _keep_share(self, key: str, lamp_id: str, share: Share, flux: float, stats: dict,
                    written: bool = False) -> None:
        """Record a lamp's share of I (and write its file, unless a cluster's worker ``written`` it)."""
        if not written:
            self._save_share(key, share)
        self._shares.put(key, share)
        self.record.entries[key] = ImprovedEntry(lamp_id, f"improved/lamps/{key}.npz", flux, stats, share.window,
                                                 share.atlases(self.ws.prepared.atlases))

    def _save_share(self, key: str, share: Share) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        share.save(self.dir / f"{key}.npz")

    def share(self, key: str) -> Share:
        return self._shares(key)

    # ------------------------------------------------------------------ the maps
    def floor_map(self, lamp_id: str) -> tuple[np.ndarray, Grid]:
        """A cached lamp's floor photon map at its present flux, and its grid."""
        key = self.keys[lamp_id]
        image, grid = self.cache.floor(key)
        return image * np.float32(self.scale(lamp_id, self.cache.entry(key).flux_lm)), grid

    def cached_scales(self, cached: list[str]) -> list[tuple[str, float]]:
        """(key, present flux over computed flux) of cached lamps, in the order of their ids."""
        return [(self.keys[i], self.scale(i, self.cache.entry(self.keys[i]).flux_lm)) for i in sorted(cached)]

    def facade_flat(self, cached: list[str]) -> np.ndarray:
        """(T,) float32 facade lux of cached lamps at their present flux (summed in lamp order)."""
        return self.cache.facade_sum(self.cached_scales(cached))

    def facade_atlases(self, cached: list[str]) -> AtlasMaps:
        """The same, atlas by atlas: only the atlases the cached lamps light are held."""
        atlases = self.ws.prepared.atlases
        sums = {a: flat.astype(np.float32) for a, flat in
                atlas_sums(atlases.offset, self.cache.facade_parts(self.cached_scales(cached)))}
        return AtlasMaps(atlases, sums.get, keep=len(sums) + 1)

    def improved_maps(self, lamp_ids: list[str]) -> ImprovedMaps:
        """The sum of the computed lamps' shares at their present flux, in the order of their ids: the
        stored I when they are all the computed lamps, else summed per tile and atlas as it is read."""
        ws = self.ws
        atlases = ws.prepared.atlases
        ids, computed = sorted(lamp_ids), self.computed()
        stored = bool(ids) and set(ids) == set(computed) and self.record.key == self.improved_key(computed)
        lighting = self.atlas_shares(ids)
        pages = ws.facades("I_facade") if stored and atlases.n_atlases else None

        def facade(a: int) -> np.ndarray:
            if pages is not None:
                img = pages.atlas(a)
                return np.zeros(coarse_shape(atlases, a), np.float32) if img is None else img
            return self.facade_sums(lighting(a, a + 1), a, a + 1)[a]
        if not ids:
            return ImprovedMaps(atlases, TiledMap(self.tiling, lambda t: None), facade, None)
        if stored:
            floor = ws.tiled("I_floor")
        else:
            per_tile = self.tile_shares(ids)
            floor = TiledMap(self.tiling, lambda t: self.floor_tile(per_tile, t) if t in per_tile else None)
        return ImprovedMaps(atlases, floor, facade, ws.tiled("I_coverage"))

    def atlas_shares(self, lamp_ids: list[str]) -> Callable[[int, int], list[tuple[str, float]]]:
        """For the given computed lamps, a function of an atlas range ``a0, a1`` that gives the (share key,
        flux scale) of those whose share lights one of its facade atlases, in the order of their ids."""
        rows, spans = [], []
        for i in sorted(lamp_ids):
            k = self.keys[i]
            e = self.record.entries[k]
            if e.atlases is None:  # kept by an earlier version: read it from the share
                e.atlases = self.share(k).atlases(self.ws.prepared.atlases)
            rows.append((k, self.scale(i, e.flux_lm)))
            spans.append(e.atlases)
        spans = np.array(spans, np.int64).reshape(-1, 2)

        def lighting(a0: int, a1: int) -> list[tuple[str, float]]:
            return [rows[j] for j in np.flatnonzero((spans[:, 0] < a1) & (spans[:, 1] > a0))]
        return lighting

    def facade_sums(self, shares: list[tuple[str, float]], a0: int, a1: int) -> dict[int, np.ndarray]:
        """I's facade atlases ``a0:a1`` summed from the (share key, flux scale) given (:meth:`atlas_shares`)."""
        return ImprovedMaps.facade_sums(self.ws.prepared.atlases, [(self.share(k), sc) for k, sc in shares], a0, a1)

    def floor_tile(self, per_tile: dict, t: TileId) -> np.ndarray:
        """Tile ``t`` of I's floor summed from the shares :meth:`tile_shares` gives it."""
        shares = [(self.share(k), s) for _, k, s in per_tile.get(t, [])]
        return ImprovedMaps.floor_tile(self.tiling.tile_grid(t), shares)

    @property
    def grid(self) -> Grid:
        return self.ws.floor_grid(self.settings.improve_texel_m)

    @property
    def tiling(self) -> Tiling:
        return self.ws.tiling(self.grid)

    def tile_shares(self, lamp_ids: list[str]) -> dict[TileId, list[tuple[str, str, float]]]:
        """Each tile of I's grid → the (lamp id, key, flux scale) of the given computed lamps whose share
        overlaps it, in the order of their ids."""
        grid, out = self.grid, {}
        c0, r0 = round(grid.x0 / grid.texel), round(grid.y0 / grid.texel)
        for i in sorted(lamp_ids):
            k = self.keys[i]
            e = self.record.entries[k]
            if e.window is None:  # kept by an earlier version: read it from the share
                e.window = self.share(k).window
            col, row, w, h = e.window
            for t in self.tiling.overlapping(col - c0, row - r0, w, h):
                out.setdefault(t, []).append((i, k, self.scale(i, e.flux_lm)))
        return out

    def improved_key(self, computed: dict[str, str]) -> str:
        shares = [(i, k, self.scale(i, self.record.entries[k].flux_lm)) for i, k in computed.items()]
        return K.improved_key(shares, self.grid.transform(), self.ws.geometry_key, FACADE_LEVEL, self.tiling.side)

    # ------------------------------------------------------------------ keeping it consistent
    def update(self) -> bool:
        """Derive I, L_remaining (and its facade twin), the cache's facade pages and the lamp states from
        the present keys; write what changed. Returns whether anything was written."""
        ws, m = self.ws, self.ws.manifest

        def current(key: str, lamp_id: str) -> bool:  # the lamp's present key: asked of one lamp, not made for all
            return self.keys.get(lamp_id) == key
        for key in self.cache.keys:  # a cached lamp whose share a killed run did not keep
            if current(key, self.cache.entry(key).lamp) and key not in self.record.entries:
                e = self.cache.entry(key)
                image, g = self.cache.floor(key)
                self._keep_share(key, e.lamp, Share.of(image, g, self.settings.improve_texel_m, *self.cache.facade(key),
                                                       ws.prepared.atlases), e.flux_lm, {})
        for key in [k for k, e in self.record.entries.items() if not current(k, e.lamp) and k not in self.cache]:
            (ws.out / self.record.entries.pop(key).file).unlink(missing_ok=True)
            self._shares.pop(key)
        computed = self.computed()
        wrote = self._save_improved(computed)
        lamps = ws.lamps
        aerial = lamps.subset(np.setdiff1d(np.arange(len(lamps)), lamps.rows_of(computed)))
        wrote |= ws.update_aerial("L_remaining", aerial)
        wrote |= ws.update_aerial("L_facade_remaining", aerial, facade=True)
        cached = self.cached_lamps()
        scales = self.cached_scales(cached)
        pages = K.digest([[k, s] for k, s in scales])
        self.cache.flush(self.cache.facade_parts(scales) if self.cache.record.facade_key != pages else None)
        self.cache.record.facade_key = pages
        m.lamps = LampStates.of(len(lamps), ws.files.sha256(ws.scene.lamps.file, "lamps"), computed, set(cached))
        m.photons = {i: {**self.record.entries[k].stats, "flux_lm": float(lamps.flux[lamps.index_of(i)]),
                         "computed_with_lm": self.record.entries[k].flux_lm} for i, k in computed.items()}
        m.save()
        return wrote

    def _save_improved(self, computed: dict[str, str]) -> bool:
        """Write I: its floor tiles whose shares changed, the free-floor coverage of the tiles a share
        reaches, and the facade atlases."""
        ws, tiling = self.ws, self.tiling
        key = self.improved_key(computed)
        facades = ws.prepared.atlases.n_atlases > 0
        names = ["I_floor", "I_coverage"] + ["I_facade"] * facades
        if self.record.key == key and ws.manifest.outputs_intact(names):
            return False
        per_tile = self.tile_shares(list(computed))
        ws.save_tiles("I_floor", "improved_floor", tiling,
                      {t: K.digest([[k, s] for _, k, s in per_tile.get(t, [])]) for t in tiling},
                      lambda t: self.floor_tile(per_tile, t), "lux", lamps=len(computed))
        masks = K.digest({"geometry": ws.geometry_key, "floor_texel_m": self.settings.floor_texel_m})
        ws.save_tiles("I_coverage", "improved_coverage", tiling,
                      {t: K.digest([masks, tiling.tile_grid(t).transform()]) if t in per_tile else "unused"
                       for t in tiling},
                      lambda t: ws.floor_masks.coverage(tiling.tile_grid(t)) if t in per_tile
                      else np.zeros(tiling.tile_grid(t).shape, np.float32), "free share of the texel")
        if not facades:
            ws.delete_output("I_facade")
        else:
            starts, lighting = ws.facade_pages(), self.atlas_shares(list(computed))
            base = K.digest({"geometry": ws.geometry_key, "facade_level": FACADE_LEVEL})
            ws.save_pages("I_facade", "improved_facades",  # page by page: a city's do not fit
                          {page_key(a0, a1): K.digest([base, a0, a1, lighting(a0, a1)])
                           for a0, a1 in zip(starts[:-1].tolist(), starts[1:].tolist())},
                          lambda a0, a1: list(self.facade_sums(lighting(a0, a1), a0, a1).values()), "lux")
        self.record.key = key
        ws.manifest.save()
        return True
