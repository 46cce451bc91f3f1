"""Luminous intensity distributions I(θ, φ) in candela.

Angles follow type C photometry: θ is measured from the nadir (straight down,
0..π) and φ is the C-plane angle, counter-clockwise from the luminaire's C0
direction seen from above (0..2π). A lamp's orientation (``azimuth_deg`` of
its C0 plane, counter-clockwise from +x; ``tilt_deg`` raising its C90 side)
maps world directions into this frame (:func:`world_to_local`).

Three kinds share one interface and one kernel layout (:func:`pack`):

- ``isotropic``: I = Φ / 4π;
- ``cosine:N``: full cut-off lobe I = I0 cosᴺθ below the horizon, 0 above,
  I0 = Φ (N + 1) / 2π;
- ``table``: measured candela on a (θ, φ) grid (IES / EULUMDAT), bilinear
  between the measured angles, 0 outside the measured θ range.

Profiles are normalised to emit 1 lm; a lamp multiplies by its flux. The aerial bake can read
a table resampled once on an octahedral map of the sphere instead (:func:`octahedral_intensity`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from nightbake.device.contract import DEFENSIVE, PROFILE_HEAD
from nightbake.device.contract import KIND_COSINE as COSINE, KIND_ISOTROPIC as ISOTROPIC, KIND_TABLE as TABLE
from nightbake.tolerances import PLANE_DECIMALS, PLANE_EPS_DEG, THETA_SLACK_F64


@dataclass(frozen=True)
class Profile:
    """A 1-lm intensity distribution; see module docstring for the angles.

    For ``TABLE``: ``theta`` (nθ,) and ``phi`` (nφ,) float64 radians,
    increasing, φ spanning [0, 2π] with the last column equal to the first
    (nφ = 2 for rotational symmetry); ``candela`` (nθ, nφ) float64 per lumen.
    ``meta`` holds what the file said (name, declared lumens, ...).
    """

    kind: int
    name: str
    exponent: float = 0.0
    theta: np.ndarray | None = None
    phi: np.ndarray | None = None
    candela: np.ndarray | None = None
    meta: dict = field(default_factory=dict, compare=False)

    # ----------------------------------------------------------------- evaluation
    def intensity(self, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """I(θ, φ) in cd per lm of output; θ, φ radians, any broadcastable shape."""
        theta, phi = np.broadcast_arrays(np.asarray(theta, np.float64), np.asarray(phi, np.float64))
        if self.kind == ISOTROPIC:
            return np.full(theta.shape, 1.0 / (4.0 * math.pi))
        if self.kind == COSINE:
            c = np.cos(theta)
            i0 = (self.exponent + 1.0) / (2.0 * math.pi)
            return np.where(c > 0.0, i0 * np.power(np.clip(c, 0.0, 1.0), self.exponent), 0.0)
        return _bilinear(self.theta, self.phi, self.candela, theta, np.mod(phi, 2.0 * math.pi))

    def intensity_dir(self, d_local: np.ndarray) -> np.ndarray:
        """I for (..., 3) direction vectors in the luminaire frame (need not be unit)."""
        theta, phi = direction_angles(d_local)
        return self.intensity(theta, phi)

    def octahedral_nodes(self, n: int) -> np.ndarray:
        """(n + 1, n + 1) float64 cd/lm at the nodes of an n × n octahedral map (:func:`octahedral_directions`),
        made once per n: every tile of L reads them."""
        made = self.__dict__.setdefault("_octahedral", {})  # a cache beside the frozen fields
        if n not in made:
            made[n] = self.intensity_dir(octahedral_directions(n))
        return made[n]

    def resampling_error(self, n: int) -> float:
        """How far the n × n octahedral map strays from the profile: the largest |I_map - I| over the peak I,
        at the centres of its cells, where a bilinear blend strays most."""
        c = (np.arange(n) + 0.5) / n * 2.0 - 1.0
        d = octahedral_point(*np.meshgrid(c, c))
        nodes, exact = self.octahedral_nodes(n), self.intensity_dir(d)
        peak = max(float(nodes.max()), float(exact.max()))
        return float(np.abs(octahedral_intensity(nodes, d) - exact).max()) / peak if peak > 0 else 0.0

    @cached_property
    def theta_reach(self) -> float:
        """The largest angle from the nadir at which the profile emits (radians): π/2 or less for a
        full cut-off optic, which lights nothing above the lamp."""
        if self.kind == ISOTROPIC:
            return math.pi
        if self.kind == COSINE:
            return math.pi / 2
        lit = np.flatnonzero((self.candela > 0).any(axis=1))
        if not len(lit):
            return 0.0
        k = int(lit[-1])
        return float(self.theta[min(k + 1, len(self.theta) - 1)])

    # ----------------------------------------------------------------- integrals
    def flux(self) -> float:
        """Φ = ∫∫ I sinθ dθ dφ in lm, exact for the interpolant (analytic kinds: 1)."""
        if self.kind != TABLE:
            return 1.0
        return float(self.cell_flux().sum())

    def cell_flux(self) -> np.ndarray:
        """(nθ-1, nφ-1) exact flux of the bilinear interpolant over each grid cell."""
        th, ph, cd = self.theta, self.phi, self.candela
        ta, tb = th[:-1, None], th[1:, None]
        dphi = np.diff(ph)[None, :]
        # φ-average of the cell's two columns at θa and θb (bilinear → linear in φ)
        ia = 0.5 * (cd[:-1, :-1] + cd[:-1, 1:])
        ib = 0.5 * (cd[1:, :-1] + cd[1:, 1:])
        # ∫ [ia + (ib-ia)(θ-θa)/Δθ] sinθ dθ over [θa, θb], in closed form
        s0 = np.cos(ta) - np.cos(tb)
        dt = tb - ta
        s1 = -dt * np.cos(tb) + np.sin(tb) - np.sin(ta)
        return (ia * s0 + (ib - ia) * s1 / dt) * dphi

    def flux_between(self, theta_lo: float, theta_hi: float, n: int = 4096) -> float:
        """Flux emitted with θ in [theta_lo, theta_hi] (fine midpoint quadrature), lm."""
        t = theta_lo + (np.arange(n) + 0.5) * (theta_hi - theta_lo) / n
        p = (np.arange(720) + 0.5) * (2 * math.pi / 720)
        i = self.intensity(t[:, None], p[None, :])
        return float((i * np.sin(t)[:, None]).sum() * (theta_hi - theta_lo) / n * (2 * math.pi / 720))

    # ----------------------------------------------------------------- sampling
    @cached_property
    def table(self) -> SamplingTable:
        """2-D CDF over the grid cells (table profiles) for importance sampling."""
        if self.kind != TABLE:
            raise ValueError(f"{self.name} is sampled in closed form")
        return SamplingTable.from_cells(self.theta, self.phi, self.cell_flux())

    def pdf(self, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """Density of :meth:`sample` w.r.t. solid angle, sr⁻¹: positive over the whole sphere."""
        uniform = np.full(np.broadcast(theta, phi).shape, 1.0 / (4.0 * math.pi))
        if self.kind == ISOTROPIC:
            return uniform
        # a 1-lm cosine lobe is its own pdf (sampled exactly)
        lobe = self.intensity(theta, phi) if self.kind == COSINE else self.table.pdf(theta, phi)
        return (1.0 - DEFENSIVE) * lobe + DEFENSIVE * uniform

    def sample(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map (n, 4) uniforms in [0, 1) to directions (θ, φ) radians; mirrors the kernel.

        A share ``DEFENSIVE`` of the draws (u0 < DEFENSIVE) is uniform over the sphere,
        the rest follow the profile (exactly for cosine lobes, by the cell CDF for tables).
        """
        u = np.asarray(u, np.float64)
        uniform = np.ones(len(u), bool) if self.kind == ISOTROPIC else u[:, 0] < DEFENSIVE
        theta, phi = np.empty(len(u)), np.empty(len(u))
        uu = u[uniform, 0] if self.kind == ISOTROPIC else u[uniform, 0] / DEFENSIVE  # u0 reused, rescaled
        theta[uniform] = np.arccos(np.clip(1.0 - 2.0 * uu, -1.0, 1.0))
        phi[uniform] = 2.0 * math.pi * u[uniform, 1]
        rest = ~uniform
        if rest.any():
            v = u[rest].copy()
            v[:, 0] = np.minimum((v[:, 0] - DEFENSIVE) / (1.0 - DEFENSIVE), np.nextafter(1.0, 0.0))
            if self.kind == TABLE:
                theta[rest], phi[rest] = self.table.sample(v)
            else:
                cos_t = np.power(1.0 - v[:, 0], 1.0 / (self.exponent + 1.0))
                theta[rest], phi[rest] = np.arccos(np.clip(cos_t, -1.0, 1.0)), 2.0 * math.pi * v[:, 1]
        return theta, phi


@dataclass(frozen=True)
class SamplingTable:
    """Piecewise-constant pdf over (θ, φ) cells, uniform in (cos θ, φ) within a cell.

    Cells are drawn in O(1) by Walker's alias method: cell k (row-major over the
    (nθ-1) × (nφ-1) grid) is kept with probability ``alias_prob[k]``, else its
    ``alias[k]`` is taken.
    """

    theta: np.ndarray
    phi: np.ndarray
    cell_prob: np.ndarray   # (nθ-1, nφ-1)
    alias_prob: np.ndarray  # (K,)
    alias: np.ndarray       # (K,) int64

    @classmethod
    def from_cells(cls, theta: np.ndarray, phi: np.ndarray, weight: np.ndarray) -> SamplingTable:
        w = np.clip(np.asarray(weight, np.float64), 0.0, None)
        total = w.sum()
        if not total > 0:
            raise ValueError("profile emits no light")
        prob = w / total
        keep, alias = _alias_table(prob.ravel())
        return cls(np.asarray(theta, np.float64), np.asarray(phi, np.float64), prob, keep, alias)

    def cell_solid_angle(self) -> np.ndarray:
        """(nθ-1, nφ-1) solid angle of each cell, sr."""
        ct = np.cos(self.theta)
        return (ct[:-1] - ct[1:])[:, None] * np.diff(self.phi)[None, :]

    def pdf(self, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """Density w.r.t. solid angle, sr⁻¹, at directions (θ, φ) radians."""
        theta = np.asarray(theta, np.float64)
        phi = np.mod(np.asarray(phi, np.float64), 2 * math.pi)
        i = np.clip(np.searchsorted(self.theta, theta, side="right") - 1, 0, len(self.theta) - 2)
        j = np.clip(np.searchsorted(self.phi, phi, side="right") - 1, 0, len(self.phi) - 2)
        inside = (theta >= self.theta[0]) & (theta <= self.theta[-1])
        return np.where(inside, self.cell_prob[i, j] / self.cell_solid_angle()[i, j], 0.0)

    def sample(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map (n, 4) uniforms in [0,1) to directions (θ, φ); mirrors the kernel.

        u0 picks a cell slot, u1 decides between the slot and its alias, u2 and u3
        place the direction uniformly in (cos θ, φ) within the cell.
        """
        u = np.asarray(u, np.float64)
        k = np.minimum((u[:, 0] * len(self.alias)).astype(np.int64), len(self.alias) - 1)
        cell = np.where(u[:, 1] < self.alias_prob[k], k, self.alias[k])
        i, j = np.divmod(cell, len(self.phi) - 1)
        ca, cb = np.cos(self.theta[i]), np.cos(self.theta[i + 1])
        theta = np.arccos(np.clip(ca + u[:, 2] * (cb - ca), -1.0, 1.0))
        phi = self.phi[j] + u[:, 3] * (self.phi[j + 1] - self.phi[j])
        return theta, phi


def _alias_table(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vose's alias table for probabilities p (K,): keep-probabilities and aliases."""
    k = len(p)
    scaled = p * k
    keep = np.ones(k)
    alias = np.arange(k)
    small = [i for i in range(k) if scaled[i] < 1.0]
    large = [i for i in range(k) if scaled[i] >= 1.0]
    while small and large:
        s, g = small.pop(), large.pop()
        keep[s], alias[s] = scaled[s], g
        scaled[g] -= 1.0 - scaled[s]
        (small if scaled[g] < 1.0 else large).append(g)
    return keep, alias


# ----------------------------------------------------------------------------- helpers

def direction_angles(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 3) luminaire-frame directions → (θ from nadir, φ CCW from C0), radians."""
    d = np.asarray(d, np.float64)
    theta = np.arctan2(np.hypot(d[..., 0], d[..., 1]), -d[..., 2])
    phi = np.mod(np.arctan2(d[..., 1], d[..., 0]), 2 * math.pi)
    return theta, phi


def world_to_local(azimuth_deg: np.ndarray, tilt_deg: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations taking world directions into each luminaire's frame.

    world = Rz(azimuth) · Rx(tilt) · local, so local = Rx(-tilt) · Rz(-azimuth) · world.
    """
    a = np.radians(np.asarray(azimuth_deg, np.float64))
    t = np.radians(np.asarray(tilt_deg, np.float64))
    ca, sa, ct, st = np.cos(a), np.sin(a), np.cos(t), np.sin(t)
    z, o = np.zeros_like(a), np.ones_like(a)
    rz_inv = np.stack([np.stack([ca, sa, z], -1), np.stack([-sa, ca, z], -1), np.stack([z, z, o], -1)], -2)
    rx_inv = np.stack([np.stack([o, z, z], -1), np.stack([z, ct, st], -1), np.stack([z, -st, ct], -1)], -2)
    return rx_inv @ rz_inv


def _bilinear(th: np.ndarray, ph: np.ndarray, cd: np.ndarray, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(th, theta, side="right") - 1, 0, len(th) - 2)
    j = np.clip(np.searchsorted(ph, phi, side="right") - 1, 0, len(ph) - 2)
    ft = np.clip((theta - th[i]) / (th[i + 1] - th[i]), 0.0, 1.0)
    fp = np.clip((phi - ph[j]) / (ph[j + 1] - ph[j]), 0.0, 1.0)
    v = ((1 - ft) * ((1 - fp) * cd[i, j] + fp * cd[i, j + 1])
         + ft * ((1 - fp) * cd[i + 1, j] + fp * cd[i + 1, j + 1]))
    inside = (theta >= th[0] - THETA_SLACK_F64) & (theta <= th[-1] + THETA_SLACK_F64)
    return np.where(inside, v, 0.0)


def unfold_planes(phi_deg: np.ndarray, candela: np.ndarray, symmetry: str) -> tuple[np.ndarray, np.ndarray]:
    """Expand measured C-planes to φ ∈ [0, 360] (last column = first) by the file's symmetry.

    ``phi_deg`` (m,) stored plane angles, ``candela`` (nθ, m). ``symmetry``:
    ``"none"``, ``"rotational"`` (one plane), ``"c0"`` (mirror about the
    C0–C180 plane: I(φ) = I(-φ)), ``"c90"`` (mirror about C90–C270:
    I(φ) = I(180° - φ)) or ``"quadrant"`` (both).
    """
    phi_deg = np.asarray(phi_deg, np.float64)
    if symmetry == "rotational":
        return np.array([0.0, 360.0]), np.repeat(candela[:, :1], 2, axis=1)
    angles, cols = list(np.mod(phi_deg, 360.0)), list(range(len(phi_deg)))
    if symmetry in ("c0", "quadrant"):
        angles, cols = angles + [np.mod(-a, 360.0) for a in angles], cols + cols
    if symmetry in ("c90", "quadrant"):
        angles, cols = angles + [np.mod(180.0 - a, 360.0) for a in angles], cols + cols
    a = np.round(np.array(angles), PLANE_DECIMALS)
    order = np.lexsort((np.array(cols), a))
    a, c = a[order], np.array(cols)[order]
    keep = np.concatenate([[True], np.diff(a) > PLANE_EPS_DEG])
    a, c = a[keep], c[keep]
    if a[0] != 0.0:
        raise ValueError(f"the C-planes do not unfold to one at 0° (first is {a[0]:g}°)")
    return np.append(a, 360.0), candela[:, np.append(c, c[0])]


def isotropic() -> Profile:
    return Profile(ISOTROPIC, "isotropic")


def cosine(n: float) -> Profile:
    return Profile(COSINE, f"cosine:{n:g}", exponent=float(n))


def from_table(name: str, theta_deg: np.ndarray, phi_deg: np.ndarray, candela: np.ndarray,
               meta: dict | None = None) -> Profile:
    """A table profile normalised to 1 lm; ``meta['candela_scale']`` keeps cd per lm of the file.
    ValueError when the kernels cannot carry it (values beyond the float range, angles too close)."""
    theta = np.radians(np.asarray(theta_deg, np.float64))
    phi = np.radians(np.asarray(phi_deg, np.float64))
    cd = np.asarray(candela, np.float64)
    raw = Profile(TABLE, name, theta=theta, phi=phi, candela=cd)
    with np.errstate(over="ignore", invalid="ignore"):
        flux = raw.flux()
    if not (np.isfinite(cd).all() and math.isfinite(flux)):
        raise ValueError("the candela values (× the file's multipliers) overflow the float range")
    for angles in (theta, phi):
        _interval_lut(angles)
    meta = dict(meta or {})
    meta["integrated_lm"] = flux
    if not flux > 0:
        return Profile(TABLE, name, theta=theta, phi=phi, candela=cd, meta=meta)
    return Profile(TABLE, name, theta=theta, phi=phi, candela=cd / flux, meta=meta)


LUT_MAX = 1 << 16


def _interval_lut(a: np.ndarray) -> tuple[np.ndarray, float]:
    """Uniform bins over [0, a[-1]], none wider than the narrowest interval → (bins, 4) rows of the
    interval i holding each bin's start and the angles a[i + 1], a[i], a[i + 2] (the last clamped):
    the kernel reads one row, and one comparison finishes the search and picks the interval's ends."""
    step = float(np.diff(a).min())
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        bins = a[-1] / step
    n = int(math.ceil(bins)) + 1 if bins < LUT_MAX else LUT_MAX + 1  # bins is inf for a denormal step
    if n > LUT_MAX:
        raise ValueError(f"angles {math.degrees(step):.2g}° apart are too close for the kernel tables")
    i = np.clip(np.searchsorted(a, np.arange(n) * step, side="right") - 1, 0, len(a) - 2)
    return np.stack([i, a[i + 1], a[i], a[np.minimum(i + 2, len(a) - 1)]], 1).astype(np.float32), 1.0 / step


def _cell_corners(cd: np.ndarray) -> np.ndarray:
    """(nθ - 1, nφ, 4) candela at the corners (i, j), (i, j + 1), (i + 1, j), (i + 1, j + 1) of each cell
    (the last column repeats its neighbour's, unused): one read per lookup instead of four."""
    right = np.concatenate([cd[:, 1:], cd[:, -1:]], 1)
    return np.stack([cd[:-1], right[:-1], cd[1:], right[1:]], -1)


def octahedral_directions(n: int) -> np.ndarray:
    """(n + 1, n + 1, 3) unit luminaire-frame directions of the nodes of an n × n octahedral map of the
    sphere, [row v, column u] for u, v from -1 to 1: the nadir at the centre, the lower hemisphere the
    diamond |u| + |v| ≤ 1, the upper one folded into the corners (so the floor's directions are whole)."""
    s = np.linspace(-1.0, 1.0, n + 1)
    return octahedral_point(*np.meshgrid(s, s))


def octahedral_point(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(..., 3) unit luminaire-frame directions of points (u, v) in [-1, 1]² of the octahedral map."""
    w = 1.0 - np.abs(u) - np.abs(v)  # toward the nadir
    d = np.stack([*_fold(u, v, w < 0), -w], -1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _fold(u: np.ndarray, v: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The octahedral map's fold of the upper hemisphere into the corners, where ``up``: its own inverse."""
    return (np.where(up, (1.0 - np.abs(v)) * np.copysign(1.0, u), u),
            np.where(up, (1.0 - np.abs(u)) * np.copysign(1.0, v), v))


def octahedral_coords(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) in [-1, 1]² of (..., 3) luminaire-frame directions (any length > 0) on the octahedral map
    of :func:`octahedral_directions`."""
    d = np.asarray(d, np.float64)
    x, y, w = d[..., 0], d[..., 1], -d[..., 2]
    a = np.abs(x) + np.abs(y) + np.abs(w)
    return _fold(x / a, y / a, w < 0)


def octahedral_intensity(nodes: np.ndarray, d: np.ndarray) -> np.ndarray:
    """I (cd/lm) toward (..., 3) luminaire-frame directions, bilinear between the (n + 1, n + 1) values
    ``nodes`` of a profile at :func:`octahedral_directions` (n): the resampled lookup's reference."""
    n = nodes.shape[0] - 1
    u, v = octahedral_coords(d)
    fu, fv = (u + 1.0) * (0.5 * n), (v + 1.0) * (0.5 * n)
    i, j = np.clip(fu.astype(np.int64), 0, n - 1), np.clip(fv.astype(np.int64), 0, n - 1)
    tu, tv = fu - i, fv - j
    return ((1 - tv) * ((1 - tu) * nodes[j, i] + tu * nodes[j, i + 1])
            + tv * ((1 - tu) * nodes[j + 1, i] + tu * nodes[j + 1, i + 1]))


def pack(profiles: tuple[Profile, ...] | list[Profile], octahedral: int = 0
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Kernel layout of a list of profiles.

    Returns ``head`` (P,) ``PROFILE_HEAD`` (nightbake/device/contract.py): kind, counts and offsets
    into ``data``; ``param`` (P, 4) float32
    (cosine exponent, θ-LUT bins per radian, φ-LUT bins per radian, 0) and
    ``data`` float32 holding, per table profile: θ, φ (radians), candela
    (cd/lm, nθ×nφ row-major), the θ and φ interval LUTs, the alias table
    (keep-probabilities, aliases as floats) of the cells, cos θ (nθ) and the
    cells' probabilities ((nθ-1)×(nφ-1)); with ``octahedral`` = n > 0 also the profile resampled on an
    n × n octahedral map: its (n + 1)² nodes, row-major (head field ``octa``).
    """
    n = max(len(profiles), 1)
    head = np.zeros(n, PROFILE_HEAD)
    param = np.zeros((n, 4), np.float32)
    chunks: list[np.ndarray] = []
    offset = 0
    for p, prof in enumerate(profiles):
        head["kind"][p] = prof.kind
        param[p, 0] = prof.exponent
        if prof.kind != TABLE:
            continue
        t = prof.table
        lut_t, inv_t = _interval_lut(prof.theta)
        lut_p, inv_p = _interval_lut(prof.phi)
        # each part of the data and the head's field that holds where it starts
        parts = {"theta": prof.theta, "phi": prof.phi, "cd": prof.candela.ravel(), "lut_t": lut_t.ravel(),
                 "lut_p": lut_p.ravel(), "cd4": _cell_corners(prof.candela).ravel(),
                 "alias_p": t.alias_prob, "alias_i": t.alias.astype(np.float64), "cos_theta": np.cos(prof.theta),
                 "cell_p": t.cell_prob.ravel()}
        if octahedral:
            parts["octa"] = prof.octahedral_nodes(octahedral).ravel()
        offs = offset + np.concatenate([[0], np.cumsum([len(x) for x in parts.values()])])
        sizes = {"nt": len(prof.theta), "np": len(prof.phi), "n_lut_t": len(lut_t), "n_lut_p": len(lut_p)}
        for name, value in {**dict(zip(parts, offs)), **sizes}.items():
            head[name][p] = value
        param[p, 1:3] = (inv_t, inv_p)
        chunks += [x.astype(np.float32) for x in parts.values()]
        offset = int(offs[-1])
    data = np.concatenate(chunks) if chunks else np.zeros(1, np.float32)
    return head, param, data
