"""Stage 7, report: the EN 13201 illuminance criteria of every road, from the lamps' exact direct light.

Each road of ``[roads] file`` (core/roads.py) gets the calculation fields of EN 13201-3
(core/en13201.py): the lamps within ``ROW_REACH_M`` of the road's edge, projected on its centre
line, cut it into fields between consecutive luminaires (the stretches before the first and after
the last are fields too), each with its own spacing S. An area gets one grid over its outline.

E at a grid point is the direct illuminance of every lamp within ``r_max`` of it, E = I cos θ / d²
with the lamp's own profile towards the point, and a shadow ray per lamp and point through the
buildings: the gather estimator of direct light, evaluated at the point itself instead of averaged
over a texel. The same sum without the shadow rays is what the unoccluded L gives there; comparing
the two tells which failures the buildings cause. Glass reflections and inter-reflected light are
not counted (as in an EN 13201-3 calculation). Points under a building are left out. The criteria
are maintained values: E × ``[report] maintenance_factor``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nightbake.core import en13201
from nightbake.core.roads import Road
from nightbake.stages.bake import lamp_illuminance
from nightbake.tolerances import ABOVE_FLOOR, LAMP_GAP

ROW_REACH_M = 6.0     # a lamp this far beyond a road's edge stands in its row (pavement, front gardens)
MERGE_M = 0.5         # lamps whose projections on the road lie closer than this are one field boundary
LIT_SHARE = 0.01      # a lamp "lights" a road where it gives at least this share of the road's Ē


@dataclass
class Grid:
    """A road's calculation points (local metres), which field each belongs to, and where they lie in the
    road's own frame (a line: distance along it and offset to its left; an area: local x, y)."""

    points: np.ndarray           # (m, 2)
    field: np.ndarray            # (m,) field index
    spacings: np.ndarray         # (f,) each field's length S, m (an area: its outline's longer side)
    across: int                  # points across the road
    st: np.ndarray               # (m, 2) the points in the road's frame, m

    def frame(self, road: Road, xy: np.ndarray) -> np.ndarray:
        """(k, 2) local points ``xy`` in the road's frame."""
        import shapely

        if road.is_area:
            return np.asarray(xy, np.float64).reshape(-1, 2)
        line = shapely.LineString(road.coords)
        s = shapely.line_locate_point(line, shapely.points(xy))
        c = shapely.get_coordinates(shapely.line_interpolate_point(line, s))
        ahead = shapely.get_coordinates(shapely.line_interpolate_point(line, s + 0.01))
        behind = shapely.get_coordinates(shapely.line_interpolate_point(line, s - 0.01))
        tan = ahead - behind
        side = np.sign(tan[:, 0] * (xy[:, 1] - c[:, 1]) - tan[:, 1] * (xy[:, 0] - c[:, 0]))
        return np.stack([s, side * np.linalg.norm(xy - c, axis=1)], axis=1)


@dataclass
class RoadResult:
    road: Road
    grid: Grid
    e: np.ndarray                # (m,) maintained illuminance with the buildings' shadows, lux (NaN: under a building)
    e_free: np.ndarray           # (m,) the same without shadows (the unoccluded L), lux
    lamps: list[str] = field(default_factory=list)  # the lamps that light it, brightest first
    mf: float = 1.0

    def figures(self, free: bool = False) -> tuple[float, float, float]:
        """(Ē, E_min, U0) over the points not under a building (maintained lux, lux, ratio)."""
        e = (self.e_free if free else self.e)[np.isfinite(self.e)]
        if not len(e):
            return 0.0, 0.0, 0.0
        avg, low = float(e.mean()), float(e.min())
        return avg, low, low / avg if avg > 0 else 0.0

    def best(self, free: bool = False) -> str:
        """The best C and P classes the road meets ("C4 and P2", "P3", "none")."""
        avg, low, _ = self.figures(free)
        best = [b for b in (en13201.best_class(en13201.C_CLASSES, avg, low),
                            en13201.best_class(en13201.P_CLASSES, avg, low)) if b]
        return " and ".join(best) or "none"

    def verdict(self, free: bool = False) -> tuple[bool | None, str]:
        """(whether it meets its class — None without an illuminance class —, a sentence)."""
        avg, low, u0 = self.figures(free)
        cls = self.road.cls
        if cls is None:
            return None, f"no class given; meets {self.best(free)}"
        if cls in en13201.M_CLASSES:
            return None, f"{cls}: luminance class, not computed"
        c = en13201.CLASSES[cls]
        if en13201.meets(c, avg, low):
            return True, f"meets {cls}"
        why = [f"Ē {avg:.2f} < {c.e_avg:g} lx"] if avg < c.e_avg else []
        why += [f"Ē {avg:.2f} > {c.e_avg_max:g} lx (1.5 × class)"] if avg > c.e_avg_max else []
        why += [f"E_min {low:.2f} < {c.e_min:g} lx"] if low < c.e_min else []
        why += [f"U0 {u0:.2f} < {c.u0:.2f}"] if u0 < c.u0 else []
        return False, f"fails {cls}: {', '.join(why)}"

    @property
    def shadowed_failure(self) -> bool:
        """Fails its class, which it would meet without the buildings' shadows."""
        return self.verdict()[0] is False and self.verdict(free=True)[0] is True


def line_grid(road: Road, lamp_xy: np.ndarray) -> Grid:
    """The fields of a road line between consecutive luminaires near it (``lamp_xy`` (n, 2) local)."""
    import shapely

    line = shapely.LineString(road.coords)
    length = line.length
    s = np.zeros(0)
    if len(lamp_xy):
        pts = shapely.points(lamp_xy)
        near = shapely.distance(line, pts) <= road.width / 2 + ROW_REACH_M
        s = np.sort(shapely.line_locate_point(line, pts[near]))
    cuts = [0.0]
    for v in s:
        if MERGE_M < v < length - MERGE_M and v - cuts[-1] > MERGE_M:
            cuts.append(float(v))
    cuts.append(length)
    across = en13201.points_across(road.width, road.lanes) - road.width / 2  # left of the line is +
    along, which = [], []
    for k, (a, b) in enumerate(zip(cuts[:-1], cuts[1:])):
        d = a + en13201.points_along(b - a)
        along.append(d)
        which.append(np.full(len(d), k))
    along, which = np.concatenate(along), np.concatenate(which)
    centre = shapely.get_coordinates(shapely.line_interpolate_point(line, along))
    seg = np.diff(road.coords, axis=0)
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(seg, axis=1))]
    k = np.clip(np.searchsorted(cum, along, side="right") - 1, 0, len(seg) - 1)
    tangent = seg[k] / np.linalg.norm(seg[k], axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    points = (centre[:, None, :] + across[None, :, None] * normal[:, None, :]).reshape(-1, 2)
    st = np.stack([np.repeat(along, len(across)), np.tile(across, len(along))], axis=1)
    return Grid(points, np.repeat(which, len(across)), np.diff(cuts), len(across), st)


def area_grid(road: Road) -> Grid:
    """One field over an area: a square lattice at most 1.5 m apart (≥ 3 a side) inside its outline."""
    import shapely

    poly = shapely.Polygon(road.coords)
    x0, y0, x1, y1 = poly.bounds
    xs = x0 + en13201.points_across(x1 - x0, None)
    ys = y0 + en13201.points_across(y1 - y0, None)
    X, Y = (a.ravel() for a in np.meshgrid(xs, ys))
    inside = shapely.contains_xy(poly, X, Y)
    points = np.stack([X[inside], Y[inside]], axis=1)
    if not len(points):  # a sliver: its one point inside
        points = shapely.get_coordinates(poly.point_on_surface())
    return Grid(points, np.zeros(len(points), np.int64), np.array([max(x1 - x0, y1 - y0)]), len(xs), points)


def direct_light(lamps, device, points: np.ndarray, r_max: float,
                 counted: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Direct illuminance at floor points (m, 2) local, lux: with shadows (m,), without (m,), and each
    lamp's sum (n,) with shadows over the ``counted`` (m,) bool points (default all)."""
    from scipy.spatial import cKDTree

    m = len(points)
    if not len(lamps) or not m:
        return np.zeros(m), np.zeros(m), np.zeros(len(lamps))
    near = cKDTree(lamps.position[:, :2]).query_ball_point(points, r_max)
    pi = np.repeat(np.arange(m), [len(v) for v in near])
    li = np.fromiter((j for v in near for j in v), np.int64, len(pi))
    e = np.zeros(len(pi))
    for j in np.unique(li):
        sel = li == j
        e[sel] = lamp_illuminance(lamps, j, points[pi[sel], 0], points[pi[sel], 1], r_max)
    p = np.c_[points[pi], np.full(len(pi), ABOVE_FLOOR)]
    to_lamp = lamps.position[li] - p
    dist = np.linalg.norm(to_lamp, axis=1)
    lit = e * ~device.occluded(p, to_lamp / dist[:, None], dist * (1 - LAMP_GAP))
    keep = np.ones(m, bool) if counted is None else counted
    return np.bincount(pi, lit, m), np.bincount(pi, e, m), np.bincount(li[keep[pi]], lit[keep[pi]], len(lamps))


def under_buildings(device, points: np.ndarray) -> np.ndarray:
    """(m,) bool: a building stands over the point."""
    up = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    return device.occluded(np.c_[points, np.full(len(points), ABOVE_FLOOR)], up, np.float32(1e5))


def evaluate(road: Road, lamps, device, r_max: float, mf: float) -> RoadResult:
    """A road's grid, its maintained illuminance with and without shadows, and the lamps that light it."""
    grid = area_grid(road) if road.is_area else line_grid(road, lamps.position[:, :2])
    under = under_buildings(device, grid.points) if len(grid.points) else np.zeros(0, bool)
    e, e_free, per_lamp = direct_light(lamps, device, grid.points, r_max, counted=~under)
    e, e_free = np.where(under, np.nan, e * mf), np.where(under, np.nan, e_free * mf)
    result = RoadResult(road, grid, e, e_free, mf=mf)
    avg = result.figures()[0]
    if avg > 0:
        share = per_lamp * mf / len(grid.points)
        result.lamps = [lamps.ids[j] for j in np.argsort(-share) if share[j] >= LIT_SHARE * avg]
    return result
