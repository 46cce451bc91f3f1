"""IES LM-63 photometric files (1991, 1995, 2002, 2019 editions), type C photometry.

The candela table is unfolded to the full sphere of C-planes (0..360°) from
any of the horizontal symmetries LM-63 allows: a single plane (rotational
symmetry), 0–90 (quadrant), 0–180 and 90–270 (bilateral), 0–360 (none).
Vertical angles may span 0–90, 90–180 or 0–180; outside them I = 0.
Candela = value × candela multiplier × ballast factor (× the ballast-lamp
factor of the 1991/1995 editions). ``lumens per lamp = -1`` marks absolute
photometry: there is no declared lamp flux.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from nightbake.core.files import check_file, read_text
from nightbake.errors import NightbakeError
from nightbake.photometry.profile import Profile, from_table, unfold_planes

_NUMBER = re.compile(r"[^\s,]+")


class _Tokens:
    """Numbers after the TILT line, each with its 1-based line number."""

    def __init__(self, lines: list[str], first_line: int, path: Path):
        self.items: list[tuple[str, int]] = []
        for no, line in enumerate(lines, start=first_line):
            self.items += [(tok, no) for tok in _NUMBER.findall(line)]
        self.pos = 0
        self.path = path
        self.last_line = first_line + len(lines) - 1

    def take(self, n: int, what: str) -> tuple[np.ndarray, list[int]]:
        if self.pos + n > len(self.items):
            have = len(self.items) - self.pos
            raise NightbakeError(f"file ends early: expected {n} values for {what}, found {have} "
                                 f"(truncated file, or a count in the header is wrong)", self.path, self.last_line)
        chunk = self.items[self.pos:self.pos + n]
        self.pos += n
        values = np.empty(n)
        for k, (tok, line) in enumerate(chunk):
            try:
                values[k] = float(tok)
            except ValueError:
                raise NightbakeError(f"{what}: {tok!r} is not a number", self.path, line) from None
            if not np.isfinite(values[k]):
                raise NightbakeError(f"{what}: {tok!r} is not finite", self.path, line)
        return values, [line for _, line in chunk]

    def line(self) -> int:
        return self.items[self.pos][1] if self.pos < len(self.items) else self.last_line


def read_ies(path: Path) -> Profile:
    """Parse an LM-63 file into a 1-lm :class:`Profile` with the file's facts in ``meta``."""
    lines = read_text(path, "latin-1").splitlines()
    if not lines:
        raise NightbakeError("empty file", path, 1)
    first = lines[0].strip().upper()
    edition = "1986"
    if first.startswith("IESNA:LM-63-") or first.startswith("IES:LM-63-"):
        edition = first.rsplit("-", 1)[-1]
    elif first.startswith("IESNA91"):
        edition = "1991"
    keywords: dict[str, str] = {}
    tilt_at = None
    last_key = None
    for no, line in enumerate(lines):
        s = line.strip()
        if s.upper().startswith("TILT"):
            tilt_at = no
            break
        m = re.match(r"\[(\w+)\]\s*(.*)", s)
        if m:
            key, value = m.group(1).upper(), m.group(2).strip()
            if key == "MORE" and last_key:
                keywords[last_key] += " " + value
            else:
                keywords[key] = value
                last_key = key
    if tilt_at is None:
        raise NightbakeError("no TILT= line: not an IES LM-63 file", path)
    tilt_spec = lines[tilt_at].split("=", 1)[1].strip() if "=" in lines[tilt_at] else ""
    tokens = _Tokens(lines[tilt_at + 1:], tilt_at + 2, path)
    tilt = None
    if tilt_spec.upper() == "INCLUDE":
        tilt = _read_tilt(tokens, path)
    elif tilt_spec.upper() != "NONE":
        tilt_file = path.parent / tilt_spec
        if not tilt_file.exists():
            raise NightbakeError(f"TILT={tilt_spec}: tilt file not found ({tilt_file})", path, tilt_at + 1)
        tilt_file = check_file(tilt_file, path, tilt_at + 1, "tilt file")
        tilt = _read_tilt(_Tokens(read_text(tilt_file, "latin-1").splitlines(), 1, tilt_file), tilt_file)

    head_line = tokens.line()
    head, _ = tokens.take(10, "the photometric header (lamps, lumens, multiplier, angles, type, units, size)")
    n_lamps, lumens, multiplier, n_v, n_h, ptype, units = head[:7]
    if ptype != 1:
        name = {2: "B", 3: "A"}.get(int(ptype), str(ptype))
        raise NightbakeError(f"photometric type {name}: only type C (roadway and area luminaires) is supported",
                             path, head_line)
    if n_v < 2 or n_h < 1 or n_v != int(n_v) or n_h != int(n_h):
        raise NightbakeError(f"bad angle counts: {n_v:g} vertical, {n_h:g} horizontal", path, head_line)
    if multiplier <= 0:
        raise NightbakeError(f"candela multiplier {multiplier:g} must be > 0", path, head_line)
    ballast, _ = tokens.take(3, "ballast factor, ballast-lamp factor / future use, input watts")
    factor = ballast[0] * (ballast[1] if edition in ("1986", "1991", "1995") and ballast[1] > 0 else 1.0)
    v, v_lines = tokens.take(int(n_v), "vertical angles")
    h, h_lines = tokens.take(int(n_h), "horizontal angles")
    cd, cd_lines = tokens.take(int(n_v) * int(n_h), "candela values")
    if tokens.pos < len(tokens.items):
        raise NightbakeError(f"{len(tokens.items) - tokens.pos} numbers after the candela table: the angle "
                             f"counts in the header ({int(n_v)} × {int(n_h)}) disagree with the data",
                             path, tokens.line())
    _check_increasing(v, v_lines, "vertical angles", path)
    _check_increasing(h, h_lines, "horizontal angles", path)
    if not ((v[0] in (0.0, 90.0)) and (v[-1] in (90.0, 180.0))):
        raise NightbakeError(f"vertical angles {v[0]:g}..{v[-1]:g}: type C needs 0–90, 90–180 or 0–180",
                             path, v_lines[0])
    neg = np.flatnonzero(cd < 0)
    if len(neg):
        raise NightbakeError(f"negative candela value {cd[neg[0]]:g}", path, cd_lines[neg[0]])
    with np.errstate(over="ignore"):  # an overflow to inf is refused with the table's other faults
        table = cd.reshape(int(n_h), int(n_v)).T * multiplier * factor  # (nθ, nφ_file)
    phi, full = unfold_horizontal(h, table, path, h_lines[0])
    declared = None if lumens < 0 else float(n_lamps * lumens)
    meta = {"format": f"IES LM-63-{edition}", "path": str(path), "keywords": keywords,
            "declared_lm": declared, "absolute": bool(lumens < 0), "n_lamps": int(n_lamps), "input_watts": ballast[2],
            "candela_multiplier": multiplier, "ballast_factor": ballast[0], "tilt": tilt,
            "luminaire": keywords.get("LUMINAIRE") or keywords.get("LUMCAT") or path.stem,
            "manufacturer": keywords.get("MANUFAC", ""), "angles": f"{len(v)} vertical × {len(h)} horizontal"}
    try:
        prof = from_table(path.name, v, phi, full, meta)
    except ValueError as e:
        raise NightbakeError(str(e), path, cd_lines[0]) from None
    if not prof.meta["integrated_lm"] > 0:
        raise NightbakeError("the candela table emits no light (all zero)", path, cd_lines[0])
    return prof


def unfold_horizontal(h: np.ndarray, table: np.ndarray, path: Path, line: int) -> tuple[np.ndarray, np.ndarray]:
    """Expand the file's horizontal planes to φ ∈ [0, 360] by the symmetry their range implies."""
    lo, hi = h[0], h[-1]
    if len(h) == 1:
        symmetry = "rotational"
    elif lo == 0 and hi == 90:
        symmetry = "quadrant"
    elif lo == 0 and hi == 180:
        symmetry = "c0"
    elif lo == 90 and hi == 270:
        symmetry = "c90"
    elif lo == 0 and 180 < hi <= 360:
        symmetry = "none"
    else:
        raise NightbakeError(f"horizontal angles {lo:g}..{hi:g}: LM-63 allows 0, 0–90, 0–180, 90–270 or 0–360",
                             path, line)
    try:
        return unfold_planes(h, table, symmetry)
    except ValueError as e:
        raise NightbakeError(f"horizontal angles: {e}", path, line) from None


def _check_increasing(a: np.ndarray, lines: list[int], what: str, path: Path) -> None:
    bad = np.flatnonzero(np.diff(a) <= 0)
    if len(bad):
        raise NightbakeError(f"{what} must increase: {a[bad[0]]:g} then {a[bad[0] + 1]:g}", path, lines[bad[0] + 1])


def _read_tilt(tokens: _Tokens, path: Path) -> dict:
    geometry, _ = tokens.take(1, "TILT lamp-to-luminaire geometry")
    n, _ = tokens.take(1, "TILT number of angle/factor pairs")
    if n[0] < 1 or n[0] != int(n[0]):
        raise NightbakeError(f"TILT: bad number of pairs {n[0]:g}", path, tokens.line())
    angles, lines = tokens.take(int(n[0]), "TILT angles")
    factors, flines = tokens.take(int(n[0]), "TILT multiplying factors")
    _check_increasing(angles, lines, "TILT angles", path)
    if np.any(factors < 0):
        raise NightbakeError("TILT: negative multiplying factor", path, flines[int(np.argmax(factors < 0))])
    return {"geometry": int(geometry[0]), "angles": angles.tolist(), "factors": factors.tolist()}


def tilt_factor(profile: Profile, tilt_deg: float) -> float:
    """Lamp output factor at a luminaire tilt from a TILT table (1 without one)."""
    t = profile.meta.get("tilt")
    if not t:
        return 1.0
    return float(np.interp(abs(tilt_deg), t["angles"], t["factors"]))
