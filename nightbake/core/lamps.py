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

import csv
import hashlib
import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from nightbake.core.budget import MAX_COORD_M
from nightbake.core.files import read_text
from nightbake.errors import NightbakeError
from nightbake.photometry import TABLE, Profile, resolve_profile, world_to_local
from nightbake.photometry.ies import tilt_factor
from nightbake.photometry.spectra import NEUTRAL, check_spectrum

REQUIRED = ("id", "x", "y", "z", "flux_lm")
# what float32 maps can carry: E = Φ I/Φ cos θ / d² stays far below 3e38 lux at these limits
Z_RANGE_M = (1e-4, 1e5)
MAX_FLUX_LM = 1e12     # a thousand of the brightest searchlights ever built
OPTIONAL = ("profile", "azimuth_deg", "tilt_deg", "dimming", "spectrum")


@dataclass(frozen=True)
class Lamps:
    """n lamps in the local frame (world - origin)."""

    ids: tuple[str, ...]
    position: np.ndarray       # (n, 3) float64, m
    flux: np.ndarray           # (n,) float64, lm (dimming applied)
    profile_index: np.ndarray  # (n,) int32 into ``profiles``
    profiles: tuple[Profile, ...]
    azimuth_deg: np.ndarray    # (n,) float64
    tilt_deg: np.ndarray       # (n,) float64
    spectrum: tuple[str, ...] = ()  # (n,) canonical spectrum specs (spectra.check_spectrum); () all neutral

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

    @cached_property
    def _row_of(self) -> dict[str, int]:
        return {lamp_id: i for i, lamp_id in enumerate(self.ids)}

    def index_of(self, lamp_id: str) -> int:
        try:
            return self._row_of[lamp_id]
        except KeyError:
            raise NightbakeError(f"no lamp with id {lamp_id!r}") from None

    def intensity(self, i: int, d_world: np.ndarray) -> np.ndarray:
        """Candela of lamp ``i`` toward (..., 3) world directions."""
        d_local = np.einsum("ij,...j->...i", self.rotation[i], d_world)
        return self.flux[i] * self.profiles[self.profile_index[i]].intensity_dir(d_local)

    def subset(self, idx: np.ndarray) -> Lamps:
        idx = np.asarray(idx, dtype=np.int64)
        return Lamps(tuple(self.ids[i] for i in idx), self.position[idx], self.flux[idx],
                     self.profile_index[idx], self.profiles, self.azimuth_deg[idx], self.tilt_deg[idx],
                     tuple(self.spectra[i] for i in idx))

    def select(self, lamp_ids) -> Lamps:
        """The lamps of these ids, in that order."""
        return self.subset([self.index_of(i) for i in lamp_ids])

    @property
    def spectra(self) -> tuple[str, ...]:
        """(n,) each lamp's canonical spectrum spec."""
        return self.spectrum or (NEUTRAL,) * len(self)

    @staticmethod
    def empty() -> Lamps:
        z = np.zeros(0)
        return Lamps((), np.zeros((0, 3)), z, np.zeros(0, np.int32), (), z, z)


def _csv_rows(text: str, path: Path):
    """(line, cells) of each CSV row; a malformed row (an unclosed quote) is an error naming its line."""
    reader = csv.reader(text.splitlines(), strict=True)
    while True:
        try:
            cells = next(reader)
        except StopIteration:
            return
        except csv.Error as e:
            raise NightbakeError(f"malformed CSV: {e}", path, reader.line_num) from None
        yield reader.line_num, cells


def load_lamps(path: Path, origin: np.ndarray, default_profile: str, default_spectrum: str = NEUTRAL) -> Lamps:
    """Parse and validate the lamps CSV; errors name the file and line."""
    text = read_text(path, "utf-8-sig")
    rows_of = _csv_rows(text, path)
    try:
        header = [h.strip() for h in next(rows_of)[1]]
    except StopIteration:
        raise NightbakeError("empty file (expected a header id,x,y,z,flux_lm)", path, 1) from None
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise NightbakeError(f"header lacks column(s) {', '.join(missing)} (need {','.join(REQUIRED)})", path, 1)
    unknown = [c for c in header if c not in REQUIRED + OPTIONAL]
    if unknown:
        raise NightbakeError(f"unknown column {unknown[0]!r} (known: {', '.join(REQUIRED + OPTIONAL)})", path, 1)
    if len(set(header)) != len(header):
        raise NightbakeError("duplicate column in header", path, 1)
    col = {c: header.index(c) for c in header}

    ids: list[str] = []
    seen: dict[str, int] = {}
    rows: list[tuple[float, ...]] = []
    profile_of_row: list[int] = []
    profiles: list[Profile] = []
    profile_ids: dict[str, int] = {}
    spectra: list[str] = []
    spectrum_of: dict[str, str] = {}
    for line, cells in rows_of:
        if not cells or all(not c.strip() for c in cells):
            continue
        if len(cells) != len(header):
            raise NightbakeError(f"expected {len(header)} cells, found {len(cells)}", path, line)
        get = {c: cells[i].strip() for c, i in col.items()}
        lamp_id = get["id"]
        if not lamp_id:
            raise NightbakeError("empty lamp id", path, line)
        if lamp_id in seen:
            raise NightbakeError(f"duplicate lamp id {lamp_id!r} (first on line {seen[lamp_id]})", path, line)
        seen[lamp_id] = line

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
        spec = get.get("profile", "") or default_profile
        if spec not in profile_ids:
            profile_ids[spec] = len(profiles)
            profiles.append(resolve_profile(spec, path.parent, path, line))
        prof = profiles[profile_ids[spec]]
        sp = get.get("spectrum", "") or default_spectrum
        if sp not in spectrum_of:
            spectrum_of[sp] = check_spectrum(sp, path.parent, path, line)
        spectra.append(spectrum_of[sp])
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
        ids.append(lamp_id)
        rows.append((x - origin[0], y - origin[1], z, flux * dimming, number("azimuth_deg", 0.0, -360.0, 360.0), tilt))
        profile_of_row.append(profile_ids[spec])

    if not ids:
        return Lamps((), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int32), tuple(profiles),
                     np.zeros(0), np.zeros(0))
    a = np.array(rows, dtype=np.float64)
    return Lamps(tuple(ids), a[:, :3].copy(), a[:, 3].copy(), np.array(profile_of_row, np.int32),
                 tuple(profiles), a[:, 4].copy(), a[:, 5].copy(), tuple(spectra))
