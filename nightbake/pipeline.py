"""The one place that knows the stage order, writes the files and keeps the manifest.

Each stage here is a short function: gather typed inputs from the workspace,
call the stage module, write its outputs (atomically) and record them. A stage
whose key — a hash of its parameters and input hashes — matches the manifest
and whose outputs are intact is skipped.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from nightbake.stages import bake, compose, preprocess
from nightbake.config import Camera, Scene, load_camera
from nightbake.errors import NightbakeError
from nightbake.core.imageio import atomic_path, read_exr, write_exr, write_png, write_text
from nightbake.core.lamps import Lamps, load_lamps
from nightbake.light.lighting import AerialLighting
from nightbake.store.manifest import Manifest, sha256_file, sha256_json
from nightbake.photometry import TABLE
from nightbake.progress import Reporter
from nightbake.core.raster import Grid


class Workspace:
    """A scene and its output folder: loaded inputs, products of earlier stages, the manifest."""

    def __init__(self, scene: Scene, out: Path, reporter: Reporter | None = None):
        self.scene = scene
        self.out = Path(out)
        self.report = reporter or Reporter(quiet=True)
        self.out.mkdir(parents=True, exist_ok=True)
        self.manifest = Manifest(self.out)
        m = self.manifest.data
        m["scene"] = {"path": str(scene.path), "name": scene.scene.name, "origin": list(scene.scene.origin)}
        m["parameters"] = scene.parameters()

    # ------------------------------------------------------------------ inputs
    @cached_property
    def lamps(self) -> Lamps:
        return load_lamps(self.scene.lamps.file, self.scene.origin, self.scene.lamps.default_profile)

    @cached_property
    def input_hashes(self) -> dict[str, str]:
        """sha256 of every input file, recorded in the manifest."""
        s = self.scene
        files = {"scene": s.path, "lamps": s.lamps.file}
        if s.buildings is not None:
            files["mesh"] = s.buildings.mesh
        if s.floor.orthophoto is not None:
            files["orthophoto"] = s.floor.orthophoto
        if s.night is not None and s.night.photo is not None:
            files["night_photo"] = s.night.photo
        for p in self.lamps.profiles:
            if p.kind == TABLE and "path" in p.meta:
                files[f"profile:{Path(p.meta['path']).name}"] = Path(p.meta["path"])
        return {role: self.manifest.record_input(role, path) for role, path in files.items()}

    # ------------------------------------------------------------------ products
    @cached_property
    def prepared(self) -> preprocess.Prepared:
        return preprocess.Prepared.load(self._need("prepared"))

    @cached_property
    def device(self):
        from nightbake.device.rays import DeviceScene

        return DeviceScene(self.prepared.bvh, self.prepared.buildings.triangles)

    def aerial_grid(self) -> Grid:
        return self.floor_grid(self.scene.aerial.texel_m)

    def floor_grid(self, texel: float) -> Grid:
        """A grid over the floor domain, anchored on the improved-map texel so all maps align."""
        return Grid.covering(*self.prepared.domain, texel, anchor=self.scene.improve.texel_m)

    def _need(self, name: str) -> Path:
        p = self.manifest.output_path(name)
        if p is None or not p.is_file():
            stage = {"prepared": "preprocess", "floor_albedo": "preprocess", "L": "bake"}.get(name, name)
            raise NightbakeError(f"{name} is missing: run `nightbake {stage}` first", self.out)
        return p

    def load_L(self) -> np.ndarray:
        return read_exr(self._need("L"))

    def materials(self) -> compose.Materials:
        s = self.scene
        image, grid = None, None
        if s.floor.orthophoto is not None:
            image = read_exr(self._need("floor_albedo"))
            grid = Grid.from_transform(self.manifest.data["outputs"]["floor_albedo"]["transform"])
        b = s.buildings
        return compose.Materials(image, grid, s.floor.albedo, b.facade_albedo if b else 0.35,
                                 b.roof_albedo if b else -1.0, b.glass_ior if b else 1.5)

    # ------------------------------------------------------------------ photons
    @cached_property
    def facade_texels(self):
        from nightbake.device.facades import FacadeTexels

        return FacadeTexels(self.prepared.buildings, self.prepared.atlases)

    @property
    def unoccluded_facades(self) -> bool:
        """Whether untraced lamps light the facades with the facade twin of L (else the paper's dimming)."""
        return self.scene.aerial.facade_model == "unoccluded" and self.prepared.atlases.n_texels > 0

    def facade_names(self, prefix: str) -> list[str]:
        return [f"{prefix}_{a}" for a in range(self.prepared.atlases.n_atlases)]

    def save_facades(self, prefix: str, folder: str, flat: np.ndarray, **info) -> None:
        """A flat (T,) facade map as one EXR per atlas, ``folder/facade_A.exr``."""
        a = self.prepared.atlases
        for k in range(a.n_atlases):
            self.save_exr(f"{prefix}_{k}", f"{folder}/facade_{k}.exr", a.image(flat, k), "lux", atlas=k, **info)

    def load_facades(self, prefix: str) -> np.ndarray:
        """The flat (T,) float32 facade map saved by :meth:`save_facades`."""
        a = self.prepared.atlases
        out = np.zeros(a.n_texels, np.float32)
        for k, name in enumerate(self.facade_names(prefix)):
            out[a.offset[k]:a.offset[k + 1]] = read_exr(self._need(name)).ravel()
        return out

    def aerial_lighting(self, remaining: bool = True) -> AerialLighting:
        """L and the facade light of the lamps never computed (``remaining``), or of every lamp."""
        b = self.prepared.buildings
        rem = self.manifest.output_path("L_remaining")
        use_rem = remaining and rem is not None and rem.is_file()
        L = read_exr(rem) if use_rem else self.load_L()
        facades = None
        if self.unoccluded_facades:
            facades = self.load_facades("L_facade_remaining" if use_rem else "L_facade")
        return AerialLighting(L, self.aerial_grid(), self.typical_lamp_height(), b.triangles, b.normals, facades,
                              self.prepared.atlases)

    @cached_property
    def trace_settings(self):
        from nightbake.stages.trace import TraceSettings

        s = self.scene
        return TraceSettings.from_tables(s.photons, s.aerial.r_max_m, s.improve.texel_m)

    @cached_property
    def tracer(self):
        from nightbake.stages.preprocess import REC709
        from nightbake.stages.trace import PhotonTracer

        b, m = self.prepared.buildings, self.materials()
        albedo = None
        if m.floor_image is not None:  # a photon's bounce sees the reflectance's luminance
            albedo = (np.ascontiguousarray(m.floor_image @ REC709.astype(np.float32)), m.floor_grid)
        return PhotonTracer(b, self.prepared.atlases, self.device, self.trace_settings, albedo, m.floor_albedo,
                            m.facade_albedo, m.roof_albedo, m.glass_ior, self.facade_texels)

    @cached_property
    def cache(self):
        from nightbake.light.cache import PhotonCache

        return PhotonCache(self.out, self.manifest.data, self.trace_settings, self.scene.cache.capacity_lamps,
                           self.prepared.atlases)

    def ensure_traced(self, lamp_ids: list[str]) -> dict:
        """Make sure the lamps are computed and cached: trace the misses, fold each into I at once
        (so eviction loses nothing), and take the newly computed lamps out of L."""
        ids = list(dict.fromkeys(lamp_ids))
        hits, misses = self.cache.touch(ids)
        if len(misses) > self.scene.cache.capacity_lamps:
            self.report.warn(f"{len(misses)} lamps to trace but the cache holds {self.scene.cache.capacity_lamps}: "
                             "the least recently used leave it (for I) as they are traced")
        regions, new_ids = [], []
        if misses:
            lamps = self.lamps.subset([self.lamps.index_of(i) for i in misses])
            n_ph = self.trace_settings.photons if self.tracer.traces_photons else 0
            improved, in_improved = self.improved, set(self.manifest.data["improved"]["lamps"])
            done = 0
            what = self.tracer.describe()
            with self.report.bar(f"{len(misses)} lamps: {what}", len(misses)) as up:
                t0 = time.perf_counter()
                for result in self.tracer.trace(lamps):
                    self.cache.insert(result)
                    self.manifest.data["photons"][result.lamp_id] = result.stats
                    if result.lamp_id not in in_improved:  # traced again after eviction: I has it already
                        improved.add(result.floor, result.floor_grid, self.scene.improve.texel_m,
                                     result.facade_index, result.facade_value, self.built(result.floor_grid))
                        self.manifest.data["improved"]["lamps"].append(result.lamp_id)
                        in_improved.add(result.lamp_id)
                        regions.append(result.floor_grid)
                        new_ids.append(result.lamp_id)
                    done += 1
                    up(done)
                seconds = time.perf_counter() - t0
            rate = f", {len(misses) * n_ph / max(seconds, 1e-9) / 1e6:.2f} M photons/s" if n_ph else ""
            self.report.info(f"  {len(misses)} lamps computed in {seconds:.2f} s ({what}{rate})")
        self.cache.flush()
        wrote = self._save_improved(regions, new_ids)
        return {"requested": len(ids), "hits": len(hits), "traced": len(misses), "improved": wrote}

    def built(self, grid: Grid) -> np.ndarray:
        """(H, W) uint8: 1 where a floor-texel grid's texel centre is under a building (the splat's mask)."""
        off = grid.lattice_offset(Grid(0.0, 0.0, self.trace_settings.floor_texel_m, 1, 1))
        if off is None:  # not on the floor-texel grid: footprints decide
            xs, ys = grid.centres()
            return self.prepared.buildings.inside(xs[None, :], ys[:, None]).astype(np.uint8)
        side = max(grid.width, grid.height)
        return self.tracer.masks.slot(*off, side, normaliser=False)[0][:grid.height, :grid.width]

    # ------------------------------------------------------------------ improved maps (push-pull)
    def _improved_key(self) -> str:
        from dataclasses import asdict

        from nightbake.stages.improve import FACADE_LEVEL

        return sha256_json({"trace": asdict(self.trace_settings), "facade_level": FACADE_LEVEL,
                            "prepared": self.manifest.output_hashes(["prepared"])})

    @cached_property
    def improved(self):
        """I: loaded when it belongs to these photon settings and this scene, else empty."""
        from nightbake.stages.improve import ImprovedMaps

        grid = self.floor_grid(self.scene.improve.texel_m)
        atlases = self.prepared.atlases
        rec = self.manifest.data.get("improved")
        names = ["I_floor", "I_coverage"] + [f"I_facade_{a}" for a in range(atlases.n_atlases)]
        if rec and rec.get("key") == self._improved_key() and self.manifest.outputs_intact(names):
            floor = read_exr(self.manifest.output_path("I_floor"))
            facades = {a: read_exr(self.manifest.output_path(f"I_facade_{a}")) for a in range(atlases.n_atlases)}
            return ImprovedMaps(grid, atlases, floor, facades, read_exr(self.manifest.output_path("I_coverage")))
        self.manifest.data["improved"] = {"key": self._improved_key(), "lamps": [], "L_base": None}
        maps = ImprovedMaps(grid, atlases)
        for lamp_id in self.cache.cached:  # the cache's lamps go straight back in
            image, g = self.cache.floor(lamp_id)
            maps.add(image, g, self.scene.improve.texel_m, *self.cache.facade(lamp_id), self.built(g))
            self.manifest.data["improved"]["lamps"].append(lamp_id)
        return maps

    def _save_improved(self, regions: list, new_ids: list[str] = ()) -> bool:
        """Write I and L of the remaining lamps (floor and facades) where they changed; record every
        lamp's state. ``regions``: the floor slots, ``new_ids``: the lamps newly computed. Returns
        whether anything was written."""
        from nightbake.stages.improve import remaining_aerial, remaining_facades

        imp = self.improved  # (creates the manifest's record when I starts anew)
        rec = self.manifest.data["improved"]
        names = ["I_floor", "I_coverage"] + [f"I_facade_{a}" for a in imp.facades]
        wrote = False
        if regions or not self.manifest.outputs_intact(names):
            self.save_exr("I_floor", "improved_floor.exr", imp.floor, "lux", imp.grid, lamps=len(rec["lamps"]))
            self.save_exr("I_coverage", "improved_coverage.exr", imp.coverage, "free share of the texel", imp.grid)
            for a, img in imp.facades.items():
                self.save_exr(f"I_facade_{a}", f"improved/facade_{a}.exr", img, "lux", atlas=a,
                              block=self.prepared.buildings.block_names[self.prepared.atlases.block[a]],
                              side=["exterior", "interior"][int(self.prepared.atlases.side[a])])
            wrote = True
        computed = set(rec["lamps"])
        L_path = self.manifest.output_path("L")
        if L_path is not None and L_path.is_file():
            L_hash = self.manifest.data["outputs"]["L"]["sha256"]
            grid = self.aerial_grid()
            aerial_ids = set(self.lamps.ids) - computed
            if rec.get("L_base") != L_hash or not self.manifest.outputs_intact(["L_remaining"]):
                # L itself changed (or L_remaining is gone): all of it, from the lamps never computed
                L_rem = remaining_aerial(np.zeros(grid.shape, np.float32), grid, self.lamps, aerial_ids, [grid],
                                         self.scene.aerial.r_max_m)
            elif regions:
                L_rem = remaining_aerial(read_exr(self.manifest.output_path("L_remaining")), grid, self.lamps,
                                         aerial_ids, regions, self.scene.aerial.r_max_m)
            else:
                L_rem = None
            if L_rem is not None:
                self.save_exr("L_remaining", "aerial_L_remaining.exr", L_rem, "lux", grid, lamps=len(aerial_ids))
                rec["L_base"] = L_hash
                wrote = True
        if self.unoccluded_facades and self.manifest.outputs_intact(self.facade_names("L_facade")):
            LF_hash = sha256_json(self.manifest.output_hashes(self.facade_names("L_facade")))
            aerial_ids = set(self.lamps.ids) - computed
            r_max = self.scene.aerial.r_max_m
            if rec.get("LF_base") != LF_hash or not self.manifest.outputs_intact(self.facade_names("L_facade_remaining")):
                LF_rem = remaining_facades(None, self.facade_texels, self.lamps, aerial_ids, None, r_max)
            elif new_ids:
                LF_rem = remaining_facades(self.load_facades("L_facade_remaining"), self.facade_texels, self.lamps,
                                           aerial_ids, new_ids, r_max)
            else:
                LF_rem = None
            if LF_rem is not None:
                self.save_facades("L_facade_remaining", "aerial_facades_remaining", LF_rem, lamps=len(aerial_ids))
                rec["LF_base"] = LF_hash
                wrote = True
        states = self.manifest.data["lamps"]
        cached = set(self.cache.cached)
        for i in self.lamps.ids:
            states[i] = {"state": "cached" if i in cached else "improved" if i in computed else "aerial"}
        self.manifest.save()
        return wrote

    def lighting(self, close: bool):
        """The lighting compose and measure use: E_total, with the cache for close views."""
        from nightbake.light.lighting import TotalLighting

        aerial = self.aerial_lighting()
        if not close:  # far views: L and I, as the paper's aerial approach
            return TotalLighting.build(aerial, self.improved, [], np.zeros(self.prepared.atlases.n_texels, np.float32),
                                       self.scene.improve.texel_m)
        cached = [self.cache.floor(i) for i in self.cache.cached]
        return TotalLighting.build(aerial, self.improved, cached, self.cache.facade_flat(), self.scene.improve.texel_m)

    def lamp_sources(self) -> dict[str, list[str]]:
        """Which lamps a view or a measurement takes from L, from I and from the cache."""
        states = self.manifest.data["lamps"]
        out: dict[str, list[str]] = {"aerial": [], "improved": [], "cached": []}
        for i in self.lamps.ids:
            out[states.get(i, {}).get("state", "aerial")].append(i)
        return out

    def typical_lamp_height(self) -> float:
        return float(np.median(self.lamps.position[:, 2])) if len(self.lamps) else 8.0

    # ------------------------------------------------------------------ writing
    def save_exr(self, name: str, rel: str, pixels: np.ndarray, units: str, grid: Grid | None = None,
                 channels: tuple[str, ...] | None = None, **info) -> None:
        path = self.out / rel
        attrs = {"units": units, **(grid.exr_attributes(self.scene.origin) if grid is not None else {})}
        write_exr(path, pixels, channels, attrs)
        a = np.asarray(pixels)
        extra = {"transform": grid.transform(self.scene.origin)} if grid is not None else {}
        self.manifest.record_output(name, path, shape=list(a.shape[:2]),
                                    channels=list(channels or (["Y"] if a.ndim == 2 else ["R", "G", "B"])),
                                    dtype="float32", units=units, **extra, **info)

    def save_json(self, name: str, rel: str, data: dict) -> None:
        path = self.out / rel
        write_text(path, json.dumps(data, indent=1) + "\n")
        self.manifest.record_output(name, path, kind="json")

    # ------------------------------------------------------------------ stages
    def run_stage(self, name: str, key: dict, outputs: list[str], fn: Callable[[], None]) -> bool:
        """Run ``fn`` unless the stage's key and outputs are unchanged; returns True if it ran."""
        digest = sha256_json(key)
        rec = self.manifest.data["stages"].get(name, {})
        if rec.get("key") == digest and self.manifest.outputs_intact(outputs):
            self.report.info(f"[dim]{name:<10} skipped: inputs and parameters unchanged[/dim]")
            rec["status"] = "skipped"
            self.manifest.save()
            return False
        t0 = time.perf_counter()
        fn()
        seconds = time.perf_counter() - t0
        self.manifest.data["stages"][name] = {"key": digest, "status": "done", "seconds": round(seconds, 4),
                                              "outputs": outputs}
        self.manifest.save()
        self.report.info(f"[green]{name:<10}[/green] done in {seconds:.2f} s")
        return True


# ----------------------------------------------------------------------------- stages

def run_preprocess(ws: Workspace) -> None:
    s = ws.scene
    hashes = ws.input_hashes
    key = {"inputs": {k: v for k, v in hashes.items() if k != "scene"},
           "params": {t: ws.manifest.data["parameters"].get(t) for t in ("floor", "night", "buildings", "grid")},
           "texels": [s.photons.facade_texel_m, s.photons.floor_texel_m, s.photons.splat_radius_m, s.aerial.r_max_m,
                      s.improve.texel_m],
           "format": preprocess.PREPARED_VERSION}
    outputs = ["prepared", "lamp_grid"] + (["floor_albedo"] if s.floor.orthophoto is not None else [])

    def work() -> None:
        refl = preprocess.floor_reflectance(s)
        if refl is not None:
            image, grid = refl
            ws.save_exr("floor_albedo", "floor_albedo.exr", image, "reflectance (linear)", grid)
        prepared = preprocess.prepare_geometry(s, ws.lamps)
        if prepared.buildings.dropped:
            ws.report.warn(f"{prepared.buildings.dropped} degenerate (zero-area) or repeated triangles dropped "
                           f"from {s.buildings.mesh}")
        path = ws.out / "prepared.npz"
        with atomic_path(path) as tmp:
            prepared.save(tmp)
        b = prepared.buildings
        ws.manifest.record_output("prepared", path, kind="npz", triangles=len(b), blocks=len(b.block_names),
                                  atlases=prepared.atlases.n_atlases, atlas_texels=prepared.atlases.n_texels,
                                  bvh_nodes=0 if prepared.bvh is None else prepared.bvh.n_nodes,
                                  domain_local=list(prepared.domain))
        ws.__dict__.pop("prepared", None)
        ws.save_json("lamp_grid", "lamp_grid.json", preprocess.lamp_grid(ws.lamps, s.grid.cell_m, prepared.domain))

    ws.run_stage("preprocess", key, outputs, work)


def run_bake(ws: Workspace) -> None:
    s = ws.scene
    hashes = ws.input_hashes
    key = {"lamps": hashes["lamps"], "profiles": {k: v for k, v in hashes.items() if k.startswith("profile:")},
           "aerial": ws.manifest.data["parameters"]["aerial"], "default_profile": s.lamps.default_profile,
           "prepared": ws.manifest.output_hashes(["prepared"]), "improve_texel": s.improve.texel_m}

    facades = ws.facade_names("L_facade") if ws.unoccluded_facades else []

    def work() -> None:
        grid = ws.aerial_grid()
        with ws.report.bar(f"aerial map L, {len(ws.lamps)} lamps, {grid.width}×{grid.height}", grid.height) as up:
            L = bake.aerial_map(ws.lamps, grid, s.aerial.r_max_m, progress=lambda d, t: up(d))
        ws.save_exr("L", "aerial_L.exr", L, "lux", grid, lamps=len(ws.lamps))
        if facades:  # the facade twin of L: every lamp's unoccluded light on every facade texel in its reach
            ws.save_facades("L_facade", "aerial_facades",
                            bake.facade_map(ws.lamps, ws.facade_texels, s.aerial.r_max_m), lamps=len(ws.lamps))
        ws.manifest.data["lamps"] = {i: {"state": "aerial"} for i in ws.lamps.ids}

    ws.run_stage("bake", key, ["L"] + facades, work)


def run_compose(ws: Workspace, camera_file: Path, trace: bool = True, aerial_only: bool = False) -> Path:
    """Render one camera; returns the PNG path. A close camera traces the lamps it needs first
    (unless ``trace`` is off); ``aerial_only`` renders from L of every lamp (the far solution)."""
    s = ws.scene
    cam = load_camera(camera_file, s.origin)
    ws.manifest.record_input(f"camera:{cam.name}", Path(camera_file))
    close = cam.position[2] < s.compose.close_height_m and not aerial_only
    if close and trace:
        ws.ensure_traced(close_lamps(ws, cam))
    name = f"{cam.name}-L" if aerial_only else cam.name
    state = {"cache": ws.cache.cached, "improved": ws.manifest.data.get("improved", {}).get("lamps", [])}
    key = {"camera": sha256_file(Path(camera_file)), "compose": ws.manifest.data["parameters"]["compose"],
           "materials": [ws.manifest.data["parameters"].get(t) for t in ("floor", "buildings")],
           "upstream": ws.manifest.output_hashes(["prepared", "L", "L_remaining", "I_floor", "floor_albedo"]
                                                 + ws.facade_names("L_facade") + ws.facade_names("L_facade_remaining")),
           "state": None if aerial_only else state, "close": close, "aerial_only": aerial_only}
    names = [f"view:{name}:exr", f"view:{name}:png"]

    def work() -> None:
        if aerial_only:
            light = ws.aerial_lighting(remaining=False)
            sources = {"aerial": list(ws.lamps.ids), "improved": [], "cached": []}
        else:
            light = ws.lighting(close)
            sources = ws.lamp_sources()
            if not close:  # far views read I for every computed lamp
                sources = {"aerial": sources["aerial"], "improved": sources["improved"] + sources["cached"],
                           "cached": []}
        image = render_view(ws, cam, light)
        ws.save_exr(names[0], f"views/{name}.exr", image, "cd/m2", camera=str(camera_file))
        png = ws.out / "views" / f"{name}.png"
        write_png(png, compose.tone_map(image, cam.exposure))
        ws.manifest.record_output(names[1], png, shape=[cam.height, cam.width], channels=["R", "G", "B"],
                                  dtype="uint8", units="display sRGB", exposure=cam.exposure)
        ws.manifest.data["views"][name] = {"camera": str(camera_file), "close": close, "sources": sources,
                                           "clamped_lux": getattr(light, "clamped", 0.0)}

    ws.run_stage(f"compose:{name}", key, names, work)
    return ws.out / "views" / f"{name}.png"


def close_lamps(ws: Workspace, cam: Camera, coarse: tuple[int, int] = (80, 45)) -> list[str]:
    """The lamps that light what a close camera sees near it: the lamp grid is queried around
    the camera, and a lamp is kept when its reach holds a point the camera sees within two grid
    cells. Farthest first: when they outnumber the cache, the nearest are the ones it keeps."""
    from dataclasses import replace

    c = ws.scene.grid.cell_m
    r_max = ws.scene.aerial.r_max_m
    near_ids = lamps_near_camera(ws, cam, 2 * c + r_max)
    if not near_ids:
        return []
    small = replace(cam, width=coarse[0], height=coarse[1])
    eye, dirs = compose.primary_rays(small)
    t, prim, _, _ = ws.device.closest_hits(np.broadcast_to(eye, dirs.shape), dirs, np.float32(2 * c))
    seen = (eye + t.astype(np.float64)[:, None] * dirs)[prim != -1][:, :2]
    idx = np.array([ws.lamps.index_of(i) for i in near_ids])
    xy = ws.lamps.position[idx, :2]
    lit = np.zeros(len(idx), bool)
    for k0 in range(0, len(seen), 512):
        d2 = ((seen[None, k0:k0 + 512] - xy[:, None]) ** 2).sum(-1)
        lit |= (d2 <= r_max**2).any(axis=1)
    order = np.argsort(np.hypot(*(xy - eye[:2]).T))
    # traced farthest first, so the nearest stay in the cache when it is too small for all
    return [near_ids[k] for k in order[::-1] if lit[k]]


def lamps_near_camera(ws: Workspace, cam: Camera, radius: float | None = None) -> list[str]:
    """The lamps of the grid cells a disc around the camera touches (default: one cell —
    the camera's cell and the eight around it; paper: 40 m cells)."""
    grid = json.loads(ws.manifest.output_path("lamp_grid").read_text())
    r = ws.scene.grid.cell_m if radius is None else radius
    return preprocess.lamps_near(grid, cam.position[0], cam.position[1], r)


def run_trace(ws: Workspace, lamp_ids: list[str]) -> dict:
    """Trace (or find in the cache) the given lamps; the trace stage of `nightbake trace`."""
    unknown = [i for i in lamp_ids if i not in set(ws.lamps.ids)]
    if unknown:
        raise NightbakeError(f"no lamp with id {unknown[0]!r} in {ws.scene.lamps.file}")
    t0 = time.perf_counter()
    summary = ws.ensure_traced(lamp_ids)
    status = "done" if summary["traced"] else "skipped"
    ws.manifest.data["stages"]["trace"] = {"status": status, "seconds": round(time.perf_counter() - t0, 4),
                                           **summary}
    ws.manifest.save()
    if not summary["traced"]:
        ws.report.info(f"[dim]{'trace':<10} skipped: the {summary['requested']} lamps needed are in the cache[/dim]")
    return summary


def lamps_reaching(ws: Workspace, grid: Grid) -> list[str]:
    """Ids of the lamps whose reach (r_max) touches a grid's rectangle."""
    p = ws.lamps.position
    dx = np.maximum(np.maximum(grid.x0 - p[:, 0], p[:, 0] - grid.x1), 0.0)
    dy = np.maximum(np.maximum(grid.y0 - p[:, 1], p[:, 1] - grid.y1), 0.0)
    return [ws.lamps.ids[i] for i in np.flatnonzero(dx * dx + dy * dy <= ws.scene.aerial.r_max_m**2)]


def run_measure(ws: Workspace, window: tuple[float, float, float, float], texel: float, source: str,
                lamp_ids: list[str] | None = None):
    """Floor illuminance over a world window from one source (see nightbake.stages.measure)."""
    from nightbake.stages.measure import SOURCES, Measurement, sample_floor_map, window_grid

    if source not in SOURCES:
        raise NightbakeError(f"--source {source!r}: choose one of {', '.join(SOURCES)}")
    grid = window_grid(window, texel, ws.scene.origin)
    if lamp_ids is None:
        lamp_ids = lamps_reaching(ws, grid)
    unknown = [i for i in lamp_ids if i not in set(ws.lamps.ids)]
    if unknown:
        raise NightbakeError(f"--lamps: no lamp with id {unknown[0]!r} in {ws.scene.lamps.file}")
    xs, ys = grid.centres()
    if source == "aerial":
        sub = ws.lamps.subset([ws.lamps.index_of(i) for i in lamp_ids])
        lux = bake.aerial_map(sub, grid, ws.scene.aerial.r_max_m).astype(np.float64)
    elif source == "photons":
        lux = np.zeros(grid.shape)
        cap = ws.scene.cache.capacity_lamps
        for k in range(0, len(lamp_ids), cap):  # no more at a time than the cache holds
            part = lamp_ids[k:k + cap]
            ws.ensure_traced(part)
            for i in part:
                image, g = ws.cache.floor(i)
                lux += sample_floor_map(image, g, grid)
    else:  # the very E_total a close view composes (all the scene's lamps)
        ws.ensure_traced([])
        lux = ws.lighting(close=True).floor_grid(grid)
    out = np.where(ws.built(grid) > 0, np.nan, lux).astype(np.float32)
    return Measurement(grid, out, source, tuple(lamp_ids))


def render_view(ws: Workspace, cam: Camera, light) -> np.ndarray:
    b = ws.prepared.buildings
    c = ws.scene.compose
    return compose.render(cam, ws.device, b.normals, b.material, ws.materials(), light, ws.lamps.position,
                          c.sky_cd_m2, c.ambient_lux)


def run_improve(ws: Workspace) -> None:
    """Bring I and L of the remaining lamps up to date (also done by trace and compose)."""
    t0 = time.perf_counter()
    wrote = ws.ensure_traced([])["improved"]
    ws.manifest.data["stages"]["improve"] = {"status": "done" if wrote else "skipped",
                                             "seconds": round(time.perf_counter() - t0, 4),
                                             "lamps_in_I": len(ws.manifest.data["improved"]["lamps"])}
    ws.manifest.save()
    ws.report.info(f"{'improve':<10} {len(ws.manifest.data['improved']['lamps'])} lamps in I" if wrote else
                   f"[dim]{'improve':<10} skipped: I and L are up to date[/dim]")


@dataclass(frozen=True)
class RunResult:
    views: list[Path]


def run_all(ws: Workspace, cameras: list[Path] | None = None) -> RunResult:
    """Every stage in order: preprocess, bake, trace (the lamps the close cameras need), improve,
    compose (the scene's cameras, or the given ones)."""
    cams = cameras if cameras is not None else list(ws.scene.compose.cameras)
    run_preprocess(ws)
    run_bake(ws)
    needed = []
    for c in cams:
        cam = load_camera(c, ws.scene.origin)
        if cam.position[2] < ws.scene.compose.close_height_m:
            needed += close_lamps(ws, cam)
    run_trace(ws, list(dict.fromkeys(needed)))
    run_improve(ws)
    views = [run_compose(ws, c) for c in cams]
    return RunResult(views)
