"""Validity keys: what every product depends on, in one place.

A key is a digest of exactly the inputs a product is made from; a product whose
recorded key matches (and whose files are intact) is reused, any other is made
again. Nothing else decides staleness.

========================  ====================================================
product                   depends on
========================  ====================================================
prepared geometry         the mesh's content, the facade texel, the origin, the
                          format version (not the lamps)
floor albedo              orthophoto and night photo contents, [floor] bounds,
                          [night] threshold, the origin
domain, lamp grid         the lamps' ids and positions, the reach and margins of
                          the maps, the floor bounds, the buildings (geometry key)
L, its facade twin        per lamp a *signature* (position, flux, orientation,
                          profile content); the map's *base* (grid, reach, the
                          OpenCL device)
a lamp's photon maps      trace settings, geometry key, the materials the tracer
                          reads, the OpenCL device (platform, device, driver: a
                          kernel's low bits are its compiler's), the lamp's id
                          (its random key), position,
                          orientation and profile content — not its flux: maps
                          are linear in flux, a flux change rescales them
I                         the computed lamps (keys and flux scales), its grid,
                          the geometry key
a view                    the camera file, [compose], the materials, and the
                          hashes of the maps it reads
========================  ====================================================

Input files are keyed by their path relative to the scene folder; their sha256
is recomputed only when size or mtime changed.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np

from nightbake.core.lamps import Lamps
from nightbake.errors import NightbakeError
from nightbake.photometry import Profile
from nightbake.store.manifest import InputRecord, sha256_file, sha256_json

KEY_CHARS = 24  # hex digits of a per-lamp key (96 bits: no collision in any city)


def digest(data) -> str:
    """The key of a JSON-able document."""
    return sha256_json(data)


class InputFiles:
    """sha256 of input files by path relative to the scene folder, re-hashed only when changed."""

    def __init__(self, root: Path, records: dict[str, InputRecord]):
        self.root, self.records = root, records

    def rel(self, path: Path) -> str:
        return os.path.relpath(Path(path).resolve(), self.root.resolve()).replace(os.sep, "/")

    def sha256(self, path: Path, role: str) -> str:
        from nightbake.errors import NightbakeError

        rel = self.rel(path)
        try:
            st = os.stat(path)
        except OSError as e:
            raise NightbakeError(f"cannot read input ({e.strerror})", path) from None
        rec = self.records.get(rel)
        if rec is None or rec.size != st.st_size or rec.mtime_ns != st.st_mtime_ns:
            try:
                sha = sha256_file(Path(path))
            except OSError as e:
                raise NightbakeError(f"cannot read input ({e.strerror})", path) from None
            rec = InputRecord(str(path), st.st_size, st.st_mtime_ns, sha, rec.roles if rec else [])
            self.records[rel] = rec
        if role not in rec.roles:
            rec.roles = sorted({*rec.roles, role})
        return rec.sha256


# ----------------------------------------------------------------------------- lamps

def profile_digest(p: Profile) -> str:
    """The content of a 1-lm profile: its kind, exponent and tables (not the file's name or path)."""
    h = hashlib.sha256(np.array([p.kind, p.exponent], np.float64).tobytes())
    for a in (p.theta, p.phi, p.candela):
        if a is not None:
            h.update(np.ascontiguousarray(a, np.float64).tobytes())
    return h.hexdigest()


class LampDigests(Mapping[str, str]):
    """Lamp id → its key of KEY_CHARS hex digits: the digest of ``context`` and the lamp's id, profile
    content, position and orientation (and ``with_flux``, its flux), made when a lamp's is first asked
    for (a trace of 32 lamps of a city of 100,000 makes 32, where all took 0.32 s) and held as
    KEY_CHARS / 2 bytes a lamp in the lamps' order (a dict of strings takes 110 bytes a lamp)."""

    def __init__(self, lamps: Lamps, context: str, with_flux: bool):
        self.lamps, self._context, self._with_flux = lamps, context.encode(), with_flux
        self._profiles = [profile_digest(p).encode() for p in lamps.profiles]
        # zeroed pages are mapped when first written: a city's rows take memory as their keys are made
        self._raw = np.zeros((len(lamps), KEY_CHARS // 2), np.uint8)
        self._made = np.zeros(len(lamps), bool)

    def make(self, rows) -> LampDigests:
        """Make the keys of rows ``rows`` (k,) not made yet, at once (a lamp at a time costs twice as much)."""
        rows = np.asarray(rows, np.int64).ravel()
        rows = rows[~self._made[rows]]
        if len(rows):
            lamps = self.lamps
            cols = [lamps.position[rows], lamps.azimuth_deg[rows, None], lamps.tilt_deg[rows, None]]
            data = np.ascontiguousarray(np.concatenate(cols + [lamps.flux[rows, None]] * self._with_flux, 1), np.float64)
            made = []
            for lamp_id, prof, row in zip(lamps.ids.take(rows), lamps.profile_index[rows].tolist(), data):
                h = hashlib.sha256(self._context)
                h.update(lamp_id.encode("utf-8") + b"\0" + self._profiles[prof] + row.tobytes())
                made.append(h.digest()[:KEY_CHARS // 2])
            self._raw[rows] = np.frombuffer(b"".join(made), np.uint8).reshape(len(rows), -1)
            self._made[rows] = True
        return self

    def of_rows(self, base: str, rows) -> str:
        """The key of ``base`` and the lamps of rows ``rows`` (k,), in that order: a digest of their keys'
        bytes, one call for a tile's lamps (each lamp's key already holds its id)."""
        rows = np.asarray(rows, np.int64).ravel()
        self.make(rows)
        h = hashlib.sha256(base.encode())
        h.update(self._raw[rows].tobytes())
        return h.hexdigest()

    def at(self, k: int) -> str:
        """The key of row ``k``."""
        if not self._made[k]:
            self.make([k])
        return self._raw[k].tobytes().hex()

    def __getitem__(self, lamp_id: str) -> str:
        try:
            return self.at(self.lamps.index_of(lamp_id))
        except NightbakeError:
            raise KeyError(lamp_id) from None

    def __iter__(self) -> Iterator[str]:
        return iter(self.lamps.ids)

    def __len__(self) -> int:
        return len(self.lamps)


def lamp_keys(lamps: Lamps, trace_context: str) -> LampDigests:
    """Per lamp, the key of its photon maps: ``trace_context`` (see :func:`trace_context`) and the lamp's
    id (its random key), position, orientation and profile content — not its flux."""
    return LampDigests(lamps, trace_context, with_flux=False)


def aerial_signatures(lamps: Lamps) -> LampDigests:
    """Per lamp, everything its aerial pattern depends on: position, flux, orientation, profile content
    (all made at once: the tiles' keys ask for every lamp's)."""
    return LampDigests(lamps, "aerial", with_flux=True).make(np.arange(len(lamps)))


def trace_context(settings: dict, geometry: str, materials: dict, device: str) -> str:
    """The part of every lamp's photon-map key that the scene sets: the trace settings the scene uses
    (:meth:`TraceSettings.relevant`), the geometry, the materials the tracer reads
    (:meth:`TraceSettings.materials_read`), and the OpenCL device the kernels run on
    (:func:`nightbake.device.runtime.identity`)."""
    return digest({"trace": settings, "geometry": geometry, "materials": materials, "device": device})


# ----------------------------------------------------------------------------- scene products

def geometry_key(mesh_sha: str | None, facade_texel_m: float, origin, version: int, tile_m: float | None) -> str:
    return digest({"mesh": mesh_sha, "facade_texel_m": facade_texel_m, "origin": list(origin), "format": version,
                   "tile_m": tile_m})


def albedo_key(ortho_sha: str | None, night_sha: str | None, bounds, dark_threshold: float | None,
               origin) -> str:
    return digest({"orthophoto": ortho_sha, "night": night_sha, "bounds": bounds, "dark_threshold": dark_threshold,
                   "origin": list(origin)})


def domain_key(lamps: Lamps, geometry: str, reach: list[float], bounds, origin, cell_m: float) -> str:
    """Domain and lamp grid: the lamps' ids and positions (not their light), reach, bounds, buildings."""
    pos = hashlib.sha256(np.ascontiguousarray(lamps.position[:, :2], np.float64).tobytes())
    pos.update("\0".join(lamps.ids).encode("utf-8"))
    return digest({"lamps": pos.hexdigest(), "geometry": geometry, "reach": reach, "bounds": bounds,
                   "origin": list(origin), "cell_m": cell_m})


def improved_key(shares: list[tuple[str, str, float]], grid: dict, geometry: str, facade_level: int,
                 tile: int) -> str:
    """I: the computed lamps as (id, key, flux scale), sorted, its grid, its tiles and the geometry."""
    return digest({"lamps": sorted(shares), "grid": grid, "geometry": geometry, "facade_level": facade_level,
                   "tile": tile})
