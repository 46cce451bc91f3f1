"""What a request costs before anything is allocated: texels, rays and bytes.

Every stage asks :func:`require` about the arrays its parameters imply; a request
that cannot be held in this machine's memory, or indexed by the kernels' 32-bit
indices, is refused with a message that names its cause (the key and its value)
and the estimate, instead of a MemoryError after many GiB, an integer overflow
or a crash in a library.
"""

from __future__ import annotations

import ctypes
import functools
import math
import os
from pathlib import Path

from nightbake.errors import NightbakeError

MAX_INDEX = 2**31 - 1  # the kernels index their buffers with 32-bit ints
MAX_RAYS = 1e13        # days of work on any machine this runs on: surely a typo
MAX_COORD_M = 1e8      # world x, y: no projection goes beyond ±2e7 m; more is a unit mistake
# peak bytes per element, measured on runs (the maps a stage keeps at once, its copies for writing)
BYTES_PER_FLOOR_TEXEL = 24   # a window of L or I: its remaining twin, the EXR copy, the lookups of compose
DISK_PER_FLOOR_TEXEL = 8     # the tiles of a floor map and of its twin (L_remaining; I's coverage), float32, at most
BYTES_PER_ATLAS_TEXEL = 64   # trace, near its lamps: owner, chart, normaliser, photon sums, kernel copies
BYTES_PER_STORED_ATLAS_TEXEL = 24  # on disk: owner and chart, the facade twins, the cache's and I's pages
BYTES_PER_EXPORTED_TEXEL = 256  # the glTF export: where each texel lies (float64), its light, the lightmaps
BYTES_PER_PIXEL = 400        # compose: rays, hits, shading (float64, glass rays), image and PNG
BYTES_PER_WINDOW_TEXEL = 48  # measure: the lux grid (float64), the mask, the aerial bake and its copies
BYTES_PER_SLOT_TEXEL = 40    # trace: gather output, masks, photon sums (int64) and the slot copies
ATLAS_PACKING = 2.0          # xatlas atlases hold about twice the surface (charts, padding), measured


def memory_bytes() -> int:
    """Physical memory of this machine."""
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # not POSIX: assume a modest machine
        return 8 << 30


def cores() -> int:
    """CPU cores this process may run on."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def size(n: float) -> str:
    """Bytes as a short human figure."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} PiB"


def require(count: float, what: str, cause: str, bytes_each: float, hint: str = "",
            where: str | Path | None = None, line: int | None = None, limit: float = MAX_INDEX) -> None:
    """Refuse ``count`` elements (``what``: "texels in L") of ``bytes_each`` that ``cause`` asks for
    ("[aerial] texel_m = 1e-05") when they exceed ``limit`` or this machine's memory."""
    total = count * bytes_each
    mem = memory_bytes()
    if math.isfinite(total) and count <= limit and total <= mem:
        return
    why = f"more than the {limit:.3g} the kernels can index" if not count <= limit else \
        f"{size(total)}; this machine has {size(mem)}"
    raise NightbakeError(f"{cause} gives {count:.3g} {what} ({why})" + (f": {hint}" if hint else ""), where, line)


def require_disk(count: float, what: str, cause: str, bytes_each: float, folder: Path, hint: str = "",
                 where: str | Path | None = None, line: int | None = None) -> None:
    """Refuse ``count`` elements of ``bytes_each`` stored in ``folder`` when they exceed the free space
    of its file system (tiled maps need not fit in memory, but their tiles must fit on disk)."""
    import shutil

    total = count * bytes_each
    p = Path(folder)
    while not p.exists() and p != p.parent:
        p = p.parent
    free = shutil.disk_usage(p).free
    if math.isfinite(total) and total <= free:
        return
    raise NightbakeError(f"{cause} gives {count:.3g} {what} ({size(total)} on disk; {p} has {size(free)} free)"
                         + (f": {hint}" if hint else ""), where, line)


def grid_texels(width_m: float, height_m: float, texel_m: float) -> float:
    """Texels of a grid covering width × height metres (float: never overflows)."""
    return (math.ceil(width_m / texel_m) + 1.0) * (math.ceil(height_m / texel_m) + 1.0)


@functools.cache
def _glibc(name: str):
    try:
        return getattr(ctypes.CDLL(None), name)  # glibc's
    except (OSError, AttributeError):  # another C library: its own policy
        return None


MMAP_THRESHOLD = 1 << 20  # bytes from which an allocation is mapped on its own, and unmapped when freed
M_MMAP_THRESHOLD = -3  # mallopt's parameter (malloc.h)


@functools.cache
def map_large_arrays() -> None:
    """Map every allocation of MMAP_THRESHOLD or more on its own, once a process. glibc raises that
    threshold to the largest block freed (up to 32 MB), after which a tile's or page's arrays are cut from
    the heap, and what they leave between longer-lived blocks stays resident (RssAnon between facade
    pages: 36 MB more for a 10,000-lamp city, 43 MB for a 100,000-lamp one). The price is a fresh
    page-fault per page of each such array: the 100,000-lamp city's facade bake takes about 6 s more
    (22–23 s against 17 s, peaking at 143 MB against 167–171 MB)."""
    mallopt = _glibc("mallopt")
    if mallopt is not None:
        mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)


def release_freed_memory() -> None:
    """Give the pages the C heap holds free back to the system. The arrays of one tile or page are freed
    into the heap, whose resident size would otherwise stay at its high-water mark, and that mark
    creeps up with the number of tiles and pages a stage writes."""
    trim = _glibc("malloc_trim")
    if trim is not None:
        trim(0)
