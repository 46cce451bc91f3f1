"""The browser view: ``city.html`` beside the glb, the quickest way to look at a bake.

The page loads the glb beside it with three.js, shipped beside it too (``nightbake-viewer.js``: three.js
and web/viewer.js bundled by ``make viewer``), so it needs no network; it has orbit controls and an
exposure slider, and shows each surface lit by its lightmap as nightbake compose would. A browser refuses
a page opened as file:// the file beside it: the page then says so and takes the glb dropped on it.
"""

from __future__ import annotations

import html
import math
import shutil
from pathlib import Path

from nightbake.core.imageio import atomic_path, write_text
from nightbake.exports.gltf import QUANTITY

WEB = Path(__file__).parent / "web"
SCRIPT = "nightbake-viewer.js"


def write_page(folder: Path, glb: str, title: str, exposure: float) -> Path:
    """``folder/NAME.html`` for ``folder/GLB`` (and the script beside it); ``exposure`` per cd/m²."""
    with atomic_path(folder / SCRIPT) as tmp:
        shutil.copyfile(WEB / SCRIPT, tmp)
    page = (WEB / "page.html").read_text(encoding="utf-8").format(
        title=html.escape(title), glb=html.escape(glb), script=SCRIPT, quantity=html.escape(QUANTITY.split(";")[0]),
        log_exposure=f"{math.log10(min(max(exposure, 1e-3), 100.0)):.2f}")
    path = folder / f"{Path(glb).stem}.html"
    write_text(path, page)
    return path
