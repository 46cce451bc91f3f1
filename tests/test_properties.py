"""Property tests of every reader a user feeds: scene TOML, lamps CSV, camera JSON, IES and LDT.

For any input, a reader returns a valid object or raises :class:`NightbakeError` naming the file —
never another exception. Inputs are drawn near the valid ones (real keys, columns and numbers with
some cells, tokens or bytes broken), where parsers fail in interesting ways, and fully random too.
"""

from __future__ import annotations

import json
import math
import re
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from nightbake.config import TABLES, load_camera, load_scene
from nightbake.core.lamps import OPTIONAL, REQUIRED, load_lamps
from nightbake.errors import NightbakeError
from nightbake.photometry.ies import read_ies
from nightbake.photometry.ldt import read_ldt
from nightbake.photometry.write import street_luminaire_ies

from conftest import ldt_text

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

plausible = st.one_of(st.floats(0.01, 50.0), st.integers(1, 64))
numbers = st.one_of(plausible, st.integers(-10**12, 10**12), st.floats(allow_nan=True, allow_infinity=True),
                    st.sampled_from([0, 1, -1, 1e-300, 1e300, 1e39, 4096, 2**31, 0.25]))
text = st.text(alphabet=st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=12)
scalars = st.one_of(numbers, text, st.booleans())
values = st.one_of(scalars, st.lists(plausible, min_size=2, max_size=3), st.lists(scalars, max_size=5))


def accepts_or_names(read, path: Path, data: bytes) -> object | None:
    """Write ``data`` to ``path`` and read it: the object, or None after an error naming the file."""
    path.write_bytes(data)
    try:
        out = read(path)
    except NightbakeError as e:
        assert e.where is not None and path.name in e.where, f"the error names no file: {e}"
        event("refused")
        return None
    event("accepted")  # --hypothesis-show-statistics: both outcomes must be common
    return out


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    return "[" + ", ".join(toml_value(x) for x in v) + "]"


KEYS = {t: sorted(c.__dataclass_fields__) for t, c in TABLES.items()}
edits = st.lists(st.sampled_from(sorted(TABLES)).flatmap(
    lambda t: st.tuples(st.just(t), st.sampled_from(KEYS[t] + ["nope"]), values)), max_size=3)


@SETTINGS
@given(edits=edits, garble=st.one_of(st.none(), st.binary(max_size=40)), cut=st.integers(0, 400))
def test_scene_toml(edits, garble, cut):
    tables = {"scene": {"name": "t"}, "lamps": {"file": "lamps.csv"}}  # valid; then edited and garbled
    for t, k, v in edits:
        tables.setdefault(t, {})[k] = v
    body = "".join(f"[{t}]\n" + "".join(f"{k} = {toml_value(v)}\n" for k, v in kv.items()) for t, kv in tables.items())
    data = body.encode("utf-8")
    if garble is not None:
        data = data[:cut] + garble + data[cut:]
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "lamps.csv").write_text("id,x,y,z,flux_lm\nA,0,0,8,1000\n")
        scene = accepts_or_names(load_scene, Path(d) / "scene.toml", data)
        if scene is not None:
            assert np.isfinite(scene.origin).all()


garbage_cell = st.one_of(numbers.map(str), text, st.sampled_from(["", '"', "a.ies", "b.ldt#2", "cosine:x"]))
profile_cell = st.sampled_from(["isotropic", "cosine:2", ""])


def cell(column: str):
    """What the column holds."""
    return profile_cell if column == "profile" else st.floats(0.5, 60.0).map(lambda v: f"{v:g}")


@SETTINGS
@given(header=st.permutations(REQUIRED + OPTIONAL).flatmap(
           lambda cols: st.integers(len(REQUIRED) - 1, len(cols)).map(lambda n: list(cols[:n]))),
       data=st.data(), garble=st.one_of(st.none(), st.binary(max_size=20)))
def test_lamps_csv(header, data, garble):
    # mostly rows of the header's length, some shorter or longer
    n_cells = st.one_of(st.just(len(header)), st.just(len(header)), st.integers(0, 10))
    row = n_cells.flatmap(lambda n: st.tuples(*[cell(header[k] if k < len(header) else "") for k in range(n)]))
    rows = [list(r) for r in data.draw(st.lists(row, max_size=5))]
    for _ in range(data.draw(st.integers(0, 2))):  # then a few cells become anything
        if rows and rows[k := data.draw(st.integers(0, len(rows) - 1))]:
            rows[k][data.draw(st.integers(0, len(rows[k]) - 1))] = data.draw(garbage_cell)
    rows = [[f"L{k}" if c == "id" else cell for c, cell in zip(header, r)] + r[len(header):]
            for k, r in enumerate(rows)]
    text_ = "\n".join([",".join(header)] + [",".join(r) for r in rows]).encode("utf-8")
    if garble is not None:
        text_ += garble
    with tempfile.TemporaryDirectory() as d:
        lamps = accepts_or_names(lambda p: load_lamps(p, np.zeros(2), "isotropic"), Path(d) / "lamps.csv", text_)
        if lamps is not None:
            assert np.isfinite(lamps.position).all() and (lamps.flux >= 0).all() and np.isfinite(lamps.flux).all()


camera_keys = st.sampled_from(["position", "look_at", "up", "fov_deg", "width", "height", "exposure", "name", "x"])


@SETTINGS
@given(cam=st.dictionaries(camera_keys, st.one_of(plausible, st.lists(plausible, min_size=3, max_size=3), values),
                           max_size=2),
       raw=st.one_of(st.none(), st.none(), st.binary(max_size=30)))
def test_camera_json(cam, raw):
    base = dict(position=[0, -30, 20], look_at=[0, 0, 0], up=[0, 0, 1], fov_deg=60, width=32, height=24,
                exposure=1.0)
    data = raw if raw is not None else json.dumps({**base, **cam}).encode("utf-8")
    with tempfile.TemporaryDirectory() as d:
        c = accepts_or_names(load_camera, Path(d) / "cam.json", data)
        if c is not None:
            assert np.isfinite(c.position).all() and c.width >= 1 and c.height >= 1


def broken(valid: str):
    """A valid file with some whitespace-separated tokens replaced, a cut, or bytes spliced in."""
    tokens = re.split(r"(\s+)", valid)  # words at even indices, the whitespace between them at odd

    @st.composite
    def draw(draw):
        t = list(tokens)
        for _ in range(draw(st.integers(0, 3))):
            t[2 * draw(st.integers(0, (len(t) - 1) // 2))] = draw(st.one_of(numbers.map(str), text))
        data = "".join(t).encode("utf-8")
        if draw(st.booleans()):
            data = data[:draw(st.integers(0, len(data)))]
        if draw(st.booleans()):
            k = draw(st.integers(0, len(data)))
            data = data[:k] + draw(st.binary(max_size=8)) + data[k:]
        return data

    return draw()


IES = street_luminaire_ies("P", 5000.0, 0.8)
LDT = ldt_text(1, [0.0], [0.0, 45.0, 90.0, 135.0, 180.0], [[300, 250, 100, 0, 0]], sets=2)


def check_profile(p) -> None:
    if p is not None:
        assert np.isfinite(p.meta["integrated_lm"]) and p.meta["integrated_lm"] > 0


@SETTINGS
@given(data=broken(IES))
def test_ies(data):
    with tempfile.TemporaryDirectory() as d:
        check_profile(accepts_or_names(read_ies, Path(d) / "p.ies", data))


@SETTINGS
@given(data=broken(LDT), lamp_set=st.integers(1, 3))
def test_ldt(data, lamp_set):
    with tempfile.TemporaryDirectory() as d:
        check_profile(accepts_or_names(lambda p: read_ldt(p, lamp_set), Path(d) / "p.ldt", data))
