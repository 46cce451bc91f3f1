"""Stage 3, trace: photons per lamp into floor and facade photon maps (paper §3.3).

Per lamp, N photons leave the luminaire with directions drawn from its
profile (kernels/photons.cl: ``emit``), are traced through the buildings BVH
and the floor within the lamp's reach — a vertical cylinder of radius r_max,
the same influence radius as L — (``trace``), and the diffuse hits are
splatted with a constant-radius kernel into

- the lamp's **floor photon map**: a square slot around the lamp, aligned to
  the improved-map grid so that it mips down onto it exactly, and
- its **facade photon map**: the texels of the facade atlases within reach,
  kept sparse. A group of lamps reads only those atlases (:class:`Neighbourhood`).

Both hold illuminance in lux. Energies are summed as 64-bit integers of a
per-lamp quantum, so the maps are bit-identical whatever the batching.
Every photon's fate is booked: floor, facades, absorbed (glass transmission,
surfaces hit from behind, the specular depth limit), escaped (upward, nothing
in reach) and outside (downward, leaving the reach: the paper's ~2 %).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field

import numpy as np

from nightbake.core import budget, bvh as bvh_mod
from nightbake.core.atlas import AtlasSelection, AtlasSet
from nightbake.device.runtime import Deferred, runtime
from nightbake.device.facades import BlockCharts, FacadeTexels, Surfaces
from nightbake.device.floor import FloorMasks
from nightbake.device.rays import DeviceScene
from nightbake.config import PhotonsTable
from nightbake.core.geometry import GLASS
from nightbake.core.imageio import LUMA
from nightbake.core.lamps import Lamps
from nightbake.photometry.profile import COSINE, DEFENSIVE, ISOTROPIC, pack
from nightbake.core.raster import Grid
from nightbake.stages.preprocess import Prepared
from nightbake.store.tiles import TiledMap
from nightbake.core.shadows import Receivers, bin_tiles, shadow_polygons
from nightbake.device.contract import (BLOCK, FLOOR_SLOTS, LANES, LEDGER, LEDGER_ENERGIES, MAX_EDGES, PHOTON_SCENE,
                                       SHADOW_TILE, struct)
from nightbake.tolerances import MIN_QUANTUM

LEDGER_GROUP = 4096      # photons per partial sum of the ledger on the device
CHUNK = 1 << 20          # photons of one lamp traced together; fixed, so results never depend on it
BATCH_PHOTONS = 1 << 21  # photons per kernel launch (several lamps share a launch)
HEADROOM = 2.0**61       # integer sums stay below 2^63 with a factor 4 to spare
GROUP_LAMPS = 32         # lamps computed together when photons do not set the group size


@dataclass(frozen=True)
class TraceSettings:
    """What a trace depends on (resolved from [photons], [aerial] and [improve])."""

    photons: int
    floor_texel_m: float
    facade_texel_m: float
    splat_radius_m: float
    diffuse_bounces: int
    specular_depth: int
    seed: int
    r_max_m: float
    improve_texel_m: float
    direct: str = "gather"     # "gather" (per texel) or "photons" (the paper's estimator)
    gather_samples: int = 4    # sub-texel points per texel of the gather (a square number)
    gather_edge: int = 16      # points of the texels a shadow edge crosses (0: none)

    @classmethod
    def from_tables(cls, p: PhotonsTable, r_max: float, improve_texel: float) -> TraceSettings:
        return cls(p.per_lamp, p.floor_texel_m, p.facade_texel_m, p.splat_radius_m, p.diffuse_bounces,
                   p.specular_depth, p.seed, r_max, improve_texel, p.direct, p.gather_samples, p.gather_edge_samples)

    def traces_photons(self, has_glass: bool) -> bool:
        """Photons are traced only for what the scene needs: all light when they are the direct
        estimator, else glass reflections and diffuse bounces (none in a scene without either)."""
        return self.direct == "photons" or self.diffuse_bounces > 0 or (has_glass and self.specular_depth > 0)

    def lamps_per_group(self, has_glass: bool) -> int:
        """Lamps computed together: enough photons for a full launch, at most GROUP_LAMPS."""
        if not self.traces_photons(has_glass):
            return GROUP_LAMPS
        return max(1, min(GROUP_LAMPS, BATCH_PHOTONS // max(self.photons, 1)))

    def describe(self, has_glass: bool) -> str:
        """What computing a lamp means with these settings, in a few words."""
        if self.direct == "photons":
            return f"{self.photons:,} photons each"
        extra = [w for w, on in (("glass", has_glass and self.specular_depth),
                                 (f"{self.diffuse_bounces} bounces", self.diffuse_bounces)) if on]
        photons = f", {self.photons:,} photons each for {' and '.join(extra)}" if extra else ""
        edge = f" ({self.gather_edge} where shadow edges cross)" if self.gather_edge else ""
        return f"direct light gathered, {self.gather_samples} points a texel{edge}{photons}"

    def relevant(self, has_glass: bool) -> dict:
        """The settings a lamp's maps depend on in a scene with (or without) glass: photon settings only
        when photons are traced, gather settings only when direct light is gathered (so changing a
        setting the scene does not use keeps every cached lamp)."""
        d = asdict(self)
        if not self.traces_photons(has_glass):
            for k in ("photons", "seed", "specular_depth", "diffuse_bounces"):
                d.pop(k)
        elif not has_glass:
            d.pop("specular_depth")
        if self.direct != "gather":
            d.pop("gather_samples"), d.pop("gather_edge")
        return d

    def materials_read(self, has_glass: bool, floor: object, facade: float, roof: float, glass_ior: float) -> dict:
        """The materials a lamp's maps depend on: reflectances only when photons bounce, the glass index
        only when photons meet glass (direct light does not depend on either)."""
        out = {}
        if self.traces_photons(has_glass) and self.diffuse_bounces > 0:
            out.update(floor=floor, facade=facade, roof=roof)
        if has_glass and self.specular_depth > 0 and self.traces_photons(has_glass):
            out["glass_ior"] = glass_ior
        return out

    @property
    def margin_m(self) -> float:
        """Slot margin beyond the reach: the splat radius plus two texels of binning."""
        return self.splat_radius_m + 2 * self.floor_texel_m

    @property
    def slot_coarse(self) -> int:
        """Improved-map texels along a floor slot: the reach and the margin, snapped outward."""
        return math.ceil(2 * (self.r_max_m + self.margin_m) / self.improve_texel_m) + 1

    @property
    def splat_texels(self) -> int:
        """Half-width of the splat footprint in floor texels."""
        return math.ceil(self.splat_radius_m / self.floor_texel_m)

    @property
    def slot_side(self) -> int:
        """Floor texels along a floor slot."""
        return self.slot_coarse * round(self.improve_texel_m / self.floor_texel_m)

    def slot_origin(self, xy: np.ndarray) -> np.ndarray:
        """(n, 2) lower-left corners of the lamps' floor slots, on the improved-map grid."""
        t = self.improve_texel_m
        return np.floor((np.asarray(xy, np.float64) - self.r_max_m - self.margin_m) / t) * t


def gather_pattern(n: int) -> np.ndarray:
    """(n, 2) float32 sub-texel points of the gather, in texel units: one point in each cell of a
    k × k grid (n = k²), sheared so that no two points share a row or a column of the n × n grid
    (a rotated grid): straight shadow edges of any direction, axis-aligned ones included, cut the
    points in n + 1 ways, not k + 1. k = 1 is the texel centre."""
    k = math.isqrt(n)
    if k * k != n:
        raise ValueError(f"gather_samples = {n} is not a square number")
    i, j = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    x = (i + (j + 0.5) / k) / k
    y = (j + (k - 1 - i + 0.5) / k) / k
    return np.stack([x.ravel(), y.ravel()], axis=1).astype(np.float32)


@dataclass(frozen=True)
class Reach:
    """The buildings' triangles within reach of some lamps (:meth:`PhotonTracer.reach`), on the device."""

    tri: np.ndarray       # (k,) int64 ascending: the scene's triangles, which the kernels number 0 … k-1
    dev: DeviceScene      # their BVH
    tri_normal: object    # their normals and materials

    @property
    def bvh(self) -> list:
        """The BVH arguments of the kernels."""
        return [self.dev.nodes, self.dev.tris, np.int32(self.dev.n_nodes)]


@dataclass(frozen=True)
class Neighbourhood:
    """All a group of lamps can reach (:meth:`PhotonTracer.neighbourhood`): the triangles and the facade
    atlases."""

    scene: Reach          # the triangles
    sel: AtlasSelection   # the atlases, numbered from 0 (their flat indices map back with ``sel.flat``)
    texels: FacadeTexels  # their texels on the device
    splat: list           # the splat kernel's buffers: by the triangles in reach, then the atlases'


@dataclass(frozen=True)
class FacadeLayout:
    """Where a group of lamps keeps its facade maps: for lamp i, the texel rectangles of the charts
    in its reach, one after another (``chart_local[i, c]``: start of chart c's rectangle, -1 when
    out of reach), lamp after lamp (lamp i's texels start at ``start[i]``)."""

    chart_local: np.ndarray  # (n_lamps, n_charts) int64
    reach: tuple             # per lamp, the chart indices in reach
    start: np.ndarray        # (n_lamps + 1,) int64

    @property
    def size(self) -> int:
        return int(self.start[-1])

    @property
    def n_charts(self) -> int:
        return self.chart_local.shape[1]

    @classmethod
    def of(cls, tx: FacadeTexels, lamps: Lamps, r_max: float) -> FacadeLayout:
        """The charts (of ``tx``) in each lamp's reach (photons may land on any of them: bounces, glass)."""
        rects = tx.atlases.chart_rect
        nl = len(lamps)
        local = np.full((nl, max(len(rects), 1)), -1, np.int64)
        pt, charts = tx.chart_grid.pairs_in_reach(lamps.position[:, :2], r_max)
        cut = np.searchsorted(pt, np.arange(nl + 1))
        reach = tuple(charts[cut[i]:cut[i + 1]] for i in range(nl))
        start = np.zeros(nl + 1, np.int64)
        for i, charts in enumerate(reach):
            sizes = rects[charts, 3].astype(np.int64) * rects[charts, 4]
            local[i, charts] = start[i] + np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
            start[i + 1] = start[i] + int(sizes.sum())
        return cls(local, reach, start)

    def lamp_of_texel(self, per_lamp: np.ndarray) -> np.ndarray:
        """(size,) a per-lamp value spread over each lamp's texels."""
        return np.repeat(per_lamp, np.diff(self.start)) if self.size else np.zeros(1)

    def sparse(self, a: AtlasSet, values: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Each lamp's nonzero facade texels as (flat atlas index (k,) int64, lux (k,) float32)."""
        nz = np.flatnonzero(values[:self.size])
        lamp = np.searchsorted(self.start, nz, side="right") - 1
        # the (lamp, chart) rectangles lie one after another: which one holds each texel
        pair_lamp = np.concatenate([np.full(len(c), i) for i, c in enumerate(self.reach)] + [np.zeros(0, np.int64)])
        pair_chart = np.concatenate(list(self.reach) + [np.zeros(0, np.int64)]).astype(np.int64)
        first = self.chart_local[pair_lamp, pair_chart]
        k = np.searchsorted(first, nz, side="right") - 1
        c = pair_chart[k]
        at, rx, ry, rw = (a.chart_rect[c, j].astype(np.int64) for j in range(4))
        off = nz - first[k]
        idx = a.offset[at] + (ry + off // rw) * a.width[at].astype(np.int64) + rx + off % rw
        val = values[nz].astype(np.float64)
        # a photon may land in another chart's rectangle: sum each lamp's entries per texel
        order = np.lexsort((idx, lamp))
        lamp, idx, val = lamp[order], idx[order], val[order]
        starts = np.flatnonzero(np.concatenate([[True], (lamp[1:] != lamp[:-1]) | (idx[1:] != idx[:-1])])) \
            if len(idx) else np.zeros(0, np.int64)
        val = np.add.reduceat(val, starts) if len(starts) else val
        lamp, idx = lamp[starts], idx[starts]
        cut = np.searchsorted(lamp, np.arange(len(self.reach) + 1))
        return [(idx[cut[i]:cut[i + 1]], val[cut[i]:cut[i + 1]].astype(np.float32)) for i in range(len(self.reach))]


def merge_sparse(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Two sparse facade maps summed: (flat texels, lux), each texel once, sorted."""
    idx = np.concatenate([a[0], b[0]])
    if not len(idx):
        return idx, np.zeros(0, np.float32)
    idx, inv = np.unique(idx, return_inverse=True)
    return idx, np.bincount(inv, weights=np.concatenate([a[1], b[1]]).astype(np.float64)).astype(np.float32)


@dataclass
class LampPhotons:
    """The accurate solution of one lamp."""

    lamp_id: str
    floor: np.ndarray            # (side, side) float32 lux
    floor_grid: Grid             # where the slot lies (local metres)
    facade_index: np.ndarray     # (k,) int64 texels of the scene's flat atlas array
    facade_value: np.ndarray     # (k,) float32 lux
    stats: dict = field(default_factory=dict)


class PhotonTracer:
    """The kernels of the trace over one prepared scene: each group of lamps takes the triangles and the
    atlases within its reach to the device (:meth:`neighbourhood`), not the city's."""

    def __init__(self, prepared: Prepared, settings: TraceSettings, albedo: TiledMap | None = None,
                 floor_albedo: float = 0.2, facade_albedo: float = 0.35, roof_albedo: float = -1.0,
                 glass_ior: float = 1.5, masks: FloorMasks | None = None):
        buildings, atlases = prepared.buildings, prepared.atlases
        self.b, self.atlases, self.near, self.s = buildings, atlases, prepared.near, settings
        self.rt = runtime()
        rt = self.rt
        self.chart_grid = BlockCharts(atlases, prepared.near)
        r_t = settings.splat_radius_m / settings.facade_texel_m
        self.facade_kernel = (math.ceil(r_t), 1.0 / r_t**2)
        self.pattern = rt.to_device(gather_pattern(settings.gather_samples))
        self.edge_pattern = rt.to_device(gather_pattern(max(settings.gather_edge, 1)))
        self.floor_image = albedo  # the floor reflectance (RGB, read per tile); None: floor_albedo everywhere
        g = albedo.grid if albedo is not None else Grid(0.0, 0.0, 1.0, 0, 0)
        # the fields of PhotonScene (nightbake/device/contract.py) but the albedo window and store_direct,
        # which each launch sets
        self.scene = dict(seed=settings.seed, r_max=settings.r_max_m, ax0=g.x0, ay0=g.y0,
                          atx=g.texel, aty=g.texel_y, floor_albedo=floor_albedo,
                          facade_albedo=facade_albedo, roof_albedo=roof_albedo, glass_ior=glass_ior,
                          specular_depth=settings.specular_depth, diffuse_bounces=settings.diffuse_bounces)
        self.z_top = prepared.index.z_max
        self.masks = masks if masks is not None else FloorMasks(self.near, settings.floor_texel_m,
                                                                settings.splat_radius_m)
        self.has_glass = bool(len(buildings) and (buildings.material == GLASS).any())

    @property
    def traces_photons(self) -> bool:
        return self.s.traces_photons(self.has_glass)

    def describe(self) -> str:
        return self.s.describe(self.has_glass)

    def neighbourhood(self, lamps: Lamps) -> Neighbourhood:
        """The triangles and the facade atlases within reach of the lamps, on the device: all that their
        gather and their photons read (a photon leaving its lamp's reach is not followed). The triangles
        are those of the blocks meeting a lamp's floor slot; a hit does not depend on which others the BVH
        holds (kernels/nightbake.h: ``closest_hit``), so a lamp's maps do not depend on its group."""
        rt, a = self.rt, self.atlases
        charts = self.chart_grid.pairs_in_reach(lamps.position[:, :2], self.s.r_max_m)[1]
        sel = a.select(np.unique(a.chart_rect[charts, 0]))
        local = sel.atlases
        scene = self.reach(lamps.position[:, :2], sel.triangles)
        tx = FacadeTexels(self.b.subset(sel.triangles), local)
        budget.require(local.n_texels, "facade texels within reach", f"{len(lamps)} lamps at a time with [aerial] "
                       f"r_max_m = {self.s.r_max_m:g} and [photons] facade_texel_m = {self.s.facade_texel_m:g}",
                       budget.BYTES_PER_ATLAS_TEXEL, "lower [aerial] r_max_m or raise [photons] facade_texel_m")
        if not self.traces_photons:
            return Neighbourhood(scene, sel, tx, [])
        # the facade splat's normalisers (chart-aware kernel sums; each depends on its own atlas only)
        norm = rt.empty((max(local.n_texels, 1),), np.float32)
        if local.n_texels:
            texel_atlas = np.repeat(np.arange(local.n_atlases, dtype=np.int32), np.diff(local.offset))
            rt.launch(rt.kernel("photons", "facade_normaliser"), (local.n_texels,), np.int64(local.n_texels),
                      rt.to_device(texel_atlas), tx.width, rt.to_device(local.height.astype(np.int32)), tx.offset,
                      tx.chart, np.int32(self.facade_kernel[0]), np.float32(self.facade_kernel[1]), norm)
        # the splat reads these by the triangle a photon hit: charts of the atlases in reach, else -1
        tri = scene.tri
        tri_chart = np.full(max(len(tri), 1), -1, np.int32)
        tri_chart[np.searchsorted(tri, sel.triangles)] = local.tri_chart
        return Neighbourhood(scene, sel, tx, [
            rt.to_device(a.tri_uv[tri].astype(np.float32).ravel()), rt.to_device(tri_chart),
            rt.to_device(a.tri_texel_area[tri].astype(np.float32)), tx.width, tx.offset, tx.chart, tx.chart_rect,
            norm])

    def reach(self, xy: np.ndarray, also: np.ndarray) -> Reach:
        """The triangles of the blocks that meet the floor slots of lamps at ``xy`` (n, 2), and ``also``."""
        s = self.s
        corner = s.slot_origin(xy)
        tri = np.union1d(self.near.in_boxes(np.c_[corner, corner + s.slot_side * s.floor_texel_m]), also)
        sub = self.b.subset(tri)
        return Reach(tri, DeviceScene(bvh_mod.build(sub.triangles) if len(tri) else None, sub.triangles),
                     Surfaces(sub).tri_normal)

    # ------------------------------------------------------------------ per-lamp setup
    @staticmethod
    def max_weight_ratio(lamps: Lamps) -> np.ndarray:
        """(n,) bound on I/pdf over directions (a photon carries at most flux/N times this)."""
        ratio = np.ones(len(lamps.profiles))
        for k, prof in enumerate(lamps.profiles):
            if prof.kind == ISOTROPIC:
                continue
            if prof.kind == COSINE:
                ratio[k] = 1.0 / (1.0 - DEFENSIVE)
                continue
            t = prof.table
            cd = prof.candela
            corner = np.maximum.reduce([cd[:-1, :-1], cd[1:, :-1], cd[:-1, 1:], cd[1:, 1:]])
            pdf = (1 - DEFENSIVE) * t.cell_prob / t.cell_solid_angle() + DEFENSIVE / (4 * math.pi)
            ratio[k] = float((corner / pdf).max())
        return ratio[lamps.profile_index] * 1.01

    # ------------------------------------------------------------------ tracing
    def lamps_per_group(self) -> int:
        return self.s.lamps_per_group(self.has_glass)

    def trace(self, lamps: Lamps, progress: Callable[[int], None] | None = None) -> Iterator[LampPhotons]:
        """The accurate solution of every lamp of ``lamps``; yields one result per lamp, in order.

        Lamps go in groups; the host prepares a group (shadow polygons, blocks) while the device
        computes the one before."""
        per_group = self.lamps_per_group()
        s = self.s
        self.check(len(lamps), min(per_group, len(lamps)))
        self.masks.prefetch(np.rint(s.slot_origin(lamps.position[:, :2]) / s.floor_texel_m).astype(np.int64),
                            s.slot_side)
        pending = None
        for start in range(0, len(lamps) + per_group, per_group):
            idx = np.arange(start, min(len(lamps), start + per_group))
            job = self._start_group(lamps.subset(idx)) if len(idx) else None
            if pending is not None:
                yield from self._finish_group(*pending)
                if progress:
                    progress(len(pending[0]))
            pending = job
            if job is None:
                break

    def check(self, n_lamps: int, group: int) -> None:
        """Refuse a trace whose slots cannot be held or indexed, or whose rays would take days."""
        s, side = self.s, self.s.slot_side
        photons = s.photons * (1 + s.diffuse_bounces) if self.traces_photons else 0
        budget.require(group * side**2, "floor-slot texels", f"[photons] floor_texel_m = {s.floor_texel_m:g} "
                       f"(slots of {side}² texels to reach [aerial] r_max_m = {s.r_max_m:g}, {group} lamps at a time)",
                       budget.BYTES_PER_SLOT_TEXEL,
                       "raise [photons] floor_texel_m or lower [aerial] r_max_m")
        budget.require(n_lamps * (photons + side**2 * (s.gather_samples + s.gather_edge)), "rays",
                       f"[photons] per_lamp = {s.photons} and the slots of {side}² texels for {n_lamps} lamps", 0,
                       "lower [photons] per_lamp or raise [photons] floor_texel_m", limit=budget.MAX_RAYS)

    def _start_group(self, lamps: Lamps) -> tuple:
        """Queue a group's work: the gathers run on the device behind whatever is queued (the host goes
        on), photons are traced at once. Returns what :meth:`_finish_group` needs."""
        s = self.s
        origin = s.slot_origin(lamps.position[:, :2])
        slot_idx = np.rint(origin / s.floor_texel_m).astype(np.int64)
        near = self.neighbourhood(lamps)
        gather = (self._gather_floor(lamps, slot_idx, near), self._gather_facade(lamps, near)) \
            if s.direct == "gather" else None
        photons = None
        if self.traces_photons:
            layout = FacadeLayout.of(near.texels, lamps, s.r_max_m)
            photons = (layout, *self._photons(lamps, slot_idx, layout, near, store_direct=s.direct == "photons"))
        return lamps, origin, near, gather, photons

    def _finish_group(self, lamps: Lamps, origin: np.ndarray, near: Neighbourhood, gather, photons
                      ) -> Iterator[LampPhotons]:
        s = self.s
        nl, side = len(lamps), s.slot_side
        area = s.floor_texel_m**2
        floor = np.zeros((nl, side, side), np.float32)
        facades = [(np.zeros(0, np.int64), np.zeros(0, np.float32))] * nl  # per lamp: flat texels, lux
        gathered = np.zeros((nl, 2))
        ledger = np.zeros((nl, len(LEDGER_ENERGIES)))
        counts = np.zeros((nl, 2), np.int64)
        if gather is not None:
            floor += gather[0].result()
            facades = gather[1].result()
            gathered[:, 0] = floor.sum(axis=(1, 2), dtype=np.float64) * area
            gathered[:, 1] = [near.texels.flux(*f) for f in facades]
        if photons is not None:
            layout, p_floor, p_facade, ledger, counts = photons
            floor += p_floor
            facades = [merge_sparse(a, b) for a, b in zip(facades, layout.sparse(near.sel.atlases, p_facade))]
        for i, (idx, val) in enumerate(facades):
            grid = Grid(float(origin[i, 0]), float(origin[i, 1]), s.floor_texel_m, side, side)
            stats = {"estimator": s.direct, "photons": int(s.photons) if photons is not None else 0,
                     **{name: float(v) for name, v in zip(LEDGER_ENERGIES, ledger[i])},
                     "floor": float(floor[i].sum(dtype=np.float64) * area),
                     "facades": near.texels.flux(idx, val) if photons is not None else float(gathered[i, 1]),
                     "gathered_floor": float(gathered[i, 0]), "gathered_facades": float(gathered[i, 1]),
                     "photons_on_floor": int(counts[i, 0]), "photons_on_facades": int(counts[i, 1]),
                     "flux_lm": float(lamps.flux[i])}
            yield LampPhotons(lamps.ids[i], floor[i], grid, near.sel.flat(idx), val, stats)

    def floor_shadows(self, lamps: Lamps, slot_idx: np.ndarray) -> Receivers:
        """The shadow polygons of the buildings on each lamp's floor slot (slot texel frame)."""
        s = self.s
        t, side = s.floor_texel_m, s.slot_side
        near = [self.near.near(q[0], q[1], s.r_max_m, z_below=q[2]) for q in lamps.position]
        lamp_of = np.repeat(np.arange(len(lamps)), [len(k) for k in near])
        k = np.concatenate(near + [np.zeros(0, np.int64)])
        to_2d = np.zeros((len(k), 2, 4))
        to_2d[:, 0, 0] = to_2d[:, 1, 1] = 1.0 / t
        to_2d[:, :, 3] = -slot_idx[lamp_of]
        up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (len(k), 3))
        edges, box, pair = shadow_polygons(self.b.triangles[k], lamps.position[lamp_of], up, np.zeros(len(k)), to_2d)
        n = len(lamps)
        return bin_tiles(box, lamp_of[pair], np.full(n, side), np.full(n, side), edges)

    def _gather_floor(self, lamps: Lamps, slot_idx: np.ndarray, near: Neighbourhood, raster: bool = True
                      ) -> Deferred:
        """(n, side, side) float32 lux of direct light gathered on the lamps' floor slots (deferred);
        visibility from the shadow polygons (``raster``) or from shadow rays through the BVH."""
        rt, s = self.rt, self.s
        nl, side = len(lamps), s.slot_side
        state = np.stack([self.masks.state(int(x), int(y), side) for x, y in slot_idx])
        shadows = self.floor_shadows(lamps, slot_idx) if raster else None
        poly = [np.zeros((1, MAX_EDGES, 4), np.float32), np.zeros(2, np.int32), np.zeros(1, np.int32)] \
            if shadows is None else [shadows.edges, shadows.tile_start, shadows.tile_poly]
        out, edge = rt.empty((nl, side, side), np.float32), rt.empty((nl, side, side), np.uint8)
        slots = struct(FLOOR_SLOTS, n_slots=nl, side=side, texel=s.floor_texel_m, r_max=s.r_max_m, z_top=self.z_top,
                       raster=raster, tiles_x=-(-side // SHADOW_TILE))
        floor_args = [slots, rt.to_device(slot_idx.astype(np.int32)), near.scene.tri_normal, rt.to_device(state),
                      *(rt.to_device(a) for a in poly)]
        lamp_args = [*self._lamp_args(lamps)[:3], *self._profile_args(lamps)]
        bvh = near.scene.bvh
        blocks = -(-side // BLOCK)
        rt.launch(rt.kernel("gather", "gather_floor"), (blocks, blocks, nl), *floor_args, *lamp_args,
                  np.int32(s.gather_samples), self.pattern, np.int32(s.gather_edge), *bvh, out, edge)
        if s.gather_edge:
            rt.launch(rt.kernel("gather", "gather_floor_edges"), (side, side, nl), *floor_args, *lamp_args,
                      np.int32(s.gather_edge), self.edge_pattern, *bvh, out, edge)
        return rt.fetch(out, (nl, side, side), np.float32)

    def _gather_facade(self, lamps: Lamps, near: Neighbourhood) -> Deferred:
        """Each lamp's direct light gathered on the facade texels (of ``near``) it may light (deferred): a list
        of (flat texels (k,) int64, lux (k,) float32) per lamp, in the order of its blocks."""
        rt, s, tx = self.rt, self.s, near.texels
        rows, lamp = tx.lit_pairs(lamps, s.r_max_m)
        blk = tx.blocks[0][rows]
        n = len(blk)
        out, edge = rt.empty((max(LANES * n, 1),), np.float32), rt.empty((max(LANES * n, 1),), np.uint8)
        if n:
            blocks = rt.to_device(np.concatenate([lamp[:, None], blk], axis=1).astype(np.int32))
            lamp_args = [*self._lamp_args(lamps)[:3], *self._profile_args(lamps)]
            bvh = near.scene.bvh
            rt.launch(rt.kernel("gather", "gather_facade"), (n,), np.int32(n), blocks, np.float32(s.r_max_m),
                      np.float32(s.facade_texel_m), *lamp_args, np.int32(s.gather_samples), self.pattern,
                      np.int32(s.gather_edge), *bvh, tx.tri_normal, *tx.bufs, out, edge)
            if s.gather_edge:
                rt.launch(rt.kernel("gather", "gather_facade_edges"), (LANES * n,), np.int32(n), blocks,
                          np.float32(s.r_max_m), *lamp_args, np.int32(s.gather_edge), self.edge_pattern, *bvh,
                          tx.tri_normal, *tx.bufs, out, edge)
        idx = tx.block_texels(blk).ravel()

        def per_lamp(val: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
            lit = np.flatnonzero(val[:LANES * n] > 0)  # only texels the chart owns carry light
            cut = np.searchsorted(np.repeat(lamp, LANES)[lit], np.arange(len(lamps) + 1))
            return [(idx[lit[cut[i]:cut[i + 1]]], val[lit[cut[i]:cut[i + 1]]]) for i in range(len(lamps))]

        return rt.fetch(out, (max(LANES * n, 1),), np.float32, per_lamp)

    def _photons(self, lamps: Lamps, slot_idx: np.ndarray, layout: FacadeLayout, near: Neighbourhood,
                 store_direct: bool):
        """Photon maps of the lamps: floor (n, side, side) and facades (layout.size,) float32 lux, the
        ledger (n, len(LEDGER_ENERGIES)) lm and the photons stored on floor and facades (n, 2)."""
        rt, s, n_ph = self.rt, self.s, self.s.photons
        nl = len(lamps)
        D = 1 + s.diffuse_bounces
        side = s.slot_side
        floor_area = s.floor_texel_m**2
        facade_area = 0.5 * s.facade_texel_m**2  # xatlas charts stretch a little; stay on the safe side
        w_max = lamps.flux / n_ph * self.max_weight_ratio(lamps)
        q = np.maximum(n_ph * D * w_max / min(floor_area, facade_area) / HEADROOM, MIN_QUANTUM)
        lamp_bufs, prof_bufs = self._lamp_args(lamps), self._profile_args(lamps)
        inv_q = rt.to_device((1.0 / q).astype(np.float64))

        # free-floor masks and splat normalisers of the slots (1 = inside a building)
        parts = [self.masks.slot(int(x), int(y), side) for x, y in slot_idx]
        mask = rt.to_device(np.stack([m for m, _ in parts]))
        norm = rt.to_device(np.stack([n for _, n in parts]))
        slot_buf = rt.to_device(slot_idx.astype(np.int32))
        floor_acc = rt.zeros((nl, side, side), np.int64)
        facade_acc = rt.zeros((max(layout.size, 1),), np.int64)

        n_led = len(LEDGER)
        ledger_sum = np.zeros((nl, n_led), np.int64)
        k_trace = rt.kernel("photons", "emit_trace")
        k_bin, k_facade = rt.kernel("photons", "bin_floor"), rt.kernel("photons", "splat_facade")
        k_reduce = rt.kernel("photons", "reduce_ledger")
        chart_local_buf = rt.to_device(layout.chart_local)
        scene_args = self._scene_args(near.scene, store_direct, lamps)
        # chunks (lamp, first photon, count) of at most CHUNK photons, launched BATCH_PHOTONS at a time;
        # results never depend on the split (integer sums), only on each photon's id
        chunks = [(i, c0, min(CHUNK, n_ph - c0)) for i in range(nl) for c0 in range(0, n_ph, CHUNK)]
        b0 = 0
        while b0 < len(chunks):
            total, b1 = 0, b0
            while b1 < len(chunks) and (b1 == b0 or total + chunks[b1][2] <= BATCH_PHOTONS):
                total += chunks[b1][2]
                b1 += 1
            part = chunks[b0:b1]
            counts = np.array([c for _, _, c in part])
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
            table = [np.int32(len(part)), rt.to_device(starts),
                     rt.to_device(np.array([(i, c0) for i, c0, _ in part], np.int32))]
            n = int(counts.sum())
            hit_a, hit_prim = rt.empty((n * D, 4), np.float32), rt.empty((n * D,), np.int32)
            led = rt.empty((n, n_led), np.int64)
            rt.launch(k_trace, (n,), np.int32(n), *table, *lamp_bufs, *prof_bufs, inv_q, *scene_args,
                    hit_a, hit_prim, led)
            rt.launch(k_bin, (n * D,), np.int32(n * D), np.int32(D), *table, hit_a, hit_prim, slot_buf, inv_q,
                  np.int32(side), np.float32(s.floor_texel_m), norm, floor_acc)
            rt.launch(k_facade, (n * D,), np.int32(n * D), np.int32(D), *table, hit_a, hit_prim, inv_q,
                     *near.splat, np.int32(layout.n_charts), chart_local_buf, np.int32(self.facade_kernel[0]),
                     np.float32(self.facade_kernel[1]), facade_acc)
            # integer sums of the ledger in groups that never straddle two chunks
            ranges = np.concatenate([np.stack([np.arange(st, st + c, LEDGER_GROUP),
                                               np.minimum(np.arange(st, st + c, LEDGER_GROUP) + LEDGER_GROUP,
                                                          st + c)], 1) for st, c in zip(starts, counts)])
            lamp_of = np.repeat([i for i, _, _ in part], -(-counts // LEDGER_GROUP))
            partial = rt.empty((len(ranges), n_led), np.int64)
            rt.launch(k_reduce, (len(ranges),), np.int32(len(ranges)), rt.to_device(ranges.astype(np.int32)),
                     led, partial)
            np.add.at(ledger_sum, lamp_of, rt.from_device(partial, (len(ranges), n_led), np.int64))
            b0 = b1
        energy, lux = rt.empty((nl, side, side), np.float32), rt.empty((nl, side, side), np.float32)
        rt.launch(rt.kernel("photons", "deposits_energy"), (side, side, nl), np.int32(nl), np.int32(side),
                                                rt.to_device(q.astype(np.float64)), floor_acc, energy)
        rt.launch(rt.kernel("photons", "spread_floor"), (side, side, nl), np.int32(nl), np.int32(side),
                                             np.int32(s.splat_texels), np.float32(self.masks.kr2),
                                             np.float32(1.0 / floor_area), mask, norm, energy, lux)
        floor_lux = rt.from_device(lux, (nl, side, side), np.float32)
        facade = rt.from_device(facade_acc, (max(layout.size, 1),), np.int64) * layout.lamp_of_texel(q)
        n_e = len(LEDGER_ENERGIES)
        return floor_lux, facade.astype(np.float32), ledger_sum[:, :n_e] * q[:, None], ledger_sum[:, n_e:]

    def _lamp_args(self, lamps: Lamps) -> list:
        """The lamp buffers of kernels/photons.cl: position and flux, rotation, profile, RNG key, 1/N."""
        rt = self.rt
        pos = np.concatenate([lamps.position, lamps.flux[:, None]], axis=1).astype(np.float32)
        return [rt.to_device(pos), rt.to_device(lamps.rotation.astype(np.float32).ravel()),
                rt.to_device(lamps.profile_index.astype(np.int32)), rt.to_device(lamps.rng_key.astype(np.uint32)),
                rt.to_device(np.full(len(lamps), 1.0 / self.s.photons, np.float32))]

    def _profile_args(self, lamps: Lamps) -> list:
        return [self.rt.to_device(x) for x in pack(lamps.profiles)]

    def _single_chunk(self) -> list:
        """A chunk table of one chunk: lamp 0 from its photon 0."""
        return [np.int32(1), self.rt.to_device(np.zeros(1, np.int32)), self.rt.to_device(np.zeros((1, 2), np.int32))]

    def _scene_args(self, scene: Reach, store_direct: bool = True, lamps: Lamps | None = None) -> list:
        """SCENE_ARGS of kernels/photons.cl: the triangles of ``scene``, the floor reflectance within reach of
        ``lamps`` (every photon stays within its lamp's reach; None: all of it); ``store_direct`` off leaves
        first diffuse hits to the gather."""
        window = np.zeros(1, np.float32)
        c0 = r0 = w = h = 0
        if self.floor_image is not None:
            g = self.floor_image.grid
            c0, r0, c1, r1 = 0, 0, g.width, g.height
            if lamps is not None:  # the texels within reach of a lamp, and one more each way
                xy, r = lamps.position[:, :2], self.s.r_max_m
                origin, texel, size = np.array([g.x0, g.y0]), np.array([g.texel, g.texel_y]), [g.width, g.height]
                c0, r0 = np.clip(np.floor((xy.min(axis=0) - r - origin) / texel) - 1, 0, size).astype(int)
                c1, r1 = np.clip(np.floor((xy.max(axis=0) + r - origin) / texel) + 2, 0, size).astype(int)
            if c1 > c0 and r1 > r0:  # a photon's bounce sees the reflectance's luminance
                window = self.floor_image.read(slice(r0, r1), slice(c0, c1)) @ LUMA.astype(np.float32)
                w, h = c1 - c0, r1 - r0
        fields = struct(PHOTON_SCENE, **self.scene, n_nodes=scene.dev.n_nodes, ac0=c0, ar0=r0, aw=w, ah=h,
                        store_direct=store_direct)
        return [fields, scene.dev.nodes, scene.dev.tris, scene.tri_normal,
                self.rt.to_device(np.ascontiguousarray(window, np.float32))]

    # ------------------------------------------------------------------ single steps (tests, checks)
    def emitted_rays(self, lamps: Lamps, lamp: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The photons lamp ``lamp`` emits: origins (N, 3), unit directions (N, 3), energies (N,) lm."""
        rt, n = self.rt, self.s.photons
        sub = lamps.subset(np.array([lamp]))
        ray_o, ray_d = rt.empty((n, 4), np.float32), rt.empty((n, 4), np.float32)
        rt.launch(rt.kernel("photons", "emit"), (n,), np.int32(n), *self._single_chunk(), np.uint32(self.s.seed),
                                     *self._lamp_args(sub), *self._profile_args(sub), ray_o, ray_d)
        o = rt.from_device(ray_o, (n, 4), np.float32)
        d = rt.from_device(ray_d, (n, 4), np.float32)
        return o[:, :3], d[:, :3], o[:, 3]

    def trace_rays(self, origin: np.ndarray, direction: np.ndarray, energy: np.ndarray, centre: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, dict]:
        """Trace given photons (as if from a lamp at ``centre``): hit records (N, D, 4) and prims (N, D),
        and the ledger summed (lm). Records hold (x, y, 0, energy) on the floor and (u, v, 0, energy)
        on a triangle."""
        rt, s = self.rt, self.s
        n = len(origin)
        D = 1 + s.diffuse_bounces
        scene = self.reach(np.asarray(centre, np.float64)[None, :2], np.zeros(0, np.int64))
        o4 = np.zeros((n, 4), np.float32)
        d4 = np.zeros((n, 4), np.float32)
        o4[:, :3], o4[:, 3], d4[:, :3] = origin, energy, direction
        hit_a, hit_prim = rt.empty((n * D, 4), np.float32), rt.empty((n * D,), np.int32)
        ledger = rt.empty((n, len(LEDGER)), np.int64)
        q = max(float(np.abs(energy).max()) * D / HEADROOM * n, MIN_QUANTUM)
        pos = np.array([[centre[0], centre[1], 0.0, 0.0]], np.float32)
        rt.launch(rt.kernel("photons", "trace"), (n,), np.int32(n), *self._single_chunk(), rt.to_device(o4), rt.to_device(d4),
            rt.to_device(pos), rt.to_device(np.array([1.0 / q])), rt.to_device(np.zeros((1, 2), np.uint32)),
            *self._scene_args(scene), hit_a, hit_prim, ledger)
        led = rt.from_device(ledger, (n, len(LEDGER)), np.int64).sum(axis=0)
        prim = rt.from_device(hit_prim, (n, D), np.int32)
        prim = np.where(prim >= 0, scene.tri[np.maximum(prim, 0)] if len(scene.tri) else 0, prim).astype(np.int32)
        return (rt.from_device(hit_a, (n, D, 4), np.float32), prim,
                {name: float(v * q) for name, v in zip(LEDGER_ENERGIES, led)})
