"""Constants the host and the kernels share, defined here once and given to every kernel build
as ``-D`` defines (so a constant can never differ between Python and OpenCL)."""

from __future__ import annotations

from nightbake.core import shadows

EDGE_NEAR = 30.0  # a texel closer to its lamp than this many texels takes the finer pattern (see gather.cl)


def defines() -> dict[str, int | float]:
    """The ``-D`` defines of every program build."""
    return {"MAX_EDGES": shadows.MAX_EDGES, "SHADOW_TILE": shadows.TILE, "EDGE_NEAR": f"{EDGE_NEAR}f"}
