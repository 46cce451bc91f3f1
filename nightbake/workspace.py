"""A scene and its output folder: the manifest, lazily loaded inputs and products, the files.

The workspace loads what a stage asks for once (the lamps, the prepared geometry,
its device buffers, the floor masks, the light state) and forgets it on an explicit
:meth:`Workspace.invalidate` when the product it came from is made again. It writes
every file atomically and records it in the manifest; :meth:`Workspace.run_product`
skips a product whose key (:mod:`nightbake.store.keys`) and files are unchanged.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Callable, Iterable
from functools import cached_property
from pathlib import Path

import numpy as np

from nightbake.config import Scene
from nightbake.core import budget
from nightbake.core.atlas import AtlasMaps
from nightbake.core.budget import release_freed_memory
from nightbake.core.geometry import GLASS
from nightbake.core.imageio import atomic_path, link_or_copy, read_exr, write_exr
from nightbake.core.lamps import Lamps, load_lamps
from nightbake.core.raster import Grid
from nightbake.device.facades import FacadeTexels
from nightbake.errors import NightbakeError
from nightbake.light.lighting import AerialLighting
from nightbake.photometry import TABLE
from nightbake.progress import Reporter
from nightbake.stages import bake, compose, preprocess
from nightbake.store import keys as K
from nightbake.store.manifest import (PART_FILES, AerialRecord, Manifest, OutputRecord, sha256_json, stored_parts,
                                      tile_file)
from nightbake.store.pages import FacadePages, page_atlases, page_key, write_page
from nightbake.store.tiles import TiledMap, TileId, Tiling, tile_key

# what each lazily loaded attribute is made from: invalidating one forgets those made from it
DEPENDS = {
    "lamps": ("domain_key", "light", "tints"),
    "prepared": ("device", "floor_masks", "has_glass", "light"),
    "floor_albedo": ("light", "_materials"),
    "lamp_grid": ("light",),
}
STAGE_OF = {"prepared": "preprocess", "floor_albedo": "preprocess", "lamp_grid": "preprocess", "L": "bake",
            "L_facade": "bake"}  # and the light state's maps: improve


class Workspace:
    """A scene and its output folder."""

    def __init__(self, scene: Scene, out: Path, reporter: Reporter | None = None):
        budget.map_large_arrays()
        self.scene = scene
        self.out = Path(out)
        self.report = reporter or Reporter(quiet=True)
        self.out.mkdir(parents=True, exist_ok=True)
        self.manifest = Manifest(self.out)
        m = self.manifest
        m.scene = {"path": str(scene.path), "name": scene.scene.name, "origin": list(scene.scene.origin)}
        m.parameters = scene.parameters()
        self.files = K.InputFiles(scene.root, m.inputs)
        self.cluster = None  # a light.cluster.Cluster that traces the lamps, or None: in-process

    def invalidate(self, *names: str) -> None:
        """Forget loaded attributes (and what was made from them): their product was made again."""
        for name in names:
            self.__dict__.pop(name, None)
            self.invalidate(*DEPENDS.get(name, ()))

    # ------------------------------------------------------------------ inputs
    @cached_property
    def lamps(self) -> Lamps:
        t = self.scene.lamps
        return load_lamps(t.file, self.scene.origin, t.default_profile, t.default_spectrum)

    @cached_property
    def tints(self) -> dict[str, np.ndarray]:
        """Canonical spectrum → (3,) linear Rec.709 tint (luminance 1) of every spectrum the lamps use."""
        from nightbake.photometry import spectra

        white = spectra.check_spectrum(self.scene.lamps.white_point, self.scene.lamps.file.parent)
        return {sp: spectra.tint(sp, white) for sp in self.spectra}

    def lamp_tints(self) -> np.ndarray:
        """(n, 3) each lamp's tint, in lamp order."""
        return np.array([self.tints[sp] for sp in self.lamps.spectra]).reshape(-1, 3)

    def record_inputs(self) -> None:
        """Hash every input file of the scene into the manifest (by path relative to the scene)."""
        s = self.scene
        files = [("scene", s.path), ("lamps", s.lamps.file)]
        if s.buildings is not None:
            files.append(("mesh", s.buildings.mesh))
        if s.floor.orthophoto is not None:
            files.append(("orthophoto", s.floor.orthophoto))
        if s.night is not None and s.night.photo is not None:
            files.append(("night_photo", s.night.photo))
        files += [("profile", Path(p.meta["path"])) for p in self.lamps.profiles
                  if p.kind == TABLE and "path" in p.meta]
        files += [("spectrum", Path(sp)) for sp in self.spectra if sp.endswith(".csv")]
        if s.roads is not None:
            files.append(("roads", s.roads.file))
        for role, path in files:
            self.files.sha256(path, role)

    # ------------------------------------------------------------------ keys of the scene products
    @cached_property
    def geometry_key(self) -> str:
        s = self.scene
        mesh = self.files.sha256(s.buildings.mesh, "mesh") if s.buildings is not None else None
        return K.geometry_key(mesh, s.photons.facade_texel_m, s.scene.origin, preprocess.PREPARED_VERSION,
                              s.buildings.tile_m if s.buildings is not None else None)

    @cached_property
    def albedo_key(self) -> str:
        s = self.scene
        night = s.night.photo if s.night is not None else None
        return K.albedo_key(self.files.sha256(s.floor.orthophoto, "orthophoto"),
                            None if night is None else self.files.sha256(night, "night_photo"), s.floor.bounds,
                            s.night.dark_threshold if night is not None else None, s.scene.origin)

    @cached_property
    def domain_key(self) -> str:
        s = self.scene
        return K.domain_key(self.lamps, self.geometry_key, preprocess.domain_reach(s), s.floor.bounds, s.scene.origin,
                            s.grid.cell_m)

    @cached_property
    def kernel_device(self) -> str:
        """The OpenCL platform, device and driver the kernels run on: every kernel-made map's bits depend
        on them, so its key does."""
        from nightbake.device.runtime import runtime

        return runtime().identity

    # ------------------------------------------------------------------ products
    @cached_property
    def prepared(self) -> preprocess.Prepared:
        return preprocess.Prepared.load(self.need("prepared"))

    @cached_property
    def lamp_grid(self) -> dict:
        return json.loads(self.need("lamp_grid").read_text(encoding="utf-8"))

    @property
    def domain(self) -> tuple[float, float, float, float]:
        """The local floor rectangle every light map covers: in the manifest, so that a stage does not
        read a city's lamp grid for it (a folder of an earlier version has it in the grid only)."""
        self.need("lamp_grid")
        domain = self.manifest.outputs["lamp_grid"].info.get("domain_local")
        return tuple(domain if domain is not None else self.lamp_grid["domain_local"])

    @cached_property
    def device(self):
        from nightbake.device.rays import DeviceScene

        return DeviceScene(self.prepared.bvh, self.prepared.buildings.triangles)

    @cached_property
    def floor_masks(self):
        """The under-building masks, their tiles stored in ``masks/<key>/`` and read back by every later
        process; a folder of another key (other geometry, texel, splat radius or device) is stale."""
        import shutil

        from nightbake.device.floor import FloorMasks

        p = self.scene.photons
        key = K.digest({"geometry": self.geometry_key, "texel": p.floor_texel_m, "splat_radius": p.splat_radius_m,
                        "tile": FloorMasks.TILE, "device": self.kernel_device})[:K.KEY_CHARS]
        root = self.out / "masks"
        for old in root.glob("*"):  # nothing where the folder is not yet
            if old.name != key:
                shutil.rmtree(old, ignore_errors=True)
        return FloorMasks(self.prepared.near, p.floor_texel_m, p.splat_radius_m, store=root / key)

    @cached_property
    def has_glass(self) -> bool:
        b = self.prepared.buildings
        return bool(len(b) and (b.material == GLASS).any())

    @cached_property
    def light(self):
        """The light state (:class:`nightbake.light.state.LightState`)."""
        from nightbake.light.state import LightState

        return LightState(self)

    def aerial_grid(self) -> Grid:
        return self.floor_grid(self.scene.aerial.texel_m)

    def floor_grid(self, texel: float) -> Grid:
        """A grid over the floor domain, anchored on the improved-map texel so all maps align."""
        return Grid.covering(*self.domain, texel, anchor=self.scene.improve.texel_m)

    def need(self, name: str) -> Path:
        """The file (or a tiled map's folder) of an output that must exist (else: which command makes it)."""
        p = self.manifest.output_path(name)
        rec = self.manifest.outputs.get(name)
        if p is None or not (p.is_file() or stored_parts(rec.info) is not None):
            stage = STAGE_OF.get(name.partition(":")[0], "improve")
            raise NightbakeError(f"{name} is missing: run `nightbake {stage}` first", self.out)
        return p

    def load(self, name: str) -> np.ndarray:
        """An EXR output whole (a tiled map assembled: small scenes, tests and studies only)."""
        path = self.need(name)
        return self.tiled(name).whole() if "tiles" in self.manifest.outputs[name].info else read_exr(path)

    def tiled(self, name: str, keep: int = 8) -> TiledMap:
        """A tiled map output, read a tile at a time."""
        folder = self.need(name)
        info = self.manifest.outputs[name].info
        if "tiles" not in info:  # one EXR (as an earlier version stored every map): a single tile
            image = self.load(name)
            return TiledMap(Tiling(Grid.from_transform(info["transform"]), max(image.shape[:2])), lambda t: image,
                            len(info["channels"]), keep)
        tiles = info["tiles"]

        def load(t: TileId) -> np.ndarray | None:
            entry = tiles.get(tile_key(t))
            return None if entry is None or entry[1] is None else read_exr(folder / tile_file(tile_key(t)))
        return TiledMap(Tiling(Grid.from_transform(info["transform"]), info["tile"]["side"]), load,
                        len(info["channels"]), keep)

    def tiling(self, grid: Grid) -> Tiling:
        return Tiling(grid, self.scene.tiles.texels)

    def materials(self) -> compose.Materials:
        if "_materials" not in self.__dict__:
            s = self.scene
            image = self.tiled("floor_albedo") if s.floor.orthophoto is not None else None
            b = s.buildings
            self.__dict__["_materials"] = compose.Materials(image, s.floor.albedo,
                                                            b.facade_albedo if b else 0.35,
                                                            b.roof_albedo if b else -1.0, b.glass_ior if b else 1.5)
        return self.__dict__["_materials"]

    # ------------------------------------------------------------------ aerial maps
    @property
    def unoccluded_facades(self) -> bool:
        """Whether untraced lamps light the facades with the facade twin of L (else the paper's dimming)."""
        return self.scene.aerial.facade_model == "unoccluded" and self.prepared.atlases.n_texels > 0

    def facades(self, name: str, keep: int = 8) -> FacadePages:
        """A paged facade map output, read a page at a time."""
        return FacadePages(self.need(name), self.manifest.outputs[name].info["pages"], keep)

    def load_facades(self, name: str) -> np.ndarray:
        """A paged facade map as one flat (T,) float32 array (tests and studies: the stages work page by page)."""
        a, pages = self.prepared.atlases, self.facades(name)
        out = np.zeros(a.n_texels, np.float32)
        for k in range(a.n_atlases):
            img = pages.atlas(k)
            if img is not None:
                out[a.offset[k]:a.offset[k + 1]] = img.ravel()
        return out

    @property
    def spectra(self) -> list[str]:
        """The distinct spectra of the lamps, in order of first use."""
        return list(dict.fromkeys(self.lamps.spectra))

    def update_aerial(self, name: str, lamps: Lamps, facade: bool = False) -> bool:
        """Bring an aerial map (``L``/``L_remaining``, or with ``facade`` its twin) to exactly what a whole
        bake of ``lamps`` gives — and, where the scene's lamps have several spectra, the map of each
        spectrum's lamps (``NAME:SLUG``), which views tint. Returns whether anything was written."""
        from nightbake.photometry.spectra import slug

        m = self.manifest
        if facade and not self.unoccluded_facades:  # no facade texels, or the paper's dimming: no twin
            gone = [n for n in m.outputs if n.partition(":")[0] == name]
            for n in gone:
                self.delete_output(n)
                m.aerial.pop(n, None)
            return bool(gone)
        wrote = self._update_aerial(name, lamps, facade)
        groups = {slug(sp): sp for sp in self.spectra} if len(self.spectra) > 1 else {}
        for g, sp in groups.items():
            rows = [k for k, lamp_sp in enumerate(lamps.spectra) if lamp_sp == sp]
            wrote |= self._update_aerial(f"{name}:{g}", lamps.subset(rows), facade)
        for old in [n for n in m.aerial if n.startswith(name + ":") and n.partition(":")[2] not in groups]:
            del m.aerial[old]  # a spectrum no lamp has any more
            self.delete_output(old)
        return wrote

    def aerial_names(self, remaining: bool) -> list[str]:
        """The outputs holding L (``remaining``: of the lamps never computed): the map, its facade twin, and
        their per-spectrum maps."""
        floor, facade = ("L_remaining", "L_facade_remaining") if remaining else ("L", "L_facade")

        return sorted(n for n in self.manifest.outputs if n.partition(":")[0] in (floor, facade))

    def _update_aerial(self, name: str, lamps: Lamps, facade: bool) -> bool:
        """One aerial map, re-baked only where the lamps that reach it came, went or changed since it was
        made; L of the remaining lamps starts from L (its twin from L's twin)."""
        s, m = self.scene, self.manifest
        base_name, _, group = name.partition(":")
        stem = {"L": "aerial_L", "L_remaining": "aerial_L_remaining", "L_facade": "aerial_facades",
                "L_facade_remaining": "aerial_facades_remaining"}[base_name] + (f"_{group}" if group else "")
        donor = name.replace("_remaining", "") if "_remaining" in base_name else None
        if facade:
            return self._update_facade_twin(name, stem, lamps, donor)
        grid = self.aerial_grid()
        preprocess.check_map(grid.width * grid.height, max(grid.shape), "L", f"[aerial] texel_m = {grid.texel:g} over "
                             f"a {grid.width * grid.texel:.4g} × {grid.height * grid.texel:.4g} m floor",
                             "raise [aerial] texel_m", self.out, s.path, s.line_of("aerial", "texel_m"))
        tiling = self.tiling(grid)
        base = K.digest({"grid": grid.transform(), "r_max": s.aerial.r_max_m, "tile": tiling.side,
                         "device": self.kernel_device, **s.aerial.lookup_key})
        members = tiling.members(lamps.position[:, :2], s.aerial.r_max_m * (1 + 1e-6) + 1e-3 * grid.texel)
        sig = K.aerial_signatures(lamps)
        keys = {t: sig.of_rows(base, members.get(t, ())) for t in tiling}
        old = m.outputs.get(name)
        with self.report.bar(f"aerial map {name}, {len(lamps)} lamps, {grid.width}×{grid.height} in {len(tiling)} "
                             "tiles", len(tiling)) as up:
            def produce(t: TileId) -> np.ndarray:
                rows, cols = tiling.window(t)
                return bake.aerial_map(lamps.subset(members.get(t, [])), grid, s.aerial.r_max_m, rows=rows, cols=cols,
                                       octahedral=s.aerial.octahedral)
            self.save_tiles(name, stem, tiling, keys, produce, "lux", donors=(donor,) if donor else (), progress=up,
                            lamps=len(lamps))
        m.aerial[name] = AerialRecord(base, {})
        m.save()
        return old is None or old.sha256 != m.outputs[name].sha256

    def facade_pages(self) -> np.ndarray:
        """(P + 1,) first atlas of each page the facade stages work in: [tiles] texels² texels a page."""
        return self.prepared.atlases.pages(self.scene.tiles.texels ** 2)

    def _update_facade_twin(self, name: str, folder: str, lamps: Lamps, donor: str | None) -> bool:
        """The facade twin of L (or of the remaining lamps), baked page by page: a page whose lamps in
        reach are those it was baked with keeps its file, one whose lamps ``donor``'s page had is linked
        from it, the others are baked."""
        s, m, a = self.scene, self.manifest, self.prepared.atlases
        r_max = s.aerial.r_max_m
        base = K.digest({"geometry": self.geometry_key, "r_max": r_max, "device": self.kernel_device,
                         **s.aerial.lookup_key})
        sig = K.aerial_signatures(lamps)
        starts = self.facade_pages()

        def near(a0: int, a1: int) -> np.ndarray:  # found again when baked: a city's lists are megabytes
            # a hair wider than r_max: the kernel decides per texel in float32
            return bake.lamps_near_box(lamps, a.page_box(a0, a1), r_max * (1 + 1e-6) + 1e-3 * a.texel_m)
        keys = {page_key(a0, a1): sig.of_rows(K.digest([base, a0, a1]), near(a0, a1))
                for a0, a1 in zip(starts[:-1].tolist(), starts[1:].tolist())}

        def produce(a0: int, a1: int) -> list[np.ndarray]:
            page = a.page(a0, a1)
            flat = bake.facade_map(lamps.subset(near(a0, a1)), FacadeTexels(
                self.prepared.buildings.subset(page.triangles), page.atlases), r_max, s.aerial.octahedral)
            return [page.atlases.image(flat, k) for k in range(a1 - a0)]
        old = m.outputs.get(name)
        with self.report.bar(f"facade map {name}, {len(lamps)} lamps, {a.n_atlases} atlases in {len(keys)} pages",
                             len(keys)) as up:
            self.save_pages(name, folder, keys, produce, "lux", donors=(donor,) if donor else (), progress=up)
        m.aerial[name] = AerialRecord(base, {})
        m.save()
        return old is None or old.sha256 != m.outputs[name].sha256

    def aerial_lighting(self, remaining: bool = True, spectrum: str | None = None) -> AerialLighting:
        """L and the facade light of the lamps never computed (``remaining``), or of every lamp; of the
        lamps of one ``spectrum`` only, where the scene has several."""
        from nightbake.photometry.spectra import slug

        b = self.prepared.buildings
        group = f":{slug(spectrum)}" if spectrum is not None and len(self.spectra) > 1 else ""
        L = self.tiled(("L_remaining" if remaining else "L") + group)
        facades = None
        if self.unoccluded_facades:
            facades = AtlasMaps(self.prepared.atlases,
                                self.facades(("L_facade_remaining" if remaining else "L_facade") + group).atlas)
        return AerialLighting(L, self.typical_lamp_height(), b.triangles, b.normals, facades)

    def typical_lamp_height(self) -> float:
        return float(np.median(self.lamps.position[:, 2])) if len(self.lamps) else 8.0

    # ------------------------------------------------------------------ writing
    def save_exr(self, name: str, rel: str, pixels: np.ndarray, units: str, grid: Grid | None = None,
                 channels: tuple[str, ...] | None = None, **info) -> None:
        """Write an EXR output and record it — unless the file already holds these very pixels and
        attributes."""
        m, path = self.manifest, self.out / rel
        attrs = {"units": units, **(grid.exr_attributes(self.scene.origin) if grid is not None else {})}
        a = np.ascontiguousarray(pixels, np.float32)
        content = K.digest({"pixels": hashlib.sha256(a.tobytes()).hexdigest(), "shape": list(a.shape),
                            "attributes": attrs, "channels": list(channels or ()), "rel": rel, "info": info})
        rec = m.outputs.get(name)
        if rec is not None and rec.info.get("content") == content and m.outputs_intact([name]):
            return
        write_exr(path, a, channels, attrs)
        extra = {"transform": grid.transform(self.scene.origin)} if grid is not None else {}
        m.record_output(name, path, shape=list(a.shape[:2]), channels=list(channels or (
            ["Y"] if a.ndim == 2 else ["R", "G", "B"])), dtype="float32", units=units, content=content, **extra, **info)

    def save_tiles(self, name: str, rel: str, tiling: Tiling, keys: dict[TileId, str],
                   produce: Callable[[TileId], np.ndarray], units: str, channels: tuple[str, ...] | None = None,
                   donors: tuple[str, ...] = (), progress: Callable[[int], None] | None = None, **info) -> None:
        """Bring the tiled map output ``name`` (folder ``rel``) to the tiles whose keys are ``keys``
        (:meth:`_save_parts`)."""
        tiles = {tile_key(t): t for t in keys}

        def write(tk: str, path: Path) -> bool:
            pixels = np.ascontiguousarray(produce(tiles[tk]), np.float32)
            lit = bool(pixels.any())
            if lit:
                write_exr(path, pixels, channels, {"units": units, **tiling.tile_grid(tiles[tk]).exr_attributes(
                    self.scene.origin)})
            return lit
        g = tiling.grid
        self._save_parts(name, rel, "tiles", {"tile": tiling.describe(), "transform": g.transform(self.scene.origin)},
                         {tile_key(t): k for t, k in keys.items()}, write, donors, progress,
                         {"shape": [g.height, g.width], "channels": list(channels or ["Y"]), "dtype": "float32",
                          "units": units, **info})

    def save_pages(self, name: str, rel: str, keys: dict[str, str], produce: Callable[[int, int], list[np.ndarray]],
                   units: str, donors: tuple[str, ...] = (), progress: Callable[[int], None] | None = None) -> None:
        """Bring the paged facade map output ``name`` (folder ``rel``) to the pages whose keys are ``keys``
        (by :func:`page_key`; ``produce(a0, a1)`` gives the (h, w) images of atlases a0:a1) (:meth:`_save_parts`)."""
        at, b = self.prepared.atlases, self.prepared.buildings

        def write(pk: str, path: Path) -> bool:
            a0, a1 = page_atlases(pk)
            images = [np.ascontiguousarray(img, np.float32) for img in produce(a0, a1)]
            lit = any(img.any() for img in images)
            if lit:
                names = b.block_names.take(at.block[a0:a1])  # one read for the page's atlases
                write_page(path, a0, images, [{"block": n, "side": ["exterior", "interior"][int(side)]}
                                              for n, side in zip(names, at.side[a0:a1].tolist())], units)
            return lit
        for old in [n for n in self.manifest.outputs if n.rpartition("_")[0] == name and n.rpartition("_")[2].isdigit()]:
            self.delete_output(old)  # the map of one file per atlas an earlier version kept
        self._save_parts(name, rel, "pages", {}, keys, write, donors, progress,
                         {"atlases": at.n_atlases, "dtype": "float32", "units": units})

    def _save_parts(self, name: str, rel: str, field: str, layout: dict, keys: dict[str, str],
                    write: Callable[[str, Path], bool], donors: tuple[str, ...], progress: Callable[[int], None] | None,
                    info: dict) -> None:
        """Bring output ``name``, a map stored in parts (``field``: "tiles" or "pages") in folder ``rel``, to
        the parts whose keys are ``keys``: a part whose key and file are unchanged is kept, one whose key a
        ``donors`` map laid out alike holds is linked from it, the others are written by ``write(part,
        path)``, which returns False (and writes nothing) for a part of zeros."""
        m, folder = self.manifest, self.out / rel
        file_of = PART_FILES[field]

        def parts_of(n: str) -> dict:  # the parts of output n, if it is laid out as this map
            rec = m.outputs.get(n)
            if rec is None or field not in rec.info or any(rec.info.get(k) != v for k, v in layout.items()):
                return {}
            return rec.info[field]
        prev = m.outputs.get(name)
        mine = prev is not None and prev.path == rel
        if prev is not None and not mine:  # a map stored elsewhere, or whole by an earlier version
            self.delete_output(name)
        stale = prev.info.get(field, {}) if mine else {}  # whatever its layout: removed unless still used
        old = parts_of(name) if mine else {}
        sources = [(self.out / m.outputs[d].path, parts_of(d)) for d in donors if d in m.outputs]
        new = {}
        for done, (part, key) in enumerate(keys.items(), 1):
            path = folder / file_of(part)
            hit = next(((src, e) for src, e in ((f, d.get(part)) for f, d in [(folder, old), *sources])
                        if e is not None and e[0] == key
                        and (e[1] is None or m.hashes.intact(src / file_of(part), e[1]))),
                       None)
            if hit is not None:
                src, entry = hit
                if src != folder or entry[1] is None:
                    path.unlink(missing_ok=True)
                    if entry[1] is not None:
                        link_or_copy(src / file_of(part), path)
                        m.hashes.known_as(src / file_of(part), entry[1])  # a link moves both files' ctime
                        m.hashes.known_as(path, entry[1])
                new[part] = list(entry)
            elif write(part, path):
                new[part] = [key, m.hashes.sha256(path)]
            else:
                path.unlink(missing_ok=True)
                new[part] = [key, None]
            release_freed_memory()
            if progress:
                progress(done)
        for part in set(stale) - set(new):
            (folder / file_of(part)).unlink(missing_ok=True)
        content = sha256_json({p: sha for p, (_, sha) in new.items()})  # what the parts hold, not why
        m.outputs[name] = OutputRecord(rel, content, json.loads(json.dumps(
            {"kind": field, **layout, **info, field: new})))

    def delete_output(self, name: str) -> None:
        """Remove an output's file (a tiled map's tiles and folder) and its record."""
        m = self.manifest
        rec = m.outputs.get(name)
        if rec is None:
            return
        path, stored = m.output_path(name), stored_parts(rec.info)
        if stored is not None:
            parts, file_of = stored
            for part in parts:
                (path / file_of(part)).unlink(missing_ok=True)
            with contextlib.suppress(OSError):
                path.rmdir()
        else:
            path.unlink(missing_ok=True)
        m.forget_output(name)

    def save_json(self, name: str, rel: str, data: dict | Iterable[str], **info) -> None:
        """Write and record a JSON output: a document, or its text in pieces (written as they come)."""
        path = self.out / rel
        pieces = json.JSONEncoder(indent=1).iterencode(data) if isinstance(data, dict) else data
        with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
            f.writelines(pieces)
            f.write("\n")
        self.manifest.record_output(name, path, kind="json", **info)

    def run_product(self, name: str, key: str, outputs: list[str], make) -> bool:
        """Make a product unless its key matches and its outputs are intact; returns whether it was made."""
        m = self.manifest
        if m.products.get(name) == key and m.outputs_intact(outputs):
            return False
        make()
        m.products[name] = key
        m.save()
        return True
