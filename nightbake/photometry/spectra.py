"""Lamp colour: a spectrum per lamp, reduced to the tint its light is drawn in.

Light maps stay photopic illuminance Y in lux; a lamp's colour is a factor on its share of them. The
factor is its spectrum's CIE 1931 2° tristimulus values (colour-science's colour-matching functions),
adapted with CAT02 from the view's white point to D65, in linear Rec.709 RGB, scaled to luminance 1
(``LUMA · rgb = 1``) — so a tinted view has exactly the luminance of the grey one. A colour outside
Rec.709 (low-pressure sodium's 589 nm doublet) is clipped into the gamut and scaled back to luminance 1.

A spectrum spec is a preset name (:data:`PRESETS`, colour-science's CIE illuminants and measured light
sources) or an SPD CSV file ``wavelength_nm,power`` (relative power, 5 nm or finer, over 380–780 nm;
a header line is allowed), relative to the lamps file.
"""

from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path

import numpy as np

from nightbake.core.files import check_file, read_text
from nightbake.core.imageio import LUMA
from nightbake.errors import NightbakeError

NEUTRAL = "neutral"  # the white point's own colour: grey light, as without spectra
# name → (colour-science dataset, key, what it is)
PRESETS = {
    "hps": ("illuminant", "HP1", "high-pressure sodium (CIE HP1, about 1950 K)"),
    "hps-deluxe": ("illuminant", "HP2", "colour-enhanced high-pressure sodium (CIE HP2, about 2500 K)"),
    "lps": ("light_source", "LPS", "low-pressure sodium"),
    "metal-halide": ("illuminant", "HP4", "metal halide (CIE HP4, about 4000 K)"),
    "mercury": ("light_source", "Mercury", "high-pressure mercury"),
    "fluorescent": ("illuminant", "FL2", "cool white fluorescent (CIE F2)"),
    "incandescent": ("illuminant", "A", "incandescent (CIE A, 2856 K); also gas lanterns"),
    "led-2700k": ("illuminant", "LED-B1", "phosphor-converted LED (CIE LED-B1, 2733 K)"),
    "led-3000k": ("illuminant", "LED-B2", "phosphor-converted LED (CIE LED-B2, 2998 K)"),
    "led-4000k": ("illuminant", "LED-B3", "phosphor-converted LED (CIE LED-B3, 4103 K)"),
    "led-5000k": ("illuminant", "LED-B4", "phosphor-converted LED (CIE LED-B4, 5109 K)"),
    "D65": ("illuminant", "D65", "CIE daylight D65 (a white point: no adaptation)"),
}
SPD_RANGE_NM = (380.0, 780.0)
SPD_MAX_STEP_NM = 5.0


def check_spectrum(spec: str, base: Path, where: str | Path = "spectrum", line: int | None = None) -> str:
    """A spectrum spec made canonical (a preset name, or the SPD file's absolute path, read and checked);
    errors name ``where``/``line``."""
    s = spec.strip()
    if s == NEUTRAL or s in PRESETS:
        return s
    if Path(s).suffix.lower() != ".csv":
        raise NightbakeError(f"spectrum {spec!r}: expected {NEUTRAL}, one of {', '.join(PRESETS)} "
                             "or an SPD .csv file", where, line)
    try:
        path = check_file(base / s, where, line)
    except NightbakeError as e:
        raise NightbakeError(f"spectrum {spec!r}: {e.message}", where, line) from None
    read_spd(path)
    return str(path)


def read_spd(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(wavelengths nm, relative power) of an SPD CSV; errors name the file and line."""
    wl, power = [], []
    for no, raw in enumerate(read_text(path, "utf-8-sig").splitlines(), 1):
        cells = [c.strip() for c in raw.split(",")]
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        try:
            w, p = (float(c) for c in cells)
        except ValueError:
            if not wl and no == 1:  # a header
                continue
            raise NightbakeError(f"expected two numbers `wavelength_nm,power`, found {raw.strip()!r}", path, no) from None
        if not (np.isfinite(w) and np.isfinite(p)) or p < 0:
            raise NightbakeError(f"power {p:g} at {w:g} nm must be finite and ≥ 0", path, no)
        if wl and w <= wl[-1]:
            raise NightbakeError(f"wavelength {w:g} nm does not increase", path, no)
        wl.append(w)
        power.append(p)
    wl, power = np.array(wl), np.array(power)
    if len(wl) < 2 or wl[0] > SPD_RANGE_NM[0] or wl[-1] < SPD_RANGE_NM[1]:
        raise NightbakeError(f"an SPD must cover {SPD_RANGE_NM[0]:g}–{SPD_RANGE_NM[1]:g} nm", path)
    if np.diff(wl).max() > SPD_MAX_STEP_NM:
        raise NightbakeError(f"an SPD needs samples {SPD_MAX_STEP_NM:g} nm apart or closer", path)
    if not power.any():
        raise NightbakeError("an SPD with no power", path)
    return wl, power


def slug(spec: str) -> str:
    """A file-name-safe name of a canonical spec: the preset's, or ``spd-`` and a digest of the path."""
    return spec if spec == NEUTRAL or spec in PRESETS else "spd-" + hashlib.sha256(spec.encode()).hexdigest()[:10]


def _spd(spec: str) -> tuple[np.ndarray, np.ndarray]:
    if spec in PRESETS:
        import colour

        kind, key, _ = PRESETS[spec]
        sd = (colour.SDS_ILLUMINANTS if kind == "illuminant" else colour.SDS_LIGHT_SOURCES)[key]
        return np.asarray(sd.wavelengths, np.float64), np.asarray(sd.values, np.float64)
    return read_spd(Path(spec))


def xyz(spec: str) -> np.ndarray:
    """(3,) CIE 1931 XYZ of a spectrum, normalised to Y = 1: ∫ S(λ) x̄ȳz̄(λ) dλ on the CMFs' 1 nm samples."""
    import colour

    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"]
    wl, power = _spd(spec)
    s = np.interp(cmfs.wavelengths, wl, power, left=0.0, right=0.0)  # no light outside the SPD
    v = s @ np.asarray(cmfs.values, np.float64)
    return v / v[1]


@lru_cache(maxsize=256)
def _tint(spec: str, white: str, stamp: tuple) -> tuple[float, float, float]:
    import colour

    if spec == NEUTRAL:
        return (1.0, 1.0, 1.0)
    rec709 = colour.RGB_COLOURSPACES["ITU-R BT.709"]
    d65 = colour.xy_to_XYZ(rec709.whitepoint)
    v = xyz(spec)
    if white not in (NEUTRAL, "D65"):
        v = colour.adaptation.chromatic_adaptation_VonKries(v, xyz(white), d65, transform="CAT02")
    rgb = np.maximum(np.asarray(rec709.matrix_XYZ_to_RGB) @ v, 0.0)  # out of gamut: clipped
    return tuple(float(c) for c in rgb / (LUMA @ rgb))


def tint(spec: str, white: str) -> np.ndarray:
    """(3,) linear Rec.709 RGB with luminance 1: the colour a lamp of spectrum ``spec`` lights with, seen by
    an eye adapted to ``white`` (both canonical specs)."""
    stamp = tuple((st.st_size, st.st_mtime_ns) for st in (Path(x).stat() for x in (spec, white) if x.endswith(".csv")))
    return np.array(_tint(spec, white, stamp))
