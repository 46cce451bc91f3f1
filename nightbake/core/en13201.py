"""EN 13201 road lighting: the calculation grids of part 3 and the lighting classes of part 2.

Grids (EN 13201-3:2015, §7.2 and §7.3, illuminance): a field between two consecutive luminaires
(spacing S) has N points along the road, spaced D = S/N, the first at D/2 from the field's start;
N = 10 for S ≤ 30 m, else the smallest integer with D ≤ 3 m. Across a carriageway, three points per
lane at W_L/6, W_L/2 and 5 W_L/6 from the lane's edge (the points of part 3's luminance grid, which
the illuminance of carriageways shares here); across an area (a footway, a square), n ≥ 3 points spaced
d = W/n ≤ 1.5 m, the first at d/2 from the edge.

Classes (EN 13201-2:2015, tables 1, 2 and 3): maintained values, which the report gets by
multiplying the computed (new) illuminance by the maintenance factor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MAX_D_LONG_M = 3.0
FEW_POINTS = 10            # N for S ≤ 30 m
SHORT_FIELD_M = 30.0
MAX_D_ACROSS_M = 1.5
MIN_ACROSS = 3


@dataclass(frozen=True)
class Criteria:
    """What a class asks: maintained average illuminance Ē ≥ ``e_avg`` (and ≤ ``e_avg_max`` where
    set: P classes), E_min ≥ ``e_min``, U0 = E_min / Ē ≥ ``u0`` (lux, lux, ratio)."""

    e_avg: float
    e_min: float = 0.0
    u0: float = 0.0
    e_avg_max: float = math.inf


# EN 13201-2 table 3 (P classes; Ē must not exceed 1.5 × the class's Ē, the table's note) and
# table 2 (C classes, U0 ≥ 0.40), best first
P_CLASSES = {name: Criteria(e, m, 0.0, 1.5 * e) for name, e, m in
             [("P1", 15.0, 3.0), ("P2", 10.0, 2.0), ("P3", 7.5, 1.5), ("P4", 5.0, 1.0), ("P5", 3.0, 0.6),
              ("P6", 2.0, 0.4)]}
C_CLASSES = {name: Criteria(e, 0.0, 0.40) for name, e in
             [("C0", 50.0), ("C1", 30.0), ("C2", 20.0), ("C3", 15.0), ("C4", 10.0), ("C5", 7.5)]}
# EN 13201-2 table 1: L̄ (cd/m²), U0, Ul, fTI (%) — luminance classes, not computed by nightbake
M_CLASSES = {"M1": (2.0, 0.40, 0.70, 10), "M2": (1.5, 0.40, 0.70, 10), "M3": (1.0, 0.40, 0.60, 15),
             "M4": (0.75, 0.40, 0.60, 15), "M5": (0.50, 0.35, 0.40, 15), "M6": (0.30, 0.35, 0.40, 20)}
CLASSES = {**P_CLASSES, **C_CLASSES}


def points_along(length: float) -> np.ndarray:
    """(N,) distances of a field's points from its start (m), for a field of ``length`` S."""
    if length <= 0:
        return np.zeros(0)
    n = FEW_POINTS if length <= SHORT_FIELD_M else math.ceil(length / MAX_D_LONG_M - 1e-9)
    d = length / n
    return d / 2 + d * np.arange(n)


def points_across(width: float, lanes: int | None) -> np.ndarray:
    """(n,) distances of the points from the left edge (m): three per lane (``lanes`` ≥ 1), or, for an
    area (``lanes`` None), n ≥ 3 points at most 1.5 m apart."""
    if lanes is not None:
        w = width / lanes
        return (np.arange(lanes)[:, None] * w + w * np.array([1 / 6, 1 / 2, 5 / 6])[None]).ravel()
    n = max(MIN_ACROSS, math.ceil(width / MAX_D_ACROSS_M - 1e-9))
    d = width / n
    return d / 2 + d * np.arange(n)


def meets(c: Criteria, e_avg: float, e_min: float, cap: bool = True) -> bool:
    """Whether maintained Ē and E_min (lux) meet a class; ``cap``: with the P classes' Ē ≤ 1.5 × class."""
    u0 = e_min / e_avg if e_avg > 0 else 0.0
    return e_avg >= c.e_avg and e_min >= c.e_min and u0 >= c.u0 and (not cap or e_avg <= c.e_avg_max)


def best_class(family: dict[str, Criteria], e_avg: float, e_min: float) -> str | None:
    """The best class of a family (P or C) whose minima maintained Ē and E_min meet, or None (a road
    brighter than 1.5 × a P class's Ē still "meets" it here: the cap is a limit for a declared class)."""
    return next((name for name, c in family.items() if meets(c, e_avg, e_min, cap=False)), None)
