"""The manifest's file hashes: each of the folder's files hashed again only when its stat changed."""

import hashlib
import json
import os
import time

from nightbake.store import manifest as M


def counting(monkeypatch) -> list:
    """The files FileHashes reads to hash them, from now on."""
    read, real = [], M.sha256_file
    monkeypatch.setattr(M, "sha256_file", lambda p: read.append(p.name) or real(p))
    return read


def later(monkeypatch, seconds: float) -> None:
    """FileHashes's clock moved on, as for a command run that much later."""
    monkeypatch.setattr(M.FileHashes, "clock", staticmethod(lambda: time.time_ns() + int(seconds * 1e9)))


def test_a_file_is_hashed_again_only_when_its_stat_changed(tmp_path, monkeypatch):
    tile = tmp_path / "r0_c0.exr"
    tile.write_bytes(b"one tile")
    read, hashes = counting(monkeypatch), M.FileHashes(tmp_path)
    later(monkeypatch, 10)
    first = hashes.sha256(tile)
    assert first == hashlib.sha256(b"one tile").hexdigest() and hashes.intact(tile, first) and read == ["r0_c0.exr"]
    read.clear()
    assert hashes.sha256(tile) == first and read == []  # unchanged: a stat, no read
    st = os.stat(tile)
    time.sleep(0.05)  # past the coarse clock's tick that stamped it
    with open(tile, "r+b") as f:  # the same size written over in place, its mtime set back: the ctime moved
        f.write(b"two")
    os.utime(tile, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert os.stat(tile).st_mtime_ns == st.st_mtime_ns and os.stat(tile).st_size == st.st_size
    assert not hashes.intact(tile, first) and read == ["r0_c0.exr"]
    read.clear()
    (tmp_path / "new").write_bytes(b"one tile")
    os.replace(tmp_path / "new", tile)  # another file renamed into its place: another inode
    assert hashes.intact(tile, first) and read == ["r0_c0.exr"]
    tile.unlink()
    assert not hashes.intact(tile, first)


def test_a_file_hashed_as_it_was_written_is_hashed_again(tmp_path, monkeypatch):
    """Within RACY_NS of its times a file could change in the same tick of the clock that stamps them."""
    tile = tmp_path / "r0_c0.exr"
    tile.write_bytes(b"one tile")
    read, hashes = counting(monkeypatch), M.FileHashes(tmp_path)
    hashes.sha256(tile)
    hashes.sha256(tile)
    assert read == ["r0_c0.exr"] * 2
    later(monkeypatch, 3)
    hashes.sha256(tile)  # hashed 3 s after it was written: from now on a stat is enough
    hashes.sha256(tile)
    assert read == ["r0_c0.exr"] * 3


def test_the_hashes_are_kept_with_the_manifest_and_a_damaged_record_is_hashed_again(tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.exr").write_bytes(b"aaaa")
    (out / "b.exr").write_bytes(b"bbbb")
    later(monkeypatch, 10)
    m = M.Manifest(out)
    m.record_output("A", out / "a.exr")
    m.record_output("B", out / "b.exr")
    (out / "b.exr").unlink()
    m.save()
    kept = json.loads((out / M.HASHES).read_text())
    assert list(kept) == ["a.exr"] and kept["a.exr"][-1] == M.sha256_file(out / "a.exr")  # b's file is gone
    read = counting(monkeypatch)
    assert M.Manifest(out).outputs_intact(["A"]) and read == []
    for damaged in ("{not json", "[1, 2]", json.dumps({"a.exr": "nothing"}), json.dumps({"a.exr": [1, 2]})):
        (out / M.HASHES).write_text(damaged)
        assert M.Manifest(out).outputs_intact(["A"]) and read == ["a.exr"]
        read.clear()
