"""Facade maps stored as pages: one EXR per run of facade atlases.

A page is a run of consecutive atlases (:meth:`AtlasSet.pages`: at most ``[tiles]
texels``² texels). Atlases go in Morton order of their blocks within a preprocess tile, and
tile after tile along a curve of neighbours (:func:`nightbake.core.geometry.curve_ranks`), so
a page is a compact patch of the city, whatever its size: in the 100,000-lamp bench city at
most 2.0 × 3.0 km with 1,752 lamps in reach, in the 10,000-lamp one 2.0 × 2.5 km with 1,460
(with the tiles row by row, a page across a row's end spanned the city: 12 × 1 km, 8,650).
Its file ``FOLDER/page_A0_A1.exr`` is one image holding atlases A0 … A1 - 1 side by side
(:func:`pack`: rows of atlases, tallest first); its ``nightbake:layout`` attribute lists, per
atlas, [atlas, x, y, width, height, block, side], so any EXR reader can cut an atlas out. A
page that would hold only zeros has no file. The manifest keeps one record per map with each
page's key and file hash, as it does the tiles of a floor map (:mod:`nightbake.store.tiles`): a
stage remakes the pages whose key changed and links those another map holds, and the record
grows with the pages, not with the atlases. (One image, not a multi-part file of an atlas each:
OpenEXR holds every part's buffers open until the file closes, about 100 kB a part.)
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from nightbake.core.imageio import read_exr_and_attributes, write_exr
from nightbake.core.recent import Recent
from nightbake.store.manifest import page_file


def page_key(a0: int, a1: int) -> str:
    """How the manifest names the page of atlases ``a0:a1``: "A0_A1"."""
    return f"{a0}_{a1}"


def page_atlases(page: str) -> tuple[int, int]:
    """The atlases ``a0, a1`` of page "A0_A1"."""
    a0, a1 = page.split("_")
    return int(a0), int(a1)


def pack(shapes: list[tuple[int, int]]) -> tuple[np.ndarray, tuple[int, int]]:
    """Places for images of (height, width) ``shapes`` side by side in one image: rows as wide as a square
    of their area (at least the widest), filled tallest first. Returns (k, 2) [x, y] corners and the
    image's (height, width)."""
    h = np.array([s[0] for s in shapes], np.int64)
    w = np.array([s[1] for s in shapes], np.int64)
    width = max(int(w.max()), math.ceil(math.sqrt(float((h * w).sum()))))
    xy = np.zeros((len(shapes), 2), np.int64)
    x = y = row = 0
    for k in np.argsort(-h, kind="stable"):
        if x + w[k] > width:
            x, y, row = 0, y + row, 0
        xy[k] = x, y
        x, row = x + int(w[k]), max(row, int(h[k]))
    return xy, (y + row, width)


def write_page(path: Path, a0: int, images: list[np.ndarray], about: list[dict], units: str) -> None:
    """Atlases ``a0``, ``a0 + 1``, … (their (h, w) float32 images; ``about`` each: its block and side)
    packed into one page file."""
    xy, shape = pack([img.shape for img in images])
    page = np.zeros(shape, np.float32)
    layout = []
    for k, (img, (x, y)) in enumerate(zip(images, xy.tolist())):
        page[y:y + img.shape[0], x:x + img.shape[1]] = img
        layout.append([a0 + k, x, y, img.shape[1], img.shape[0], about[k]["block"], about[k]["side"]])
    write_exr(path, page, attributes={"units": units, "layout": json.dumps(layout, separators=(",", ":"))})


def read_page(path: Path) -> dict[int, np.ndarray]:
    """Atlas → its (h, w) float32 image, of a page file :func:`write_page` wrote."""
    page, attributes = read_exr_and_attributes(path)
    layout = json.loads(attributes["layout"])
    return {a: page[y:y + h, x:x + w].copy() for a, x, y, w, h, *_ in layout}  # copies: a kept atlas keeps no page


class FacadePages:
    """A paged facade map read a page at a time: ``atlas(a)`` gives atlas a's (h, w) lux, or None where
    its page has no file (all zeros). The last ``keep`` pages read stay in memory."""

    def __init__(self, folder: Path, pages: dict[str, list], keep: int = 8):
        self._bounds = sorted(page_atlases(p) for p in pages)
        self._starts = np.array([b[0] for b in self._bounds], np.int64)
        self._lit = {b for b in self._bounds if pages[page_key(*b)][1] is not None}
        self._page = Recent(lambda b: read_page(folder / page_file(page_key(*b))), keep)

    def atlas(self, a: int) -> np.ndarray | None:
        i = int(np.searchsorted(self._starts, a, side="right")) - 1
        if i < 0 or a >= self._bounds[i][1] or self._bounds[i] not in self._lit:
            return None
        return self._page(self._bounds[i])[a]
