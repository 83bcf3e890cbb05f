"""Angle / width bins and their centres (`fsg_jax.data.bins`), against hand-computed edges and centres."""

import numpy as np
import pytest

from fsg_jax.data import bins


def test_angle_bins_round_trip_and_edges():
    b = np.arange(18)
    assert np.array_equal(bins.angle_to_bin(bins.bin_to_angle(b)), b)
    assert bins.angle_to_bin(-np.pi / 2) == 0
    assert bins.angle_to_bin(np.pi / 2) == 0  # pi-periodic: +90 deg is -90 deg
    assert bins.angle_to_bin(0.0) == 9
    assert bins.angle_to_bin(np.deg2rad(-0.5)) == 8
    assert bins.angle_to_bin(np.deg2rad(179.0)) == bins.angle_to_bin(np.deg2rad(-1.0)) == 8
    np.testing.assert_allclose(bins.bin_to_angle(9), np.deg2rad(5))


def test_width_bins_round_trip_and_clipping():
    b = np.arange(15)
    assert np.array_equal(bins.width_to_bin(bins.bin_to_width_m(b)), b)
    assert list(bins.width_to_bin([0.0, 0.0099, 0.01, 0.1495, 0.15, 0.3, -0.01])) == [0, 0, 1, 14, 14, 14, 0]
    np.testing.assert_allclose(bins.bin_to_width_m(0), 0.005)

def test_bin_centres_agree_on_host_and_device():
    """Hand values of the centres; the jax.numpy ones (float32) match the numpy ones (float64)."""
    jnp = pytest.importorskip("jax.numpy")
    np.testing.assert_allclose(bins.angle_bin_centres(), np.deg2rad(np.arange(18) * 10.0 - 85.0), atol=1e-12)
    np.testing.assert_allclose(bins.width_bin_centres_mm(), np.arange(15) * 10.0 + 5.0)
    device = bins.angle_bin_centres(18, xp=jnp)
    assert device.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(device), bins.angle_bin_centres(18), atol=2e-7)
    np.testing.assert_array_equal(np.asarray(bins.width_bin_centres_mm(16, 10.0, xp=jnp)),
                                  np.arange(16, dtype=np.float32) * 10 + 5)
    np.testing.assert_allclose(bins.bin_to_width_m(np.arange(15)) * 1000.0, bins.width_bin_centres_mm())


def test_width_units_centres_and_opening():
    """Upstream's released heads: 16 bins of 10 px (>= 150 px in bin 15), centre 10 b + 5 px; the opening of a
    px width at depth z is px z / fx in metres (and a view resized by s has s frame px per view px)."""
    np.testing.assert_array_equal(bins.width_bin_centres(16, "px"), np.arange(16) * 10.0 + 5.0)
    np.testing.assert_array_equal(bins.width_bin_centres(15, "mm"), bins.width_bin_centres_mm())
    assert bins.opening_px_mm(75.0, "px", 500.0, 0.8) == pytest.approx((75.0, 120.0))  # 75 px x 0.8 m / 500 px
    assert bins.opening_px_mm(75.0, "px", 500.0, 0.8, view_scale=2.0) == pytest.approx((150.0, 240.0))
    assert bins.opening_px_mm(75.0, "mm", 500.0, 0.8, view_scale=2.0) == pytest.approx((46.875, 75.0))
    with pytest.raises(ValueError, match="width unit must be one of"):
        bins.width_bin_centres(16, "inch")
