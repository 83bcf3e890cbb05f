"""`fsg_jax.baselines`: upstream's post-processing and grasp detection of the released GG-CNN / GR-ConvNet,
against scikit-image (which upstream calls) and hand-computed cases."""

import numpy as np
import pytest

from fsg_jax import baselines as B

skimage = pytest.importorskip("skimage")
from skimage.feature import peak_local_max  # noqa: E402
from skimage.filters import gaussian  # noqa: E402


def test_post_process_equals_upstream_skimage_calls():
    rng = np.random.default_rng(0)
    pos, cos, sin, width = (rng.normal(size=(37, 41)).astype(np.float32) for _ in range(4))
    q, angle, opening = B.post_process(pos, cos, sin, width)
    # upstream: gaussian(x, sigma, preserve_range=True) of Q, atan2(sin, cos) / 2 and 150 x width
    np.testing.assert_allclose(q, gaussian(pos, 2.0, preserve_range=True), rtol=0, atol=1e-6)
    np.testing.assert_allclose(angle, gaussian(np.arctan2(sin, cos) / 2.0, 2.0, preserve_range=True), atol=1e-6)
    np.testing.assert_allclose(opening, gaussian(width * 150.0, 1.0, preserve_range=True), atol=1e-4)


def test_gaussian_of_a_constant_and_of_an_edge_pixel():
    """'nearest' mode: a constant map stays constant (no darkening at the border); a delta in the corner
    keeps the mass of the kernel reflected onto it (hand-computed from the 1-D sampled Gaussian)."""
    q, _, _ = B.post_process(np.full((9, 9), 0.7), np.ones((9, 9)), np.zeros((9, 9)), np.zeros((9, 9)))
    np.testing.assert_allclose(q, 0.7, atol=1e-12)
    delta = np.zeros((30, 30))
    delta[0, 0] = 1.0
    k = np.exp(-0.5 * (np.arange(-8, 9) / 2.0) ** 2)
    k /= k.sum()
    want00 = k[:9].sum() ** 2  # per axis, taps -8..0 all read pixel 0 (replicated); separable
    q, _, _ = B.post_process(delta, np.ones_like(delta), np.zeros_like(delta), np.zeros_like(delta))
    assert q[0, 0] == pytest.approx(want00, rel=1e-9)


def test_best_peak_equals_peak_local_max():
    rng = np.random.default_rng(1)
    for trial in range(6):
        q = gaussian(rng.random((70, 90)), 3.0) * rng.uniform(0.2, 1.6)
        want = peak_local_max(q, min_distance=20, threshold_abs=0.2, num_peaks=1)
        got = B.best_peak(q)
        if len(want) == 0:
            assert got is None, trial
        else:
            assert got == tuple(int(v) for v in want[0]), trial
    # below the threshold, or only near the border: no grasp
    assert B.best_peak(np.full((60, 60), 0.1)) is None
    edge = np.zeros((60, 60))
    edge[5, 30] = 1.0
    assert B.best_peak(edge) is None and len(peak_local_max(edge, 20, 0.2, num_peaks=1)) == 0


def test_centre_crop_geometry_and_decode():
    v = B.CentreCrop.of_frame((480, 640), 224)
    assert (v.top, v.left, v.crop) == (128, 208, 224)  # upstream's CameraData crop of a 640 x 480 frame
    assert v.to_frame(0, 0) == (208.0, 128.0)
    small = B.CentreCrop.of_frame((40, 60), 64)  # smaller than the view: its short side, resized up
    assert (small.top, small.left, small.crop) == (0, 10, 40)
    assert small.to_frame(-0.5, -0.5) == (10 - 0.5, -0.5)  # pixel edges map to pixel edges
    # a Q bump at view (30, 40): the grasp is there, with the smoothed angle and 150 x width
    q = np.zeros((64, 64), np.float32)
    q[30, 40] = 50.0
    maps = {"pos": q, "cos": np.full_like(q, np.cos(0.8)), "sin": np.full_like(q, np.sin(0.8)),
            "width": np.full_like(q, 0.2)}
    view = B.CentreCrop(10, 20, 64, 64)
    g = B.decode(maps, view)
    assert (g["view_row"], g["view_col"]) == (30, 40) and (g["x"], g["y"]) == (60.0, 40.0)
    assert g["theta"] == pytest.approx(0.4) and g["width_px"] == pytest.approx(30.0)
    assert g["jaw_px"] == pytest.approx(15.0)
    assert B.decode({**maps, "pos": q * 0}, view) is None


def test_network_input_normalisation():
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, (50, 70, 3), dtype=np.uint8)
    depth = rng.integers(400, 900, (50, 70)).astype(np.uint16)
    view = B.CentreCrop.of_frame(depth.shape, 40)
    x = B.network_input(rgb, depth, view, 4)
    crop_d = depth[5:45, 15:55] / 1000.0
    crop_c = rgb[5:45, 15:55] / 255.0
    np.testing.assert_allclose(x[0, ..., 0], np.clip(crop_d - crop_d.mean(), -1, 1), atol=1e-6)
    np.testing.assert_allclose(x[0, ..., 1:], crop_c - crop_c.mean(), atol=1e-6)
    assert B.network_input(rgb, depth, view, 1).shape == (1, 40, 40, 1)
    with pytest.raises(ValueError, match="input channels"):
        B.network_input(rgb, depth, view, 2)


def test_fill_missing_depth_keeps_valid_pixels():
    d = np.full((20, 20), 600, np.uint16)
    d[8:11, 8:11] = 0
    f = B.fill_missing_depth(d)
    np.testing.assert_array_equal(f[d > 0], 600)
    np.testing.assert_allclose(f[8:11, 8:11], 600, rtol=1e-4)
