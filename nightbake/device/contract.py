"""The host ↔ kernel contract: every constant and struct that Python and the OpenCL kernels share.

Each is written once, here (tolerances in nightbake/tolerances.py), and reaches every kernel build
from nightbake/device/runtime.py: constants as ``-D`` defines (:func:`defines`), structs as C
declarations that pyopencl generates from their numpy dtypes (:data:`STRUCTS`). The kernels define
none of them; tests/test_contract.py keeps it so.
"""

from __future__ import annotations

import numpy as np

from nightbake import tolerances as tol

# ----------------------------------------------------------------------------- ray hits
PRIM_SKY, PRIM_FLOOR = -1, -2  # a hit's primitive when it is no triangle: nothing in reach; the floor z = 0

# ----------------------------------------------------------------------------- buildings
MAT_WALL, MAT_ROOF, MAT_GLASS, MAT_UNDERSIDE = 0, 1, 2, 3  # a triangle's material (core/geometry.py)
BVH_DEPTH = 64  # the deepest binary BVH the kernels traverse (their stack takes three pushes a level)
LEAF_BITS = 4   # a BVH leaf is coded -1 - (first << LEAF_BITS | count): at most 2^LEAF_BITS - 1 triangles

# ----------------------------------------------------------------------------- lamps
KIND_ISOTROPIC, KIND_COSINE, KIND_TABLE = 0, 1, 2  # profile kinds (photometry/profile.py)
# share of emitted directions drawn uniformly over the sphere: the sampling pdf stays positive
# everywhere, so estimates that divide by it (E[1/pdf] = 4π) have bounded variance
DEFENSIVE = 0.01

# ----------------------------------------------------------------------------- texels and packets
BLOCK = 4               # texels along a block side: a block's BLOCK² texels are the lanes of float16 arithmetic
LANES = BLOCK * BLOCK   # rays in a packet, texels in a block
AERIAL_TILE = 16        # the aerial map bins lamps in squares of this many texels, a work-group each
AERIAL_STRIP = 8        # texels a work-item of the aerial kernel sums, as one float8 (AVX2's width)
SHADOW_TILE = 16        # texels along a tile of shadow polygons (a multiple of BLOCK)
MAX_EDGES = 5           # a triangle clipped by two parallel planes keeps at most five sides
EDGE_NEAR = 30.0        # a texel closer to its lamp than this many texels takes the finer pattern (gather.cl)

# ----------------------------------------------------------------------------- photon ledger
LEDGER_ENERGIES = ("emitted", "absorbed", "escaped", "outside", "bounced", "stored", "direct")  # quanta
LEDGER_COUNTS = ("n_floor", "n_facade")  # photons stored on the floor, on facades
LEDGER = LEDGER_ENERGIES + LEDGER_COUNTS  # a photon's row of the ledger (L_<NAME> in the kernels)

# ----------------------------------------------------------------------------- structs
# a profile's kind, sizes and offsets into the profiles' data array (photometry/profile.py: pack): 64
# bytes, one cache line
PROFILE_HEAD = np.dtype([(name, np.int32) for name in (
    "kind", "nt", "np", "theta", "phi", "cd", "lut_t", "n_lut_t", "lut_p", "n_lut_p", "alias_p", "alias_i",
    "cos_theta", "cell_p", "cd4", "octa")])
# what a photon meets (photons.cl): reach, BVH size, albedo image placement, materials, path limits
PHOTON_SCENE = np.dtype([
    ("seed", np.uint32), ("r_max", np.float32), ("n_nodes", np.int32),
    ("ax0", np.float32), ("ay0", np.float32), ("atx", np.float32), ("aty", np.float32),
    ("ac0", np.int32), ("ar0", np.int32), ("aw", np.int32), ("ah", np.int32),  # the albedo's window
    ("floor_albedo", np.float32), ("facade_albedo", np.float32), ("roof_albedo", np.float32),
    ("glass_ior", np.float32),
    ("specular_depth", np.int32), ("diffuse_bounces", np.int32), ("store_direct", np.int32)])
# the lamps' floor slots of a gather launch (gather.cl): size, reach, highest roof, shadow polygons or rays
FLOOR_SLOTS = np.dtype([
    ("n_slots", np.int32), ("side", np.int32), ("texel", np.float32), ("r_max", np.float32),
    ("z_top", np.float32), ("raster", np.int32), ("tiles_x", np.int32)])
STRUCTS = {"ProfileHead": PROFILE_HEAD, "PhotonScene": PHOTON_SCENE, "FloorSlots": FLOOR_SLOTS}


def struct(dtype: np.dtype, **fields) -> np.ndarray:
    """A struct of ``dtype`` to pass by value to a kernel (0-d array), every field given by name."""
    missing = set(dtype.names) - set(fields)
    if missing:
        raise TypeError(f"struct fields missing: {', '.join(sorted(missing))}")
    out = np.zeros((), dtype)
    for name, value in fields.items():
        out[name] = value
    return out


# ----------------------------------------------------------------------------- the splat kernel
SPLAT_WEIGHT_C = "inline float splat_weight(float d2, float kr2) { return fmax(0.0f, 1.0f - d2 * kr2); }\n"


def splat_weight(d2: np.ndarray, kr2: float) -> np.ndarray:
    """K = max(0, 1 - d²/r²) of a photon splat at squared distance ``d2`` (kr2 = 1/r²), as
    ``splat_weight`` of the kernels (SPLAT_WEIGHT_C): the weights the normalisers sum."""
    return np.maximum(0.0, 1.0 - d2 * kr2)


# ----------------------------------------------------------------------------- the build
def defines() -> dict[str, int | float]:
    """The ``-D`` defines of every program build."""
    ledger = {f"L_{name.upper()}": i for i, name in enumerate(LEDGER)}
    return {
        "NB_CONTRACT": 1,
        "PRIM_SKY": PRIM_SKY, "PRIM_FLOOR": PRIM_FLOOR,
        "MAT_ROOF": MAT_ROOF, "MAT_GLASS": MAT_GLASS,
        "BVH_STACK": 3 * BVH_DEPTH, "LEAF_BITS": LEAF_BITS,
        "KIND_ISOTROPIC": KIND_ISOTROPIC, "KIND_COSINE": KIND_COSINE, "KIND_TABLE": KIND_TABLE,
        "DEFENSIVE": DEFENSIVE,
        "BLOCK": BLOCK, "LANES": LANES, "AERIAL_TILE": AERIAL_TILE, "AERIAL_STRIP": AERIAL_STRIP,
        "SHADOW_TILE": SHADOW_TILE,
        "MAX_EDGES": MAX_EDGES, "EDGE_NEAR": EDGE_NEAR,
        "LEDGER": len(LEDGER), **ledger,
        **{name: getattr(tol, name) for name in (
            "FLOOR_EPS", "SPAWN_OFFSET", "SHADOW_OFFSET", "LAMP_GAP", "DET_EPS", "BARY_EPS", "TINY", "HUGE",
            "ATAN_EPS", "VERTICAL_EPS2", "THETA_SLACK", "ABOVE_FLOOR", "XY_DET_EPS")},
    }


def c_literal(value: int | float) -> str:
    """``value`` as OpenCL C: floats single precision (the decimal repr, so the float is the same
    one a literal in the source gave), negative numbers in parentheses (they stay one operand)."""
    text = f"{value!r}f" if isinstance(value, float) else str(int(value))
    return f"({text})" if value < 0 else text
