"""Every numeric tolerance of nightbake, each with why it has its value.

The kernels' tolerances reach them as ``-D`` defines (nightbake/device/contract.py), so the host
and the device never disagree about one. Changing a value changes results: the golden image and
the oracle tests tell by how much. Units: metres unless said.
"""

# ----------------------------------------------------------------------------- rays (kernels, oracles)
FLOOR_EPS = 1e-4       # the floor sits this far below z = 0 for rays: buildings' undersides win the tie
SPAWN_OFFSET = 1e-4    # a photon reflected or bounced restarts this far along the normal: it misses its own surface
SHADOW_OFFSET = 1e-3   # facade shadow rays leave the surface this far along its normal: it does not shadow itself
LAMP_GAP = 1e-6        # shadow rays stop this fraction short of the lamp: a triangle touching the lamp hides nothing
DET_EPS = 1e-20        # a ray-triangle determinant below this: the ray runs parallel to the plane (or degenerate)
BARY_EPS = 1e-7        # barycentric slack: a ray through an edge shared by two triangles hits one (no cracks)
TINY = 1e-30           # magnitudes below this count as zero where they would divide (directions, lengths, pow)
HUGE = 1e30            # the inverse of a zero direction component: huge but finite, so slabs never see 0 · ∞
ATAN_EPS = 1e-37       # atan2's denominator floor (a normal float): atan2(0, 0) is 0, not 0 / 0
VERTICAL_EPS2 = 1e-24  # a photon direction with less horizontal length² is vertical: it never leaves its reach
THETA_SLACK = 1e-6     # rad: a table profile emits this far past its measured θ (float32 angles err by ~3e-7)
ABOVE_FLOOR = 1e-3     # a point this high is above the floor: masks seek the roofs over it, rays start there
XY_DET_EPS = 1e-12     # m²: a triangle of smaller xy determinant is vertical: no extent seen from above

# ----------------------------------------------------------------------------- geometry
MIN_AREA_M2 = 1e-8     # m²: triangles smaller than this cannot be hit and are dropped
REPEAT_DECIMALS = 5    # triangles whose corners agree to this many decimals (10 µm) are one triangle given twice
TOUCH_M = 0.01         # footprints closer than this belong to the same block
COURTYARD_STEP_M = 0.05    # a wall's footprint segment is probed this far outward for a courtyard
COURTYARD_OVERLAP_M = 1e-3  # a probe that runs longer than this inside a courtyard makes an interior wall
DIV_EPS = 1e-12        # divisors that may vanish are at least this (the quotient is masked out there)

# ----------------------------------------------------------------------------- shadow polygons
SLAB_EPS = 1e-300      # an edge whose height over the plane changes less than this crosses no slab plane
SHADOW_REL_FAR = 1e-5  # the sliver at the lamp left out of a shadow (its shadow lies beyond any receiver)
EDGE_EPS = 1e-12       # texels: a shadow polygon's edge shorter than this has no direction and is dropped
POLY_AREA_EPS = 1e-9   # texels²: shadow polygons smaller than this shade nothing and are dropped

# ----------------------------------------------------------------------------- texel grids and atlases
SNAP_EPS = 1e-9        # texels: a span this close to a whole number of texels is that number (no sliver texel)
LATTICE_EPS = 1e-6     # texels: grids whose corners are this close to a common lattice share it
TEXEL_REL_EPS = 1e-12  # relative: texel sizes this close are the same texel
UV_DET_EPS = 1e-12     # texels²: a triangle of smaller UV determinant has no texels (no UV → surface map)
UV_AREA_EPS = 1e-9     # texels²: a triangle of smaller UV area takes the nominal texel area
WEIGHT_EPS = 1e-9      # an atlas lookup whose bilinear weights in its chart sum to less takes the nearest texel

# ----------------------------------------------------------------------------- photometry and light
THETA_SLACK_F64 = 1e-12  # rad: the host's profile (float64) emits this far past its measured θ
PLANE_DECIMALS = 9       # degrees: C-plane angles unfolded by symmetry are rounded to this many decimals...
PLANE_EPS_DEG = 1e-7     # ...and planes closer than this are one
MIN_LAMP_HEIGHT = 1e-3   # the paper's facade dimming divides by the lamp height: at least this
MIN_QUANTUM = 1e-300     # lm: a photon energy quantum is at least this (a lamp of zero flux divides by it)
