"""The lamps CSV: world → local coordinates, and clear errors for every malformed row."""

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
