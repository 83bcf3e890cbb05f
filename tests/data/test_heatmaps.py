import numpy as np
import pytest

from fsg_jax.data import heatmaps
from fsg_jax.data.rects import polygon_pixels


def test_compact_patch_hand_computed():
    # horizontal rect: centre (20, 10), open point 12 px to the right -> opening 24, jaw 8
    # compact patch: 24/6 = 4 px along x (x in [18, 22]), 8/2 = 4 px across (y in [8, 12]), inclusive
    rect = np.array([[20.0, 10.0, 32.0, 10.0, 8.0, 0.9, 4]])
    maps = heatmaps.grasp_maps(rect, [0.042], (24, 40))
    ys, xs = np.nonzero(maps["owner"])
    assert set(zip(ys.tolist(), xs.tolist())) == {(y, x) for y in range(8, 13) for x in range(18, 23)}
    assert np.all(maps["owner"][ys, xs] == 5)
    assert np.all(maps["angle"][ys, xs] == 9)  # theta = 0 -> bin 9 ([0, 10) deg)
    assert np.all(maps["width"][ys, xs] == 4)  # 42 mm
    assert maps["angle"][maps["owner"] == 0].max() == 0


def test_patch_equals_polygon_of_scaled_corners():
    rng = np.random.default_rng(3)
    for _ in range(20):
        c = rng.uniform(10, 50, 2)
        th, L, h = rng.uniform(-np.pi, np.pi), rng.uniform(6, 40), rng.uniform(4, 20)
        o = c + L / 2 * np.array([np.cos(th), -np.sin(th)])
        rect = np.array([[c[0], c[1], o[0], o[1], h, 0.5, 1]])
        maps = heatmaps.grasp_maps(rect, [0.05], (60, 60))
        corners = heatmaps.compact_patch_corners(rect)[0]
        rr, cc = polygon_pixels(corners[:, 1], corners[:, 0], (60, 60))
        want = np.zeros((60, 60), bool)
        want[rr, cc] = True
        assert np.array_equal(maps["owner"] > 0, want)
        # the patch's angle bin is the rect's angle bin
        if want.any():
            assert set(np.unique(maps["angle"][want])) == {heatmaps.angle_to_bin(th)}


def test_overwrite_order_is_by_score():
    # two overlapping patches; the higher score wins regardless of input order
    a = [20.0, 10.0, 32.0, 10.0, 8.0, 0.3, 1]
    b = [21.0, 10.0, 21.0, -2.0, 8.0, 0.9, 2]  # vertical, id 2, better score
    for rects, widths in (([a, b], [0.02, 0.08]), ([b, a], [0.08, 0.02])):
        maps = heatmaps.grasp_maps(np.array(rects), widths, (24, 40))
        assert maps["owner"][10, 21] == 3 and maps["width"][10, 21] == 8
    # equal scores: later input wins (stable order)
    b2 = list(b)
    b2[5] = 0.3
    assert heatmaps.grasp_maps(np.array([a, b2]), [0.02, 0.08], (24, 40))["owner"][10, 21] == 3
    assert heatmaps.grasp_maps(np.array([b2, a]), [0.08, 0.02], (24, 40))["owner"][10, 21] == 2


def test_empty_and_bad_inputs():
    maps = heatmaps.grasp_maps(np.zeros((0, 7)), np.zeros(0), (5, 6), with_quality=True)
    assert all(m.shape == (5, 6) and not m.any() for m in maps.values())
    with pytest.raises(ValueError, match="widths_m"):
        heatmaps.grasp_maps(np.zeros((2, 7)), np.zeros(3), (5, 6))


def test_quality_target_values_and_blur():
    owner = np.zeros((41, 41), np.uint8)
    owner[10:15, 10:15] = 8  # target id 7
    owner[25:30, 25:30] = 3
    raw = heatmaps.quality_target(owner, 7, sigma_px=0)
    assert raw[12, 12] == 1.0 and raw[27, 27] == 0.25 and raw[0, 0] == 0.0
    blurred = heatmaps.quality_target(owner, 7, sigma_px=2.0)
    assert blurred[12, 12] < 1.0 and blurred[12, 12] > blurred[27, 27] > blurred[0, 0] >= 0
    np.testing.assert_allclose(blurred.sum(), raw.sum(), rtol=1e-4)  # reflect borders keep the mass here
    assert heatmaps.sigma_for_size(721) == 18.0 and heatmaps.sigma_for_size(360) == pytest.approx(18 * 360 / 721)


def test_sparse_gaussian_filter_is_scipys_bit_for_bit():
    import scipy.ndimage

    rng = np.random.default_rng(0)
    for i in range(40):  # small frames, and large ones whose filtered bands end inside the frame
        h, w = rng.integers(3, 90, 2) if i % 2 else rng.integers(90, 240, 2)
        img = np.zeros((h, w), np.float32)
        for _ in range(rng.integers(0, 4)):  # a few patches, as a quality target's raw map (0 / 0.25 / 1)
            r, c = rng.integers(0, h), rng.integers(0, w)
            img[r:r + rng.integers(1, 20), c:c + rng.integers(1, 20)] = rng.choice([0.25, 1.0])
        sigma, truncate = float(rng.uniform(0.5, 12)), float(rng.uniform(1, 4))
        want = scipy.ndimage.gaussian_filter(img, sigma, mode="reflect", truncate=truncate)
        np.testing.assert_array_equal(heatmaps.sparse_gaussian_filter(img, sigma, truncate), want)
