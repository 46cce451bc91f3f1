"""Many small records of bytes held in one buffer: a city's lamp ids, block names and footprints.

A city's 100,000 lamp ids as Python strings take 6 MB; held here, they take their bytes
and an offset each (1.4 MB), and a record becomes a Python object only when it is read.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence

import numpy as np

from nightbake.core.imageio import FileArray

DECODE_AT_ONCE = 8192  # records decoded per step of an iteration


class Packed(Sequence):
    """n records: ``data`` (bytes,) uint8 one after the other, record k is ``data[offset[k]:offset[k + 1]]``,
    read as ``bytes`` (a subclass reads them as what they encode)."""

    def __init__(self, data: np.ndarray, offset: np.ndarray):
        # data (bytes,) uint8 and offset (n + 1,) int64: arrays, or FileArrays left in a prepared file
        self.data = data
        self.offset = offset if isinstance(offset, FileArray) else np.asarray(offset, np.int64)

    def _decode(self, raw: bytes):
        return raw

    @classmethod
    def of_bytes(cls, records: Iterable[bytes]):
        records = list(records)
        offset = np.zeros(len(records) + 1, np.int64)
        np.cumsum(np.fromiter(map(len, records), np.int64, len(records)), out=offset[1:])
        return cls(np.frombuffer(b"".join(records), np.uint8).copy(), offset)

    @classmethod
    def concat(cls, parts: Sequence[Packed]):
        """The records of ``parts`` one after the other."""
        ends = np.cumsum([0] + [len(p.data) for p in parts])
        offset = [np.zeros(1, np.int64)] + [p.offset[1:] + e for p, e in zip(parts, ends[:-1].tolist())]
        return cls(np.concatenate([p.data for p in parts] + [np.zeros(0, np.uint8)]), np.concatenate(offset))

    def __len__(self) -> int:
        return len(self.offset) - 1

    def take(self, idx) -> Packed:
        """The records at ``idx`` (k,) (rows, or a mask of n), in that order."""
        idx = np.asarray(idx)
        idx = np.flatnonzero(idx) if idx.dtype == bool else idx.astype(np.int64).ravel()
        start = self.offset[idx]
        size = self.offset[idx + 1] - start
        offset = np.zeros(len(idx) + 1, np.int64)
        np.cumsum(size, out=offset[1:])
        # byte j of record r comes from start[r] + (j - offset[r])
        at = np.repeat(start - offset[:-1], size) + np.arange(offset[-1], dtype=np.int64)
        return type(self)(self.data[at], offset)

    def __getitem__(self, key):
        if isinstance(key, slice):
            return self.take(np.arange(len(self))[key])
        if not isinstance(key, (int, np.integer)):
            return self.take(key)
        if not -len(self) <= key < len(self):
            raise IndexError(key)
        k = int(key) % len(self)
        return self._decode(self.data[self.offset[k]:self.offset[k + 1]].tobytes())

    def __iter__(self) -> Iterator:
        for s in range(0, len(self), DECODE_AT_ONCE):
            off = self.offset[s:s + DECODE_AT_ONCE + 1]
            raw = self.data[off[0]:off[-1]].tobytes()
            cut = (off - off[0]).tolist()
            yield from (self._decode(raw[a:b]) for a, b in zip(cut[:-1], cut[1:]))


class Strings(Packed):
    """n strings in UTF-8: reads as a sequence of ``str``, equal to any sequence of the same strings."""

    def _decode(self, raw: bytes) -> str:
        return raw.decode("utf-8")

    @classmethod
    def of(cls, items: Iterable[str]) -> Strings:
        return items if isinstance(items, Strings) else cls.of_bytes(s.encode("utf-8") for s in items)

    def __eq__(self, other) -> bool:
        if isinstance(other, Strings):
            return np.array_equal(self.offset, other.offset) and np.array_equal(self.data, other.data)
        if isinstance(other, (str, bytes)) or not isinstance(other, Sequence):
            return NotImplemented
        return len(self) == len(other) and all(a == b for a, b in zip(self, other))

    __hash__ = None  # mutable buffers: not a dict key

    def __repr__(self) -> str:
        head = ", ".join(repr(s) for s in self[:4])
        return f"Strings([{head}{', …' if len(self) > 4 else ''}], n={len(self)})"

    def __getstate__(self) -> dict:
        # the index is of this process's string hashes (PYTHONHASHSEED): another process makes its own
        return {k: v for k, v in self.__dict__.items() if k != "_index"}

    # ------------------------------------------------------------------ lookup
    _hash = staticmethod(hash)

    def _by_hash(self) -> tuple[np.ndarray, np.ndarray]:
        """The strings' hashes in ascending order and the rows they are of: 16 bytes a string, where a dict
        of string → row takes 66 (7 MB for a city's 100,000 lamp ids); made on the first lookup."""
        if "_index" not in self.__dict__:
            h = np.fromiter(map(self._hash, self), np.int64, len(self))
            order = np.argsort(h, kind="stable")
            self._index = (h[order], order)
        return self._index

    def find(self, s: str) -> int:
        """The first row holding ``s``; -1 where none does."""
        h, rows = self._by_hash()
        key = self._hash(s)
        j = int(np.searchsorted(h, key))
        while j < len(h) and h[j] == key:  # strings of equal hash follow each other
            if self[int(rows[j])] == s:
                return int(rows[j])
            j += 1
        return -1

    def rows_of(self, items: Iterable[str]) -> np.ndarray:
        """(k,) int64 rows of these strings, in that order; -1 for one not here (one search for all)."""
        items = list(items)
        h, rows = self._by_hash()
        want = np.fromiter(map(self._hash, items), np.int64, len(items))
        first = rows[np.minimum(np.searchsorted(h, want), len(h) - 1)] if len(h) else np.full(len(want), -1)
        # the first row of each hash mostly holds the string asked for; find walks on (or says there is none)
        return np.array([r if r >= 0 and self[r] == s else self.find(s) for r, s in zip(first.tolist(), items)],
                        np.int64)

    def __contains__(self, s) -> bool:
        return isinstance(s, str) and self.find(s) >= 0
