"""EULUMDAT (.ldt) photometric files.

Written here rather than taken from PyPI: the ``eulumdat`` bindings have no
CPython 3.11 x86-64 wheel (the source build needs crates.io), and
``eulumdat-py`` assumes equidistant C-planes when unfolding symmetry.

Layout: 26 header lines, 6 lines per lamp set, 10 direct ratios, the C-plane
angles, the γ angles, then the intensities in cd per 1000 lm of lamp flux,
one per line, plane by plane. The stored planes depend on the symmetry
indicator Isym (Mc planes in all):

    0  no symmetry          all Mc planes
    1  about the vertical   one plane
    2  about C0–C180        C0 … C180           (Mc/2 + 1 planes)
    3  about C90–C270       C270 … C0 … C90     (Mc/2 + 1 planes, from index 3Mc/4)
    4  about both           C0 … C90            (Mc/4 + 1 planes)

candela = value × (lamp-set flux / 1000) × conversion factor. The lamp sets of
a file are alternative equipments for one distribution: the first is used
unless the profile spec picks another (``file.ldt#2``). A negative number of
lamps marks absolute photometry: the set's flux is then the luminaire's, and
no lamp flux is declared.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nightbake.core.files import read_text
from nightbake.errors import NightbakeError
from nightbake.photometry.profile import Profile, from_table, unfold_planes

SYMMETRY = {0: "none", 1: "rotational", 2: "c0", 3: "c90", 4: "quadrant"}


class _Lines:
    def __init__(self, path: Path):
        self.path = path
        self.lines = read_text(path, "latin-1").splitlines()
        self.pos = 0

    def text(self, what: str) -> str:
        if self.pos >= len(self.lines):
            raise NightbakeError(f"file ends early: expected {what} on line {self.pos + 1} (truncated file, or a "
                                 f"count in the header is wrong)", self.path, len(self.lines))
        self.pos += 1
        return self.lines[self.pos - 1].strip()

    def number(self, what: str) -> float:
        raw = self.text(what)
        try:
            v = float(raw.replace(",", "."))
        except ValueError:
            raise NightbakeError(f"{what}: {raw!r} is not a number", self.path, self.pos) from None
        if not np.isfinite(v):
            raise NightbakeError(f"{what}: {raw!r} is not finite", self.path, self.pos)
        return v

    def integer(self, what: str, lo: int = 0) -> int:
        v = self.number(what)
        if v != int(v) or v < lo:
            raise NightbakeError(f"{what} must be an integer ≥ {lo}, got {v:g}", self.path, self.pos)
        return int(v)

    def numbers(self, n: int, what: str) -> tuple[np.ndarray, int]:
        first = self.pos + 1
        return np.array([self.number(what) for _ in range(n)]), first


class LampSetError(NightbakeError):
    """The file is fine; the set asked of it is not there (the asker is the culprit)."""


def read_ldt(path: Path, lamp_set: int = 1) -> Profile:
    """Parse a EULUMDAT file into a 1-lm :class:`Profile` with the file's facts in ``meta``."""
    f = _Lines(path)
    company = f.text("the company identification")
    ityp = f.integer("type indicator Ityp")
    isym_line = f.pos + 1
    isym = f.integer("symmetry indicator Isym")
    if isym not in SYMMETRY:
        raise NightbakeError(f"symmetry indicator Isym = {isym}: must be 0..4", path, isym_line)
    mc = f.integer("number of C-planes Mc", 1)
    f.number("distance between C-planes Dc")
    ng = f.integer("number of intensities per C-plane Ng", 2)
    f.number("distance between intensities Dg")
    report, name, number, file_name, date = (f.text(w) for w in ("measurement report", "luminaire name",
                                                                  "luminaire number", "file name", "date/user"))
    dims = [f.number(w) for w in ("luminaire length", "luminaire width", "luminaire height",
                                  "luminous area length", "luminous area width", "luminous area height C0",
                                  "C90", "C180", "C270")]
    dff = f.number("downward flux fraction DFF")
    lorl = f.number("light output ratio LORL")
    conversion = f.number("conversion factor for luminous intensities")
    tilt = f.number("tilt of the luminaire during measurement")
    n_sets_line = f.pos + 1
    n_sets = f.integer("number of lamp sets", 1)
    sets = []
    for k in range(n_sets):
        n_lamps = f.number(f"lamp set {k + 1}: number of lamps")
        lamp_type = f.text(f"lamp set {k + 1}: lamp type")
        flux = f.number(f"lamp set {k + 1}: total luminous flux")
        cct = f.text(f"lamp set {k + 1}: colour temperature")
        cri = f.text(f"lamp set {k + 1}: colour rendering")
        watts = f.number(f"lamp set {k + 1}: wattage")
        sets.append(dict(n_lamps=n_lamps, type=lamp_type, flux_lm=flux, cct=cct, cri=cri, watts=watts))
    if not 1 <= lamp_set <= n_sets:
        raise LampSetError(f"lamp set {lamp_set} asked for, the file has {n_sets}", path, n_sets_line)
    chosen = sets[lamp_set - 1]
    if chosen["flux_lm"] <= 0:
        raise NightbakeError(f"lamp set {lamp_set}: flux {chosen['flux_lm']:g} lm must be > 0", path)
    f.numbers(10, "direct ratio")
    c_angles, c_line = f.numbers(mc, "C-plane angle")
    g_angles, g_line = f.numbers(ng, "γ angle")
    stored = {0: mc, 1: 1, 2: mc // 2 + 1, 3: mc // 2 + 1, 4: mc // 4 + 1}[isym]
    values, v_line = f.numbers(stored * ng, "luminous intensity")
    rest = [ln for ln in f.lines[f.pos:] if ln.strip()]
    if rest:
        raise NightbakeError(f"{len(rest)} lines after the intensity table: Mc = {mc}, Ng = {ng} and Isym = {isym} "
                             f"disagree with the data", path, f.pos + 1)
    bad = np.flatnonzero(values < 0)
    if len(bad):
        raise NightbakeError(f"negative luminous intensity {values[bad[0]]:g}", path, v_line + int(bad[0]))
    for arr, line, what in ((c_angles, c_line, "C-plane"), (g_angles, g_line, "γ")):
        dec = np.flatnonzero(np.diff(arr) <= 0)
        if len(dec):
            raise NightbakeError(f"{what} angles must increase: {arr[dec[0]]:g} then {arr[dec[0] + 1]:g}",
                                 path, line + int(dec[0]) + 1)
    if not (0.0 <= g_angles[0] and g_angles[-1] <= 180.0):  # unmeasured γ emit nothing
        raise NightbakeError(f"γ angles {g_angles[0]:g}..{g_angles[-1]:g} must lie within 0–180", path, g_line)
    # the stored planes, by index into the C-angle list
    first = {0: 0, 1: 0, 2: 0, 3: 3 * mc // 4, 4: 0}[isym]
    plane_idx = (first + np.arange(stored)) % mc
    with np.errstate(over="ignore"):  # an overflow to inf is refused with the table's other faults
        table = values.reshape(stored, ng).T * (chosen["flux_lm"] / 1000.0) * conversion  # (nγ, planes)
    try:
        phi, full = unfold_planes(c_angles[plane_idx], table, SYMMETRY[isym])
    except ValueError as e:
        raise NightbakeError(f"C-planes with Isym = {isym}: {e}", path, isym_line) from None
    absolute = bool(chosen["n_lamps"] < 0)
    meta = {"format": "EULUMDAT", "path": str(path), "company": company, "luminaire": name or path.stem,
            "manufacturer": company, "number": number, "report": report, "file_name": file_name, "date": date,
            "type_indicator": ityp, "symmetry": isym, "dimensions_mm": dims, "declared_dff": dff,
            "declared_lorl": lorl, "conversion_factor": conversion, "measurement_tilt": tilt,
            "lamp_sets": sets, "lamp_set": lamp_set, "absolute": absolute,
            "declared_lm": None if absolute else chosen["flux_lm"], "input_watts": chosen["watts"],
            "angles": f"{mc} C-planes ({stored} stored) × {ng} γ"}
    try:
        prof = from_table(path.name if lamp_set == 1 else f"{path.name}#{lamp_set}", g_angles, phi, full, meta)
    except ValueError as e:
        raise NightbakeError(str(e), path, v_line) from None
    if not prof.meta["integrated_lm"] > 0:
        raise NightbakeError("the intensity table emits no light (all zero)", path, v_line)
    return prof
