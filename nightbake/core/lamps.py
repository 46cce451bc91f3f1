"""The lamps table: positions, flux, photometry and orientation of every lamp.

CSV columns: ``id,x,y,z,flux_lm`` (required), ``profile``, ``azimuth_deg``,
``tilt_deg``, ``dimming``, ``spectrum`` (optional). ``x, y`` are world coordinates, ``z`` the
mounting height above the floor. ``flux_lm`` is the luminaire's output; an empty
cell keeps a photometric file's own integrated output (times the IES TILT factor
at the lamp's tilt, when the file has a TILT table). ``dimming`` (default 1)
multiplies the output: a dimming scheme is one column, and since every map is
linear in flux, trying one rescales the computed lamps instead of tracing them. ``spectrum`` names the
lamp's light (:mod:`nightbake.photometry.spectra`): it tints views and exports, never the lux maps.
"""

from __future__ import annotations

import codecs
import csv
import hashlib
import math
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from nightbake.core.budget import MAX_COORD_M, release_freed_memory
from nightbake.core.files import decode_text, read_bytes
from nightbake.core.packed import Strings
from nightbake.errors import NightbakeError
from nightbake.photometry import TABLE, Profile, resolve_profile, world_to_local
from nightbake.photometry.ies import tilt_factor
from nightbake.photometry.profile import octahedral_intensity
from nightbake.photometry.spectra import NEUTRAL, check_spectrum

REQUIRED = ("id", "x", "y", "z", "flux_lm")
# what float32 maps can carry: E = Φ I/Φ cos θ / d² stays far below 3e38 lux at these limits
Z_RANGE_M = (1e-4, 1e5)
MAX_FLUX_LM = 1e12     # a thousand of the brightest searchlights ever built
OPTIONAL = ("profile", "azimuth_deg", "tilt_deg", "dimming", "spectrum")


@dataclass(frozen=True)
class Lamps:
    """n lamps in the local frame (world - origin)."""

    ids: Strings               # (n,) unique ids (a tuple given is packed)
    position: np.ndarray       # (n, 3) float64, m
    flux: np.ndarray           # (n,) float64, lm (dimming applied)
    profile_index: np.ndarray  # (n,) int32 into ``profiles``
    profiles: tuple[Profile, ...]
    azimuth_deg: np.ndarray    # (n,) float64
    tilt_deg: np.ndarray       # (n,) float64
    spectrum: tuple[str, ...] = ()  # (n,) canonical spectrum specs (spectra.check_spectrum); () all neutral

    def __post_init__(self) -> None:
        object.__setattr__(self, "ids", Strings.of(self.ids))

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def rotation(self) -> np.ndarray:
        """(n, 3, 3) world → luminaire-frame rotations."""
        return world_to_local(self.azimuth_deg, self.tilt_deg)

    @property
    def rng_key(self) -> np.ndarray:
        """(n, 2) uint32 per-lamp random-stream keys, a hash of the id (independent of row order)."""
        out = np.empty((len(self), 2), np.uint32)
        for i, lamp_id in enumerate(self.ids):
            h = hashlib.sha256(lamp_id.encode("utf-8")).digest()
            out[i] = np.frombuffer(h[:8], "<u4")
        return out

    def index_of(self, lamp_id: str) -> int:
        """The row of lamp ``lamp_id``; an error naming it where there is none."""
        k = self.ids.find(lamp_id)
        if k < 0:
            raise NightbakeError(f"no lamp with id {lamp_id!r}")
        return k

    def rows_of(self, lamp_ids) -> np.ndarray:
        """(k,) int64 rows of these ids, in that order (one search for all of them)."""
        lamp_ids = list(lamp_ids)
        rows = self.ids.rows_of(lamp_ids)
        if (rows < 0).any():
            raise NightbakeError(f"no lamp with id {lamp_ids[int(np.argmax(rows < 0))]!r}")
        return rows

    def intensity(self, i: int, d_world: np.ndarray, octahedral: int = 0) -> np.ndarray:
        """Candela of lamp ``i`` toward (..., 3) world directions; ``octahedral`` = n > 0: a table profile
        read resampled on an n × n octahedral map, as L's ``resampled`` lookup reads it."""
        d_local = np.einsum("ij,...j->...i", self.rotation[i], d_world)
        profile = self.profiles[self.profile_index[i]]
        if octahedral and profile.kind == TABLE:
            return self.flux[i] * octahedral_intensity(profile.octahedral_nodes(octahedral), d_local)
        return self.flux[i] * profile.intensity_dir(d_local)

    def subset(self, idx: np.ndarray) -> Lamps:
        idx = np.asarray(idx, dtype=np.int64)
        return Lamps(self.ids.take(idx), self.position[idx], self.flux[idx],
                     self.profile_index[idx], self.profiles, self.azimuth_deg[idx], self.tilt_deg[idx],
                     tuple(self.spectrum[i] for i in idx) if self.spectrum else ())

    def select(self, lamp_ids) -> Lamps:
        """The lamps of these ids, in that order."""
        return self.subset(self.rows_of(lamp_ids))

    @property
    def spectra(self) -> tuple[str, ...]:
        """(n,) each lamp's canonical spectrum spec."""
        return self.spectrum or (NEUTRAL,) * len(self)

    @staticmethod
    def empty() -> Lamps:
        z = np.zeros(0)
        return Lamps((), np.zeros((0, 3)), z, np.zeros(0, np.int32), (), z, z)


_LINE = re.compile(r"[^\r\n]*(?:\r\n|\r|\n)|[^\r\n]+\Z")  # a line and its end: read lazily, not split up front


def _csv_rows(text: str, path: Path):
    """(line, cells) of each CSV row; a malformed row (an unclosed quote) is an error naming its line."""
    reader = csv.reader((m.group() for m in _LINE.finditer(text)), strict=True)
    while True:
        try:
            cells = next(reader)
        except StopIteration:
            return
        except csv.Error as e:
            raise NightbakeError(f"malformed CSV: {e}", path, reader.line_num) from None
        yield reader.line_num, cells


CHUNK_ROWS = 8192  # rows parsed at a time: the parse holds one chunk's cells, never the whole file's


_LAST: dict = {}  # the last file parsed: its key → (its lamps, the origin they are about, the files they read)


def load_lamps(path: Path, origin: np.ndarray, default_profile: str, default_spectrum: str = NEUTRAL) -> Lamps:
    """Parse and validate the lamps CSV; errors name the file and line. A command reads it twice (the
    scene's origin, then the workspace): the same bytes, with the profile and spectrum files they name
    unchanged, are parsed once, and their lamps are held about one origin at a time (read-only)."""
    data = read_bytes(path)
    key = (str(path), default_profile, default_spectrum, hashlib.sha256(data).hexdigest())
    origin = np.asarray(origin, np.float64)[:2]
    hit = _LAST.get(key)
    if hit is None or hit[2] != _files_read(hit[0]) or (hit[1].any() and not np.array_equal(hit[1], origin)):
        _LAST.clear()
        world = _read(data, path, default_profile, default_spectrum)
        del data
        release_freed_memory()  # the parse's buffers
        _LAST[key] = hit = (world, np.zeros(2), _files_read(world))
    lamps, about, files = hit
    if not np.array_equal(about, origin):  # world coordinates made local, in place of them: x - o, as always
        position = lamps.position.copy()
        position[:, :2] -= origin
        position.flags.writeable = False
        _LAST[key] = (lamps := replace(lamps, position=position), origin, files)
    return lamps


def _read(data: bytes, path: Path, default_profile: str, default_spectrum: str) -> Lamps:
    """The lamps of a CSV file's bytes, in world coordinates: cut into cells by numpy where it can be
    (:func:`_cut`), else (quotes, a fault) by the csv module, which names the line at fault."""
    decode_text(data, path, "utf-8-sig")  # bytes that are not UTF-8 text: the error names their line
    lamps = _cut(data, path, default_profile, default_spectrum)
    return lamps if lamps is not None else _parse(decode_text(data, path, "utf-8-sig"), path, default_profile,
                                                  default_spectrum)


def _files_read(lamps: Lamps) -> list:
    """(path, size, mtime_ns) of the photometric and spectrum files the lamps were read with."""
    paths = [p.meta["path"] for p in lamps.profiles if p.kind == TABLE and "path" in p.meta]
    paths += [sp for sp in dict.fromkeys(lamps.spectrum) if sp.endswith(".csv")]
    out = []
    for f in paths:
        try:
            st = Path(f).stat()
            out.append((f, st.st_size, st.st_mtime_ns))
        except OSError:
            out.append((f, None, None))
    return out


def _parse(text: str, path: Path, default_profile: str, default_spectrum: str) -> Lamps:
    """The lamps of a CSV's text, in world coordinates."""
    rows_of = _csv_rows(text, path)
    try:
        header = _header(next(rows_of)[1], path)
    except StopIteration:
        raise NightbakeError("empty file (expected a header id,x,y,z,flux_lm)", path, 1) from None
    table = _LampTable(path, header, default_profile, default_spectrum)
    chunk: list[tuple[int, list[str]]] = []
    for line, cells in rows_of:
        if any(map(str.strip, cells)):
            chunk.append((line, cells))
        if len(chunk) == CHUNK_ROWS:
            table.add(chunk)
            chunk = []
    table.add(chunk)
    return table.lamps()


def _header(cells: list[str], path: Path) -> list[str]:
    """The column names of the first row's cells, checked."""
    header = [h.strip() for h in cells]
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise NightbakeError(f"header lacks column(s) {', '.join(missing)} (need {','.join(REQUIRED)})", path, 1)
    unknown = [c for c in header if c not in REQUIRED + OPTIONAL]
    if unknown:
        raise NightbakeError(f"unknown column {unknown[0]!r} (known: {', '.join(REQUIRED + OPTIONAL)})", path, 1)
    if len(set(header)) != len(header):
        raise NightbakeError("duplicate column in header", path, 1)
    return header


def _in_range(x, y, z, flux, dimming, azimuth, tilt) -> bool:
    """Whether every row's values (k,) each lie where :meth:`_LampTable._row` accepts them."""
    with np.errstate(invalid="ignore", over="ignore"):
        values = np.stack([x, y, z, flux * dimming, azimuth, tilt])
        return bool((np.isfinite(values).all(axis=0) & (np.abs(x) <= MAX_COORD_M) & (np.abs(y) <= MAX_COORD_M)
                     & (Z_RANGE_M[0] <= z) & (z <= Z_RANGE_M[1]) & (np.abs(tilt) <= 90.0)
                     & (np.abs(azimuth) <= 360.0) & (flux >= 0) & (dimming >= 0)
                     & (flux * dimming <= MAX_FLUX_LM)).all())


_STRIPPED = np.zeros(256, bool)  # the ASCII bytes str.strip removes
_STRIPPED[[9, 10, 11, 12, 13, 28, 29, 30, 31, 32]] = True
# the other characters str.strip removes, as UTF-8: a file holding one is read by the csv module
_WIDE_SPACES = tuple(chr(c).encode() for c in range(0x80, 0x3001) if chr(c).isspace())
CUT_BYTES = 1 << 18  # bytes of rows cut into cells at a time (the cut's arrays: a few times this)


def _cut(data: bytes, path: Path, default_profile: str, default_spectrum: str) -> Lamps | None:
    """The lamps of a CSV file's bytes, cut into cells by numpy a block of rows at a time: no Python object
    per cell (100,000 rows made 10 MB of them, and the few that outlived the parse held the allocator's
    arenas). None where only the csv module reads the file as it means (a quote, a lone CR, a Unicode
    space, a field over its limit), or where any row is at fault: :func:`_parse` then says which line."""
    if b'"' in data or data.count(b"\r") != data.count(b"\r\n") or any(w in data for w in _WIDE_SPACES):
        return None
    at = len(codecs.BOM_UTF8) if data.startswith(codecs.BOM_UTF8) else 0
    if at == len(data):
        return None
    stop = data.find(b"\n", at)
    stop = len(data) if stop < 0 else stop
    table = _LampTable(path, _header(data[at:stop].decode("utf-8").split(","), path), default_profile,
                       default_spectrum)
    buf, ids = np.frombuffer(data, np.uint8), []
    at = stop + 1
    while at < len(data):
        stop = len(data) if at + CUT_BYTES >= len(data) else data.find(b"\n", at + CUT_BYTES) + 1 or len(data)
        got = table.cut(buf[at:stop])
        if got is None:
            return None
        ids.append(got)
        at = stop
    if ids:
        ids = np.sort(np.concatenate(ids))
        if (ids[1:] == ids[:-1]).any():  # a duplicate id: the csv parse names both lines
            return None
    return table.lamps()


def _cells(block: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """(k,) the bytes of cells [start, end) of ``block`` (uint8), as a fixed-width bytes array."""
    size = end - start
    w = max(int(size.max(initial=0)), 1)
    at = np.minimum(start[:, None] + np.arange(w), len(block) - 1)
    return np.where(np.arange(w) < size[:, None], block[at], 0).astype(np.uint8).view(f"S{w}")[:, 0]


class _LampTable:
    """The lamps read so far, a chunk of rows at a time. A chunk is parsed column by column; one with any
    fault is parsed again row by row (:meth:`_row`, the reference), which raises at its first bad line."""

    def __init__(self, path: Path, header: list[str], default_profile: str, default_spectrum: str):
        self.path, self.width = path, len(header)
        self.col = {c: header.index(c) for c in header}
        self.default_profile, self.default_spectrum = default_profile, default_spectrum
        self.ids: list[Strings] = []  # per chunk: no lamp keeps a Python string past the parse
        self.seen: dict[str, int] = {}  # id → its line
        self.values: list[np.ndarray] = []  # (k, 6) per chunk: x, y, z, flux × dimming, azimuth, tilt (world)
        self.profile_rows: list[np.ndarray] = []  # (k,) int32 per chunk
        self.profiles: list[Profile] = []
        self.profile_ids: dict[str, int] = {}
        self.spectra: list[str] = []
        self.spectrum_of: dict[str, str] = {}

    def add(self, chunk: list[tuple[int, list[str]]]) -> None:
        if not chunk:
            return
        got = self._columns(chunk)
        if got is None:
            rows = [self._row(line, cells) for line, cells in chunk]
            got = (np.array([r[0] for r in rows], np.float64).reshape(-1, 6), np.array([r[1] for r in rows], np.int32),
                   [r[2] for r in rows], [r[3] for r in rows])
        values, prof, ids, spectra = got
        for line_and_cells, lamp_id in zip(chunk, ids):
            self.seen[lamp_id] = line_and_cells[0]
        self.ids.append(Strings.of(ids))
        self.spectra += spectra
        self.values.append(values)
        self.profile_rows.append(prof)

    def lamps(self) -> Lamps:
        if not self.ids:
            return Lamps((), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int32), tuple(self.profiles),
                         np.zeros(0), np.zeros(0))
        a = np.concatenate(self.values)
        cols = [a[:, :3].copy(), a[:, 3].copy(), np.concatenate(self.profile_rows), a[:, 4].copy(), a[:, 5].copy()]
        for c in cols:
            c.flags.writeable = False
        spectra = () if all(sp == NEUTRAL for sp in self.spectra) else tuple(self.spectra)
        return Lamps(Strings.concat(self.ids), cols[0], cols[1], cols[2], tuple(self.profiles), cols[3], cols[4], spectra)

    def cut(self, block: np.ndarray) -> np.ndarray | None:
        """Add the rows of ``block`` (bytes,) uint8, whole lines of a CSV without quotes; their ids (k,) as
        fixed-width bytes, for the check for duplicates across blocks. None where any row is at fault."""
        nl = np.flatnonzero(block == 10)
        first, last = np.concatenate([[0], nl + 1]), np.concatenate([nl, [len(block)]])
        filled = np.zeros(len(block) + 1, np.int32)
        np.cumsum(~(_STRIPPED[block] | (block == 44)), out=filled[1:])
        keep = filled[last] > filled[first]  # a row of blank cells is no row, as in the csv parse
        first, last = first[keep], last[keep]
        if not len(first):
            return np.zeros(0, "S1")
        comma = np.flatnonzero(block == 44)
        c0 = np.searchsorted(comma, first)
        if (np.searchsorted(comma, last) - c0 != self.width - 1).any():
            return None
        cuts = comma[c0[:, None] + np.arange(self.width - 1)]
        start = np.concatenate([first[:, None], cuts + 1], axis=1)
        end = np.concatenate([cuts, last[:, None]], axis=1)
        if (end - start).max() > csv.field_size_limit():
            return None
        for step, edge in ((1, start), (-1, end)):  # strip: move each edge past the spaces next to it
            while (m := (start < end) & _STRIPPED[block[np.clip(edge - (step < 0), 0, len(block) - 1)]]).any():
                edge += step * m
        k, col = len(first), self.col

        def cells(name: str) -> np.ndarray:
            return _cells(block, start[:, col[name]], end[:, col[name]]) if name in col else np.zeros(k, "S1")

        def number(name: str, default: float | None = None) -> np.ndarray:
            raw = cells(name)
            out = np.full(k, 0.0 if default is None else default)
            given = raw != b""
            if default is None and not given.all():
                raise ValueError(name)
            out[given] = raw[given].astype(np.float64)
            return out

        def each(name: str, default: str, resolve) -> tuple[list, np.ndarray]:
            # a column's distinct cells resolved in the order of their first row, as the rows read them
            u, at, inv = np.unique(cells(name), return_index=True, return_inverse=True)
            got = [None] * len(u)
            for q in np.argsort(at, kind="stable"):
                got[q] = resolve(u[q].decode("utf-8") or default, None)
            return got, inv.ravel()
        try:
            x, y, z, tilt = number("x"), number("y"), number("z"), number("tilt_deg", 0.0)
            azimuth, dimming = number("azimuth_deg", 0.0), number("dimming", 1.0)
            prof, inv = each("profile", self.default_profile, self._profile)
            prof = np.asarray(prof, np.int32)[inv]
            spectra, inv = each("spectrum", self.default_spectrum, self._spectrum)
            raw = cells("flux_lm")
            given = raw != b""
            flux = np.zeros(k)
            flux[given] = raw[given].astype(np.float64)
            if not (np.abs(tilt) <= 90.0).all():
                return None
            for p in np.unique(prof[~given]).tolist():  # an empty flux: the file's output at the lamp's tilt
                rows = np.flatnonzero(~given & (prof == p))
                profile = self.profiles[p]
                file_lm = profile.meta.get("integrated_lm") if profile.kind == TABLE else None
                if file_lm is None:
                    return None
                tilts, t_inv = np.unique(tilt[rows], return_inverse=True)
                flux[rows] = np.array([float(file_lm) * tilt_factor(profile, t) for t in tilts])[t_inv.ravel()]
        except (ValueError, NightbakeError):  # the csv parse says which line, and what
            return None
        if not _in_range(x, y, z, flux, dimming, azimuth, tilt):
            return None
        j = col["id"]
        size = end[:, j] - start[:, j]
        if not size.all():
            return None
        offset = np.zeros(k + 1, np.int64)
        np.cumsum(size, out=offset[1:])
        self.ids.append(Strings(block[np.repeat(start[:, j] - offset[:-1], size) + np.arange(offset[-1])], offset))
        self.values.append(np.stack([x, y, z, flux * dimming, azimuth, tilt], axis=1))
        self.profile_rows.append(prof)
        self.spectra += [spectra[i] for i in inv.tolist()]
        return _cells(block, start[:, j], end[:, j])

    def _profile(self, spec: str, line: int) -> int:
        if spec not in self.profile_ids:
            self.profiles.append(resolve_profile(spec, self.path.parent, self.path, line))
            self.profile_ids[spec] = len(self.profiles) - 1
        return self.profile_ids[spec]

    def _spectrum(self, sp: str, line: int) -> str:
        if sp not in self.spectrum_of:
            self.spectrum_of[sp] = check_spectrum(sp, self.path.parent, self.path, line)
        return self.spectrum_of[sp]

    def _columns(self, chunk: list[tuple[int, list[str]]]):
        """(values (k, 6), profile indices (k,), ids, spectra) of a chunk every row of which is valid, else None."""
        if any(len(cells) != self.width for _, cells in chunk):
            return None
        cols = list(zip(*(cells for _, cells in chunk)))
        get = {c: [v.strip() for v in cols[i]] for c, i in self.col.items()}
        ids = get["id"]
        if not all(ids) or len(set(ids)) != len(ids) or any(i in self.seen for i in ids):
            return None

        def number(name: str, default: float | None = None) -> np.ndarray:
            raw = get.get(name)
            if raw is None:
                return np.full(len(ids), default, np.float64)
            return np.array([float(v) if v or default is None else default for v in raw], np.float64)
        try:
            x, y, z, tilt = number("x"), number("y"), number("z"), number("tilt_deg", 0.0)
            azimuth, dimming = number("azimuth_deg", 0.0), number("dimming", 1.0)
            lines = [line for line, _ in chunk]
            prof = np.array([self._profile(s or self.default_profile, line)
                             for s, line in zip(get.get("profile", [""] * len(ids)), lines)], np.int32)
            spectra = [self._spectrum(s or self.default_spectrum, line)
                       for s, line in zip(get.get("spectrum", [""] * len(ids)), lines)]
        except (ValueError, NightbakeError):  # the row-by-row parse says which line, and what
            return None
        flux = np.empty(len(ids))
        lumens = {}  # (profile, tilt) → the file's output at that tilt
        for k, raw in enumerate(get["flux_lm"]):
            if raw:
                try:
                    flux[k] = float(raw)
                except ValueError:
                    return None
                continue
            p = self.profiles[prof[k]]
            file_lm = p.meta.get("integrated_lm") if p.kind == TABLE else None
            if file_lm is None:
                return None
            key = (int(prof[k]), float(tilt[k]))
            if key not in lumens:
                lumens[key] = float(file_lm) * tilt_factor(p, tilt[k])
            flux[k] = lumens[key]
        if not _in_range(x, y, z, flux, dimming, azimuth, tilt):
            return None
        return np.stack([x, y, z, flux * dimming, azimuth, tilt], axis=1), prof, ids, spectra

    def _row(self, line: int, cells: list[str]) -> tuple[tuple[float, ...], int, str, str]:
        """One row, checked in full: (x, y, z, flux × dimming, azimuth, tilt), profile index, id, spectrum."""
        path = self.path
        if len(cells) != self.width:
            raise NightbakeError(f"expected {self.width} cells, found {len(cells)}", path, line)
        get = {c: cells[i].strip() for c, i in self.col.items()}
        lamp_id = get["id"]
        if not lamp_id:
            raise NightbakeError("empty lamp id", path, line)
        if lamp_id in self.seen:
            raise NightbakeError(f"duplicate lamp id {lamp_id!r} (first on line {self.seen[lamp_id]})", path, line)
        self.seen[lamp_id] = line

        def number(name: str, default: float | None = None, lo: float = -math.inf, hi: float = math.inf) -> float:
            raw = get.get(name, "")
            if raw == "" and default is not None:
                return default
            try:
                v = float(raw)
            except ValueError:
                raise NightbakeError(f"{name} = {raw!r} is not a number", path, line) from None
            if not math.isfinite(v):
                raise NightbakeError(f"{name} = {raw!r} must be finite", path, line)
            if not lo <= v <= hi:
                raise NightbakeError(f"{name} = {raw!r} must lie in [{lo:g}, {hi:g}]", path, line)
            return v

        x, y = number("x", lo=-MAX_COORD_M, hi=MAX_COORD_M), number("y", lo=-MAX_COORD_M, hi=MAX_COORD_M)
        z = number("z")
        if z <= 0:
            raise NightbakeError(f"z = {z:g}: a lamp must hang above the floor (z > 0)", path, line)
        if not Z_RANGE_M[0] <= z <= Z_RANGE_M[1]:
            raise NightbakeError(f"z = {z:g} m must lie in [{Z_RANGE_M[0]:g}, {Z_RANGE_M[1]:g}]", path, line)
        k = self._profile(get.get("profile", "") or self.default_profile, line)
        prof = self.profiles[k]
        sp = self._spectrum(get.get("spectrum", "") or self.default_spectrum, line)
        tilt = number("tilt_deg", 0.0)
        if not -90.0 <= tilt <= 90.0:
            raise NightbakeError(f"tilt_deg = {tilt:g} must lie in [-90, 90]", path, line)
        if get["flux_lm"] == "":
            file_lm = prof.meta.get("integrated_lm") if prof.kind == TABLE else None
            if file_lm is None:
                raise NightbakeError("flux_lm is empty; only lamps with a photometric file may omit it",
                                     path, line)
            flux = float(file_lm) * tilt_factor(prof, tilt)
        else:
            flux = number("flux_lm")
            if flux < 0:
                raise NightbakeError(f"flux_lm = {flux:g} must be ≥ 0", path, line)
        dimming = number("dimming", 1.0)
        if dimming < 0:
            raise NightbakeError(f"dimming = {dimming:g} must be ≥ 0 (1: full output)", path, line)
        if not flux * dimming <= MAX_FLUX_LM:
            raise NightbakeError(f"flux_lm = {flux * dimming:g} lm is more than the {MAX_FLUX_LM:g} lm float32 maps can carry",
                                 path, line)
        return (x, y, z, flux * dimming, number("azimuth_deg", 0.0, -360.0, 360.0), tilt), k, lamp_id, sp
