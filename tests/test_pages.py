"""Facade maps stored as pages: one EXR per run of atlases, one manifest entry per page."""

from __future__ import annotations

import json

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from nightbake import pipeline
from nightbake.config import load_scene
from nightbake.core.imageio import read_exr, read_exr_attributes, write_exr
from nightbake.store.manifest import OutputRecord, page_file, sha256_file
from nightbake.store.pages import FacadePages, pack, page_key, write_page

from conftest import write_scene


def test_a_page_holds_its_atlases_side_by_side(tmp_path):
    """Atlases of different sizes come back bit for bit from one image, each where the page's layout says,
    with its block and side; the same pixels give the same bytes; an atlas on a page with no file, or on no
    page, reads None."""
    rng = np.random.default_rng(5)
    images = [rng.random((h, w)).astype(np.float32) for h, w in ((3, 7), (11, 2), (1, 1), (6, 6), (2, 30))]
    about = [{"block": f"way/{k}", "side": "exterior"} for k in range(5)]
    path = tmp_path / page_file(page_key(10, 15))
    write_page(path, 10, images, about, "lux")
    sha = sha256_file(path)
    write_page(path, 10, images, about, "lux")
    assert sha256_file(path) == sha  # no time stamps: identical maps are identical files
    pages = FacadePages(tmp_path, {page_key(10, 15): ["key", sha], page_key(15, 20): ["key", None]}, keep=1)
    for k, img in enumerate(images):
        np.testing.assert_array_equal(pages.atlas(10 + k), img)
    assert pages.atlas(9) is None and pages.atlas(16) is None and pages.atlas(20) is None
    # what any EXR reader finds: the layout, and each atlas at its place in the one image
    page, layout = read_exr(path), json.loads(read_exr_attributes(path)["layout"])
    assert [row[0] for row in layout] == list(range(10, 15))
    for (a, x, y, w, h, block, side), img in zip(layout, images):
        assert (block, side) == (f"way/{a - 10}", "exterior")
        np.testing.assert_array_equal(page[y:y + h, x:x + w], img)
    assert read_exr_attributes(path)["units"] == "lux"


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 40), st.integers(1, 40)), min_size=1, max_size=60))
def test_packed_atlases_do_not_overlap_and_fit(shapes):
    xy, (height, width) = pack(shapes)
    used = np.zeros((height, width), np.int32)
    for (h, w), (x, y) in zip(shapes, xy):
        used[y:y + h, x:x + w] += 1
        assert x + w <= width and y + h <= height
    assert used.max() == 1 and used.sum() == sum(h * w for h, w in shapes)


def test_a_facade_map_is_one_record_of_its_pages(tmp_path):
    """The twin of L is one manifest record with an entry per page, whatever the number of atlases; the
    files of one per atlas an earlier version kept are removed when the map is written."""
    boxes = [(20.0 * i, 0.0, 20.0 * i + 8, 8, 6.0 + i) for i in range(6)]
    lamps = [dict(id=f"P{k}", x=14.0 + 20.0 * k, y=4.0, z=7.0, flux_lm=8000.0) for k in range(3)]
    scene = write_scene(tmp_path / "s", lamps, boxes=boxes, extra="[tiles]\ntexels = 64\n[photons]\nfacade_texel_m = 1.0\n")
    ws = pipeline.Workspace(load_scene(scene), tmp_path / "out")
    pipeline.run_preprocess(ws)
    stale = ws.out / "aerial_facades" / "facade_3.exr"
    write_exr(stale, np.ones((2, 2), np.float32))
    ws.manifest.outputs["L_facade_3"] = OutputRecord("aerial_facades/facade_3.exr", sha256_file(stale), {})
    pipeline.run_bake(ws)
    names = [n for n in ws.manifest.outputs if n.startswith("L_facade")]
    starts = ws.facade_pages()
    assert names == ["L_facade"] and not stale.exists()
    assert ws.prepared.atlases.n_atlases > len(starts) - 1 > 1
    pages = ws.manifest.outputs["L_facade"].info["pages"]
    assert list(pages) == [page_key(a0, a1) for a0, a1 in zip(starts[:-1].tolist(), starts[1:].tolist())]
    assert {p.name for p in (ws.out / "aerial_facades").iterdir()} == {
        page_file(p) for p, (_, sha) in pages.items() if sha is not None}


HEAP_AFTER_PAGES = """
import ctypes, sys
from pathlib import Path
import numpy as np
from nightbake.store.pages import read_page, write_page

class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                               "fsmblks", "uordblks", "fordblks", "keepcost")]
info = ctypes.CDLL(None).mallinfo2
info.restype = Info
folder, images = Path(sys.argv[1]), [np.ones((4, 4), np.float32)] * 600
def page(p):  # a page's layout of 600 atlases, its own block names: about 30 kB of text
    path = folder / f"page_{p}.exr"
    write_page(path, 600 * p, images, [{"block": f"way/{p}-{k}", "side": "exterior"} for k in range(600)], "lux")
    assert len(read_page(path)) == 600
page(0)
before = info().uordblks
for p in range(1, 61):
    page(p)
print((info().uordblks - before) / 2**20)
"""


def test_pages_written_and_read_leave_no_text_behind_in_the_process(tmp_path):
    """A page's layout is text of tens of kB, each page's its own: writing and reading 60 pages may not
    leave it in the process (OpenImageIO keeps every distinct string attribute: 2.9 MB here)."""
    import ctypes
    import subprocess
    import sys

    import pytest

    if not hasattr(ctypes.CDLL(None), "mallinfo2"):
        pytest.skip("not glibc ≥ 2.33: no mallinfo2 to count the heap's bytes in use")
    run = subprocess.run([sys.executable, "-c", HEAP_AFTER_PAGES, str(tmp_path)], capture_output=True, text=True,
                         check=True)
    assert float(run.stdout) < 0.5, run.stdout
