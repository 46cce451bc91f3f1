"""The triangles near a place, found block by block: no stage after preprocess passes over a city's triangles.

Preprocess stores the triangles block after block, the blocks in the Morton order of their atlases
(:func:`in_block_order`), with each block's range of triangles and the box around them
(:class:`BlockIndex`). The triangles stay in the prepared file (:class:`nightbake.core.imageio.FileArray`),
so a query reads the triangles of the blocks it finds and no others: a group of lamps, a floor tile's
masks and a page of facades hold the triangles within their reach, not the city's.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from nightbake.core.geometry import Buildings
from nightbake.core.shadows import BoxGrid, boxes_near

BLOCK_CELL_M = 64.0  # cell of the grid over the blocks' boxes
BOXES_KEPT = 1 << 17  # triangles whose boxes a query keeps for the next (20 bytes each, and an entry per block)


def in_block_order(b: Buildings, block_order: np.ndarray) -> Buildings:
    """``b`` with its triangles sorted by the rank of their block in ``block_order`` (B,), keeping the order
    of each block's own triangles."""
    rank = np.empty(len(block_order), np.int64)
    rank[block_order] = np.arange(len(block_order))
    return b.subset(np.argsort(rank[b.block], kind="stable"))


def ranges(first: np.ndarray, count: np.ndarray) -> np.ndarray:
    """The indices first[k] … first[k] + count[k] - 1 of every k, concatenated (int64)."""
    first, count = np.asarray(first, np.int64), np.asarray(count, np.int64)
    return np.repeat(first - np.cumsum(count) + count, count) + np.arange(int(count.sum()))


@dataclass(frozen=True)
class BlockIndex:
    """Where each block's triangles lie (the triangles are stored block after block) and their box."""

    first: np.ndarray  # (B,) int64: the block's first triangle
    count: np.ndarray  # (B,) int64: its triangles
    box: np.ndarray    # (B, 6) float32: x, y, z minima then maxima of its triangles' corners (+inf, -inf: none)

    @classmethod
    def of(cls, b: Buildings) -> BlockIndex:
        """The index of ``b``, whose blocks' triangles must be contiguous (:func:`in_block_order`)."""
        n_blocks = len(b.block_names)
        count = np.bincount(b.block, minlength=n_blocks).astype(np.int64)
        first = np.zeros(n_blocks, np.int64)
        box = np.tile(np.array([np.inf] * 3 + [-np.inf] * 3, np.float32), (n_blocks, 1))
        if len(b):
            start = np.flatnonzero(np.r_[True, b.block[1:] != b.block[:-1]])
            blk = b.block[start]
            if len(np.unique(blk)) != len(blk):
                raise ValueError("the triangles are not in block order")
            first[blk] = start
            box[blk, :3] = np.minimum.reduceat(b.triangles.min(axis=1), start)
            box[blk, 3:] = np.maximum.reduceat(b.triangles.max(axis=1), start)
        return cls(first, count, box)

    @property
    def z_max(self) -> float:
        """The highest corner of any triangle (0 without any)."""
        return float(self.box[:, 5].max()) if (self.count > 0).any() else 0.0


class NearTriangles:
    """The triangles near a place, read block by block from buildings stored in block order."""

    def __init__(self, buildings: Buildings, index: BlockIndex, cell: float = BLOCK_CELL_M):
        self.b, self.index = buildings, index
        box = index.box
        self.blocks = BoxGrid(box[:, :2], box[:, 3:5], box[:, 2], cell, keep=index.count > 0)
        self._boxes: OrderedDict[int, np.ndarray] = OrderedDict()  # block → its triangles' boxes, last used last
        self._held = 0  # triangles in _boxes

    def triangles_of(self, blocks: np.ndarray) -> np.ndarray:
        """(k,) int64 ascending: the triangles of ``blocks``."""
        blocks = np.asarray(blocks, np.int64)
        return np.sort(ranges(self.index.first[blocks], self.index.count[blocks]))

    def near(self, x: float, y: float, radius: float, z_below: float = np.inf) -> np.ndarray:
        """What ``TriangleGrid(triangles).near`` answers: the triangles whose xy box comes within ``radius``
        of (x, y) (square test) and that reach below ``z_below``, sorted."""
        blk = self.blocks.near(x, y, radius, z_below)
        blk = blk[np.argsort(self.index.first[blk], kind="stable")]  # their triangles in ascending order
        box = self._triangle_boxes(blk)
        k = ranges(self.index.first[blk], self.index.count[blk])
        return k[boxes_near(box[:, :2], box[:, 2:4], box[:, 4], x, y, radius, z_below)]

    def _triangle_boxes(self, blocks: np.ndarray) -> np.ndarray:
        """(k, 5) float32 x lo, y lo, x hi, y hi, z lo of the triangles of ``blocks``, block after block: the
        boxes of the blocks used last are kept (neighbouring queries share most of their blocks)."""
        first, count = self.index.first, self.index.count
        missing = np.array([b for b in blocks.tolist() if b not in self._boxes], np.int64)
        if len(missing):
            tri = self.b.triangles[ranges(first[missing], count[missing])]
            box = np.concatenate([tri[:, :, :2].min(axis=1), tri[:, :, :2].max(axis=1), tri[:, :, 2:].min(axis=1)], 1)
            for b, part in zip(missing.tolist(), np.split(box, np.cumsum(count[missing])[:-1])):
                self._boxes[b] = part
                self._held += len(part)
        for b in blocks.tolist():
            self._boxes.move_to_end(b)
        out = np.concatenate([self._boxes[b] for b in blocks.tolist()] + [np.zeros((0, 5), np.float32)])
        while self._held > BOXES_KEPT and len(self._boxes) > len(blocks):
            self._held -= len(self._boxes.popitem(last=False)[1])
        return out

    def in_boxes(self, boxes: np.ndarray) -> np.ndarray:
        """(k,) int64 ascending: the triangles of every block whose xy box meets one of ``boxes`` (n, 4)
        (x lo, y lo, x hi, y hi): all a kernel working inside those boxes can hit."""
        blocks = [self.blocks.near((x0 + x1) / 2, (y0 + y1) / 2, max(x1 - x0, y1 - y0) / 2)
                  for x0, y0, x1, y1 in np.asarray(boxes, np.float64)]
        return self.triangles_of(np.unique(np.concatenate(blocks + [np.zeros(0, np.int64)])))
