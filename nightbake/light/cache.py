"""The photon-map cache C (paper §3.3): atlas pages with a least-recently-used policy.

- Entries are keyed by the lamp's photon-map key (:func:`nightbake.store.keys.lamp_keys`):
  a lamp edited back and forth, or traced under other settings for one command, finds
  its maps again; an entry whose key no lamp has any more is never read.
- Floor: fixed-size slots (one entry each) in square atlas pages of PAGE_SLOTS² slots,
  ``cache/floor_page_P.exr``. A page's sha256 is recorded when it is written; entries
  on a page that no longer matches (an interrupted write) are dropped.
- Facades: each entry's sparse map in ``cache/facade_lamp_KEY.npz`` (immutable: its
  name is its key); ``cache/facade_A.exr`` holds, per facade atlas a cached lamp lights,
  the sum of the cached lamps the current scene uses.
- Maps are stored at the flux they were computed with (``flux_lm``); the light state
  scales them to the lamp's present flux.

Capacity is ``capacity_lamps``: inserting into a full cache evicts the least
recently used entry. Memory is bounded by the capacity, not by the city.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nightbake.core.atlas import AtlasSet, atlas_sums
from nightbake.core.imageio import atomic_path, read_exr, write_exr, write_npz
from nightbake.core.raster import Grid
from nightbake.stages.trace import LampPhotons
from nightbake.store.manifest import CacheEntry, CacheRecord, sha256_file

PAGE_SLOTS = 8  # floor pages hold 8 × 8 lamps


class PhotonCache:
    """Read-write view of ``DIR/cache`` and its manifest record."""

    def __init__(self, out: Path, record: CacheRecord | None, slot_side: int, floor_texel_m: float, capacity: int,
                 atlases: AtlasSet):
        self.dir = out / "cache"
        self.side, self.texel, self.capacity, self.atlases = slot_side, floor_texel_m, capacity, atlases
        if record is None or record.slot_side != slot_side or record.page_slots != PAGE_SLOTS:
            # other slots: the pages cannot hold these maps; start empty
            self._remove_files()
            record = CacheRecord(slot_side, PAGE_SLOTS, capacity)
        record.capacity = capacity
        self.record = record
        self._pages: dict[int, np.ndarray] = {}
        self._facades: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._dirty: set[int] = set()
        self._drop_torn_pages()
        while len(record.entries) > capacity:
            self.evict(record.lru[0])

    # ------------------------------------------------------------------ queries
    def __contains__(self, key: str) -> bool:
        return key in self.record.entries

    def entry(self, key: str) -> CacheEntry:
        return self.record.entries[key]

    @property
    def keys(self) -> list[str]:
        """Cached keys, least recently used first."""
        return list(self.record.lru)

    def touch(self, hits: list[str], misses: int) -> None:
        """Count a request's hits and misses and mark the hits as recently used."""
        self.record.hits += len(hits)
        self.record.misses += misses
        lru = self.record.lru
        for k in hits:
            lru.remove(k)
            lru.append(k)

    def floor(self, key: str) -> tuple[np.ndarray, Grid]:
        """An entry's floor photon map (side, side) lux (at its ``flux_lm``) and its grid."""
        e = self.record.entries[key]
        x, y, w, h = e.rect
        return self._page(e.page)[y:y + h, x:x + w], Grid(e.floor_min_local[0], e.floor_min_local[1], self.texel, w, h)

    def facade(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        """An entry's facade photon map: flat atlas texel indices and lux (at its ``flux_lm``)."""
        if key not in self._facades:
            with np.load(self.dir / self.record.entries[key].facade_file, allow_pickle=False) as z:
                self._facades[key] = (z["index"], z["value"])
        return self._facades[key]

    def facade_parts(self, scaled: list[tuple[str, float]]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Entries' sparse facade maps (flat indices, float64 lux) times their scales, in the order given."""
        return [(self.facade(k)[0], s * self.facade(k)[1].astype(np.float64)) for k, s in scaled]

    def facade_sum(self, scaled: list[tuple[str, float]]) -> np.ndarray:
        """(T,) float32: the sum of entries' facade maps times their scales, in the order given."""
        out = np.zeros(self.atlases.n_texels, np.float32)
        for a, img in atlas_sums(self.atlases.offset, self.facade_parts(scaled)):
            out[self.atlases.offset[a]:self.atlases.offset[a + 1]] = img
        return out

    # ------------------------------------------------------------------ updates
    def insert(self, key: str, result: LampPhotons, flux_lm: float) -> None:
        """Store a lamp's maps (most recently used), evicting the least recently used to make room."""
        while len(self.record.entries) >= self.capacity:
            self.evict(self.record.lru[0])
        used = {e.slot for e in self.record.entries.values()}
        slot = next(k for k in range(self.capacity + 1) if k not in used)
        page, k = divmod(slot, PAGE_SLOTS * PAGE_SLOTS)
        x, y = (k % PAGE_SLOTS) * self.side, (k // PAGE_SLOTS) * self.side
        self._page(page)[y:y + self.side, x:x + self.side] = result.floor
        self._dirty.add(page)
        fname = self.write_facade(key, result)
        self.record.entries[key] = CacheEntry(result.lamp_id, slot, page, [x, y, self.side, self.side],
                                              [result.floor_grid.x0, result.floor_grid.y0], fname,
                                              int(len(result.facade_index)), float(flux_lm))
        self.record.lru.append(key)
        self._facades[key] = (result.facade_index, result.facade_value)

    def write_facade(self, key: str, result: LampPhotons) -> str:
        """A lamp's sparse facade map, ``facade_lamp_KEY.npz`` (immutable: a cluster's worker may have
        written it already); returns its name."""
        fname = f"facade_lamp_{key}.npz"
        if not (self.dir / fname).is_file():
            with atomic_path(self.dir / fname) as tmp:
                write_npz(tmp, index=result.facade_index, value=result.facade_value)
        return fname

    def evict(self, key: str) -> None:
        """Drop an entry (its slot becomes free)."""
        e = self.record.entries.pop(key)
        self.record.lru.remove(key)
        self.record.evictions += 1
        x, y, w, h = e.rect
        self._page(e.page)[y:y + h, x:x + w] = 0.0
        self._dirty.add(e.page)
        (self.dir / e.facade_file).unlink(missing_ok=True)
        self._facades.pop(key, None)

    def flush(self, facade_parts: list[tuple[np.ndarray, np.ndarray]] | None = None) -> None:
        """Write the changed floor pages (atomically, recording their hashes) and, if given, the facade
        pages: the sum of the sparse maps ``facade_parts`` (:meth:`facade_parts`), atlas by atlas."""
        self.dir.mkdir(parents=True, exist_ok=True)
        for p in sorted(self._dirty):
            path = self.dir / f"floor_page_{p}.exr"
            write_exr(path, self._pages[p], attributes={"units": "lux"})
            self.record.pages[str(p)] = sha256_file(path)
        self._dirty.clear()
        if facade_parts is not None:
            lit = set()
            for a, flat in atlas_sums(self.atlases.offset, facade_parts):
                page = flat.astype(np.float32).reshape(self.atlases.height[a], self.atlases.width[a])
                if page.any():
                    write_exr(self.dir / f"facade_{a}.exr", page, attributes={"units": "lux"})
                    lit.add(f"facade_{a}")
            for p in self.dir.glob("facade_*.exr"):  # an atlas no cached lamp lights has no page
                if p.stem not in lit:
                    p.unlink()

    # ------------------------------------------------------------------ internals
    def _page(self, page: int) -> np.ndarray:
        if page not in self._pages:
            p = self.dir / f"floor_page_{page}.exr"
            n = PAGE_SLOTS * self.side
            self._pages[page] = read_exr(p) if p.is_file() else np.zeros((n, n), np.float32)
        return self._pages[page]

    def _drop_torn_pages(self) -> None:
        """Forget the entries of pages whose file is not the one recorded (a write the run never recorded)."""
        for page in sorted({e.page for e in self.record.entries.values()}):
            p = self.dir / f"floor_page_{page}.exr"
            if not p.is_file() or sha256_file(p) != self.record.pages.get(str(page)):
                for k in [k for k, e in self.record.entries.items() if e.page == page]:
                    self.record.entries.pop(k)
                    self.record.lru.remove(k)
                self.record.pages.pop(str(page), None)
                p.unlink(missing_ok=True)

    def _remove_files(self) -> None:
        if self.dir.is_dir():
            for p in self.dir.iterdir():
                if p.name.startswith(("floor_page_", "facade_")):
                    p.unlink()
