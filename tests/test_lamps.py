"""The lamps CSV: world → local coordinates, and clear errors for every malformed row."""

import os

import numpy as np
import pytest

from nightbake.errors import NightbakeError
from nightbake.core.lamps import load_lamps


def load(tmp_path, text, origin=(0.0, 0.0), default="isotropic"):
    p = tmp_path / "lamps.csv"
    p.write_text(text)
    return load_lamps(p, np.array(origin), default)


def test_valid_rows(tmp_path):
    lamps = load(tmp_path, "id,x,y,z,flux_lm,profile,azimuth_deg\nA,500010.5,6700020,8,12000,cosine:2,90\n"
                           "B,500000,6700000,6,3000,,\n", origin=(500000.0, 6700000.0))
    assert lamps.ids == ("A", "B")
    np.testing.assert_array_equal(lamps.position, [[10.5, 20.0, 8.0], [0.0, 0.0, 6.0]])
    assert [lamps.profiles[i].name for i in lamps.profile_index] == ["cosine:2", "isotropic"]
    assert lamps.azimuth_deg.tolist() == [90.0, 0.0]
    # rotation: azimuth 90 maps world +y onto the luminaire's C0 axis
    np.testing.assert_allclose(lamps.rotation[0] @ [0, 1, 0], [1, 0, 0], atol=1e-12)


@pytest.mark.parametrize("rows, message, line", [
    ("A,0,0,8,100\nA,1,1,8,100\n", "duplicate lamp id 'A' (first on line 2)", 3),
    ("A,0,0,8\n", "expected 5 cells, found 4", 2),
    ("A,0,zero,8,100\n", "y = 'zero' is not a number", 2),
    ("A,0,0,nan,100\n", "must be finite", 2),
    ("A,0,0,inf,100\n", "must be finite", 2),
    ("A,0,0,0,100\n", "z > 0", 2),
    ("A,0,0,8,-1\n", "flux_lm = -1 must be ≥ 0", 2),
    ("A,0,0,8,\n", "flux_lm is empty", 2),
    (",0,0,8,100\n", "empty lamp id", 2),
])
def test_bad_rows_name_the_line(tmp_path, rows, message, line):
    with pytest.raises(NightbakeError) as e:
        load(tmp_path, "id,x,y,z,flux_lm\n" + rows)
    assert message in str(e.value)
    assert e.value.line == line and e.value.where.endswith("lamps.csv")


@pytest.mark.parametrize("header, message", [("id,x,y,z\n", "lacks column(s) flux_lm"),
                                             ("id,x,y,z,flux_lm,colour\n", "unknown column 'colour'"),
                                             ("", "empty file")])
def test_bad_header(tmp_path, header, message):
    with pytest.raises(NightbakeError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load(tmp_path, header)


def test_bad_profile_spec(tmp_path):
    with pytest.raises(NightbakeError, match="cosine:N needs") as e:
        load(tmp_path, "id,x,y,z,flux_lm,profile\nA,0,0,8,100,cosine:-1\n")
    assert e.value.line == 2
    with pytest.raises(NightbakeError, match="no such file"):
        load(tmp_path, "id,x,y,z,flux_lm,profile\nA,0,0,8,100,missing.ies\n")


def test_rng_keys_depend_on_id_not_row(tmp_path):
    a = load(tmp_path, "id,x,y,z,flux_lm\nA,0,0,8,1\nB,0,0,8,1\n")
    b = load(tmp_path, "id,x,y,z,flux_lm\nB,0,0,8,1\nA,0,0,8,1\n")
    np.testing.assert_array_equal(a.rng_key[0], b.rng_key[1])
    assert not np.array_equal(a.rng_key[0], a.rng_key[1])


def mixed_rows(n):
    """n valid rows that use every optional column, several profiles and blank cells."""
    rows = ["id,x,y,z,flux_lm,profile,azimuth_deg,tilt_deg,dimming"]
    for i in range(n):
        rows.append(f"L{i},{1000 + 3.25 * i},{-7.5 * i},{4 + i % 5},{1000 + 17 * i},"
                    f"{['', 'cosine:2', 'isotropic', 'cosine:0.5'][i % 4]},{(37 * i) % 360 - 180},"
                    f"{['', 5, -12.5][i % 3]},{['', 0.5, 1][i % 3]}")
    return "\n".join(rows) + "\n\n"


def assert_same_lamps(a, b):
    assert a.ids == b.ids and list(a.ids) == list(b.ids)
    for name in ("position", "flux", "profile_index", "azimuth_deg", "tilt_deg"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name
    assert [p.name for p in a.profiles] == [p.name for p in b.profiles] and a.spectrum == b.spectrum


def test_a_file_cut_by_numpy_equals_its_chunks_read_by_columns_and_its_rows_one_by_one(tmp_path, monkeypatch):
    import nightbake.core.lamps as L

    monkeypatch.setattr(L, "CHUNK_ROWS", 7)
    monkeypatch.setattr(L, "CUT_BYTES", 100)  # many blocks, cut mid-file
    cut = load(tmp_path, mixed_rows(40), origin=(1000.0, 0.0))
    monkeypatch.setattr(L, "_cut", lambda *a: None)  # the csv module's parse, chunk by chunk
    monkeypatch.setattr(L, "_LAST", {})  # not the parse just made
    chunks = load(tmp_path, mixed_rows(40), origin=(1000.0, 0.0))
    monkeypatch.setattr(L._LampTable, "_columns", lambda self, chunk: None)  # every chunk row by row
    monkeypatch.setattr(L, "_LAST", {})
    rows = load(tmp_path, mixed_rows(40), origin=(1000.0, 0.0))
    assert len(cut) == 40
    assert_same_lamps(cut, rows)
    assert_same_lamps(chunks, rows)
    assert [p.name for p in cut.profiles] == ["isotropic", "cosine:2", "cosine:0.5"]
    assert cut.flux[1] == (1000 + 17) * 0.5 and cut.position[2].tolist() == [6.5, -15.0, 6.0]


@pytest.mark.parametrize("line, column, value, message", [
    (11, 0, "L2", "duplicate lamp id 'L2' (first on line 4)"),
    (9, 3, "-3", "z = -3: a lamp must hang above the floor"),
    (7, 5, "cosine:-2", "cosine:N needs"),
])
def test_a_bad_row_in_any_chunk_names_its_own_line(tmp_path, monkeypatch, line, column, value, message):
    import nightbake.core.lamps as L

    monkeypatch.setattr(L, "CHUNK_ROWS", 3)  # the bad rows lie in the third and fourth chunks
    lines = mixed_rows(12).splitlines()
    cells = lines[line - 1].split(",")
    cells[column] = value
    lines[line - 1] = ",".join(cells)
    with pytest.raises(NightbakeError) as e:
        load(tmp_path, "\n".join(lines) + "\n")
    assert message in str(e.value) and e.value.line == line


def test_the_same_file_is_parsed_once_until_it_or_a_photometric_file_it_names_changes(tmp_path, monkeypatch):
    import nightbake.core.lamps as L
    from nightbake.photometry.write import street_luminaire_ies

    parses = []
    parse = L._read
    monkeypatch.setattr(L, "_read", lambda *a: parses.append(1) or parse(*a))
    ies = tmp_path / "street.ies"
    ies.write_text(street_luminaire_ies("street", 10000.0, 0.8))
    text = "id,x,y,z,flux_lm,profile\nA,10,20,8,,street.ies\nB,0,0,6,3000,cosine:2\n"
    a = load(tmp_path, text)  # as a command reads it: in world coordinates (finding the origin), then
    b = load(tmp_path, text, origin=(10.0, 0.0))  # about the scene's origin
    assert len(parses) == 1 and a.profiles is b.profiles
    assert a.position[0].tolist() == [10.0, 20.0, 8.0] and b.position[0].tolist() == [0.0, 20.0, 8.0]
    assert a.flux[0] == b.flux[0] == pytest.approx(10000.0, rel=1e-6)
    assert load(tmp_path, text, origin=(10.0, 0.0)) is b and not b.position.flags.writeable  # one copy held
    ies.write_text(street_luminaire_ies("street", 12000.0, 0.8))  # the photometric file changed
    assert load(tmp_path, text).flux[0] == pytest.approx(12000.0, rel=1e-6) and len(parses) == 2
    assert load(tmp_path, text.replace("3000", "4000")).flux[1] == 4000.0 and len(parses) == 3


def test_rows_are_found_by_id_among_many_and_among_equal_hashes(tmp_path):
    n = 5000
    (tmp_path / "l.csv").write_text("id,x,y,z,flux_lm\n" + "".join(f"lamp-{k},{k},0,8,1000\n" for k in range(n)))
    lamps = load_lamps(tmp_path / "l.csv", np.zeros(2), "isotropic")
    want = np.random.default_rng(3).permutation(n)
    assert lamps.rows_of([f"lamp-{k}" for k in want]).tolist() == want.tolist()
    assert [lamps.index_of(f"lamp-{k}") for k in want[:50]] == want[:50].tolist()
    assert lamps.select(["lamp-7", "lamp-2"]).ids == ("lamp-7", "lamp-2")
    for missing in (lambda: lamps.index_of("lamp-x"), lambda: lamps.rows_of(["lamp-1", "lamp-x"])):
        with pytest.raises(NightbakeError, match="no lamp with id 'lamp-x'"):
            missing()


def test_lamps_sent_to_another_process_find_their_rows_by_its_own_hashes(tmp_path):
    """Each process hashes strings with its own seed: a pickled Lamps must not carry this one's index."""
    import pickle
    import subprocess
    import sys

    (tmp_path / "l.csv").write_text("id,x,y,z,flux_lm\n" + "".join(f"L{k},{k},0,8,1000\n" for k in range(50)))
    lamps = load_lamps(tmp_path / "l.csv", np.zeros(2), "isotropic")
    assert lamps.index_of("L37") == 37  # the index is made here, with this process's hashes
    (tmp_path / "lamps.pkl").write_bytes(pickle.dumps(lamps))
    code = ("import pickle, sys; lamps = pickle.load(open(sys.argv[1], 'rb')); "
            "print(lamps.index_of('L37'), lamps.rows_of(['L3', 'L49']).tolist())")
    for seed in ("1", "2"):
        got = subprocess.run([sys.executable, "-c", code, str(tmp_path / "lamps.pkl")], capture_output=True,
                             text=True, env={**os.environ, "PYTHONHASHSEED": seed}, check=True).stdout
        assert got.split("\n")[0] == "37 [3, 49]"


def _cell(draw, st, kind, row):
    """One valid cell of a ``kind`` column as a user's file may write it: spaces around, numerals in any
    form, optional cells left empty."""
    pad = st.sampled_from(["", " ", "\t", "  "])
    if kind == "id":
        core = draw(st.text("AbZé-_/. ", max_size=5)) + str(row)
    elif kind == "profile":
        core = draw(st.sampled_from(["", "isotropic", "cosine:2", "cosine:0.5"]))
    elif kind == "spectrum":
        core = draw(st.sampled_from(["", "neutral", "hps", "led-3000k"]))
    else:
        lo = {"z": 0.5, "tilt_deg": -90.0, "dimming": 0.0, "flux_lm": 0.0}.get(kind, -360.0)
        v = draw(st.one_of(st.floats(lo, 90.0 if kind == "tilt_deg" else 360.0), st.sampled_from([1.0, 12.0])))
        core = draw(st.sampled_from(["{:g}", "{:.3f}", "{:e}", "{:+.1f}", "{:.0f}"])).format(v)
        if float(core) < lo or (kind == "z" and float(core) <= 0):
            core = "1"
        if kind in ("azimuth_deg", "tilt_deg", "dimming"):
            core = draw(st.sampled_from([core, core, ""]))
        core = draw(st.sampled_from([core] * 8 + ["1_0", ".5"]))
    return draw(pad) + core + draw(pad)


FAULTS = ["", "x", "nan", "-3", "1e400", "A0", "cosine:-1", "mauve"]  # a cell no column accepts everywhere


def _files():
    from hypothesis import strategies as st

    @st.composite
    def csv_file(draw):
        from nightbake.core.lamps import OPTIONAL

        cols = ["id", "x", "y", "z", "flux_lm"] + draw(st.lists(st.sampled_from(OPTIONAL), unique=True))
        cols = draw(st.permutations(cols))
        end = draw(st.sampled_from(["\n", "\r\n"]))
        lines = [" , ".join(cols) if draw(st.booleans()) else ",".join(cols)]
        for row in range(draw(st.integers(0, 12))):
            if draw(st.integers(0, 5)) == 0:
                lines.append(draw(st.sampled_from(["", " ", ",,,", " , ,\t"])))
            lines.append(",".join(_cell(draw, st, c, row) for c in cols))
        if len(lines) > 1 and draw(st.integers(0, 3)) == 0:  # one faulty cell
            k = draw(st.integers(1, len(lines) - 1))
            cells = lines[k].split(",")
            cells[draw(st.integers(0, len(cells) - 1))] = draw(st.sampled_from(FAULTS))
            lines[k] = ",".join(cells)
        text = end.join(lines) + draw(st.sampled_from(["", end, end + end]))
        return draw(st.sampled_from(["", "\ufeff"])) + text
    return csv_file()


def test_numpy_cuts_any_file_as_the_csv_module_reads_it_or_leaves_it_to_the_csv_module(tmp_path):
    """Where the cut reads a file, the lamps equal the csv module's parse of it; where the csv module
    finds a fault, the cut declines (and the csv parse names the line)."""
    from hypothesis import HealthCheck, given, settings

    import nightbake.core.lamps as L

    read = []

    @settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(_files())
    def check(text):
        data = text.encode("utf-8")
        cut = L._cut(data, tmp_path / "l.csv", "isotropic", "neutral")
        try:
            ref = L._parse(data.decode("utf-8-sig"), tmp_path / "l.csv", "isotropic", "neutral")
        except NightbakeError:
            ref = None
        assert (cut is None) >= (ref is None)  # a file the csv module refuses, the cut refuses too
        if cut is not None:
            assert_same_lamps(cut, ref)
            read.append(len(cut))
    check()
    assert sum(n > 0 for n in read) >= 50  # the cut read files with lamps in them, not only empty ones


@pytest.mark.parametrize("text", ['id,x,y,z,flux_lm\n"A,1",0,0,8,1\n', "id,x,y,z,flux_lm\rA,0,0,8,1\r",
                                  "id,x,y,z,flux_lm\nA\u00a0,0,0,8,1\n"])
def test_what_only_the_csv_module_reads_it_reads(tmp_path, text):
    import nightbake.core.lamps as L

    assert L._cut(text.encode(), tmp_path / "l.csv", "isotropic", "neutral") is None
    assert load(tmp_path, text).ids == (text.split("\n")[1].split('"')[1] if '"' in text else "A",)


def test_a_duplicate_id_in_another_block_is_named_with_both_lines(tmp_path, monkeypatch):
    import nightbake.core.lamps as L

    monkeypatch.setattr(L, "CUT_BYTES", 64)
    rows = "".join(f"L{k},{k},0,8,100\n" for k in range(30)) + "L3,0,0,8,100\n"
    with pytest.raises(NightbakeError, match="duplicate lamp id 'L3' \\(first on line 5\\)") as e:
        load(tmp_path, "id,x,y,z,flux_lm\n" + rows)
    assert e.value.line == 32
