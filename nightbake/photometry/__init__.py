"""Lamp photometry: profile specs → :class:`Profile` objects, and their key figures.

A spec is ``isotropic``, ``cosine:N`` or the path of an IES LM-63 / EULUMDAT
file relative to the lamps file; ``file.ldt#2`` picks a EULUMDAT file's second
lamp set.
"""

from __future__ import annotations

import math
from pathlib import Path

from nightbake.core.files import check_file
from nightbake.errors import NightbakeError
from nightbake.photometry.ldt import LampSetError
from nightbake.photometry.profile import (COSINE, ISOTROPIC, TABLE, Profile, cosine, direction_angles,
                                          isotropic, world_to_local)

__all__ = ["Profile", "ISOTROPIC", "COSINE", "TABLE", "resolve_profile", "direction_angles", "world_to_local"]

# a file replaced in place (same path, new size or mtime) is read again
_FILE_CACHE: dict[tuple[Path, int, int, int], Profile] = {}


def resolve_profile(spec: str, base: Path, where: str | Path = "profile", line: int | None = None) -> Profile:
    """Turn a profile spec into a 1-lm :class:`Profile`; errors name ``where``/``line``."""
    s = spec.strip()
    if s == "isotropic":
        return isotropic()
    if s.startswith("cosine:"):
        try:
            n = float(s.split(":", 1)[1])
        except ValueError:
            n = math.nan
        if not (math.isfinite(n) and 0.0 <= n <= 10000.0):
            raise NightbakeError(f"profile {spec!r}: cosine:N needs 0 ≤ N ≤ 10000", where, line)
        return cosine(n)
    name, _, set_no = s.partition("#")
    if Path(name).suffix.lower() not in (".ies", ".ldt"):
        raise NightbakeError(f"profile {spec!r}: expected isotropic, cosine:N or an .ies/.ldt file", where, line)
    try:
        path = check_file(base / name, where, line)
    except NightbakeError as e:
        raise NightbakeError(f"profile {spec!r}: {e.message}", where, line) from None
    if set_no and (not set_no.isdigit() or int(set_no) < 1 or path.suffix.lower() != ".ldt"):
        raise NightbakeError(f"profile {spec!r}: '#N' picks lamp set N ≥ 1 of an .ldt file", where, line)
    st = path.stat()
    key = (path, int(set_no or 1), st.st_size, st.st_mtime_ns)
    if key not in _FILE_CACHE:
        try:
            _FILE_CACHE[key] = load_file(path, key[1])
        except LampSetError as e:
            raise NightbakeError(f"profile {spec!r}: {e.message} ({path.name})", where, line) from None
    return _FILE_CACHE[key]


def load_file(path: Path, lamp_set: int = 1) -> Profile:
    """Read an IES LM-63 or EULUMDAT file into a 1-lm profile (metadata in ``meta``)."""
    if path.suffix.lower() == ".ies":
        from nightbake.photometry.ies import read_ies
        return read_ies(path)
    from nightbake.photometry.ldt import read_ldt
    return read_ldt(path, lamp_set)


def summary(profile: Profile) -> dict:
    """Key figures of a luminaire (JSON-able).

    ``declared_lm``: the lamps' flux the file declares (None for absolute photometry);
    ``integrated_lm``: the luminaire's output, the integral of its intensity table;
    ``lor``: integrated / declared (1 for absolute photometry);
    ``downward_fraction``: share of the output below the horizon;
    ``ulr``: upward light ratio, share of the output above the horizon;
    ``ulor``: upward light output ratio, upward flux / lamp flux (= ulr × lor).
    """
    integrated = float(profile.meta.get("integrated_lm", 1.0)) if profile.kind == TABLE else 1.0
    declared = profile.meta.get("declared_lm") if profile.kind == TABLE else None
    down = profile.flux_between(0.0, math.pi / 2)
    up = profile.flux_between(math.pi / 2, math.pi)
    total = down + up
    lor = integrated / declared if declared else 1.0
    ulr = up / total
    keys = ("format", "luminaire", "manufacturer", "angles", "input_watts", "absolute", "lamp_set",
            "declared_lorl", "declared_dff")
    return {"name": profile.name, **{k: profile.meta[k] for k in keys if k in profile.meta},
            "declared_lm": declared, "integrated_lm": integrated, "lor": lor,
            "downward_fraction": down / total, "ulr": ulr, "ulor": ulr * lor,
            "peak_cd_per_klm": float(profile.candela.max() * 1000.0) if profile.kind == TABLE else None}
