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


def test_a_chunk_read_by_columns_equals_the_rows_read_one_by_one(tmp_path, monkeypatch):
    import nightbake.core.lamps as L

    monkeypatch.setattr(L, "CHUNK_ROWS", 7)
    fast = load(tmp_path, mixed_rows(40), origin=(1000.0, 0.0))
    monkeypatch.setattr(L._LampTable, "_columns", lambda self, chunk: None)  # every chunk row by row
    monkeypatch.setattr(L, "_LAST", {})  # not the parse just made
    slow = load(tmp_path, mixed_rows(40), origin=(1000.0, 0.0))
    assert fast.ids == slow.ids and len(fast) == 40
    for name in ("position", "flux", "profile_index", "azimuth_deg", "tilt_deg"):
        a, b = getattr(fast, name), getattr(slow, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert [p.name for p in fast.profiles] == [p.name for p in slow.profiles] == ["isotropic", "cosine:2", "cosine:0.5"]
    assert fast.flux[1] == (1000 + 17) * 0.5 and fast.position[2].tolist() == [6.5, -15.0, 6.0]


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
    parse = L._parse
    monkeypatch.setattr(L, "_parse", lambda *a: parses.append(1) or parse(*a))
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
