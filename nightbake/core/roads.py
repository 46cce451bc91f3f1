"""The roads of a scene (``[roads] file``): a GeoJSON FeatureCollection in world coordinates.

A feature is a road's centre line (LineString; a MultiLineString gives one road per part) or an area
(Polygon: a square, a pavement). Properties, all optional but a line's width:

- ``name``: what the report calls it (default: ``road N``, N the feature's position in the file);
- ``class``: its EN 13201 lighting class (``P1``–``P6``, ``C0``–``C5``, ``M1``–``M6``); none: the
  report gives the best class it meets;
- ``width`` (m) and ``lanes``: a line's carriageway; a line needs one of them (width = lanes × 3.25 m);
  lanes default to round(width / 3.25);
- ``kind``: ``carriageway`` (lines: three grid points per lane) or ``footway`` (lines and areas: points
  at most 1.5 m apart across).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nightbake.core.en13201 import CLASSES, M_CLASSES
from nightbake.core.files import read_text
from nightbake.errors import NightbakeError

LANE_M = 3.25
KINDS = ("carriageway", "footway")


@dataclass(frozen=True)
class Road:
    """One road: a centre line (``width`` > 0) or an area (``width`` 0), in the local frame."""

    name: str
    cls: str | None
    kind: str              # carriageway | footway
    coords: np.ndarray     # (k, 2) m: the centre line, or the area's outer ring
    width: float           # m; 0 for an area
    lanes: int | None      # a carriageway's lanes

    @property
    def is_area(self) -> bool:
        return self.width == 0.0


def load_roads(path: Path, origin: np.ndarray) -> list[Road]:
    """Parse and check a roads GeoJSON; errors name the file, the feature and what is wrong."""
    text = read_text(path, "utf-8-sig")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise NightbakeError(f"not JSON: {e.msg}", path, e.lineno) from None
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection" or not isinstance(doc.get("features"), list):
        raise NightbakeError("expected a GeoJSON FeatureCollection", path)
    roads = []
    for k, f in enumerate(doc["features"]):
        where = f"feature {k}"
        if not isinstance(f, dict) or not isinstance(f.get("geometry"), dict):
            raise NightbakeError(f"{where}: not a GeoJSON feature with a geometry", path)
        props = f.get("properties") or {}
        name = str(props.get("name") or f"road {k}")
        where = f"{where} ({name})"
        cls = props.get("class") or None
        if cls is not None and cls not in CLASSES and cls not in M_CLASSES:
            raise NightbakeError(f"{where}: class {cls!r} is not an EN 13201-2 class (P1–P6, C0–C5, M1–M6)", path)
        kind = props.get("kind") or "carriageway"
        if kind not in KINDS:
            raise NightbakeError(f"{where}: kind {kind!r}: choose {' or '.join(KINDS)}", path)
        g = f["geometry"]
        parts = {"LineString": lambda c: [c], "MultiLineString": lambda c: c,
                 "Polygon": lambda c: [c[0]] if c else []}.get(g.get("type"))
        if parts is None:
            raise NightbakeError(f"{where}: geometry {g.get('type')!r}: expected LineString, MultiLineString "
                                 "or Polygon", path)
        area = g["type"] == "Polygon"
        width, lanes = (0.0, None) if area else _width(props, where, path)
        for part in parts(g.get("coordinates") or []):
            xy = _coords(part, where, path) - np.asarray(origin)[:2]
            if len(xy) < (4 if area else 2) or (not area and _length(xy) <= 0):
                raise NightbakeError(f"{where}: too few distinct points", path)
            roads.append(Road(name, cls, "footway" if area else kind, xy, width,
                              None if kind == "footway" or area else lanes))
    return roads


def _width(props: dict, where: str, path: Path) -> tuple[float, int]:
    def number(key: str) -> float | None:
        v = props.get(key)
        if v is None or v == "":
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise NightbakeError(f"{where}: {key} = {v!r} must be a positive number", path)
        return float(v)

    width, lanes = number("width"), number("lanes")
    if lanes is not None and lanes != int(lanes):
        raise NightbakeError(f"{where}: lanes = {lanes:g} must be a whole number", path)
    if width is None and lanes is None:
        raise NightbakeError(f"{where}: a road line needs a width (m) or lanes", path)
    width = width if width is not None else lanes * LANE_M
    return width, int(lanes) if lanes is not None else max(1, round(width / LANE_M))


def _coords(c, where: str, path: Path) -> np.ndarray:
    try:
        xy = np.array(c, np.float64)[:, :2]
    except (ValueError, TypeError, IndexError):
        raise NightbakeError(f"{where}: coordinates are not a list of [x, y] positions", path) from None
    if not np.isfinite(xy).all():
        raise NightbakeError(f"{where}: coordinates must be finite", path)
    keep = np.r_[True, np.any(np.diff(xy, axis=0) != 0, axis=1)]  # repeated points say nothing
    return xy[keep]


def _length(xy: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())
