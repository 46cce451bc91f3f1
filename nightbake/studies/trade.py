"""The speed–accuracy trade, measured on the user's own scene (`nightbake bench SCENE`).

Two references are computed for a few lamps at the heart of the scene: the direct light
(gathered with 16 sub-texel points: noise-free) plus the glass reflections (many photons, two
seeds: their difference estimates the reference's own noise), and the same with two diffuse
bounces. Then each knob is swept on its own from the scene's settings; every setting is timed
and compared with the reference of the same physics (with bounces or without) on the street
area — the free floor within the lamps' reach, per floor texel and on 1 m cells as a
lighting-design grid would — and on the facades the lamps light. Results: ``trade.csv``,
``trade.md``, ``trade.png`` (error against time, log–log, one curve per knob, the Pareto front
marked) and ``aerial_error.png`` (where and by how much the aerial approximation L is wrong).
"""

from __future__ import annotations

import csv
import math
import shutil
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nightbake import pipeline
from nightbake.config import Scene, load_scene, scene_toml
from nightbake.core.imageio import atomic_path, pyplot, save_figure, write_text
from nightbake.photometry.profile import TABLE
from nightbake.progress import Reporter
from nightbake.studies.bench import LIT_LUX, RESAMPLED, lookup_error, rss_mb

Knob = tuple[str, object, dict]  # (knob, value, overrides)


def _sweep(knob: str, table: str, key: str, values: list) -> list[Knob]:
    return [(knob, v, {table: {key: v}}) for v in values]


DIRECT = {"specular_depth": 0}  # direct light alone: no glass paths, no bounces (against the direct reference)
GATHER, PHOTONS = "direct light, gathered", "direct light, photons"
KNOBS_FULL: list[Knob] = (
    [(GATHER, f"gather {n}", {"photons": {"gather_samples": n, **DIRECT}}) for n in (1, 4, 9, 16)]
    + [(GATHER, "gather 4, no edge points", {"photons": {"gather_edge_samples": 0, **DIRECT}})]
    + [(PHOTONS, f"photons {n:,}", {"photons": {"direct": "photons", "per_lamp": n, **DIRECT}})
       for n in (10_000, 75_000, 1_000_000)]
    + _sweep("photons for glass and bounces", "photons", "per_lamp", [10_000, 75_000, 300_000, 1_000_000])
    + _sweep("splat radius (m)", "photons", "splat_radius_m", [0.25, 0.5, 1.0, 2.0])
    + _sweep("floor texel (m)", "photons", "floor_texel_m", [0.125, 0.25, 0.5, 1.0])
    + _sweep("diffuse bounces", "photons", "diffuse_bounces", [0, 1, 2])
    + _sweep("improved texel (m)", "improve", "texel_m", [0.5, 1.0, 2.0, 4.0])
    + _sweep("cache capacity", "cache", "capacity_lamps", [1, 2, 4]))
KNOBS_QUICK: list[Knob] = (
    [(GATHER, f"gather {n}", {"photons": {"gather_samples": n, **DIRECT}}) for n in (1, 4, 16)]
    + [(PHOTONS, f"photons {n:,}", {"photons": {"direct": "photons", "per_lamp": n, **DIRECT}})
       for n in (2000, 20_000)]
    + _sweep("diffuse bounces", "photons", "diffuse_bounces", [0, 1])
    + _sweep("improved texel (m)", "improve", "texel_m", [1.0, 2.0])
    + _sweep("cache capacity", "cache", "capacity_lamps", [1]))
# settings for the uses the README recommends, measured like any other (lighting analysis: its direct light too)
ANALYSIS = {"gather_samples": 16, "gather_edge_samples": 64, "per_lamp": 1_000_000, "splat_radius_m": 0.5,
            "diffuse_bounces": 2}
PRESETS = {
    "preview": {"photons": {"gather_samples": 1, "per_lamp": 10_000}},
    "close views": {},
    "lighting analysis": {"photons": ANALYSIS},
    "lighting analysis, direct light": {"photons": {**ANALYSIS, "diffuse_bounces": 0, **DIRECT}},
}
# per use: the error measure, its bound and the reference the setting must model (None: the scene's)
USES = {"preview": ("nrmse", 0.05, None), "close views": ("nrmse", 0.02, None),
        "lighting analysis": ("nrmse_cell", 0.01, "glass + 2 bounces")}
REF_SAMPLES = 64  # sub-texel points of the references' gather (no finer points at edges: all are fine)
REF_PHOTONS = {"direct": None, "glass": 0, "glass + 2 bounces": 2}  # reference → diffuse bounces (None: no photons)


@dataclass
class Row:
    knob: str
    value: object
    seconds: float
    peak_mb: float
    against: str          # the reference compared with: "direct", "glass" or "glass + 2 bounces"
    rmse_lux: float       # per floor texel
    nrmse: float          # per floor texel, / the reference's mean
    nrmse_cell: float     # on 1 m cells
    mean_rel_error: float
    e_avg: float
    e_min: float
    u0: float
    facade_nrmse: float   # per facade texel (NaN: not measured)

    def fields(self) -> list:
        return [self.knob, self.value, f"{self.seconds:.4f}", f"{self.peak_mb:.0f}", self.against,
                f"{self.rmse_lux:.5g}", f"{self.nrmse:.5g}", f"{self.nrmse_cell:.5g}", f"{self.mean_rel_error:.5g}",
                f"{self.e_avg:.5g}", f"{self.e_min:.5g}", f"{self.u0:.4f}", f"{self.facade_nrmse:.5g}"]


HEADER = ["knob", "value", "seconds", "peak_mb", "against", "rmse_lux", "nrmse", "nrmse_cell", "mean_rel_error",
          "e_avg", "e_min", "u0", "facade_nrmse"]


def reference_lamps(scene: Scene, ws: pipeline.Workspace, n: int) -> list[str]:
    """The n lamps around the one whose neighbourhood (within r_max) emits the most flux:
    the scene's best-lit street."""
    p = ws.lamps.position[:, :2]
    d = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1])
    crowd = ((d < scene.aerial.r_max_m) * ws.lamps.flux[None, :]).sum(axis=1)
    centre = p[int(np.argmax(crowd))]
    order = np.argsort(np.hypot(*(p - centre).T))
    return [ws.lamps.ids[k] for k in order[:n]]


def street_window(ws: pipeline.Workspace, ids: list[str], margin: float) -> tuple[float, ...]:
    p = ws.lamps.position[ws.lamps.rows_of(ids), :2] + ws.scene.origin
    return (float(p[:, 0].min() - margin), float(p[:, 1].min() - margin), float(p[:, 0].max() + margin),
            float(p[:, 1].max() + margin))


EVAL_CELL = 4  # the 1 m cells: 4 × 4 floor texels at the default 0.25 m, as a lighting-design grid would


def cells(lux: np.ndarray, f: int = EVAL_CELL) -> np.ndarray:
    """Average f × f blocks of texels, ignoring NaN (buildings); a block wholly under buildings is NaN."""
    h, w = (lux.shape[0] // f) * f, (lux.shape[1] // f) * f
    a = lux[:h, :w].astype(np.float64).reshape(h // f, f, w // f, f)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN cells (under buildings) stay NaN
        return np.nanmean(a, axis=(1, 3))


def floor_metrics(lux: np.ndarray, ref: np.ndarray) -> tuple[float, ...]:
    """Per texel: RMSE (lux) and RMSE / the reference's mean; on 1 m cells: RMSE / mean, the mean relative
    error, E_avg, E_min and U0 = E_min / E_avg. Texels the reference leaves dark (< 1 % of its peak)
    count in the RMSE, not in the relative figures."""
    ok = np.isfinite(ref) & np.isfinite(lux)
    e, r = lux[ok].astype(np.float64), ref[ok].astype(np.float64)
    rmse = float(np.sqrt(np.mean((e - r) ** 2)))
    mean = float(r[r > 0.01 * r.max()].mean())
    ce, cr = cells(lux), cells(ref)
    okc = np.isfinite(ce) & np.isfinite(cr)
    ce, cr = ce[okc], cr[okc]
    lit = cr > 0.01 * cr.max()
    avg = float(ce[lit].mean())
    return (rmse, rmse / mean, float(np.sqrt(np.mean((ce - cr) ** 2)) / cr[lit].mean()),
            float(np.mean(np.abs(ce[lit] - cr[lit]) / cr[lit])), avg, float(ce[lit].min()),
            float(ce[lit].min() / avg) if avg > 0 else 0.0)


def facade_nrmse(values: np.ndarray, ref: np.ndarray, visible: np.ndarray) -> float:
    """RMSE / mean over the facade texels the reference lights that one can see."""
    r, e = ref[visible].astype(np.float64), values[visible].astype(np.float64)
    return float(np.sqrt(np.mean((e - r) ** 2)) / r.mean()) if len(r) and r.mean() > 0 else float("nan")


def study_scene(scene: Scene, lamp_ids: list[str], folder: Path) -> Path:
    """The scene with only the studied lamps (absolute paths), so E_total is theirs alone."""
    folder = folder.resolve()
    folder.mkdir(parents=True, exist_ok=True)
    keep = set(lamp_ids)
    with open(scene.lamps.file, encoding="utf-8-sig", newline="") as f:
        reader = csv.DictReader(f)
        header = [h.strip() for h in reader.fieldnames or []]
        rows = [{k.strip(): v.strip() for k, v in r.items()} for r in reader]
    rows = [r for r in rows if r.get("id") in keep]
    for r in rows:  # profile files are relative to the CSV: make them absolute
        name, sep, lamp_set = r.get("profile", "").partition("#")
        if Path(name).suffix.lower() in (".ies", ".ldt"):
            r["profile"] = str((scene.lamps.file.parent / name).resolve()) + sep + lamp_set
    with atomic_path(folder / "lamps.csv") as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, header)
        w.writeheader()
        w.writerows(rows)
    params = scene.parameters()
    params["lamps"]["file"] = str(folder / "lamps.csv")
    params["compose"]["cameras"] = []
    for table, values in params.items():
        for key, v in values.items():
            if isinstance(v, str) and (scene.root / v).exists() and key != "name":
                values[key] = str((scene.root / v).resolve())
    spec = params["lamps"]["default_profile"]
    if (scene.root / spec).exists():
        params["lamps"]["default_profile"] = str((scene.root / spec).resolve())
    write_text(folder / "scene.toml", scene_toml(params))
    return folder / "scene.toml"


class Study:
    """The studied lamps, their street window and the facade texels they light."""

    def __init__(self, scene_path: Path, out: Path, quick: bool, say):
        self.out, self.quick, self.say = out, quick, say
        self.quiet = Reporter(quiet=True)
        self.quiet.warn = lambda message: None  # small caches are the point here, not a problem
        user = load_scene(scene_path)
        probe = pipeline.Workspace(user, out / "work" / "probe", self.quiet)
        pipeline.run_preprocess(probe)
        self.ids = reference_lamps(user, probe, 1 if quick else 4)
        self.scene = study_scene(user, self.ids, out / "work" / "scene")
        base = load_scene(self.scene)
        self.texel = base.photons.floor_texel_m
        self.first = self.workspace("first", {})
        self.window = street_window(self.first, self.ids, base.aerial.r_max_m / 2)

    def workspace(self, name: str, overrides: dict) -> pipeline.Workspace:
        ws = pipeline.Workspace(load_scene(self.scene, overrides), self.out / "work" / name.replace(" ", "_"),
                                self.quiet)
        pipeline.run_preprocess(ws)
        pipeline.run_bake(ws)
        return ws

    def facades(self, ws: pipeline.Workspace) -> np.ndarray | None:
        """(T,) the studied lamps' facade maps summed, when all are in the cache (else None)."""
        if not set(self.ids) <= set(ws.light.cached_lamps()):
            return None
        return ws.light.facade_flat(self.ids).astype(np.float64)

    def visible(self, ws: pipeline.Workspace, lit: np.ndarray) -> np.ndarray:
        """(T,) bool: the lit texels one can see — not the wall behind a window pane."""
        from nightbake.core.geometry import GLASS

        idx = np.flatnonzero(lit & (ws.prepared.atlases.owner >= 0))
        o, _, p = ws.prepared.atlases.texel_points(idx, ws.prepared.buildings.triangles)
        n = ws.prepared.buildings.normals[o].astype(np.float64)
        _, prim, _, _ = ws.device.closest_hits(p + 1e-3 * n, n, np.float32(0.2))
        hidden = (prim >= 0) & (ws.prepared.buildings.material[np.maximum(prim, 0)] == GLASS)
        out = np.zeros(len(lit), bool)
        out[idx[~hidden]] = True
        return out


def run_trade(scene_path: Path, out: Path, quick: bool = False, say=print) -> list[Row]:
    """Measure every knob on the scene; write the CSV, Markdown table and plots to ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(out / "work", ignore_errors=True)  # scratch: every setting starts from nothing
    st = Study(scene_path, out, quick, say)

    # the references: direct light gathered with many points; glass and bounces by many photons, two seeds
    ref_photons = 200_000 if quick else 5_000_000
    t0 = time.perf_counter()
    refs = {}
    for against, bounces in REF_PHOTONS.items():
        halves, fac = [], []
        for seed in ((101,) if bounces is None else (101, 202)):
            over = {"photons": {"gather_samples": REF_SAMPLES, "gather_edge_samples": 0, "seed": seed,
                                **(DIRECT if bounces is None else {"per_lamp": ref_photons, "splat_radius_m": 0.5,
                                                                    "diffuse_bounces": bounces})}}
            ws = st.workspace(f"ref-{against}-{seed}", over)
            halves.append(pipeline.run_measure(ws, st.window, st.texel, "photons").lux.astype(np.float64))
            fac.append(st.facades(ws))
        noise = float(np.sqrt(np.nanmean((halves[0] - halves[-1]) ** 2)) / 2)
        refs[against] = (sum(halves) / len(halves), sum(fac) / len(fac), noise)
        if bounces is None:
            ref_ws = ws
    t_ref = time.perf_counter() - t0
    visible = st.visible(ref_ws, refs["direct"][1] > 0)
    for against, (floor, _, noise) in refs.items():
        photons = "" if REF_PHOTONS[against] is None else f"; {against.replace('glass', 'glass paths')} by " \
                  f"{2 * ref_photons:,} photons a lamp, its own noise {noise:.3g} lux RMS per texel " \
                  f"({noise / np.nanmean(floor):.2%} of the mean)"
        say(f"reference ({against}): {len(st.ids)} lamps, direct light gathered with {REF_SAMPLES} points a texel"
            f"{photons}")

    def row(knob, value, seconds, against, lux, facades) -> Row:
        ref_floor, ref_fac, _ = refs[against]
        fn = facade_nrmse(facades, ref_fac, visible) if facades is not None else float("nan")
        return Row(knob, value, seconds, rss_mb(), against, *floor_metrics(lux, ref_floor), fn)

    rows = [row("reference", f"gather {REF_SAMPLES} + {2 * ref_photons:,} photons", t_ref, "glass + 2 bounces",
                refs["glass + 2 bounces"][0], refs["glass + 2 bounces"][1])]
    maps = {}  # the direct-light rows' maps: the default against a 16-point gather, as the targets are set
    plan = list(KNOBS_QUICK if quick else KNOBS_FULL)
    if not quick:
        plan += [("preset", use, over) for use, over in PRESETS.items()]
    for knob, v, over in plan:
        ws = st.workspace(f"{knob}-{v}", over)
        ws.light.ensure_traced(st.ids)  # once to warm the kernels and floor masks
        seconds = math.inf
        for _ in range(1 if quick else 2):  # then from an empty cache and I: the best of the runs
            ws.light.forget(st.ids)
            t0 = time.perf_counter()  # the cost of the solution: tracing, splatting, folding into I
            ws.light.ensure_traced(st.ids)  # with a small cache, the lamps pass through it into I
            seconds = min(seconds, time.perf_counter() - t0)
        if knob == "improved texel (m)":  # every lamp from I alone
            ws.light.evict(st.ids)
        m = pipeline.run_measure(ws, st.window, st.texel, "total")  # the study scene holds its lamps alone
        against = physics(ws)
        facades = st.facades(ws)
        rows.append(row(knob, v, seconds, against, m.lux, facades))
        if knob == GATHER:
            maps[v] = (m.lux, facades)
        r = rows[-1]
        say(f"  {knob:<30} {v!s:>17}  {seconds:7.2f} s  floor {r.nrmse:7.2%} per texel, {r.nrmse_cell:7.2%} on "
            f"1 m cells, facades {r.facade_nrmse:7.2%} (against {against})")
    # L alone: the cost of L over the street (the aerial kernel on its window), its facade light both ways
    seconds = math.inf
    for _ in range(1 if quick else 3):
        t0 = time.perf_counter()
        m = pipeline.run_measure(st.first, st.window, st.texel, "aerial")
        seconds = min(seconds, time.perf_counter() - t0)
    twin, paper = aerial_facades(st.first, ref_ws)
    for value, fac in (("L, facades unoccluded", twin), ("L, facades paper", paper)):
        rows.append(row("aerial only", value, seconds, "direct", m.lux, fac))
        r = rows[-1]
        say(f"  {'aerial only':<30} {value:>17}  {seconds:7.2f} s  floor {r.nrmse:7.2%} per texel, "
            f"{r.nrmse_cell:7.2%} on 1 m cells, facades {r.facade_nrmse:7.2%}")
    # L with the resampled lookup: its time, and how far it is from the exact L above
    lookups = {}
    measured = any(st.first.lamps.profiles[k].kind == TABLE for k in st.first.lamps.profile_index)
    for cells in (RESAMPLED[:1] if quick else RESAMPLED) if measured else ():  # else it reads nothing
        ws = st.workspace(f"lookup-{cells}", {"aerial": {"lookup": "resampled", "lookup_cells": cells}})
        t_cells = math.inf
        for _ in range(1 if quick else 3):
            t0 = time.perf_counter()
            resampled = pipeline.run_measure(ws, st.window, st.texel, "aerial")
            t_cells = min(t_cells, time.perf_counter() - t0)
        rows.append(row("aerial only", f"L resampled {cells}²", t_cells, "direct", resampled.lux, None))
        lookups[cells] = (t_cells, lookup_error(np.nan_to_num(resampled.lux), np.nan_to_num(m.lux)))
        say(f"  {'aerial only':<30} {rows[-1].value:>17}  {t_cells:7.2f} s  {lookups[cells][1]['p99']:.2%} from "
            "the exact L (99th percentile where lit)")
    why = aerial_error_map(m, refs["direct"][0], out / "aerial_error.png", say)
    why["lookup"] = (seconds, lookups)
    why["scene"] = physics(st.first)  # what the scene's own settings model: the views' reference
    why.update(facade_ratios(twin, paper, refs["direct"][1], visible))
    if "gather 4" in maps and "gather 16" in maps:  # the default against a 16-point gather
        (f4, c4), (f16, c16) = maps["gather 4"], maps["gather 16"]
        why["vs16"] = (floor_metrics(f4, f16)[1], facade_nrmse(c4, c16, visible))
    write_outputs(rows, out, refs, st.ids, why)
    return rows


def physics(ws: pipeline.Workspace) -> str:
    """The reference a workspace's settings are measured against: the light they model."""
    p = ws.scene.photons
    return "glass + 2 bounces" if p.diffuse_bounces else "glass" if p.specular_depth else "direct"


def aerial_facades(ws: pipeline.Workspace, ref_ws: pipeline.Workspace) -> tuple[np.ndarray, np.ndarray]:
    """The untraced lamps' facade light of the studied lamps, (T,) each: the facade twin of L and the
    paper's approximation (L below the point, dimmed with height), at the texel centres."""
    from dataclasses import replace

    a, b = ws.prepared.atlases, ws.prepared.buildings
    twin = ws.load_facades("L_facade") if ws.unoccluded_facades else np.zeros(a.n_texels, np.float32)
    idx = np.flatnonzero(a.owner >= 0)
    tri, uv, p = a.texel_points(idx, b.triangles)
    light = replace(ws.aerial_lighting(remaining=False), facades=None)
    paper = np.zeros(a.n_texels)
    paper[idx] = light.surface(tri, uv[:, 0], uv[:, 1], p)
    return twin.astype(np.float64), paper


def write_outputs(rows: list[Row], out: Path, refs: dict, ids: list[str], why: dict) -> None:
    """trade.csv, trade.md (with the targets and the recommended settings) and trade.png."""
    with atomic_path(out / "trade.csv") as tmp:
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(HEADER)
            w.writerows(r.fields() for r in rows)
    front = pareto(rows)
    noise = ", ".join(f"{k}: {v[2]:.3g} lux" for k, v in refs.items())
    lines = [f"References: {len(ids)} lamps; direct light gathered with {REF_SAMPLES} points a texel (noise-free), "
             f"glass reflections and bounces by photons (their own noise per texel: {noise}). Each setting is "
             "compared with the reference of the light it models (`against`: direct light alone, with glass "
             "reflections, with two diffuse bounces too).", "",
             "| knob | value | seconds | against | RMSE (lux) | floor / mean (texel) | floor / mean (1 m cells) | "
             "mean rel. error | E_avg | E_min | U0 | facades / mean | front |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        fac = "—" if not np.isfinite(r.facade_nrmse) else f"{r.facade_nrmse:.2%}"
        lines.append(f"| {r.knob} | {r.value} | {r.seconds:.2f} | {r.against} | {r.rmse_lux:.3g} | {r.nrmse:.2%} | "
                     f"{r.nrmse_cell:.2%} | {r.mean_rel_error:.2%} | {r.e_avg:.2f} | {r.e_min:.2f} | {r.u0:.3f} | "
                     f"{fac} | {'★' if r in front else ''} |")
    by = {(r.knob, str(r.value)): r for r in rows}
    default = by.get((GATHER, "gather 4"))
    analysis = by.get(("preset", "lighting analysis, direct light"))
    lines += ["", "Targets (direct light, among the buildings):", ""]
    if default is not None:
        vs16 = why.get("vs16")
        lines += [f"- default settings (gather, 4 points a texel, 16 where a shadow edge crosses or the lamp is "
                  f"near): floor {default.nrmse:.2%} of the mean per 0.25 m texel, facades {default.facade_nrmse:.2%} "
                  f"against the {REF_SAMPLES}-point reference"
                  + (f"; against a 16-point gather (the targets' reference) floor {vs16[0]:.2%} (target < 0.5 %), "
                     f"facades {vs16[1]:.2%} (target < 1 %)" if vs16 else "")]
    if analysis is not None:
        lines += [f"- preset *lighting analysis*, its direct light: floor {analysis.nrmse:.2%} per texel, facades "
                  f"{analysis.facade_nrmse:.2%} (target < 0.2 %)"]
    lines += ["", "Where the aerial approximation L goes wrong (against the direct reference):", "",
              f"- floor: RMSE {why['rmse_lux']:.3g} lux per texel; {why['shadow_texels']:.0%} of the street texels "
              f"lie in shadows L does not see and hold {why['shadow_share_of_error']:.0%} of its squared error "
              "(`aerial_error.png`);",
              f"- facades: the facade twin of L (unoccluded) gives {why['twin_ratio']:.2f}× the gathered facade "
              f"illuminance on average, mean relative error {why['twin_rel_error']:.0%}; the paper's approximation "
              f"(L below the point, dimmed with height) {why['paper_ratio']:.2f}× and {why['paper_rel_error']:.0%}, "
              f"over {why['facade_texels']:,} lit facade texels.",
              "", f"L read through the resampled table (`[aerial] lookup = \"resampled\"`), against the exact L "
              f"where it is at least {LIT_LUX:g} lux:", ""]
    exact_s, lookups = why["lookup"]
    lines += [f"- {cells}² cells: L in {t:.3g} s against {exact_s:.3g} s, off by {100 * e['median']:.2g} % (median), "
              f"{100 * e['p99']:.2g} % (99th percentile) and {100 * e['max']:.2g} % (largest)."
              for cells, (t, e) in lookups.items()] or ["- no studied lamp has a measured profile: nothing to "
                                                        "resample."]
    lines += ["", "Recommended (from the measured front):", ""]
    lines += [f"- **{use}**: {desc}" for use, desc in recommend(rows, why["scene"]).items()]
    write_text(out / "trade.md", "\n".join(lines) + "\n")
    plot(rows, front, out / "trade.png")


def pareto(rows: list[Row]) -> list[Row]:
    """Settings no other setting beats in both time and RMSE (the reference itself aside)."""
    rows = [r for r in rows if r.knob != "reference"]
    return [r for r in rows if not any(o.seconds <= r.seconds and o.rmse_lux < r.rmse_lux
                                       or o.seconds < r.seconds and o.rmse_lux <= r.rmse_lux for o in rows)]


def recommend(rows: list[Row], scene: str) -> dict[str, str]:
    """Per use, the cheapest measured setting that models the light the use needs (``scene``: the reference
    of the scene's own settings, or with bounces for lighting analysis) and whose floor error meets the
    use's bound (per texel; on 1 m cells for lighting analysis); far views read L and I, so theirs is the
    coarsest improved map within 5 % on 1 m cells."""
    measured = [r for r in rows if r.knob not in ("aerial only", "reference")]
    out = {}
    for use, (measure, bound, against) in USES.items():
        ok = [r for r in measured if r.against == (against or scene) and getattr(r, measure) <= bound]
        where = "per floor texel" if measure == "nrmse" else "on 1 m cells"
        if not ok:
            out[use] = f"no measured setting reaches {bound:.0%} {where} against the {against or scene} reference"
            continue
        r = min(ok, key=lambda r: r.seconds)
        out[use] = (f"{r.knob} = {r.value} ({r.seconds:.2f} s for the street's lamps, floor "
                    f"{getattr(r, measure):.2%} {where} against the {r.against} reference, U0 {r.u0:.3f})")
    far = [r for r in rows if r.knob == "improved texel (m)" and r.nrmse_cell <= 0.05]
    out["far views"] = (f"L for untraced lamps, I at {max(r.value for r in far)} m for traced ones"
                        if far else "L alone")
    return {k: out[k] for k in ("preview", "far views", "close views", "lighting analysis")}


def plot(rows: list[Row], front: list[Row], path: Path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 5.0), dpi=120)
    rows = [r for r in rows if r.knob != "reference"]
    for knob in dict.fromkeys(r.knob for r in rows):
        pts = sorted((r for r in rows if r.knob == knob), key=lambda r: r.seconds)
        ax.plot([r.seconds for r in pts], [max(r.nrmse, 1e-6) for r in pts], "o-", ms=4, lw=1.2, label=knob)
    f = sorted(front, key=lambda r: r.seconds)
    ax.plot([r.seconds for r in f], [max(r.nrmse, 1e-6) for r in f], "k--", lw=1, label="Pareto front")
    ax.scatter([r.seconds for r in f], [max(r.nrmse, 1e-6) for r in f], s=60, facecolors="none", edgecolors="k")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wall time (s)")
    ax.set_ylabel("floor RMSE per texel / mean, against the reference")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Speed against accuracy on the street area", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def aerial_error_map(aerial_m, ref: np.ndarray, path: Path, say) -> dict:
    """Where and why L is wrong: L − reference as a heat map; the error split into shadowed and open floor."""
    plt = pyplot()
    aerial = aerial_m.lux.astype(np.float64)
    diff = aerial - ref
    ok = np.isfinite(diff)
    shadow = ok & (ref < 0.5 * aerial)  # more than half of the direct light stopped: occlusion
    total = max(float((diff[ok] ** 2).sum()), 1e-30)
    out = {"rmse_lux": float(np.sqrt(np.mean(diff[ok] ** 2))), "shadow_texels": float(shadow.sum() / ok.sum()),
           "shadow_share_of_error": float((diff[shadow] ** 2).sum() / total),
           "mean_bias_lux": float(diff[ok].mean())}
    fig, ax = plt.subplots(figsize=(7, 5.5), dpi=120)
    g = aerial_m.grid
    lim = float(np.nanmax(np.abs(diff))) or 1.0
    im = ax.imshow(np.ma.masked_invalid(diff), origin="lower", extent=[g.x0, g.x1, g.y0, g.y1], cmap="RdBu_r",
                   vmin=-lim, vmax=lim)
    ax.set_title(f"L − reference (lux): shadows hold {out['shadow_share_of_error']:.0%} of the squared "
                 "error; white: buildings", fontsize=9)
    ax.set_xlabel("x (m, local)")
    ax.set_ylabel("y (m, local)")
    fig.colorbar(im, ax=ax, label="lux (red: L too bright, blue: too dark)")
    fig.tight_layout()
    save_figure(fig, path)
    say(f"aerial L against the reference, per floor texel: RMSE {out['rmse_lux']:.3g} lux, mean bias "
        f"{out['mean_bias_lux']:+.3g} lux; {out['shadow_texels']:.0%} of the street texels are in shadow (below "
        f"half of L) and hold {out['shadow_share_of_error']:.0%} of the squared error; see {path}")
    return out


def facade_ratios(twin: np.ndarray, paper: np.ndarray, ref: np.ndarray, visible: np.ndarray) -> dict:
    """Both facade models of untraced lamps against the gathered facades: mean ratio, mean relative error."""
    r = ref[visible]
    lit = r > 0.05 * r.mean() if len(r) else np.zeros(0, bool)
    out = {"facade_texels": int(lit.sum())}
    for name, v in (("twin", twin), ("paper", paper)):
        e = v[visible][lit]
        out[f"{name}_ratio"] = float(e.mean() / r[lit].mean()) if lit.any() else float("nan")
        out[f"{name}_rel_error"] = float(np.mean(np.abs(e - r[lit]) / r[lit])) if lit.any() else float("nan")
    return out
