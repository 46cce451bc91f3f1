"""manifest.json: the single record of what an output folder holds and how it was made.

Sections (``SCHEMA``): ``scene`` (path, name, origin), ``versions``, ``parameters``
(the resolved configuration), ``inputs`` (every input file by its path relative to
the scene, with size, mtime and sha256), ``products`` (each product's validity key,
see :mod:`nightbake.store.keys`), ``stages`` (per stage: status, seconds, what it
did), ``outputs`` (every file with sha256, shape, channels, units, world↔texel
transform), ``aerial`` (the lamps each aerial map holds), ``cache`` (the photon
cache's entries and LRU order), ``improved`` (the lamps in I), ``lamps`` (each lamp's
state), ``photons`` (per-lamp statistics) and ``views``.

Each section is a small typed record; the manifest is rewritten atomically after
every product.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from nightbake.core.imageio import atomic_path
from nightbake.errors import NightbakeError

SCHEMA = "nightbake-manifest/4"


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def tile_file(tile: str) -> str:
    """The file name of tile "ROW_COL" of a tiled map."""
    r, _, c = tile.partition("_")
    return f"r{r}_c{c}.exr"


def page_file(page: str) -> str:
    """The file name of page "A0_A1" (facade atlases A0 to A1 - 1) of a paged facade map."""
    return f"page_{page}.exr"


PART_FILES = {"tiles": tile_file, "pages": page_file}  # a map stored in parts: its field → each part's file


def stored_parts(info: dict) -> tuple[dict, Callable[[str], str]] | None:
    """A map stored in parts (tiles of a floor map, pages of a facade map): its {part: [key, sha256 or None
    for all zeros]} and the file name of a part; None for a map in one file."""
    for name, file_of in PART_FILES.items():
        if name in info:
            return info[name], file_of
    return None


HASHES = ".hashes.json"  # beside the manifest: the folder's own files' sha256 by their stat (FileHashes)
RACY_NS = 2_000_000_000  # a file changed this close to its hashing may change again unseen: file times are coarse


class FileHashes:
    """sha256 of an output folder's own files, each trusted while the file's size, mtime, ctime, inode and
    device are those it was hashed with, as git's index does: ctime cannot be set back, so a file written
    over keeps none of them. A file whose times lay within RACY_NS of its hashing is hashed again (the
    clock that stamps files is coarse: a change in the same tick leaves them as they were). A stage so
    checks a city's tiles with a stat each, not by reading them all. Kept in HASHES, written with the
    manifest; a file missing or unreadable is no more than an empty one: every file is hashed again."""

    clock = staticmethod(time.time_ns)  # what a file's times are compared with, ns

    def __init__(self, folder: Path):
        self.folder, self.path = folder, folder / HASHES
        try:
            known = json.loads(self.path.read_text(encoding="utf-8"))
            self.known: dict[str, list] = known if isinstance(known, dict) else {}
        except (OSError, ValueError):
            self.known = {}

    def sha256(self, path: Path) -> str:
        stat = self._stat(path)
        hit = self.known.get(os.path.relpath(path, self.folder))
        if isinstance(hit, list) and len(hit) == 7 and hit[:5] == stat and hit[5] - max(stat[1:3]) > RACY_NS:
            return hit[6]
        at = self.clock()
        digest = sha256_file(path)
        self.known_as(path, digest, at)
        return digest

    def known_as(self, path: Path, sha: str, at: int | None = None) -> None:
        """Record that the file at ``path`` holds what hashes to ``sha`` (hashed from time ``at`` on, ns;
        default now: linked from a file that was)."""
        self.known[os.path.relpath(path, self.folder)] = [*self._stat(path), self.clock() if at is None else at, sha]

    @staticmethod
    def _stat(path: Path) -> list[int]:
        st = os.stat(path)
        return [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino, st.st_dev]

    def intact(self, path: Path, sha: str) -> bool:
        return path.is_file() and self.sha256(path) == sha

    def save(self) -> None:
        """Write the hashes of the files still there (a stat each)."""
        self.known = {rel: v for rel, v in self.known.items() if (self.folder / rel).is_file()}
        with atomic_path(self.path) as tmp:
            tmp.write_text(json.dumps(self.known, separators=(",", ":")), encoding="utf-8")


def sha256_json(data: Any) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=_default).encode()).hexdigest()


def versions() -> dict[str, str]:
    """Versions of nightbake and the libraries that shape its numbers."""
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in ("nightbake", "numpy", "pyopencl", "pocl-binary-distribution", "intel-opencl-rt", "OpenImageIO",
                 "trimesh", "xatlas", "shapely"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


# ----------------------------------------------------------------------------- records

class Record:
    """A dataclass that reads itself from JSON (nested records included) and writes itself back."""

    NESTED: dict[str, type] = {}  # field → record type of the values of a dict-valued field

    @classmethod
    def from_json(cls, data: dict):
        names = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: v for k, v in data.items() if k in names}
        for name, typ in cls.NESTED.items():
            if name in kwargs:
                kwargs[name] = {k: typ.from_json(v) for k, v in kwargs[name].items()}
        return cls(**kwargs)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class InputRecord(Record):
    """An input file; ``sha256`` is trusted while ``size`` and ``mtime_ns`` are unchanged."""

    path: str
    size: int
    mtime_ns: int
    sha256: str
    roles: list[str] = field(default_factory=list)


@dataclass
class OutputRecord(Record):
    """A file the folder holds: where (relative), its hash, and what it is (shape, units, transform…)."""

    path: str
    sha256: str
    info: dict = field(default_factory=dict)

    @classmethod
    def from_json(cls, data: dict) -> OutputRecord:
        d = dict(data)
        return cls(d.pop("path"), d.pop("sha256"), d)

    def to_json(self) -> dict:
        return {"path": self.path, "sha256": self.sha256, **self.info}


@dataclass
class StageRecord(Record):
    """The last run of a stage: ``done`` (something was made) or ``skipped`` (all up to date)."""

    status: str
    seconds: float
    detail: dict = field(default_factory=dict)


@dataclass
class AerialRecord(Record):
    """An aerial map (L, its facade twin, or either of the remaining lamps): its ``base`` key (grid,
    reach). ``lamps`` is empty: each tile's or page's key holds the signatures of the lamps it was baked
    with (the map record's parts), where maps in one file kept [x, y, signature] per lamp here."""

    base: str
    lamps: dict[str, list] = field(default_factory=dict)


@dataclass
class CacheEntry(Record):
    """A lamp's photon maps in the cache: floor slot (page, rectangle) and sparse facade file."""

    lamp: str
    slot: int
    page: int
    rect: list[int]
    floor_min_local: list[float]
    facade_file: str
    facade_texels: int
    flux_lm: float  # the flux it was computed with (maps are linear in flux)


@dataclass
class CacheRecord(Record):
    """The photon cache C: entries by lamp key, least recently used first in ``lru``."""

    slot_side: int
    page_slots: int
    capacity: int
    entries: dict[str, CacheEntry] = field(default_factory=dict)
    lru: list[str] = field(default_factory=list)
    pages: dict[str, str] = field(default_factory=dict)  # floor page → sha256 when last written
    facade_key: str | None = None  # the cached lamps (and scales) the facade pages hold
    hits: int = 0
    misses: int = 0
    evictions: int = 0
    NESTED = {"entries": CacheEntry}


@dataclass
class ImprovedEntry(Record):
    """A computed lamp's share of I (kept after it leaves the cache): file, flux, statistics."""

    lamp: str
    file: str
    flux_lm: float
    stats: dict = field(default_factory=dict)
    window: list[int] | None = None  # [column, row, width, height] of its floor share on I's lattice
    atlases: list[int] | None = None  # [first, last + 1] of the facade atlases its share lights


@dataclass
class ImprovedRecord(Record):
    """I: the computed lamps' shares by lamp key, and the key of the maps last written."""

    entries: dict[str, ImprovedEntry] = field(default_factory=dict)
    key: str | None = None
    NESTED = {"entries": ImprovedEntry}


@dataclass
class LampState(Record):
    """Where a lamp's light comes from: ``aerial`` (L), ``improved`` (I) or ``cached`` (C)."""

    state: str
    key: str | None = None


@dataclass
class LampStates(Record):
    """Every lamp's state: the keys of the ``improved`` and ``cached`` lamps, and how many of the lamps
    file's lamps (``count``, the file's ``lamps_sha256``) are ``aerial`` — every lamp not listed. A
    city's states are as small as its traced lamps, not a record or an id per lamp. Reads as a mapping
    id → :class:`LampState` of the scene's lamps."""

    count: int = 0
    lamps_sha256: str | None = None
    improved: dict[str, str] = field(default_factory=dict)
    cached: dict[str, str] = field(default_factory=dict)

    @property
    def aerial(self) -> int:
        """How many lamps are aerial: the lamps not listed (written for the reader, read back from count)."""
        return self.count - len(self.improved) - len(self.cached)

    @classmethod
    def of(cls, count: int, lamps_sha256: str | None, computed: dict[str, str], cached: set[str]) -> LampStates:
        """The states of a scene's ``count`` lamps: cached (in ``cached``), else improved (in ``computed``,
        lamp id → key, all of them the scene's), else aerial."""
        return cls(count, lamps_sha256, {i: k for i, k in computed.items() if i not in cached},
                   {i: k for i, k in computed.items() if i in cached})

    @classmethod
    def from_json(cls, data: dict) -> LampStates:
        if isinstance(data.get("aerial"), list):  # nightbake-manifest/3: the aerial lamps' ids, and no count
            data = {**data, "count": len(data["aerial"]) + len(data.get("improved", {})) + len(data.get("cached", {}))}
        return super().from_json(data)

    @classmethod
    def from_records(cls, data: dict) -> LampStates:
        """The states as nightbake-manifest/2 kept them: a record per lamp."""
        out = cls(count=len(data))
        for i, v in data.items():
            if v["state"] != "aerial":
                getattr(out, v["state"])[i] = v["key"]
        return out

    def to_json(self) -> dict:
        return {"count": self.count, "aerial": self.aerial, **dataclasses.asdict(self)}

    def __getitem__(self, lamp_id: str) -> LampState:
        """The state of the scene's lamp ``lamp_id``: aerial unless it is listed."""
        for state in ("cached", "improved"):
            key = getattr(self, state).get(lamp_id)
            if key is not None:
                return LampState(state, key)
        return LampState("aerial")

    def __len__(self) -> int:
        return self.count

    def values(self) -> list[LampState]:
        return [LampState("aerial")] * self.aerial + [LampState(st, k) for st in ("improved", "cached")
                                                      for k in getattr(self, st).values()]


@dataclass
class ViewRecord(Record):
    camera: str
    close: bool
    sources: dict
    png: str


SECTIONS: dict[str, type] = {"inputs": InputRecord, "outputs": OutputRecord, "stages": StageRecord,
                             "aerial": AerialRecord, "views": ViewRecord}
READABLE = ("nightbake-manifest/2", "nightbake-manifest/3", SCHEMA)  # they differ only in their lamp states


class Manifest:
    """Typed read-modify-write access to ``DIR/manifest.json``."""

    def __init__(self, out_dir: Path):
        self.dir = out_dir
        self.path = out_dir / "manifest.json"
        self.hashes = FileHashes(out_dir)
        data: dict = {}
        if self.path.is_file():
            try:
                data = json.loads(self.path.read_text(encoding="utf-8"))
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise NightbakeError(f"corrupt manifest ({e}); delete the output folder to start over",
                                     self.path, getattr(e, "lineno", None)) from None
            if not isinstance(data, dict) or data.get("schema") not in READABLE:
                got = data.get("schema") if isinstance(data, dict) else None
                raise NightbakeError(f"manifest schema {got!r} is not {SCHEMA!r} (another nightbake version "
                                     "made this folder); use a fresh output folder", self.path)
        try:
            lamps = data.get("lamps") or {}
            self.lamps = (LampStates.from_records(lamps) if data.get("schema") == "nightbake-manifest/2"
                          else LampStates.from_json(lamps))
            self.scene: dict = data.get("scene", {})
            self.parameters: dict = data.get("parameters", {})
            self.products: dict[str, str] = data.get("products", {})
            self.photons: dict[str, dict] = data.get("photons", {})
            self.inputs: dict[str, InputRecord] = self._section(data, "inputs")
            self.outputs: dict[str, OutputRecord] = self._section(data, "outputs")
            self.stages: dict[str, StageRecord] = self._section(data, "stages")
            self.aerial: dict[str, AerialRecord] = self._section(data, "aerial")
            self.views: dict[str, ViewRecord] = self._section(data, "views")
            self.cache: CacheRecord | None = CacheRecord.from_json(data["cache"]) if data.get("cache") else None
            self.improved = ImprovedRecord.from_json(data.get("improved") or {})
        except (TypeError, KeyError, AttributeError) as e:
            raise NightbakeError(f"corrupt manifest ({e}); delete the output folder to start over",
                                 self.path) from None

    @staticmethod
    def _section(data: dict, name: str) -> dict:
        return {k: SECTIONS[name].from_json(v) for k, v in data.get(name, {}).items()}

    def _sections(self) -> dict:
        return {"schema": SCHEMA, "scene": self.scene, "versions": versions(), "parameters": self.parameters,
                "inputs": self.inputs, "products": self.products, "stages": self.stages, "outputs": self.outputs,
                "aerial": self.aerial, "cache": self.cache, "improved": self.improved, "lamps": self.lamps,
                "photons": self.photons, "views": self.views}

    def save(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        with atomic_path(self.path) as tmp, open(tmp, "w", encoding="utf-8") as f:
            json.dump(self._sections(), f, indent=1, default=_default)  # streamed: a city's is large
            f.write("\n")
        self.hashes.save()

    # ------------------------------------------------------------------ outputs
    def record_output(self, name: str, path: Path, **info: Any) -> str:
        digest = self.hashes.sha256(path)
        self.outputs[name] = OutputRecord(os.path.relpath(path, self.dir), digest, json.loads(
            json.dumps(info, default=_default)))
        return digest

    def forget_output(self, name: str) -> None:
        self.outputs.pop(name, None)

    def output_path(self, name: str) -> Path | None:
        rec = self.outputs.get(name)
        return None if rec is None else self.dir / rec.path

    def outputs_intact(self, names: list[str]) -> bool:
        """All named outputs exist and still have the recorded hashes."""
        for name in names:
            rec = self.outputs.get(name)
            if rec is None:
                return False
            stored = stored_parts(rec.info)
            if stored is not None:  # a map in parts: every part that has a file
                folder, (parts, file_of) = self.dir / rec.path, stored
                if any(sha is not None and not self.hashes.intact(folder / file_of(t), sha)
                       for t, (_, sha) in parts.items()):
                    return False
                continue
            if not self.hashes.intact(self.dir / rec.path, rec.sha256):
                return False
        return True

    def output_hashes(self, names: list[str]) -> dict[str, str]:
        return {n: self.outputs[n].sha256 for n in names if n in self.outputs}


def _default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, Record):
        return o.to_json()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")
