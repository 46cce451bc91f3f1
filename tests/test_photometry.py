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


@pytest.mark.parametrize("n", [8, 9, 64])
def test_the_octahedral_map_puts_the_nadir_at_its_centre_and_reads_its_nodes_back(n):
    from nightbake.photometry.profile import octahedral_coords, octahedral_directions, octahedral_intensity

    d = octahedral_directions(n)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, rtol=1e-12)
    s = np.linspace(-1, 1, n + 1)
    u, v = np.meshgrid(s, s)
    lower = np.abs(u) + np.abs(v) < 1 - 1e-12
    assert np.all(d[..., 2][lower] < 0) and np.all(d[..., 2][~lower] >= -1e-12)  # the floor's half is whole
    for corner in (d[0, 0], d[0, -1], d[-1, 0], d[-1, -1]):
        np.testing.assert_allclose(corner, [0, 0, 1], atol=1e-12)  # the zenith
    if n % 2 == 0:
        np.testing.assert_allclose(d[n // 2, n // 2], [0, 0, -1], atol=1e-12)
    # the map of a node's direction is the node (up to the fold's seams, which name one direction twice)
    cu, cv = octahedral_coords(d)
    inner = (np.abs(u) + np.abs(v) < 1 - 1e-9) | ((np.abs(u) < 1 - 1e-9) & (np.abs(v) < 1 - 1e-9))
    np.testing.assert_allclose(cu[inner], u[inner], atol=1e-12)
    np.testing.assert_allclose(cv[inner], v[inner], atol=1e-12)
    values = np.random.default_rng(n).uniform(0, 1, (n + 1, n + 1))
    back = octahedral_intensity(values, d)  # the bilinear lookup gives every node its value back
    np.testing.assert_allclose(back[inner], values[inner], rtol=1e-12, atol=1e-12)


def test_the_resampled_lookup_converges_on_the_exact_one(sample_profile):
    from nightbake.photometry.profile import octahedral_intensity

    d = np.random.default_rng(1).normal(size=(100_000, 3))
    exact = sample_profile.intensity_dir(d)
    lower = d[:, 2] < 0
    worst, mean = [], []
    for n in (32, 64, 128, 256):
        err = np.abs(octahedral_intensity(sample_profile.octahedral_nodes(n), d) - exact)
        worst.append(err.max() / exact.max())
        mean.append(err[lower].mean() / exact[lower].mean())
        # the error the bake says, from the cells' centres, is the largest one 10⁵ directions find
        assert 0.5 * worst[-1] < sample_profile.resampling_error(n) < 2 * worst[-1]
    # first order at the table's kinks and the cut-off, second order between them
    assert all(a / b > 1.8 for a, b in zip(worst, worst[1:])), worst
    assert all(a / b > 3.0 for a, b in zip(mean, mean[1:])), mean
    assert worst[-1] < 0.01 and mean[-1] < 1e-3, (worst, mean)  # 256, the default: under 1 % anywhere
    flat = from_table("FLAT", [0, 45, 90, 180], [0, 90, 360], np.full((4, 3), 100.0))
    assert flat.resampling_error(16) < 1e-12  # a constant is any blend of itself
