"""A corpus of bad and extreme inputs over every command, run in-process (OpenCL starts once).

Each case breaks a copy of one tiny scene in one way and runs one command on it. The command
must exit with code 2, print a message that names the culprit (the file or the key), print no
traceback, and leave nothing non-finite in what it wrote. The cases are a table generated here:
every key of the scene format with values of the wrong type, non-finite or out of range; and
files broken every way a file breaks (truncated, garbage, wrong encoding, a folder, a symbolic
link loop, extreme numbers).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import typing
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from nightbake.config import TABLES
from nightbake.photometry.write import street_luminaire_ies

from conftest import cli, ldt_text, raw_exr, write_boxes, write_camera

LAMPS = "id,x,y,z,flux_lm,profile\nL1,0,0,8,1000,isotropic\nL2,10,3,6,2000,street.ies\nL3,-8,-4,7,1500,lamp.ldt\n"
TABLES_TEXT = {
    "scene": {"name": '"corpus"', "origin": "[0.0, 0.0]"},
    "lamps": {"file": '"lamps.csv"'},
    "buildings": {"mesh": '"buildings.glb"'},
    "floor": {"orthophoto": '"ortho.png"', "bounds": "[-20.0, -20.0, 20.0, 20.0]"},
    "night": {"photo": '"night.png"'},
    "photons": {"per_lamp": "2000"},
    "compose": {"cameras": '["high.json"]'},
}


def scene_text(tables: dict[str, dict[str, str]]) -> str:
    return "".join(f"[{t}]\n" + "".join(f"{k} = {v}\n" for k, v in kv.items()) + "\n" for t, kv in tables.items())


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    """The intact scene (every kind of input file) and an output folder baked from it."""
    from nightbake.core.imageio import write_png

    root = tmp_path_factory.mktemp("corpus")
    s = root / "scene"
    s.mkdir()
    (s / "lamps.csv").write_text(LAMPS)
    (s / "street.ies").write_text(street_luminaire_ies("CORPUS", 5000.0, 0.85))
    (s / "lamp.ldt").write_text(ldt_text(1, [0.0], [0.0, 45.0, 90.0, 135.0, 180.0], [[300, 250, 100, 0, 0]]))
    write_boxes(s / "buildings.glb", [(4.0, -5.0, 12.0, 5.0, 10.0)], ["b/0"])
    rng = np.random.default_rng(1)
    write_png(s / "ortho.png", rng.integers(0, 255, (16, 16, 3), dtype=np.uint8))
    write_png(s / "night.png", rng.integers(60, 255, (16, 16, 3), dtype=np.uint8))
    write_camera(s / "high.json", position=[0, -40, 60], width=24, height=16)
    write_camera(s / "street.json", position=[0, -12, 1.7], look_at=[0, 0, 2], width=24, height=16)
    (s / "scene.toml").write_text(scene_text(TABLES_TEXT))
    r = cli("bake", s, "--out", root / "out", "--quiet")
    assert r.exit_code == 0, r.output
    return root


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    breaks: Callable[[Path], None]  # breaks the scene folder in place
    command: tuple[str, ...]        # {s}: the scene folder, {o}: the output folder, {f}: the scene's files
    culprit: str                    # the message names it


COMMANDS = [("preprocess", "{s}"), ("bake", "{s}"), ("trace", "{s}", "--all"), ("improve", "{s}"),
            ("compose", "{s}"), ("run", "{s}"), ("measure", "{s}", "--window", "-5", "-5", "5", "5"),
            ("compose", "{s}", "--camera", "{f}/street.json")]


def key_set(table: str, key: str, raw: str) -> Callable[[Path], None]:
    def breaks(s: Path) -> None:
        tables = {t: dict(kv) for t, kv in TABLES_TEXT.items()}
        tables.setdefault(table, {})[key] = raw
        (s / "scene.toml").write_text(scene_text(tables))
    return breaks


def bad_values(cls: type, name: str) -> list[str]:
    """TOML values the key must refuse: wrong types, non-finite, just beyond its range."""
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    hint = typing.get_type_hints(cls)[name]
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    hint = args[0] if args and typing.get_origin(hint) is not tuple else hint
    m = f.metadata
    if hint is Path:
        return ['""', "1", '"missing.file"', '"."']
    if typing.get_origin(hint) is tuple:
        if typing.get_args(hint)[0] is Path:
            return ['"high.json"', '["missing.json"]', '["."]', "[1]"]
        n = len(typing.get_args(hint))
        return ['"abc"', "[1.0]", f"[{', '.join(['nan'] * n)}]", f"[{', '.join(['1e9'] * n)}]", "[true, 0.0]"]
    if hint is str:
        return ["1", '"bogus"'] if m.get("choices") else ["1", "[1]"]
    out = ['"abc"', "true", "[1]"] + (["1.5", "1e30"] if hint is int else ["inf", "nan", "-inf"])
    for key, off in (("ge", -1), ("gt", 0), ("le", 1), ("lt", 0)):
        if m.get(key) is not None:
            v = m[key] + off * max(1, abs(m[key]))
            out.append(str(int(v)) if hint is int else repr(float(v)))
    return out


def config_cases() -> list[Case]:
    cases = []
    for table, cls in TABLES.items():
        for f in dataclasses.fields(cls):
            for raw in bad_values(cls, f.name):
                cmd = COMMANDS[len(cases) % len(COMMANDS)]
                cases.append(Case(f"[{table}] {f.name} = {raw}", key_set(table, f.name, raw), cmd,
                                  f"[{table}] {f.name}"))
    # valid one by one, impossible to hold: the stages' estimates refuse them, naming the key
    for table, key, raw, cmd in [("aerial", "texel_m", "1e-5", "bake"), ("aerial", "r_max_m", "1e9", "bake"),
                                 ("photons", "facade_texel_m", "0.001", "preprocess"),
                                 ("photons", "floor_texel_m", "1e-6", "preprocess"),
                                 ("improve", "texel_m", "1e-6", "run"), ("photons", "per_lamp", "1000000000", "trace")]:
        extra = {"photons": {"floor_texel_m": "1e-6", "splat_radius_m": "1e-6"}} if raw == "1e-6" else {}

        def breaks(s, table=table, key=key, raw=raw, extra=extra):
            tables = {t: dict(kv) for t, kv in TABLES_TEXT.items()}
            for t, kv in extra.items():
                tables.setdefault(t, {}).update(kv)
            tables.setdefault(table, {})[key] = raw
            if key == "per_lamp":  # 10⁹ photons for each of 10⁵ lamps: years of work
                (s / "lamps.csv").write_text("id,x,y,z,flux_lm\n" + "".join(f"P{i},{i % 300},{i // 300},8,1\n"
                                                                          for i in range(100_000)))
                tables["photons"]["direct"] = '"photons"'
                tables["floor"] = {}
            (s / "scene.toml").write_text(scene_text(tables))
        cmd = (cmd, "{s}", "--all") if cmd == "trace" else (cmd, "{s}")
        cases.append(Case(f"[{table}] {key} = {raw} is too much", breaks, cmd,
                          f"[{table}] {key}" if key != "per_lamp" else "per_lamp"))
    return cases


def write(rel: str, data: bytes | str) -> Callable[[Path], None]:
    def breaks(s: Path) -> None:
        p = s / rel
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()
        p.write_bytes(data.encode() if isinstance(data, str) else data)
    return breaks


def truncate(rel: str, keep: float) -> Callable[[Path], None]:
    def breaks(s: Path) -> None:
        data = (s / rel).read_bytes()
        (s / rel).write_bytes(data[:int(len(data) * keep)])
    return breaks


def as_folder(rel: str) -> Callable[[Path], None]:
    def breaks(s: Path) -> None:
        (s / rel).unlink()
        (s / rel).mkdir()
    return breaks


def link_loop(rel: str) -> Callable[[Path], None]:
    def breaks(s: Path) -> None:
        (s / rel).unlink()
        (s / f"{rel}.loop").symlink_to(s / rel)
        (s / rel).symlink_to(s / f"{rel}.loop")
    return breaks


def lamps_row(row: str) -> Callable[[Path], None]:
    return write("lamps.csv", LAMPS + row + "\n")


def camera(**kw) -> Callable[[Path], None]:
    def breaks(s: Path) -> None:
        cam = json.loads((s / "street.json").read_text())
        cam.update(kw)
        (s / "street.json").write_text(json.dumps(cam))
    return breaks


def edit(rel: str, old: str, new: str) -> Callable[[Path], None]:
    def breaks(s: Path) -> None:
        text = (s / rel).read_text(encoding="latin-1")
        assert old in text, (rel, old)
        (s / rel).write_text(text.replace(old, new, 1), encoding="latin-1")
    return breaks


GARBAGE = bytes(np.random.default_rng(7).integers(0, 256, 3000, dtype=np.uint8))
LATIN1 = "café".encode("latin-1")
ALL_FILES = {"scene.toml": "scene.toml", "lamps.csv": "lamps.csv", "buildings.glb": "buildings.glb",
             "ortho.png": "ortho.png", "night.png": "night.png", "street.ies": "street.ies", "lamp.ldt": "lamp.ldt",
             "street.json": "street.json"}
# the command that reads each file early
READER = {"scene.toml": ("bake", "{s}"), "lamps.csv": ("bake", "{s}"), "buildings.glb": ("preprocess", "{s}"),
          "ortho.png": ("preprocess", "{s}"), "night.png": ("run", "{s}"), "street.ies": ("trace", "{s}", "--all"),
          "lamp.ldt": ("improve", "{s}"), "street.json": ("compose", "{s}", "--camera", "{f}/street.json")}


def file_cases() -> list[Case]:
    cases = []
    for rel in ALL_FILES:  # every file broken every way a file breaks
        cmd = READER[rel]
        for how, breaks in [("empty", write(rel, b"")), ("garbage", write(rel, GARBAGE)),
                            ("truncated", truncate(rel, 0.5)), ("a folder", as_folder(rel)),
                            ("a symlink loop", link_loop(rel)), ("NUL bytes", write(rel, b"\x00" * 64)),
                            ("Latin-1 bytes", write(rel, LATIN1 + b"\n" + GARBAGE[:40]))]:
            if rel == "lamp.ldt" and how == "Latin-1 bytes":
                continue  # Latin-1 is EULUMDAT's own encoding: covered by garbage
            cases.append(Case(f"{rel} {how}", breaks, cmd, rel))
    bake = ("bake", "{s}")
    rows = {
        "x not a number": "L9,abc,0,8,100,isotropic", "x = nan": "L9,nan,0,8,100,isotropic",
        "x = inf": "L9,inf,0,8,100,isotropic", "x = 1e9": "L9,1e9,0,8,100,isotropic",
        "y = -1e300": "L9,0,-1e300,8,100,isotropic", "z = 0": "L9,0,0,0,100,isotropic",
        "z = -3": "L9,0,0,-3,100,isotropic", "z = 1e6": "L9,0,0,1e6,100,isotropic",
        "z = 1e-30": "L9,0,0,1e-30,100,isotropic", "flux = 1e39": "L9,0,0,8,1e39,isotropic",
        "flux = -1": "L9,0,0,8,-1,isotropic", "flux empty": "L9,0,0,8,,isotropic",
        "flux = 1e300": "L9,0,0,8,1e300,isotropic", "too few cells": "L9,0,0,8", "too many cells": "L9,0,0,8,1,isotropic,3",
        "empty id": ",0,0,8,100,isotropic", "duplicate id": "L1,0,0,8,100,isotropic",
        "unknown profile": "L9,0,0,8,100,bogus", "cosine:abc": "L9,0,0,8,100,cosine:abc",
        "cosine:1e9": "L9,0,0,8,100,cosine:1e9", "missing profile file": "L9,0,0,8,100,missing.ies",
        "profile is a folder": "L9,0,0,8,100,dir.ies", "ldt set 0": "L9,0,0,8,100,lamp.ldt#0",
        "ldt set 9": "L9,0,0,8,100,lamp.ldt#9", "ies set": "L9,0,0,8,100,street.ies#2",
        "unclosed quote": 'L9,0,0,8,100,"isotropic',
    }
    for how, row in rows.items():
        breaks = lamps_row(row)
        if how == "profile is a folder":
            def breaks(s, row=row):
                (s / "dir.ies").mkdir()
                lamps_row(row)(s)
        cases.append(Case(f"lamps.csv: {how}", breaks, bake, "lamps.csv"))
    for how, text in {"no header": "", "header lacks z": "id,x,y,flux_lm\nA,0,0,1\n",
                      "unknown column": "id,x,y,z,flux_lm,colour\nA,0,0,8,1,red\n",
                      "duplicate column": "id,x,y,z,flux_lm,x\nA,0,0,8,1,0\n",
                      "tilt = 120": "id,x,y,z,flux_lm,tilt_deg\nA,0,0,8,1,120\n",
                      "azimuth = 1e9": "id,x,y,z,flux_lm,azimuth_deg\nA,0,0,8,1,1e9\n",
                      "azimuth = nan": "id,x,y,z,flux_lm,azimuth_deg\nA,0,0,8,1,nan\n"}.items():
        cases.append(Case(f"lamps.csv: {how}", write("lamps.csv", text), bake, "lamps.csv"))
    ies = "street.ies"
    for how, (old, new) in {"no TILT": ("TILT=NONE", "NOPE"), "TILT file missing": ("TILT=NONE", "TILT=nope.tlt"),
                            "type A": ("37 37 1 2 0.4", "37 37 3 2 0.4"),
                            "multiplier 0": ("5882.4 1.0 37", "5882.4 0 37"),
                            "multiplier 1e308": ("5882.4 1.0 37", "5882.4 1e308 37")}.items():
        cases.append(Case(f"{ies}: {how}", edit(ies, old, new), ("trace", "{s}", "--all"), ies))
    ldt = ldt_text(1, [0.0], [0.0, 45.0, 90.0, 135.0, 180.0], [[300, 250, 100, 0, 0]])
    lines = ldt.splitlines()
    for how, (k, v) in {"Isym 7": (2, "7"), "Mc = -1": (3, "-1"), "Ng = 1e9": (5, "1000000000"),
                        "flux nan": (28, "nan"), "conversion 1e308": (23, "1e308"),
                        "negative intensity": (len(lines) - 1, "-5"), "gamma decreasing": (len(lines) - 6, "200")
                        }.items():
        changed = lines.copy()
        changed[k] = v
        cases.append(Case(f"lamp.ldt: {how}", write("lamp.ldt", "\n".join(changed) + "\n"), ("bake", "{s}"),
                          "lamp.ldt"))
    compose = ("compose", "{s}", "--camera", "{f}/street.json")
    for how, kw in {"width 0": dict(width=0), "width 1.5": dict(width=1.5), "16384²": dict(width=16384, height=16384),
                    "fov 180": dict(fov_deg=180), "fov -1": dict(fov_deg=-1), "position nan": dict(position=[0, 0, "x"]),
                    "position 1e300": dict(position=[1e300, 0, 1]), "look_at = position": dict(look_at=[0, -12, 1.7]),
                    "up along the view": dict(up=[0, 12, 0.3]), "up zero": dict(up=[0, 0, 0]),
                    "exposure -1": dict(exposure=-1), "unknown key": dict(zoom=2), "width true": dict(width=True),
                    "position two numbers": dict(position=[0, 0])}.items():
        cases.append(Case(f"street.json: {how}", camera(**kw), compose, "street.json"))
    cases += [Case("street.json: NaN literal", write("street.json", '{"position": [NaN, 0, 1]}'), compose, "street.json"),
              Case("street.json: a list", write("street.json", "[1, 2, 3]"), compose, "street.json"),
              Case("street.json: missing key", write("street.json", '{"position": [0, 0, 1]}'), compose, "street.json")]
    mesh = [("buildings.obj", b"v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", "degenerate"),
            ("buildings.obj", b"v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "not finite"),
            ("buildings.obj", b"v 0 0 0\nv 1e12 0 0\nv 0 1 0\nf 1 2 3\n", "beyond"),
            ("buildings.obj", GARBAGE, "no triangles"), ("buildings.ply", b"ply\nformat ascii 1.0\nend_header\n", ""),
            ("buildings.stl", b"solid x\nendsolid x\n", ""), ("buildings.xyz", b"1 2 3\n", ""),
            ("buildings.gltf", b'{"asset": {"version": "2.0"}, "buffers": [{"uri": "missing.bin"}]}', "")]
    for rel, data, _ in mesh:
        def breaks(s, rel=rel, data=data):
            (s / rel).write_bytes(data)
            key_set("buildings", "mesh", f'"{rel}"')(s)
        cases.append(Case(f"mesh {rel}: {data[:24]!r}", breaks, ("preprocess", "{s}"), rel))
    for how, data in {"float EXR of NaN": np.full((4, 4, 3), np.nan, np.float32),
                      "float EXR of inf": np.full((4, 4, 3), np.inf, np.float32)}.items():
        def breaks(s, data=data):
            raw_exr(s / "ortho.exr", data)  # (nightbake's own writer refuses non-finite pixels)
            key_set("floor", "orthophoto", '"ortho.exr"')(s)
        cases.append(Case(f"ortho: {how}", breaks, ("preprocess", "{s}"), "ortho.exr"))
    cases += [Case("ortho: PNG header claims 60000 × 60000", write("ortho.png", _png_header(60000, 60000)),
                   ("preprocess", "{s}"), "ortho.png"),
              Case("night photo all dark", write("night.png", _png(np.zeros((16, 16, 3), np.uint8))), ("run", "{s}"),
                   "night.png")]
    return cases


def _png(a: np.ndarray) -> bytes:
    import tempfile

    from nightbake.core.imageio import write_png

    with tempfile.TemporaryDirectory() as d:
        write_png(Path(d) / "x.png", a)
        return (Path(d) / "x.png").read_bytes()


def _png_header(w: int, h: int) -> bytes:
    """A PNG whose header claims w × h pixels, with one tiny data chunk."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b""))


def command_cases() -> list[Case]:
    """The commands' own options, the output folder, and the commands without a scene."""
    nothing = lambda s: None  # noqa: E731
    def out_is_file(s): (s.parent / "taken").write_text("x")
    c = [("measure: window inverted", ("measure", "{s}", "--window", "5", "5", "-5", "-5"), "--window"),
         ("measure: window beyond the planet", ("measure", "{s}", "--window", "0", "0", "1e300", "1"), "--window"),
         ("measure: texel 0", ("measure", "{s}", "--window", "0", "0", "1", "1", "--texel", "0"), "--texel"),
         ("measure: texel nan", ("measure", "{s}", "--window", "0", "0", "1", "1", "--texel", "nan"), "--texel"),
         ("measure: texel 1e-9", ("measure", "{s}", "--window", "0", "0", "10", "10", "--texel", "1e-9"), "--texel"),
         ("measure: bad source", ("measure", "{s}", "--window", "0", "0", "1", "1", "--source", "moon"), "--source"),
         ("measure: unknown lamp", ("measure", "{s}", "--window", "0", "0", "1", "1", "--source", "aerial", "--lamps", "Q"),
          "'Q'"),
         ("measure: save .txt", ("measure", "{s}", "--window", "0", "0", "1", "1", "--save", "{o}/m.txt"), "--save"),
         ("trace: no selector", ("trace", "{s}"), "--lamps"),
         ("trace: two selectors", ("trace", "{s}", "--all", "--lamps", "L1"), "--lamps"),
         ("trace: unknown lamp", ("trace", "{s}", "--lamps", "Q"), "'Q'"),
         ("trace: 0 photons", ("trace", "{s}", "--all", "--photons", "0"), "per_lamp"),
         ("trace: splat 1e300", ("trace", "{s}", "--all", "--splat-radius", "1e300"), "splat_radius_m"),
         ("trace: floor texel 3", ("trace", "{s}", "--all", "--floor-texel", "3"), "floor_texel_m"),
         ("trace: missing camera", ("trace", "{s}", "--camera", "{f}/none.json"), "none.json"),
         ("compose: missing camera", ("compose", "{s}", "--camera", "{f}/none.json"), "none.json"),
         ("compose: camera is a folder", ("compose", "{s}", "--camera", "{f}"), "folder"),
         ("set: no equals", ("bake", "{s}", "--set", "aerial.texel_m"), "aerial.texel_m"),
         ("set: unknown table", ("bake", "{s}", "--set", "sky.x=1"), "[sky]"),
         ("set: bad value", ("bake", "{s}", "--set", "aerial.texel_m=[1,"), "[aerial] texel_m"),
         ("no scene", ("run", "{s}/nowhere"), "nowhere"),
         ("scene folder without scene.toml", ("run", "{f}/.."), "scene.toml"),
         ("profile: missing", ("profile", "{f}/none.ies"), "none.ies"),
         ("profile: bad spec", ("profile", "cosine:x"), "cosine:x"),
         ("profile: text file", ("profile", "{f}/lamps.csv"), "lamps.csv"),
         ("profile: plot into a folder that is a file", ("profile", "isotropic", "--plot", "{f}/lamps.csv/p.png"),
          "lamps.csv"),
         ("bench: neither suite nor scene", ("bench", "nothing-here"), "nothing-here"),
         ("import-osm: missing", ("import-osm", "{f}/none.osm", "--out", "{o}"), "none.osm"),
         ("import-osm: garbage", ("import-osm", "{f}/buildings.glb", "--out", "{o}"), "buildings.glb"),
         ("import-osm: bad bbox", ("import-osm", "{f}/none.osm", "--out", "{o}", "--bbox", "1", "1", "0", "0"),
          "--bbox"),
         ("import-osm: out under a file", ("import-osm", "/work/shared/data/osm/neukolln.osm", "--out",
                                           "{f}/lamps.csv/x"), "lamps.csv"),
         ("sample-city: folder is a file", ("sample-city", "{f}/lamps.csv"), "lamps.csv")]
    cases = [Case(n, nothing, cmd, culprit) for n, cmd, culprit in c]
    for cmd in COMMANDS[:7]:  # every command that opens an output folder refuses one that cannot be
        cases.append(Case(f"{cmd[0]}: --out is a file", out_is_file, cmd + ("--out", "{o}/../taken"), "taken"))
        cases.append(Case(f"{cmd[0]}: --out under a file", out_is_file, cmd + ("--out", "{o}/../taken/sub"),
                          "taken"))
    return cases


CASES = config_cases() + file_cases() + command_cases()


def test_the_corpus_is_large():
    assert len(CASES) >= 250
    assert {c.command[0] for c in CASES} >= {"preprocess", "bake", "trace", "improve", "compose", "run", "measure",
                                             "profile", "bench", "import-osm", "sample-city"}


def finite_everywhere(folder: Path) -> list[str]:
    """Files under ``folder`` holding NaN or inf (EXR pixels, npz arrays, JSON numbers)."""
    import OpenImageIO as oiio

    bad = []
    for p in folder.rglob("*"):
        if p.suffix == ".exr":
            inp = oiio.ImageInput.open(str(p))
            a = inp.read_image(oiio.FLOAT)
            inp.close()
            ok = np.isfinite(a).all()
        elif p.suffix == ".npz":
            with np.load(p) as z:
                ok = all(np.isfinite(z[k]).all() for k in z.files if z[k].dtype.kind == "f")
        elif p.suffix == ".json":
            try:
                json.loads(p.read_text(), parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
                ok = True
            except ValueError:
                ok = False
        else:
            continue
        if not ok:
            bad.append(str(p))
    return bad


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input_is_a_clean_error(case, template, tmp_path):
    s, out = tmp_path / "scene", tmp_path / "out"
    shutil.copytree(template / "scene", s)
    shutil.copytree(template / "out", out)
    case.breaks(s)
    args = [a.format(s=s, o=out, f=s) for a in case.command]
    if "--out" not in args and case.command[0] not in ("profile", "bench", "import-osm", "sample-city"):
        args += ["--out", str(out)]
    r = cli(*args)
    text = r.output
    assert r.exit_code == 2, f"exit {r.exit_code}: {text}\n{r.exception!r}"
    assert isinstance(r.exception, SystemExit) and "Traceback" not in text, text
    assert "error:" in text and case.culprit in text, text
    assert not finite_everywhere(out), finite_everywhere(out)


def test_extreme_but_valid_inputs_work(template, tmp_path):
    """Values at the edge of what the validator accepts run to the end, fast and finite."""
    s, out = tmp_path / "scene", tmp_path / "out"
    shutil.copytree(template / "scene", s)
    tables = {t: dict(kv) for t, kv in TABLES_TEXT.items()}
    tables["grid"] = {"cell_m": "1e-7"}            # used to hang in preprocess.lamps_near
    tables["cache"] = {"capacity_lamps": "1000000000000"}
    tables["compose"] = {"cameras": '["high.json", "street.json"]', "close_height_m": "1e300"}
    tables["scene"]["origin"] = "[0.0, 0.0]"
    (s / "scene.toml").write_text(scene_text(tables))
    (s / "lamps.csv").write_text(LAMPS + "L4,0,0,0.0001,1e12,isotropic\nL5,30,30,1e5,0,isotropic\n")
    r = cli("run", s, "--out", out)
    assert r.exit_code == 0, r.output
    assert not finite_everywhere(out)


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads and writes whatever the permissions say")
def test_permission_denied_names_the_path(template, tmp_path):
    s = tmp_path / "scene"
    shutil.copytree(template / "scene", s)
    (s / "lamps.csv").chmod(0)
    r = cli("bake", s, "--out", tmp_path / "out")
    assert r.exit_code == 2 and "lamps.csv" in r.output and "permission" in r.output.lower()
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    r = cli("bake", s, "--out", ro / "out")
    assert r.exit_code == 2 and "ro" in r.output
