"""Profiles emit exactly their flux; table interpolation, symmetry and sampling are consistent."""

import math

import numpy as np
import pytest

from nightbake.photometry.profile import COSINE, TABLE, Profile, cosine, from_table, isotropic
from nightbake.photometry.write import street_luminaire_ies


def sphere_integral(profile, n_theta=400, n_phi=16):
    """∫ I dω by Gauss-Legendre in cos θ on each hemisphere (split at the horizon) × midpoint in φ.

    Exact for the analytic lobes (polynomials in cos θ of degree < 2·n_theta, constant in φ).
    """
    x, w = np.polynomial.legendre.leggauss(n_theta)
    total = 0.0
    phi = (np.arange(n_phi) + 0.5) * 2 * math.pi / n_phi
    for lo, hi in ((0.0, 1.0), (-1.0, 0.0)):  # cos θ: lower then upper hemisphere
        c = 0.5 * (hi - lo) * x + 0.5 * (hi + lo)
        i = profile.intensity(np.arccos(c)[:, None], phi[None, :])
        total += 0.5 * (hi - lo) * (w[:, None] * i).sum() * 2 * math.pi / n_phi
    return total


def table_integral(profile, n=8):
    """∫ I sin θ dθ dφ cell by cell: n-point Gauss in θ, 2-point Gauss in φ (the interpolant is linear in φ)."""
    x, w = np.polynomial.legendre.leggauss(n)
    x2, w2 = np.polynomial.legendre.leggauss(2)
    ta, tb = profile.theta[:-1, None], profile.theta[1:, None]
    pa, pb = profile.phi[:-1, None], profile.phi[1:, None]
    t = (0.5 * (tb - ta) * x + 0.5 * (ta + tb)).ravel()
    wt = (0.5 * (tb - ta) * w).ravel()
    p = (0.5 * (pb - pa) * x2 + 0.5 * (pa + pb)).ravel()
    wp = (0.5 * (pb - pa) * w2).ravel()
    return float((profile.intensity(t[:, None], p[None, :]) * (wt * np.sin(t))[:, None] * wp[None, :]).sum())


@pytest.mark.parametrize("profile", [isotropic(), cosine(0), cosine(1), cosine(2.5), cosine(12), cosine(200)])
def test_builtin_profiles_emit_exactly_one_lumen(profile):
    assert abs(sphere_integral(profile) - 1.0) < 1e-4


def test_cosine_is_a_full_cutoff_lobe():
    p = cosine(3)
    assert p.kind == COSINE
    assert p.intensity(math.pi / 2 + 1e-6, 0.0) == 0.0
    np.testing.assert_allclose(p.intensity(0.0, 0.0), 4 / (2 * math.pi))  # I0 = Φ (N+1) / 2π


def test_table_flux_is_exact_for_its_interpolant():
    th = np.array([0, 10, 35, 60, 80, 90.0])
    ph = np.array([0, 90, 180, 270, 360.0])
    rng = np.random.default_rng(3)
    cd = rng.uniform(50, 400, (len(th), len(ph)))
    cd[:, -1] = cd[:, 0]
    prof = from_table("t", th, ph, cd)
    assert abs(table_integral(prof) - 1.0) < 1e-9  # normalised to 1 lm by the closed-form cell integral
    raw = Profile(TABLE, "raw", theta=np.radians(th), phi=np.radians(ph), candela=cd)
    assert abs(prof.meta["integrated_lm"] / table_integral(raw) - 1.0) < 1e-9


def test_generated_street_ies_round_trips(tmp_path):
    from nightbake.photometry.ies import read_ies

    f = tmp_path / "street.ies"
    f.write_text(street_luminaire_ies("TEST", 9000.0, 0.8))
    p = read_ies(f)
    assert p.kind == TABLE
    assert abs(p.meta["integrated_lm"] / 9000.0 - 1) < 1e-3            # luminaire output, as asked
    assert abs(p.meta["declared_lm"] - 9000.0 / 0.8) < 0.1             # the lamp's lumens = output / LOR
    # full cut-off and street-side throw: C90 brighter than the house side C270 at 60°
    t = math.radians(60)
    assert p.intensity(t, math.radians(90)) > 1.5 * p.intensity(t, math.radians(270))
    assert p.intensity(math.radians(95), 0.0) == 0.0


@pytest.mark.parametrize("second_deg", [2.2250738585e-313, 1e-3])  # a denormal step, a step too fine
def test_angles_too_close_for_the_kernel_tables_are_refused(second_deg):
    theta = [0.0, second_deg, 90.0, 135.0, 180.0]
    with pytest.raises(ValueError, match="too close for the kernel tables"):
        from_table("close.ies", theta, [0.0, 360.0], np.full((5, 2), 100.0))
    from_table("fine.ies", [0.0, 0.01, 90.0, 135.0, 180.0], [0.0, 360.0], np.full((5, 2), 100.0))


def test_kernel_tables_hold_each_bins_interval_and_each_cells_corners():
    from nightbake.photometry.profile import _cell_corners, _interval_lut

    a = np.radians(np.r_[0.0, 1.0, 2.5, 3.0, 10.0, 45.0, 90.0])
    rows, inv_bin = _interval_lut(a)
    start = np.arange(len(rows)) / inv_bin
    i = rows[:, 0].astype(int)
    # a bin's start lies in its interval (the last interval takes what is beyond it)
    assert np.all(a[i] <= start + 1e-12) and np.all((start < a[i + 1]) | (i == len(a) - 2))
    np.testing.assert_array_equal(rows[:, 1:], np.stack([a[i + 1], a[i], a[np.minimum(i + 2, len(a) - 1)]],
                                                        1).astype(np.float32))
    cd = np.arange(12.0).reshape(3, 4)
    corners = _cell_corners(cd)
    assert corners.shape == (2, 4, 4)
    np.testing.assert_array_equal(corners[1, 2], [cd[1, 2], cd[1, 3], cd[2, 2], cd[2, 3]])
