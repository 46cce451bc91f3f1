"""The photon-map cache C (paper §3.3): atlas pages with a least-recently-used policy.

- Floor: fixed-size slots (one lamp each) in square atlas pages of PAGE_SLOTS²
  slots, ``cache/floor_page_P.exr``.
- Facades: one page per facade atlas, ``cache/facade_A.exr``, holding the sum of
  the cached lamps' facade photon maps; each lamp's own (sparse) map is kept in
  ``cache/facade_lamp_K.npz`` so that evicting it is exact.
- State (lamp → page and rectangle, LRU order, hits, misses, evictions) lives in
  the manifest under ``cache``.

Capacity is ``capacity_lamps``: inserting into a full cache evicts the least
recently used lamp (the pipeline folds every lamp into the improved maps I as it
is traced, so eviction loses nothing). Memory is bounded by the capacity, not by
the city.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict
from pathlib import Path

import numpy as np

from nightbake.core.atlas import AtlasSet
from nightbake.core.imageio import atomic_path, read_exr, write_exr, write_npz
from nightbake.store.manifest import sha256_json
from nightbake.core.raster import Grid
from nightbake.stages.trace import LampPhotons, TraceSettings

PAGE_SLOTS = 8  # floor pages hold 8 × 8 lamps


def lamp_file_key(lamp_id: str) -> str:
    """A file-name-safe key for a lamp id."""
    return hashlib.sha256(lamp_id.encode()).hexdigest()[:16]


class PhotonCache:
    """Read-write view of ``DIR/cache`` and its manifest record."""

    def __init__(self, out: Path, manifest: dict, settings: TraceSettings, capacity: int, atlases: AtlasSet):
        self.dir = out / "cache"
        self.settings, self.capacity, self.atlases = settings, capacity, atlases
        self.side = settings.slot_side
        key = sha256_json(asdict(settings))[:16]
        state = manifest.get("cache")
        if not state or state.get("settings_key") != key:
            # other photon settings: the cached maps are not these maps; start empty
            self._remove_files()
            state = {"settings_key": key, "settings": asdict(settings), "slot_side": self.side,
                     "page_slots": PAGE_SLOTS, "lamps": {}, "lru": [], "hits": 0, "misses": 0, "evictions": 0}
        state["capacity"] = capacity
        manifest["cache"] = state
        self.state = state
        self._pages: dict[int, np.ndarray] = {}
        self._facade_pages: dict[int, np.ndarray] = {}
        self._facade_lamps: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._dirty_pages: set[int] = set()
        self._dirty_facades: set[int] = set()
        self._touched: list[np.ndarray] = []  # facade texels to recompute at the next flush

    # ------------------------------------------------------------------ queries
    def __contains__(self, lamp_id: str) -> bool:
        return lamp_id in self.state["lamps"]

    @property
    def cached(self) -> list[str]:
        """Cached lamp ids, least recently used first."""
        return list(self.state["lru"])

    def touch(self, lamp_ids: list[str]) -> tuple[list[str], list[str]]:
        """Count hits and misses for a request and mark the hits as recently used."""
        hits = [i for i in lamp_ids if i in self]
        misses = [i for i in lamp_ids if i not in self]
        self.state["hits"] += len(hits)
        self.state["misses"] += len(misses)
        lru = self.state["lru"]
        for i in hits:
            lru.remove(i)
            lru.append(i)
        return hits, misses

    def floor(self, lamp_id: str) -> tuple[np.ndarray, Grid]:
        """A cached lamp's floor photon map (side, side) lux and its grid."""
        rec = self.state["lamps"][lamp_id]
        x, y, w, h = rec["rect"]
        page = self._page(rec["page"])
        g = Grid(rec["floor_min_local"][0], rec["floor_min_local"][1], self.settings.floor_texel_m, w, h)
        return page[y:y + h, x:x + w], g

    def facade(self, lamp_id: str) -> tuple[np.ndarray, np.ndarray]:
        """A cached lamp's facade photon map: flat atlas texel indices and lux."""
        if lamp_id not in self._facade_lamps:
            rec = self.state["lamps"][lamp_id]
            with np.load(self.dir / rec["facade_file"]) as z:
                self._facade_lamps[lamp_id] = (z["index"], z["value"])
        return self._facade_lamps[lamp_id]

    def facade_page(self, atlas: int) -> np.ndarray:
        """(H, W) float32: the sum of the cached lamps' facade maps on one atlas."""
        if atlas not in self._facade_pages:
            p = self.dir / f"facade_{atlas}.exr"
            a = self.atlases
            self._facade_pages[atlas] = (read_exr(p) if p.is_file()
                                         else np.zeros((a.height[atlas], a.width[atlas]), np.float32))
        return self._facade_pages[atlas]

    def facade_flat(self) -> np.ndarray:
        """(T,) float32 facade lux of all cached lamps over the scene's flat atlas array."""
        if self._touched:
            self.flush()
        out = np.zeros(self.atlases.n_texels, np.float32)
        for a in range(self.atlases.n_atlases):
            if (self.dir / f"facade_{a}.exr").is_file() or a in self._facade_pages:
                out[self.atlases.offset[a]:self.atlases.offset[a + 1]] = self.facade_page(a).ravel()
        return out

    # ------------------------------------------------------------------ updates
    def insert(self, result: LampPhotons) -> None:
        """Store a lamp's maps (most recently used), evicting the least recently used to make room."""
        while len(self.state["lamps"]) >= self.capacity:
            self.evict(self.state["lru"][0])
        slot = self._free_slot()
        page, k = divmod(slot, PAGE_SLOTS * PAGE_SLOTS)
        x, y = (k % PAGE_SLOTS) * self.side, (k // PAGE_SLOTS) * self.side
        pg = self._page(page)
        pg[y:y + self.side, x:x + self.side] = result.floor
        self._dirty_pages.add(page)
        fname = f"facade_lamp_{lamp_file_key(result.lamp_id)}.npz"
        self.dir.mkdir(parents=True, exist_ok=True)
        with atomic_path(self.dir / fname) as tmp:
            write_npz(tmp, index=result.facade_index, value=result.facade_value)
        self.state["lamps"][result.lamp_id] = {
            "slot": slot, "page": page, "rect": [x, y, self.side, self.side],
            "floor_min_local": [result.floor_grid.x0, result.floor_grid.y0], "facade_file": fname,
            "facade_texels": int(len(result.facade_index))}
        self.state["lru"].append(result.lamp_id)
        self._facade_lamps[result.lamp_id] = (result.facade_index, result.facade_value)
        self._touched.append(result.facade_index)

    def evict(self, lamp_id: str) -> None:
        """Drop a lamp from the cache (its slot becomes free)."""
        idx, _ = self.facade(lamp_id)
        rec = self.state["lamps"].pop(lamp_id)
        self.state["lru"].remove(lamp_id)
        self.state["evictions"] += 1
        x, y, w, h = rec["rect"]
        self._page(rec["page"])[y:y + h, x:x + w] = 0.0
        self._dirty_pages.add(rec["page"])
        (self.dir / rec["facade_file"]).unlink(missing_ok=True)
        self._facade_lamps.pop(lamp_id, None)
        self._touched.append(idx)

    def _refresh_facades(self, touched: np.ndarray) -> None:
        """Recompute the facade pages at ``touched`` texels from the cached lamps, in id order
        (so a page is a function of which lamps are cached, not of the order they came in)."""
        if not len(touched):
            return
        total = np.zeros(len(touched))
        for lamp_id in sorted(self.state["lamps"]):
            idx, val = self.facade(lamp_id)
            pos = np.searchsorted(touched, idx)
            ok = (pos < len(touched)) & (touched[np.minimum(pos, len(touched) - 1)] == idx)
            np.add.at(total, pos[ok], val[ok].astype(np.float64))
        a = self.atlases
        atlas = np.searchsorted(a.offset, touched, side="right") - 1
        for at in np.unique(atlas):
            sel = atlas == at
            page = self.facade_page(int(at)).ravel()
            page[touched[sel] - a.offset[at]] = total[sel].astype(np.float32)
            self._facade_pages[int(at)] = page.reshape(a.height[at], a.width[at])
            self._dirty_facades.add(int(at))

    def flush(self) -> None:
        """Bring the facade pages up to date and write the changed pages (atomically)."""
        if self._touched:
            self._refresh_facades(np.unique(np.concatenate(self._touched)))
            self._touched.clear()
        self.dir.mkdir(parents=True, exist_ok=True)
        for p in sorted(self._dirty_pages):
            write_exr(self.dir / f"floor_page_{p}.exr", self._pages[p], attributes={"units": "lux"})
        for a in sorted(self._dirty_facades):
            write_exr(self.dir / f"facade_{a}.exr", self._facade_pages[a], attributes={"units": "lux"})
        self._dirty_pages.clear()
        self._dirty_facades.clear()

    # ------------------------------------------------------------------ internals
    def _free_slot(self) -> int:
        used = {rec["slot"] for rec in self.state["lamps"].values()}
        return next(k for k in range(self.capacity + 1) if k not in used)

    def _page(self, page: int) -> np.ndarray:
        if page not in self._pages:
            p = self.dir / f"floor_page_{page}.exr"
            n = PAGE_SLOTS * self.side
            self._pages[page] = read_exr(p) if p.is_file() else np.zeros((n, n), np.float32)
        return self._pages[page]

    def _remove_files(self) -> None:
        if self.dir.is_dir():
            for p in self.dir.iterdir():
                if p.name.startswith(("floor_page_", "facade_")):
                    p.unlink()
