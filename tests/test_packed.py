"""Records packed in one buffer: strings read back as they went in, lookups by hash, pickling."""

import pickle

import numpy as np
import pytest

from nightbake.core.packed import Strings

WORDS = ["A", "", "Straße 7", "灯-12", "C, the corner", "x" * 300]


def test_strings_read_back_as_given_by_row_slice_rows_and_mask():
    s = Strings.of(WORDS)
    assert len(s) == len(WORDS) and list(s) == WORDS and s == WORDS and s == tuple(WORDS)
    assert [s[k] for k in range(-len(WORDS), len(WORDS))] == WORDS + WORDS
    assert s[1:4] == WORDS[1:4] and s[::-2] == WORDS[::-2]
    assert s[[5, 0, 0]] == [WORDS[5], WORDS[0], WORDS[0]]
    mask = np.array([True, False, True, False, False, True])
    assert s.take(mask) == [w for w, m in zip(WORDS, mask) if m]
    assert s != WORDS[:-1] and s != ["B"] + WORDS[1:] and s != "A"
    with pytest.raises(IndexError):
        s[len(WORDS)]


def test_strings_joined_equal_those_of_python_strings():
    assert Strings.of([]) == [] and len(Strings.of([])) == 0
    joined = Strings.concat([Strings.of(WORDS[:2]), Strings.of([]), Strings.of(WORDS[2:])])
    assert joined == Strings.of(WORDS) and joined.data.dtype == np.uint8


def test_strings_are_found_by_row_and_a_missing_one_is_minus_one():
    many = Strings.of(f"lamp-{k}" for k in range(3000))
    want = np.random.default_rng(1).permutation(3000)
    assert many.rows_of([f"lamp-{k}" for k in want]).tolist() == want.tolist()
    assert many.find("lamp-2999") == 2999 and many.find("lamp-x") == -1
    assert "lamp-7" in many and "lamp-x" not in many and 7 not in many
    assert many.rows_of(["lamp-1", "nope"]).tolist() == [1, -1]


class _Colliding(Strings):
    _hash = staticmethod(len)  # every string of a length hashes alike


def test_a_search_walks_past_strings_of_equal_hash_to_the_one_asked_for():
    s = _Colliding.of(["ab", "cd", "ef", "g", "hi"])
    assert [s.find(w) for w in ("ef", "cd", "ab", "hi", "g", "zz", "q")] == [2, 1, 0, 4, 3, -1, -1]
    assert s.rows_of(["hi", "g", "ab", "zz"]).tolist() == [4, 3, 0, -1]


def test_pickled_strings_carry_no_index_of_this_processs_hashes():
    s = Strings.of(WORDS)
    assert s.find("灯-12") == 3  # the index is made here
    back = pickle.loads(pickle.dumps(s))
    assert "_index" not in back.__dict__ and back == s and back.find("灯-12") == 3


def test_strings_left_in_a_prepared_file_read_as_those_held(tmp_path):
    from nightbake.core.imageio import FileArray, npz_arrays, write_npz

    held = Strings.of(f"block_{k:05d}-ß" for k in range(20000))
    write_npz(tmp_path / "p.npz", name=held.data, name_offset=held.offset)
    z = npz_arrays(tmp_path / "p.npz")
    left = Strings(z["name"], z["name_offset"])
    assert isinstance(left.offset, FileArray) and isinstance(left.data, FileArray)  # nothing read yet
    assert left == held and left[12345] == held[12345] and left[-1] == held[-1]
    rows = np.random.default_rng(2).integers(0, 20000, 300)
    assert left.take(rows) == held.take(rows) and left.find("block_00007-ß") == 7


def test_records_without_an_encoding_read_as_their_bytes():
    from nightbake.core.packed import Packed

    raw = [b"\x00\x01", b"", b"wkb"]
    p = Packed.of_bytes(raw)
    assert list(p) == raw and p[-1] == b"wkb" and list(p.take([2, 0])) == [b"wkb", b"\x00\x01"]
